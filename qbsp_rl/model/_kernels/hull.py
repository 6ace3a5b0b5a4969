"""Convex hulls of 2-D point sets for the BSP process (``docs/bsp-process.md`` §1.6/§5).

Andrew's monotone chain behind an Akl-Toussaint pre-filter, with quickhull for what the filter leaves;
``geometry`` holds what is measured and sampled on a hull once it is built.
"""
import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def cross(ox, oy, ax, ay, bx, by):
    """z of (a - o) x (b - o): > 0 when o, a, b turn counter-clockwise."""
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


_FILTER_BLOCK = 256  # points per block of _keep_outside's flag pass


@njit(cache=True, nogil=True, inline="always")
def _compact_block(s, e, k, polyi, npoly, work):
    """Move the ids i of the block [s, e) whose flag work[i] is set to work[k:], except the polygon's own
    vertices (flagged by rounding on a thin polygon; :func:`_append_polygon` adds them); returns the new k.
    The write position k never passes the read position i."""
    for i in range(s, e):
        if work[i] != 0:
            vert = False
            for q in range(npoly):
                vert = vert or polyi[q] == i
            if not vert:
                work[k] = i
                k += 1
    return k


@njit(cache=True, nogil=True, inline="always")
def _append_polygon(k, polyi, npoly, work):
    for j in range(npoly):
        work[k] = polyi[j]
        k += 1
    return k


@njit(cache=True, nogil=True)
def _keep_outside_many(px, py, n, polyi, npoly, work):
    """:func:`_keep_outside` for a polygon of more than 8 vertices (the edges in an array)."""
    E = np.empty((4, npoly))
    for j in range(npoly):
        jn = (j + 1) % npoly
        E[0, j] = px[polyi[j]]
        E[1, j] = py[polyi[j]]
        E[2, j] = px[polyi[jn]] - E[0, j]
        E[3, j] = py[polyi[jn]] - E[1, j]
    k = 0
    for s in range(0, n, _FILTER_BLOCK):
        e = min(n, s + _FILTER_BLOCK)
        for i in range(s, e):
            x = px[i]
            y = py[i]
            o = False
            for j in range(npoly):
                o |= E[2, j] * (y - E[1, j]) - E[3, j] * (x - E[0, j]) < 0.0
            work[i] = o
        k = _compact_block(s, e, k, polyi, npoly, work)
    return _append_polygon(k, polyi, npoly, work)


@njit(cache=True, nogil=True)
def _keep_outside(px, py, n, polyi, npoly, work):
    """Write to work[:k] the points 0..n-1 outside the closed convex CCW polygon ``polyi[:npoly]``
    (point ids), then the polygon's own vertices; returns k. A point inside or on the boundary
    that is not a vertex is a convex combination of vertices, so it is never a hull vertex.

    Block by block, a branch-free pass writes each point's flag (outside some edge) into ``work`` at the
    point's own position, then a second pass compacts the flagged ids to the front (the write position
    never passes the read position). The edges are scalars, padded to 8 with null edges (a null edge
    has every point on it: never outside)."""
    if npoly > 8:
        return _keep_outside_many(px, py, n, polyi, npoly, work)
    # unrolled on purpose: the same loop over an edge array took 108 µs against 64 at 30,000 points
    ax0 = ax1 = ax2 = ax3 = ax4 = ax5 = ax6 = ax7 = 0.0
    ay0 = ay1 = ay2 = ay3 = ay4 = ay5 = ay6 = ay7 = 0.0
    ex0 = ex1 = ex2 = ex3 = ex4 = ex5 = ex6 = ex7 = 0.0
    ey0 = ey1 = ey2 = ey3 = ey4 = ey5 = ey6 = ey7 = 0.0
    for j in range(npoly):
        jn = (j + 1) % npoly
        x0 = px[polyi[j]]
        y0 = py[polyi[j]]
        dx = px[polyi[jn]] - x0
        dy = py[polyi[jn]] - y0
        if j == 0:
            ax0, ay0, ex0, ey0 = x0, y0, dx, dy
        elif j == 1:
            ax1, ay1, ex1, ey1 = x0, y0, dx, dy
        elif j == 2:
            ax2, ay2, ex2, ey2 = x0, y0, dx, dy
        elif j == 3:
            ax3, ay3, ex3, ey3 = x0, y0, dx, dy
        elif j == 4:
            ax4, ay4, ex4, ey4 = x0, y0, dx, dy
        elif j == 5:
            ax5, ay5, ex5, ey5 = x0, y0, dx, dy
        elif j == 6:
            ax6, ay6, ex6, ey6 = x0, y0, dx, dy
        else:
            ax7, ay7, ex7, ey7 = x0, y0, dx, dy
    k = 0
    for s in range(0, n, _FILTER_BLOCK):
        e = min(n, s + _FILTER_BLOCK)
        for i in range(s, e):
            x = px[i]
            y = py[i]
            work[i] = ((ex0 * (y - ay0) - ey0 * (x - ax0) < 0.0) | (ex1 * (y - ay1) - ey1 * (x - ax1) < 0.0)
                       | (ex2 * (y - ay2) - ey2 * (x - ax2) < 0.0) | (ex3 * (y - ay3) - ey3 * (x - ax3) < 0.0)
                       | (ex4 * (y - ay4) - ey4 * (x - ax4) < 0.0) | (ex5 * (y - ay5) - ey5 * (x - ax5) < 0.0)
                       | (ex6 * (y - ay6) - ey6 * (x - ax6) < 0.0) | (ex7 * (y - ay7) - ey7 * (x - ax7) < 0.0))
        k = _compact_block(s, e, k, polyi, npoly, work)
    return _append_polygon(k, polyi, npoly, work)


@njit(cache=True, nogil=True, inline="always")
def _lex_less(px, py, i, j):
    return px[i] < px[j] or (px[i] == px[j] and py[i] < py[j])


@njit(cache=True, nogil=True)
def _quickhull(px, py, work, k):
    """Reduce the candidates work[:k] to the hull's vertices (distinct points, in no particular order);
    returns their count.

    Quickhull with an explicit stack: the chord between the lexicographic extremes L and R splits the
    candidates into those right of L→R and right of R→L (the two chains of the CCW hull); a chord's
    farthest candidate C is a vertex, and only the candidates right of A→C or of C→B can be vertices
    beyond it (a candidate right of both would be farther than C). Each step is a 3-way partition of the
    chord's segment of ``work`` in place. Unlike a filter with fixed directions, the chords follow the
    data: a far outlier that takes several compass extremes (LunarLander-v3's angle, its leg contacts)
    no longer leaves most points outside the filter polygon (docs/algorithm.md §7.1, session 15).
    """
    lo = 0
    hi = 0
    for t in range(1, k):
        i = work[t]
        if _lex_less(px, py, i, work[lo]):
            lo = t
        if _lex_less(px, py, work[hi], i):
            hi = t
    L = work[lo]
    R = work[hi]
    if px[L] == px[R] and py[L] == py[R]:
        work[0] = L
        return 1
    cap = 2 * k + 2
    stack = np.empty((cap, 4), np.int64)
    verts = np.empty(k + 2, np.int64)
    verts[0] = L
    verts[1] = R
    nv = 2
    # [right of L→R | right of R→L | neither]
    a = 0
    mid = 0
    b = k
    ax = px[L]
    ay = py[L]
    bx = px[R]
    by = py[R]
    while mid < b:
        i = work[mid]
        cr = cross(ax, ay, bx, by, px[i], py[i])
        if cr < 0.0:
            work[mid] = work[a]
            work[a] = i
            a += 1
            mid += 1
        elif cr > 0.0:
            mid += 1
        else:
            b -= 1
            work[mid] = work[b]
            work[b] = i
    stack[0, 0] = L
    stack[0, 1] = R
    stack[0, 2] = 0
    stack[0, 3] = a
    stack[1, 0] = R
    stack[1, 1] = L
    stack[1, 2] = a
    stack[1, 3] = mid
    top = 2
    while top > 0:
        top -= 1
        A = stack[top, 0]
        B = stack[top, 1]
        s = stack[top, 2]
        e = stack[top, 3]
        if e <= s:
            continue
        ax = px[A]
        ay = py[A]
        bx = px[B]
        by = py[B]
        C = work[s]
        best = cross(ax, ay, bx, by, px[C], py[C])
        for t in range(s + 1, e):
            i = work[t]
            cr = cross(ax, ay, bx, by, px[i], py[i])
            if cr < best:
                best = cr
                C = i
        verts[nv] = C
        nv += 1
        cx = px[C]
        cy = py[C]
        # [right of A→C | right of C→B | neither] (C itself and points inside the triangle are neither)
        a = s
        mid = s
        b = e
        while mid < b:
            i = work[mid]
            x = px[i]
            y = py[i]
            if cross(ax, ay, cx, cy, x, y) < 0.0:
                work[mid] = work[a]
                work[a] = i
                a += 1
                mid += 1
            elif cross(cx, cy, bx, by, x, y) < 0.0:
                mid += 1
            else:
                b -= 1
                work[mid] = work[b]
                work[b] = i
        stack[top, 0] = A
        stack[top, 1] = C
        stack[top, 2] = s
        stack[top, 3] = a
        stack[top + 1, 0] = C
        stack[top + 1, 1] = B
        stack[top + 1, 2] = a
        stack[top + 1, 3] = mid
        top += 2
    for t in range(nv):
        work[t] = verts[t]
    return nv


@njit(cache=True, nogil=True)
def convex_hull(px, py, n, out_x, out_y, work):
    """Convex hull of points ``(px[:n], py[:n])``; writes CCW vertices to ``out_x/out_y``, returns h.

    Andrew's monotone chain with collinear points dropped; duplicates removed. For n > 16 an
    Akl-Toussaint pre-filter (O(n)) keeps only the points outside the closed polygon of the extreme
    points in 8 compass directions (both ends of a tie in an axis direction), so the O(k log k) sort
    sees the few candidates that can be vertices (§5); when more than 64 are left, quickhull reduces
    them to the vertices. When those
    extremes are collinear (a feature constant in the leaf, binary
    features), the polygon is rebuilt from the two ends of the line and the farthest point on each side,
    and a set that is exactly collinear returns its segment at once. ``work`` is an int64 scratch
    array of length >= n. h = 1 for a single distinct point, h = 2 for collinear points (a segment,
    whose cyclic perimeter is 2 * length).
    """
    return _hull(px, py, n, 0, 0, 0, 0, False, out_x, out_y, work)


@njit(cache=True, nogil=True)
def convex_hull_axes(px, py, n, ix_hi, ix_lo, iy_hi, iy_lo, out_x, out_y, work):
    """:func:`convex_hull` given an index of the largest and smallest x and y (found once for all the pairs
    of a gathered node: :func:`qbsp_rl.model._kernels.grow.gather_node`); only their values are read, ties are
    resolved inside, so the hull is the same."""
    return _hull(px, py, n, ix_hi, iy_hi, ix_lo, iy_lo, True, out_x, out_y, work)


@njit(cache=True, nogil=True)
def _hull(px, py, n, e0, e2, e4, e6, have_axes, out_x, out_y, work):
    if n == 0:
        return 0
    if n > 16:
        # support points in the 8 compass directions (explicit scalars: indexing a tuple by a loop
        # variable is slow in numba), in CCW angular order; the first index of each maximum, and for the
        # axis directions both ends of a tie (a binary or discrete feature puts many points on a face of
        # the hull: its two ends are vertices, whichever point came first)
        b1 = b3 = b5 = b7 = -np.inf
        e1 = e3 = e5 = e7 = 0
        if have_axes:
            xhi = px[e0]
            yhi = py[e2]
            xlo = px[e4]
            ylo = py[e6]
        else:
            xhi = yhi = -np.inf
            xlo = ylo = np.inf
            for i in range(n):
                x = px[i]
                y = py[i]
                xhi = max(xhi, x)
                yhi = max(yhi, y)
                xlo = min(xlo, x)
                ylo = min(ylo, y)
        # the tie ends' other coordinate, tracked by value (no reloads)
        v0s = v4s = np.inf
        v0n = v4n = -np.inf
        v2w = v6w = np.inf
        v2e = v6e = -np.inf
        e0s = e0n = e2e = e2w = e4n = e4s = e6w = e6e = 0
        for i in range(n):
            x = px[i]
            y = py[i]
            if x + y > b1:
                b1 = x + y
                e1 = i
            if y - x > b3:
                b3 = y - x
                e3 = i
            if -x - y > b5:
                b5 = -x - y
                e5 = i
            if x - y > b7:
                b7 = x - y
                e7 = i
            if x == xhi:
                if y < v0s:
                    v0s = y
                    e0s = i
                if y > v0n:
                    v0n = y
                    e0n = i
            if y == yhi:
                if x > v2e:
                    v2e = x
                    e2e = i
                if x < v2w:
                    v2w = x
                    e2w = i
            if x == xlo:
                if y > v4n:
                    v4n = y
                    e4n = i
                if y < v4s:
                    v4s = y
                    e4s = i
            if y == ylo:
                if x < v6w:
                    v6w = x
                    e6w = i
                if x > v6e:
                    v6e = x
                    e6e = i
        ext = (e0s, e0n, e1, e2e, e2w, e3, e4n, e4s, e5, e6w, e6e, e7)
        polyi = np.empty(12, np.int64)
        npoly = 0
        for d in range(12):
            e = ext[d]
            if npoly == 0 or (px[e] != px[polyi[npoly - 1]] or py[e] != py[polyi[npoly - 1]]):
                polyi[npoly] = e
                npoly += 1
        while npoly > 1 and px[polyi[npoly - 1]] == px[polyi[0]] and py[polyi[npoly - 1]] == py[polyi[0]]:
            npoly -= 1
        if npoly == 1:
            out_x[0] = px[polyi[0]]
            out_y[0] = py[polyi[0]]
            return 1
        area2 = 0.0
        for j in range(npoly):
            jn = (j + 1) % npoly
            area2 += px[polyi[j]] * py[polyi[jn]] - px[polyi[jn]] * py[polyi[j]]
        if npoly >= 3 and area2 > 0.0:
            k = _keep_outside(px, py, n, polyi, npoly, work)
        else:
            # the extremes are collinear: the line through the first support and the one farthest from it
            ia = polyi[0]
            ib = polyi[1]
            best = -1.0
            for j in range(1, npoly):
                dd = np.hypot(px[polyi[j]] - px[ia], py[polyi[j]] - py[ia])
                if dd > best:
                    best = dd
                    ib = polyi[j]
            vx = px[ib] - px[ia]
            vy = py[ib] - py[ia]
            cmax = 0.0
            cmin = 0.0
            tmax = -np.inf
            tmin = np.inf
            ip = im = it_hi = it_lo = ia
            for i in range(n):
                dx = px[i] - px[ia]
                dy = py[i] - py[ia]
                cr = vx * dy - vy * dx
                t = vx * dx + vy * dy
                if cr > cmax:
                    cmax = cr
                    ip = i
                if cr < cmin:
                    cmin = cr
                    im = i
                if t > tmax:
                    tmax = t
                    it_hi = i
                if t < tmin:
                    tmin = t
                    it_lo = i
            if cmax == 0.0 and cmin == 0.0:
                if _lex_less(px, py, it_hi, it_lo):  # the segment from its lexicographically smaller end
                    it_lo, it_hi = it_hi, it_lo
                out_x[0] = px[it_lo]
                out_y[0] = py[it_lo]
                out_x[1] = px[it_hi]
                out_y[1] = py[it_hi]
                return 2
            # CCW: far end, left side, near end, right side (a side with no point is left out)
            npoly = 0
            polyi[npoly] = it_hi
            npoly += 1
            if cmax > 0.0:
                polyi[npoly] = ip
                npoly += 1
            polyi[npoly] = it_lo
            npoly += 1
            if cmin < 0.0:
                polyi[npoly] = im
                npoly += 1
            k = _keep_outside(px, py, n, polyi, npoly, work)
    else:
        for i in range(n):
            work[i] = i
        k = n
    # many candidates left (heavy tails, an outlier holding several compass extremes): quickhull keeps
    # only the vertices
    if k > 64:
        k = _quickhull(px, py, work, k)
    # lexicographic order (x, then y) of the candidates
    if k <= 32:
        for i in range(1, k):
            v = work[i]
            j = i
            while j > 0 and _lex_less(px, py, v, work[j - 1]):
                work[j] = work[j - 1]
                j -= 1
            work[j] = v
        order = work[:k]
    else:
        cand = work[:k].copy()
        ys = np.empty(k)
        for i in range(k):
            ys[i] = py[cand[i]]
        o1 = np.argsort(ys, kind="mergesort")
        xs = np.empty(k)
        for i in range(k):
            xs[i] = px[cand[o1[i]]]
        o2 = np.argsort(xs, kind="mergesort")
        order = np.empty(k, np.int64)
        for i in range(k):
            order[i] = cand[o1[o2[i]]]
    # drop duplicates in place
    m = 0
    for i in range(k):
        idx = order[i]
        if m > 0 and px[order[m - 1]] == px[idx] and py[order[m - 1]] == py[idx]:
            continue
        order[m] = idx
        m += 1
    if m == 1:
        out_x[0] = px[order[0]]
        out_y[0] = py[order[0]]
        return 1
    # monotone chain into out (lower hull then upper hull)
    h = 0
    for i in range(m):
        x = px[order[i]]
        y = py[order[i]]
        while h >= 2 and cross(out_x[h - 2], out_y[h - 2], out_x[h - 1], out_y[h - 1], x, y) <= 0.0:
            h -= 1
        out_x[h] = x
        out_y[h] = y
        h += 1
    lower = h + 1
    for i in range(m - 2, -1, -1):
        x = px[order[i]]
        y = py[order[i]]
        while h >= lower and cross(out_x[h - 2], out_y[h - 2], out_x[h - 1], out_y[h - 1], x, y) <= 0.0:
            h -= 1
        out_x[h] = x
        out_y[h] = y
        h += 1
    return h - 1  # the last point repeats the first
