"""Stored trees with per-node hulls, and their online expansion (Alg. 2 as corrected in spec §4.3).

A stored tree keeps, per node and per dimension pair, the vertices of the 2-D convex hull of every
point routed there so far (one flat vertex pool with offsets). ``left, right, parent`` are int32
(-1 = none), ``pair`` int32, cut ``cc, ss, uu``, split time ``tsplit`` (+inf for leaves),
``hoff, hlen`` (C, P) int64 offsets/lengths into ``poolx, pooly``; ``tst = [n_nodes, pool_used]``.
"""
import numpy as np
from numba import njit

from .geometry import convex_hull, hull_add_point, perimeter, point_in_hull, sample_exterior_cut
from .grow import hull_scratch, post_mean
from .rng import categorical, exponential

_EPS_PE = 1e-12


@njit(cache=True, nogil=True)
def _room(poolx, pooly, used, need):
    """The pool arrays, enlarged (doubling) so that ``need`` more vertices fit after ``used``."""
    if used + need <= poolx.shape[0]:
        return poolx, pooly
    cap = max(2 * poolx.shape[0], used + need + 16)
    nx = np.empty(cap)
    ny = np.empty(cap)
    nx[:used] = poolx[:used]
    ny[:used] = pooly[:used]
    return nx, ny


@njit(cache=True, nogil=True)
def persist(X, pairs, m0, tau2, sigma2, Y,
            p_left, p_right, p_pair, p_cc, p_ss, p_uu, p_tsplit, p_start, p_end, p_S, p_Q2, p_perm, n_nodes,
            left, right, parent, pair, cc, ss, uu, tsplit, hoff, hlen, mu, cnt, sse, poolx, pooly, tst):
    """Copy a particle into a stored tree, with the hulls of every node's points and node statistics.

    ``mu`` gets every node's posterior mean in target units, ``cnt`` its point count and ``sse`` the
    sum over outputs of its within-node squared deviations. Returns the (possibly enlarged) pool.
    """
    P = pairs.shape[0]
    N = X.shape[0]
    mo = p_S.shape[1]
    bufx, bufy, hx, hy, work = hull_scratch(N)
    used = 0
    for k in range(n_nodes):
        left[k] = p_left[k]
        right[k] = p_right[k]
        pair[k] = p_pair[k]
        cc[k] = p_cc[k]
        ss[k] = p_ss[k]
        uu[k] = p_uu[k]
        tsplit[k] = p_tsplit[k]
        parent[k] = -1
    for k in range(n_nodes):
        if left[k] >= 0:
            parent[left[k]] = k
            parent[right[k]] = k
    # Children always come after their parent in a particle, so a reverse sweep meets children
    # first: a leaf's hull is built from its points, an internal node's from its two children's hull
    # vertices (the hull of a union is the hull of the parts' hulls), N·P work instead of N·depth·P.
    for k in range(n_nodes - 1, -1, -1):
        a = p_start[k]
        b = p_end[k]
        n = b - a
        cnt[k] = n
        tot = 0.0
        for o in range(mo):
            ybar = p_S[k, o] / n if n > 0 else 0.0
            tot += max(p_Q2[k, o] - p_S[k, o] * ybar, 0.0)
            mu[k, o] = m0[o] + post_mean(n, p_S[k, o], tau2[o], sigma2[o])
        sse[k] = tot
        for p in range(P):
            if p_left[k] < 0:
                d1 = pairs[p, 0]
                d2 = pairs[p, 1]
                for i in range(n):
                    bufx[i] = X[p_perm[a + i], d1]
                    bufy[i] = X[p_perm[a + i], d2]
                h = convex_hull(bufx, bufy, n, hx, hy, work)
            else:
                c = 0
                for child in (p_left[k], p_right[k]):
                    off = hoff[child, p]
                    for i in range(hlen[child, p]):
                        bufx[c] = poolx[off + i]
                        bufy[c] = pooly[off + i]
                        c += 1
                h = convex_hull(bufx, bufy, c, hx, hy, work)
            poolx, pooly = _room(poolx, pooly, used, h)
            for i in range(h):
                poolx[used + i] = hx[i]
                pooly[used + i] = hy[i]
            hoff[k, p] = used
            hlen[k, p] = h
            used += h
    tst[0] = n_nodes
    tst[1] = used
    return poolx, pooly


@njit(cache=True, nogil=True)
def extend_batch(Xnew, order, budget, pairs, rng,
                 left, right, parent, pair, cc, ss, uu, tsplit, hoff, hlen, poolx, pooly, tst):
    """ExtendBSP (spec §4.3) for the rows of Xnew in the given order, one point at a time.

    At each node on a point's path: the hulls grow to include it; with probability
    1 - exp(-ΔPE (t_k - t_parent)) a new cut is inserted *above* the node (the subtree is kept), the
    cut separating the point from the old hull of a pair drawn ∝ its perimeter increase (§4.4), with
    a new leaf for the point. Node arrays need room for 2 * len(order) more nodes (the caller ensures
    it). Returns (poolx, pooly, number of insertions).
    """
    P = pairs.shape[0]
    newoff = np.empty(P, np.int64)
    newlen = np.empty(P, np.int64)
    dpe = np.empty(P)
    n_inserted = 0
    for oi in range(order.shape[0]):
        x = Xnew[order[oi]]
        k = 0
        t_par = 0.0
        while True:
            used = tst[1]
            total = 0.0
            for p in range(P):
                off = hoff[k, p]
                h = hlen[k, p]
                px = x[pairs[p, 0]]
                py = x[pairs[p, 1]]
                if point_in_hull(poolx[off:off + h], pooly[off:off + h], h, px, py):
                    newoff[p] = off
                    newlen[p] = h
                    dpe[p] = 0.0
                    continue
                # the monotone chain may write one vertex past the hull (h + 1 points -> h + 2 slots)
                poolx, pooly = _room(poolx, pooly, used, h + 2)
                nh = hull_add_point(poolx[off:off + h], pooly[off:off + h], h, px, py,
                                    poolx[used:used + h + 2], pooly[used:used + h + 2])
                newoff[p] = used
                newlen[p] = nh
                d = perimeter(poolx[used:used + nh], pooly[used:used + nh], nh) - perimeter(
                    poolx[off:off + h], pooly[off:off + h], h)
                used += nh
                dpe[p] = d if d > _EPS_PE else 0.0
                total += dpe[p]
            tst[1] = used
            t_k = tsplit[k] if left[k] >= 0 else budget
            inserted = False
            if total > 0.0:
                t_new = t_par + exponential(rng) / total
                if t_new < t_k:
                    q = categorical(rng, dpe, P)
                    off = hoff[k, q]
                    h = hlen[k, q]
                    theta, c, s, u, w = sample_exterior_cut(poolx[off:off + h], pooly[off:off + h], h,
                                                            x[pairs[q, 0]], x[pairs[q, 1]], rng)
                    if w > 0.0:
                        inserted = True
                        nn = tst[0]
                        k2 = nn          # the old node k moves here, keeping its subtree
                        lf = nn + 1      # the new leaf holding the point
                        left[k2] = left[k]
                        right[k2] = right[k]
                        parent[k2] = k
                        pair[k2] = pair[k]
                        cc[k2] = cc[k]
                        ss[k2] = ss[k]
                        uu[k2] = uu[k]
                        tsplit[k2] = tsplit[k]
                        for p in range(P):
                            hoff[k2, p] = hoff[k, p]
                            hlen[k2, p] = hlen[k, p]
                        if left[k2] >= 0:
                            parent[left[k2]] = k2
                            parent[right[k2]] = k2
                        used = tst[1]
                        poolx, pooly = _room(poolx, pooly, used, P)
                        for p in range(P):
                            poolx[used] = x[pairs[p, 0]]
                            pooly[used] = x[pairs[p, 1]]
                            hoff[lf, p] = used
                            hlen[lf, p] = 1
                            used += 1
                        tst[1] = used
                        left[lf] = -1
                        right[lf] = -1
                        parent[lf] = k
                        pair[lf] = -1
                        tsplit[lf] = np.inf
                        pair[k] = q
                        cc[k] = c
                        ss[k] = s
                        uu[k] = u
                        tsplit[k] = t_new
                        for p in range(P):
                            hoff[k, p] = newoff[p]
                            hlen[k, p] = newlen[p]
                        if c * x[pairs[q, 0]] + s * x[pairs[q, 1]] < u:
                            left[k] = lf
                            right[k] = k2
                        else:
                            left[k] = k2
                            right[k] = lf
                        tst[0] = nn + 2
                        n_inserted += 1
            if inserted:
                break
            for p in range(P):
                hoff[k, p] = newoff[p]
                hlen[k, p] = newlen[p]
            if left[k] < 0:
                break
            t_par = tsplit[k]
            pp = pair[k]
            if cc[k] * x[pairs[pp, 0]] + ss[k] * x[pairs[pp, 1]] < uu[k]:
                k = left[k]
            else:
                k = right[k]
    return poolx, pooly, n_inserted
