"""2-D geometry for the BSP process: convex hulls, perimeters, widths l(θ) and exact cut samplers.

References are to ``docs/bsp-process.md``: hulls §1.6/§5, the exact θ sampler §1.4, the
exterior-cut sampler for online expansion §4.4.
"""
import numpy as np
from numba import njit

from .rng import categorical, uniform, uniform_pos

_PI = np.pi
_TWO_PI = 2.0 * np.pi


@njit(cache=True, nogil=True, inline="always")
def _cross(ox, oy, ax, ay, bx, by):
    return (ax - ox) * (by - oy) - (ay - oy) * (bx - ox)


@njit(cache=True, nogil=True)
def convex_hull(px, py, n, out_x, out_y, work):
    """Convex hull of points ``(px[:n], py[:n])``; writes CCW vertices to ``out_x/out_y``, returns h.

    Andrew's monotone chain with collinear points dropped; duplicates removed; an Akl-Toussaint
    octagon pre-filter discards points strictly inside the polygon of 8 extreme points (O(n)) before
    the O(k log k) sort (§5). ``work`` is an int64 scratch array of length >= n. h = 1 for a single
    distinct point, h = 2 for collinear points (a segment, whose cyclic perimeter is 2 * length).
    """
    if n == 0:
        return 0
    k = 0
    if n > 16:
        # support points in the 8 compass directions (explicit scalars: indexing a tuple by a loop
        # variable is slow in numba), in CCW angular order
        b0 = b1 = b2 = b3 = b4 = b5 = b6 = b7 = -np.inf
        e0 = e1 = e2 = e3 = e4 = e5 = e6 = e7 = 0
        for i in range(n):
            x = px[i]
            y = py[i]
            if x > b0:
                b0 = x
                e0 = i
            if x + y > b1:
                b1 = x + y
                e1 = i
            if y > b2:
                b2 = y
                e2 = i
            if y - x > b3:
                b3 = y - x
                e3 = i
            if -x > b4:
                b4 = -x
                e4 = i
            if -x - y > b5:
                b5 = -x - y
                e5 = i
            if -y > b6:
                b6 = -y
                e6 = i
            if x - y > b7:
                b7 = x - y
                e7 = i
        ext = (e0, e1, e2, e3, e4, e5, e6, e7)
        # dedupe consecutive (cyclic) equal support points
        polyx = np.empty(8)
        polyy = np.empty(8)
        npoly = 0
        for d in range(8):
            e = ext[d]
            if npoly == 0 or (px[e] != polyx[npoly - 1] or py[e] != polyy[npoly - 1]):
                polyx[npoly] = px[e]
                polyy[npoly] = py[e]
                npoly += 1
        while npoly > 1 and polyx[npoly - 1] == polyx[0] and polyy[npoly - 1] == polyy[0]:
            npoly -= 1
        if npoly >= 3:
            # edge j of the octagon as a half-plane: inside iff ex_j * (y - ay_j) - ey_j * (x - ax_j) > 0
            ax = np.empty(8)
            ay = np.empty(8)
            ex = np.empty(8)
            ey = np.empty(8)
            for j in range(npoly):
                jn = (j + 1) % npoly
                ax[j] = polyx[j]
                ay[j] = polyy[j]
                ex[j] = polyx[jn] - polyx[j]
                ey[j] = polyy[jn] - polyy[j]
            for i in range(n):
                x = px[i]
                y = py[i]
                inside = True
                for j in range(npoly):
                    if ex[j] * (y - ay[j]) - ey[j] * (x - ax[j]) <= 0.0:
                        inside = False
                        break
                if not inside:
                    work[k] = i
                    k += 1
        else:
            for i in range(n):
                work[i] = i
            k = n
    else:
        for i in range(n):
            work[i] = i
        k = n
    cand = work[:k].copy()
    # lexicographic sort (x, then y) with two stable argsorts
    ys = np.empty(k)
    for i in range(k):
        ys[i] = py[cand[i]]
    o1 = np.argsort(ys, kind="mergesort")
    xs = np.empty(k)
    for i in range(k):
        xs[i] = px[cand[o1[i]]]
    o2 = np.argsort(xs, kind="mergesort")
    sx = np.empty(k)
    sy = np.empty(k)
    m = 0
    for i in range(k):
        idx = cand[o1[o2[i]]]
        x = px[idx]
        y = py[idx]
        if m > 0 and sx[m - 1] == x and sy[m - 1] == y:
            continue
        sx[m] = x
        sy[m] = y
        m += 1
    if m == 1:
        out_x[0] = sx[0]
        out_y[0] = sy[0]
        return 1
    # monotone chain into out (lower hull then upper hull)
    h = 0
    for i in range(m):
        while h >= 2 and _cross(out_x[h - 2], out_y[h - 2], out_x[h - 1], out_y[h - 1], sx[i], sy[i]) <= 0.0:
            h -= 1
        out_x[h] = sx[i]
        out_y[h] = sy[i]
        h += 1
    lower = h + 1
    for i in range(m - 2, -1, -1):
        while h >= lower and _cross(out_x[h - 2], out_y[h - 2], out_x[h - 1], out_y[h - 1], sx[i], sy[i]) <= 0.0:
            h -= 1
        out_x[h] = sx[i]
        out_y[h] = sy[i]
        h += 1
    return h - 1  # the last point repeats the first


@njit(cache=True, nogil=True)
def perimeter(vx, vy, h):
    """Cyclic edge-length sum of a CCW polygon (2 * length for a segment, 0 for a point)."""
    if h < 2:
        return 0.0
    total = 0.0
    for i in range(h):
        j = (i + 1) % h
        total += np.hypot(vx[j] - vx[i], vy[j] - vy[i])
    return total


@njit(cache=True, nogil=True)
def projection_range(vx, vy, h, c, s):
    """(min, max) of c x + s y over the polygon's vertices."""
    lo = np.inf
    hi = -np.inf
    for i in range(h):
        v = c * vx[i] + s * vy[i]
        lo = min(lo, v)
        hi = max(hi, v)
    return lo, hi


@njit(cache=True, nogil=True)
def width(vx, vy, h, theta):
    """l(θ): length of the projection of the polygon onto direction (cos θ, sin θ)."""
    if h < 1:
        return 0.0
    lo, hi = projection_range(vx, vy, h, np.cos(theta), np.sin(theta))
    return hi - lo


@njit(cache=True, nogil=True)
def sample_theta(vx, vy, h, rng):
    """θ ∈ (0, π] with density l(θ)/perimeter, exactly (§1.4: an edge-length mixture of ½|cos|)."""
    lengths = np.empty(h)
    for i in range(h):
        j = (i + 1) % h
        lengths[i] = np.hypot(vx[j] - vx[i], vy[j] - vy[i])
    i = categorical(rng, lengths, h)
    j = (i + 1) % h
    phi = np.arctan2(vy[j] - vy[i], vx[j] - vx[i])
    theta = (phi + np.arcsin(2.0 * uniform(rng) - 1.0)) % _PI
    if theta <= 0.0:
        theta = _PI
    return theta


@njit(cache=True, nogil=True)
def sample_cut(vx, vy, h, rng):
    """(θ, cos θ, sin θ, u): θ ∝ l(θ), u uniform on the projection, strictly above its minimum."""
    theta = sample_theta(vx, vy, h, rng)
    c = np.cos(theta)
    s = np.sin(theta)
    lo, hi = projection_range(vx, vy, h, c, s)
    u = lo + uniform_pos(rng) * (hi - lo)
    if u <= lo:  # floating-point guard: keep the lowest vertex on the left
        u = np.nextafter(lo, np.inf)
    return theta, c, s, u


@njit(cache=True, nogil=True)
def point_in_hull(vx, vy, h, x, y):
    """True if (x, y) lies in the closed polygon (a point / segment for h = 1 / 2)."""
    if h == 0:
        return False
    if h == 1:
        return x == vx[0] and y == vy[0]
    if h == 2:
        cr = _cross(vx[0], vy[0], vx[1], vy[1], x, y)
        if cr != 0.0:
            return False
        return (min(vx[0], vx[1]) <= x <= max(vx[0], vx[1])) and (min(vy[0], vy[1]) <= y <= max(vy[0], vy[1]))
    for i in range(h):
        j = (i + 1) % h
        if _cross(vx[i], vy[i], vx[j], vy[j], x, y) < 0.0:
            return False
    return True


@njit(cache=True, nogil=True)
def hull_add_point(vx, vy, h, x, y, out_x, out_y):
    """Hull of the polygon plus one point, written to out; returns the new h."""
    px = np.empty(h + 1)
    py = np.empty(h + 1)
    for i in range(h):
        px[i] = vx[i]
        py[i] = vy[i]
    px[h] = x
    py[h] = y
    work = np.empty(h + 1, np.int64)
    return convex_hull(px, py, h + 1, out_x, out_y, work)


@njit(cache=True, nogil=True)
def _wrap_pi(a):
    """Wrap an angle into [-π, π)."""
    return (a + _PI) % _TWO_PI - _PI


@njit(cache=True, nogil=True)
def exterior_pieces(vx, vy, h, x, y, out_k, out_a, out_b, out_w):
    """Angular pieces of the lines that separate (x, y) from the polygon (§4.4).

    Over normal angles φ the density of such lines is g(φ) = max(0, <p, e_φ> - h_H(φ)). On the normal
    cone of vertex k it is r_k max(0, cos(φ - α_k)); each piece [a, b] (relative to α_k) has weight
    r_k (sin b - sin a). Writes pieces and returns their count; the weights sum to ΔPE.
    """
    npieces = 0
    for k in range(h):
        dx = x - vx[k]
        dy = y - vy[k]
        r = np.hypot(dx, dy)
        if r == 0.0:
            continue
        alpha = np.arctan2(dy, dx)
        if h == 1:
            start = 0.0
            span = _TWO_PI
        else:
            kp = (k - 1) % h
            kn = (k + 1) % h
            # outward normal angles of the incoming and outgoing edges (CCW polygon)
            ein_x = vx[k] - vx[kp]
            ein_y = vy[k] - vy[kp]
            eout_x = vx[kn] - vx[k]
            eout_y = vy[kn] - vy[k]
            psi_in = np.arctan2(-ein_x, ein_y)
            psi_out = np.arctan2(-eout_x, eout_y)
            start = psi_in
            span = (psi_out - psi_in) % _TWO_PI
            if h == 2:
                # a segment: the two vertices' cones are half-planes of angle π each
                span = _PI
        s = _wrap_pi(start - alpha)
        t = s + span
        for q in range(2):
            lo = -0.5 * _PI if q == 0 else 1.5 * _PI
            hi = 0.5 * _PI if q == 0 else 2.5 * _PI
            a = max(s, lo)
            b = min(t, hi)
            if b > a:
                # shift the second window back to the principal interval around α
                aa = a if q == 0 else a - _TWO_PI
                bb = b if q == 0 else b - _TWO_PI
                w = r * (np.sin(bb) - np.sin(aa))
                if w > 0.0:
                    out_k[npieces] = k
                    out_a[npieces] = aa
                    out_b[npieces] = bb
                    out_w[npieces] = w
                    npieces += 1
    return npieces


@njit(cache=True, nogil=True)
def sample_exterior_cut(vx, vy, h, x, y, rng):
    """A line separating (x, y) from the polygon, drawn from the line measure restricted to such lines.

    Returns (θ, cos θ, sin θ, u, total_weight) in the canonical form θ ∈ (0, π]; the point lies on the
    side ``cos θ * x + sin θ * y >= u`` or ``< u`` depending on orientation (callers route it).
    """
    cap = 2 * h + 2
    ks = np.empty(cap, np.int64)
    aa = np.empty(cap)
    bb = np.empty(cap)
    ww = np.empty(cap)
    npieces = exterior_pieces(vx, vy, h, x, y, ks, aa, bb, ww)
    total = 0.0
    for i in range(npieces):
        total += ww[i]
    if npieces == 0 or total <= 0.0:
        return 0.0, 1.0, 0.0, 0.0, 0.0  # the point is not outside: caller must not insert
    i = categorical(rng, ww, npieces)
    k = ks[i]
    alpha = np.arctan2(y - vy[k], x - vx[k])
    sa = np.sin(aa[i])
    sb = np.sin(bb[i])
    rel = np.arcsin(min(1.0, max(-1.0, sa + uniform(rng) * (sb - sa))))
    phi = (alpha + rel) % _TWO_PI
    c = np.cos(phi)
    s = np.sin(phi)
    support = -np.inf
    for j in range(h):
        support = max(support, c * vx[j] + s * vy[j])
    px = c * x + s * y
    u = support + uniform_pos(rng) * (px - support)
    if u >= px:
        u = np.nextafter(px, -np.inf)
    if u <= support:
        u = np.nextafter(support, np.inf)
    if phi > 0.0 and phi <= _PI:
        return phi, c, s, u, total
    return phi - _PI, -c, -s, -u, total


@njit(cache=True, nogil=True)
def sample_theta_many(vx, vy, h, rng, n):
    """n independent draws of :func:`sample_theta` (for studying the sampler)."""
    out = np.empty(n)
    for i in range(n):
        out[i] = sample_theta(vx, vy, h, rng)
    return out
