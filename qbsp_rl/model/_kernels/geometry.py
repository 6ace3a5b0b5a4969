"""2-D geometry on a convex hull for the BSP process: perimeters, widths l(θ) and exact cut samplers.

References are to ``docs/bsp-process.md``: the exact θ sampler §1.4, the exterior-cut sampler for online
expansion §4.4. The hulls themselves are built in :mod:`qbsp_rl.model._kernels.hull` (§1.6/§5).
"""
import numpy as np
from numba import njit

from .hull import cross
from .rng import categorical, uniform, uniform_pos

_PI = np.pi
_TWO_PI = 2.0 * np.pi


@njit(cache=True, nogil=True)
def perimeter(vx, vy, h):
    """Cyclic edge-length sum of a CCW polygon (2 * length for a segment, 0 for a point)."""
    if h < 2:
        return 0.0
    total = 0.0
    for i in range(h):
        j = i + 1 if i + 1 < h else 0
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
def edge_lengths(vx, vy, h, out):
    """The polygon's cyclic edge lengths into out[:h]; returns their sum, :func:`perimeter` to the bit."""
    total = 0.0
    for i in range(h):
        j = i + 1 if i + 1 < h else 0
        out[i] = np.hypot(vx[j] - vx[i], vy[j] - vy[i])
        total += out[i]
    return total if h >= 2 else 0.0


@njit(cache=True, nogil=True)
def sample_theta_lengths(vx, vy, h, lengths, rng):
    """:func:`sample_theta` given the polygon's :func:`edge_lengths` (the same draw, no allocation)."""
    i = categorical(rng, lengths, h)
    j = (i + 1) % h
    phi = np.arctan2(vy[j] - vy[i], vx[j] - vx[i])
    theta = (phi + np.arcsin(2.0 * uniform(rng) - 1.0)) % _PI
    if theta <= 0.0:
        theta = _PI
    return theta


@njit(cache=True, nogil=True)
def sample_theta(vx, vy, h, rng):
    """θ ∈ (0, π] with density l(θ)/perimeter, exactly (§1.4: an edge-length mixture of ½|cos|)."""
    lengths = np.empty(h)
    edge_lengths(vx, vy, h, lengths)
    return sample_theta_lengths(vx, vy, h, lengths, rng)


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


@njit(cache=True, nogil=True, inline="always")
def point_in_hull(hx, hy, k, p, h, x, y):
    """True if (x, y) lies in the closed polygon ``(hx[k, p, :h], hy[k, p, :h])`` (a point / segment for
    h = 1 / 2): a stored tree's slot, read in place (the caller runs this once per pair at every node on a
    point's path, where making the row views cost more reference counting than the test itself)."""
    if h == 0:
        return False
    if h == 1:
        return x == hx[k, p, 0] and y == hy[k, p, 0]
    if h == 2:
        x0 = hx[k, p, 0]
        y0 = hy[k, p, 0]
        x1 = hx[k, p, 1]
        y1 = hy[k, p, 1]
        if cross(x0, y0, x1, y1, x, y) != 0.0:
            return False
        return (min(x0, x1) <= x <= max(x0, x1)) and (min(y0, y1) <= y <= max(y0, y1))
    i = h - 1  # edges (h - 1, 0), (0, 1), ...: the same AND as in index order, no modulo in the loop
    for j in range(h):
        if cross(hx[k, p, i], hy[k, p, i], hx[k, p, j], hy[k, p, j], x, y) < 0.0:
            return False
        i = j
    return True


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
            kp = k - 1 if k > 0 else h - 1
            kn = k + 1 if k + 1 < h else 0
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
