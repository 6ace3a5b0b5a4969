"""Stored trees with per-node hulls, and their online expansion (paper Alg. 2 as corrected in
docs/bsp-process.md §4.3).

A stored tree keeps, per node and per dimension pair, a convex polygon of at most ``HULL_MAX``
vertices in a fixed slot: ``hx, hy`` (C, P, HULL_MAX) and ``hlen`` (C, P). It is the 2-D convex hull of
the points routed to the node when that hull has at most ``HULL_MAX`` vertices, and otherwise the
polygon of the hull's extreme vertices in ``HULL_MAX`` equally spaced directions (an inscribed polygon
whose perimeter is within a factor cos(π / HULL_MAX) of the hull's). Fixed slots make online expansion
update hulls in place: memory per node is bounded whatever the data (points on a circle, such as the
cos/sin features of Acrobot, have hulls with as many vertices as points), and no garbage accumulates.

``left, right, parent`` int32 (-1 = none), ``pair`` int32, cut ``cc, ss, uu``, split time ``tsplit``
(+inf for leaves), ``mu`` (C, mo) posterior means in target units, ``cnt`` point counts, ``sse``
within-node squared deviations; ``tst = [n_nodes]``.
"""
import numpy as np
from numba import njit

from .geometry import exterior_pieces, point_in_hull, sample_exterior_cut
from .grow import gather_rows, post_mean
from .hull import convex_hull, convex_hull_axes
from .rng import categorical, exponential

HULL_MAX = 32
_EPS_PE = 1e-12


@njit(cache=True, nogil=True)
def reduce_hull(vx, vy, h, out_x, out_y):
    """Write a polygon of at most HULL_MAX vertices for the CCW hull (vx, vy)[:h]; returns its size.

    A hull with more vertices keeps the first vertex of largest projection in each of HULL_MAX
    directions (2π j / HULL_MAX), which come in CCW order as the direction turns.
    """
    if h <= HULL_MAX:
        for i in range(h):
            out_x[i] = vx[i]
            out_y[i] = vy[i]
        return h
    m = 0
    last = -1
    first = -1
    for j in range(HULL_MAX):
        ang = 2.0 * np.pi * j / HULL_MAX
        c = np.cos(ang)
        s = np.sin(ang)
        best = -np.inf
        arg = 0
        for i in range(h):
            v = c * vx[i] + s * vy[i]
            if v > best:
                best = v
                arg = i
        if arg != last and arg != first:
            out_x[m] = vx[arg]
            out_y[m] = vy[arg]
            m += 1
            last = arg
            if first < 0:
                first = arg
    return m


@njit(cache=True, nogil=True)
def _store_hull(k, p, vx, vy, h, hx, hy, hlen):
    m = reduce_hull(vx, vy, h, hx[k, p], hy[k, p])
    hlen[k, p] = m


@njit(cache=True, nogil=True)
def persist(X, pairs, m0, tau2, sigma2, Y,
            p_left, p_right, p_pair, p_cc, p_ss, p_uu, p_tsplit, p_start, p_end, p_S, p_perm, n_nodes,
            left, right, parent, pair, cc, ss, uu, tsplit, hx, hy, hlen, mu, cnt, sse, tst, scx, scy, shx, shy,
            swork, xt, ext_hi, ext_lo):
    """Copy a particle into a stored tree, with the hulls of every node's points and node statistics.

    ``mu`` gets every node's posterior mean in target units, ``cnt`` its point count and ``sse`` the sum
    over outputs of its within-node squared deviations. Children come after their parent in a particle,
    so a reverse sweep meets children first: a leaf's hull is built from its points, an internal node's
    from its two children's polygons (the hull of a union is the hull of the parts' hulls).
    ``scx, scy`` (2 HULL_MAX: an internal node's two children's stored polygons), ``shx, shy`` (N + 1),
    ``swork`` (N int64), ``xt`` (d, N) and ``ext_hi, ext_lo`` (d int64) are scratch space: a leaf's points are
    gathered once, feature by feature (:func:`.grow.gather_rows`), for the hulls of all its pairs (the same
    hulls as from the points in their order, in a fraction of the time).
    """
    P = pairs.shape[0]
    mo = p_S.shape[1]
    Q = np.zeros((n_nodes, mo))
    for k in range(n_nodes):
        left[k] = p_left[k]
        right[k] = p_right[k]
        pair[k] = p_pair[k]
        if p_left[k] >= 0:
            cc[k] = p_cc[k]
            ss[k] = p_ss[k]
            uu[k] = p_uu[k]
        else:  # a particle's leaves carry no cut (their arrays are not initialised there)
            cc[k] = 0.0
            ss[k] = 0.0
            uu[k] = 0.0
        tsplit[k] = p_tsplit[k]
        parent[k] = -1
    for k in range(n_nodes):
        if left[k] >= 0:
            parent[left[k]] = k
            parent[right[k]] = k
    for k in range(n_nodes - 1, -1, -1):
        a = p_start[k]
        b = p_end[k]
        n = b - a
        cnt[k] = n
        if p_left[k] < 0:
            for i in range(a, b):
                j = p_perm[i]
                for o in range(mo):
                    Q[k, o] += Y[j, o] * Y[j, o]
        else:
            for o in range(mo):
                Q[k, o] = Q[p_left[k], o] + Q[p_right[k], o]
        tot = 0.0
        for o in range(mo):
            ybar = p_S[k, o] / n if n > 0 else 0.0
            tot += max(Q[k, o] - p_S[k, o] * ybar, 0.0)
            mu[k, o] = m0[o] + post_mean(n, p_S[k, o], tau2[o], sigma2[o])
        sse[k] = tot
        if p_left[k] < 0:
            gather_rows(X, p_perm, a, b, xt, ext_hi, ext_lo)
        for p in range(P):
            if p_left[k] < 0:
                d1 = pairs[p, 0]
                d2 = pairs[p, 1]
                h = convex_hull_axes(xt[d1], xt[d2], n, ext_hi[d1], ext_lo[d1], ext_hi[d2], ext_lo[d2], shx, shy,
                                     swork)
            else:
                c = 0
                for child in (p_left[k], p_right[k]):
                    for i in range(hlen[child, p]):
                        scx[c] = hx[child, p, i]
                        scy[c] = hy[child, p, i]
                        c += 1
                h = convex_hull(scx, scy, c, shx, shy, swork)
            _store_hull(k, p, shx, shy, h, hx, hy, hlen)
    tst[0] = n_nodes


@njit(cache=True, nogil=True, inline="always")
def child_of(k, x, pairs, pair, cc, ss, uu, left, right):
    """The child of internal node k that point x goes to (left when c x_i + s x_j < u)."""
    pp = pair[k]
    if cc[k] * x[pairs[pp, 0]] + ss[k] * x[pairs[pp, 1]] < uu[k]:
        return left[k]
    return right[k]


@njit(cache=True, nogil=True, inline="always")
def move_down(k, k2, left, right, parent, pair, cc, ss, uu, tsplit):
    """Node k's cut, time and children move to the free slot k2, which becomes k's child (ExtendBSP inserts a
    cut above k: §4.3); the caller moves what else the node stores (hulls, or boxes and ranges)."""
    left[k2] = left[k]
    right[k2] = right[k]
    parent[k2] = k
    pair[k2] = pair[k]
    cc[k2] = cc[k]
    ss[k2] = ss[k]
    uu[k2] = uu[k]
    tsplit[k2] = tsplit[k]
    if left[k2] >= 0:
        parent[left[k2]] = k2
        parent[right[k2]] = k2


@njit(cache=True, nogil=True, inline="always")
def cut_above(k, k2, lf, q, c, s, u, t, point_left, left, right, parent, pair, cc, ss, uu, tsplit):
    """Node k becomes the inserted cut (pair q, c x + s y < u, time t) over the moved node k2 and the new leaf lf,
    which holds the point (on the left iff ``point_left``)."""
    left[lf] = -1
    right[lf] = -1
    parent[lf] = k
    pair[lf] = -1
    tsplit[lf] = np.inf
    pair[k] = q
    cc[k] = c
    ss[k] = s
    uu[k] = u
    tsplit[k] = t
    if point_left:
        left[k] = lf
        right[k] = k2
    else:
        left[k] = k2
        right[k] = lf


@njit(cache=True, nogil=True)
def extend_batch(Xnew, order, start, budget, pairs, rng,
                 left, right, parent, pair, cc, ss, uu, tsplit, hx, hy, hlen, tst):
    """ExtendBSP (§4.3) for the rows Xnew[order[start:]], one point at a time.

    At each node on a point's path: the hulls grow to include it; with probability
    1 - exp(-ΔPE (t_k - t_parent)) a new cut is inserted *above* the node (the subtree is kept), the cut
    separating the point from the old hull of a pair drawn ∝ its perimeter increase (§4.4), with a new
    leaf for the point. ΔPE is the exact perimeter increase of the stored polygons.

    A point can add at most 2 nodes; the kernel stops before a point when fewer than 2 are free.
    Returns (insertions, index into ``order`` of the first point not processed): the caller enlarges
    the node arrays and calls again from there (the random state carries over).
    """
    P = pairs.shape[0]
    H = HULL_MAX
    dpe = np.empty(P)
    outside = np.zeros(P, np.bool_)
    cap = 2 * H + 2
    ks = np.empty(cap, np.int64)
    pa = np.empty(cap)
    pb = np.empty(cap)
    pw = np.empty(cap)
    bx = np.empty(H + 1)
    by = np.empty(H + 1)
    ox = np.empty(H + 3)
    oy = np.empty(H + 3)
    work = np.empty(H + 1, np.int64)
    n_inserted = 0
    node_cap = left.shape[0]
    for oi in range(start, order.shape[0]):
        if tst[0] + 2 > node_cap:
            return n_inserted, oi
        x = Xnew[order[oi]]
        k = 0
        t_par = 0.0
        while True:
            total = 0.0
            for p in range(P):
                h = hlen[k, p]
                px = x[pairs[p, 0]]
                py = x[pairs[p, 1]]
                if h > 0 and point_in_hull(hx, hy, k, p, h, px, py):
                    outside[p] = False
                    dpe[p] = 0.0
                    continue
                outside[p] = True
                if h == 0:
                    dpe[p] = 0.0
                    continue
                npieces = exterior_pieces(hx[k, p], hy[k, p], h, px, py, ks, pa, pb, pw)
                d = 0.0
                for i in range(npieces):
                    d += pw[i]
                dpe[p] = d if d > _EPS_PE else 0.0
                total += dpe[p]
            t_k = tsplit[k] if left[k] >= 0 else budget
            inserted = False
            if total > 0.0:
                t_new = t_par + exponential(rng) / total
                if t_new < t_k:
                    q = categorical(rng, dpe, P)
                    theta, c, s, u, wsum = sample_exterior_cut(hx[k, q], hy[k, q], hlen[k, q],
                                                               x[pairs[q, 0]], x[pairs[q, 1]], rng)
                    if wsum > 0.0:
                        inserted = True
                        nn = tst[0]
                        k2 = nn          # the old node k moves here, keeping its subtree
                        lf = nn + 1      # the new leaf holding the point
                        move_down(k, k2, left, right, parent, pair, cc, ss, uu, tsplit)
                        for p in range(P):
                            hl = hlen[k, p]
                            hlen[k2, p] = hl
                            for i in range(hl):
                                hx[k2, p, i] = hx[k, p, i]
                                hy[k2, p, i] = hy[k, p, i]
                        for p in range(P):
                            hx[lf, p, 0] = x[pairs[p, 0]]
                            hy[lf, p, 0] = x[pairs[p, 1]]
                            hlen[lf, p] = 1
                        cut_above(k, k2, lf, q, c, s, u, t_new, c * x[pairs[q, 0]] + s * x[pairs[q, 1]] < u,
                                  left, right, parent, pair, cc, ss, uu, tsplit)
                        tst[0] = nn + 2
                        n_inserted += 1
            # the node (the new parent when a cut was inserted) now covers the point: grow its hulls
            for p in range(P):
                if not outside[p]:
                    continue
                h = hlen[k, p]
                for i in range(h):
                    bx[i] = hx[k, p, i]
                    by[i] = hy[k, p, i]
                bx[h] = x[pairs[p, 0]]
                by[h] = x[pairs[p, 1]]
                nh = convex_hull(bx, by, h + 1, ox, oy, work)
                _store_hull(k, p, ox, oy, nh, hx, hy, hlen)
            if inserted or left[k] < 0:
                break
            t_par = tsplit[k]
            k = child_of(k, x, pairs, pair, cc, ss, uu, left, right)
    return n_inserted, order.shape[0]
