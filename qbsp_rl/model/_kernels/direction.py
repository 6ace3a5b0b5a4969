"""One candidate direction's interval posterior (docs/algorithm.md §3.2, §3.6): the exact pass over the offset
(:func:`direction_logz`) and the offset drawn from it (:func:`sample_offset`), and the cheap binned selection
score on a leaf's subsample (:func:`direction_score`, on the rows :func:`gather_subsample` gathers). The
candidates, their selection and the growth that uses them are in :mod:`.posterior`.
"""
import numpy as np
from numba import njit

from .grow import leaf_g, post_mean
from .layout import SCORE_BINS
from .rank import count_below, local_breakpoints, value_groups
from .rng import uniform, uniform_pos
from .sort import argsort_into


@njit(cache=True, nogil=True, inline="always")
def _carry(gsum, g, h, acc):
    """A running sum over the groups below g, moved to the groups below h: returns (h, the new sum)."""
    while g < h:
        acc += gsum[g]
        g += 1
    while g > h:
        g -= 1
        acc -= gsum[g]
    return h, acc


@njit(cache=True, nogil=True)
def direction_logz(w, perm, a, b, d1, d2, c, s, S_row, g_parent, min_child, sc):
    """log Z(p, θ) = log E_u[ρ | p, θ] for the points perm[a:b] (docs/algorithm.md §3.2).

    Projects the points on (cos θ, sin θ) = (c, s), sorts them, and scores every interval between
    consecutive distinct projections: Z = Σ_j (gap_j / width) ρ_j, where ρ_j = m(L_j) m(R_j) / m(P)
    (only g changes) and ρ_j = 0 if a child would hold fewer than ``min_child`` points. Leaves sc.zs
    (sorted projections), sc.order (sorted point ids) and sc.lw (log ρ_j, index j = size of the left
    child) for :func:`sample_offset`. Returns -inf if the points do not span an interval.
    With the ranking tilt (``w.rk_kappa > 0``, §3.6) each log ρ_j is lowered by κ times the change in the
    summed rank terms of the leaf's points, both children at their posterior means (over the leaf's own
    breakpoints, :func:`local_breakpoints`).
    """
    n = b - a
    if n < 2:
        return -np.inf
    X = w.X
    for i in range(n):
        q = perm[a + i]
        sc.z[i] = c * X[q, d1] + s * X[q, d2]
    argsort_into(sc.z, n, sc.idx, sc.rk1, sc.rk2, sc.ri2, sc.rhist)
    for i in range(n):
        oi = sc.idx[i]
        sc.order[i] = perm[a + oi]
        sc.zs[i] = sc.z[oi]
    width = sc.zs[n - 1] - sc.zs[0]
    if not width > 0.0:
        return -np.inf
    mo = S_row.shape[0]
    for o in range(mo):
        sc.SL[o] = 0.0
    lo = max(min_child, 1)
    tilt = w.rk_kappa > 0.0
    nb = w.rk_pos.shape[1]
    r_parent = 0.0
    L = 0
    G = 0
    if tilt:
        # the leaf's rank terms as step functions of its value, over its own breakpoints: all of them as
        # prefix sums (fen_a); a child's rank loss is Σ t0 + (sum of the increments below its value), and the
        # Σ t0 of the two children add up to the parent's, so only the increments enter the change. The
        # breakpoints are grouped by value (equal values: points in the same leaves of the other trees), and
        # the left child's sums below its value (pl) and below the right child's (pr) are carried from one
        # interval to the next: a point entering the left adds its increments to its group's sum (and to pl /
        # pr when the group lies below), a child's value moving across groups adds or removes their sums
        L = local_breakpoints(w, sc.order, n, sc)
        v_par = post_mean(n, S_row[0], w.tau2[0], w.sigma2[0])
        r_parent = sc.fen_a[np.searchsorted(sc.lk_val[:L], v_par)]
        G = value_groups(sc.lk_val, L, sc)
    gvals = sc.g_val[:G]
    gsum = sc.g_sum
    gl = 0
    gr = G
    pl = 0.0
    pr = 0.0
    # first pass: log ρ_j of every admissible interval and their maximum; second: Σ gap_j e^(log ρ_j - max)
    best = -np.inf
    for j in range(1, n):
        q = sc.order[j - 1]
        for o in range(mo):
            sc.SL[o] += w.Y[q, o]
        if tilt:
            for k in range(nb):
                g = sc.g_of[sc.lk_pos[(j - 1) * nb + k]]
                dv = w.rk_dlt[q, k]
                gsum[g] += dv
                if g < gl:
                    pl += dv
                if g < gr:
                    pr += dv
        if sc.zs[j] <= sc.zs[j - 1] or j < lo or n - j < lo:
            sc.lw[j] = -np.inf
            continue
        for o in range(mo):
            sc.SR[o] = S_row[o] - sc.SL[o]
        lr = leaf_g(j, sc.SL, w.lgn, w.qcoef) + leaf_g(n - j, sc.SR, w.lgn, w.qcoef) - g_parent
        if tilt:
            gl, pl = _carry(gsum, gl, count_below(gvals, G, post_mean(j, sc.SL[0], w.tau2[0], w.sigma2[0]), gl), pl)
            gr, pr = _carry(gsum, gr, count_below(gvals, G, post_mean(n - j, sc.SR[0], w.tau2[0], w.sigma2[0]), gr),
                            pr)
            # left child pl, right child (all increments below its value) - pr, against the parent's
            lr -= w.rk_kappa * (pl + sc.fen_a[sc.g_start[gr]] - pr - r_parent)
        sc.lw[j] = lr
        if lr > best:
            best = lr
    if best == -np.inf:
        return -np.inf
    acc = 0.0
    for j in range(1, n):
        if sc.lw[j] != -np.inf:
            acc += (sc.zs[j] - sc.zs[j - 1]) * np.exp(sc.lw[j] - best)
    return best + np.log(acc / width)


@njit(cache=True, nogil=True)
def sample_offset(n, logz, rng, sc):
    """u from the interval posterior left by :func:`direction_logz`: j ∝ gap_j ρ_j, u uniform inside."""
    width = sc.zs[n - 1] - sc.zs[0]
    shift = logz + np.log(width)
    target = uniform(rng)
    acc = 0.0
    j_pick = -1
    for j in range(1, n):
        v = sc.lw[j]
        if v == -np.inf:
            continue
        acc += (sc.zs[j] - sc.zs[j - 1]) * np.exp(v - shift)
        j_pick = j
        if target < acc:
            break
    lo = sc.zs[j_pick - 1]
    hi = sc.zs[j_pick]
    u = lo + uniform_pos(rng) * (hi - lo)
    if u <= lo:
        u = np.nextafter(lo, np.inf)
    if u > hi:
        u = hi
    return u


@njit(cache=True, nogil=True)
def gather_subsample(w, sub, m, sc):
    """The rows of the subsample ``sub[:m]`` into contiguous scratch: features ``sc.sx`` (d, m), targets
    ``sc.sy`` (m, mo) and rank-term increments ``sc.sdlt`` (m, B); with the ranking tilt,
    for the breakpoints in the sorted order ``local_breakpoints(w, sub, m, sc)`` left (call it first), the
    subsample slot ``sc.pos_pt`` and the increment ``sc.pos_dlt`` of each. Every candidate's
    :func:`direction_score` then reads these in place of M gathers through the window."""
    if sc.sx.shape[1] < m:  # numba does not check bounds: never write past the buffer
        raise ValueError("gather_subsample: the scratch buffer is smaller than the subsample")
    d = w.X.shape[1]
    mo = w.Y.shape[1]
    nb = w.rk_pos.shape[1]
    for i in range(m):
        q = sub[i]
        for f in range(d):
            sc.sx[f, i] = w.X[q, f]
        for o in range(mo):
            sc.sy[i, o] = w.Y[q, o]
        for k in range(nb):
            sc.sdlt[i, k] = w.rk_dlt[q, k]
    if w.rk_kappa > 0.0:
        # the breakpoints in their sorted order (local_breakpoints): whose they are and their increments
        for r in range(m * nb):
            slot = sc.lk_idx[r]
            i = slot // nb
            sc.pos_pt[r] = i
            sc.pos_dlt[r] = sc.sdlt[i, slot - i * nb]


# inlined into the caller's candidate loop: as a call, its Window and Scratch tuple arguments are increfed and
# decrefed array by array (~75 atomic NRT operations each way, about 1 µs), M times per leaf
@njit(cache=True, nogil=True, inline="always")
def direction_score(w, sub, m, d1, d2, c, s, SS, g_sub, min_child, sc):
    """A cheap estimate of log Z(p, θ) on the subsample ``sub[:m]``, used only to select a candidate.

    The projections are bucketed into ``SCORE_BINS`` equal-width bins over their range and ρ is evaluated at
    the bin boundaries, each standing for 1 / B of the width: log Z̃ = log Σ_k (1/B) ρ(bins < k). The ranking
    tilt enters as in :func:`direction_logz`. Reads the subsample's rows gathered by :func:`gather_subsample`
    and, with the tilt, its breakpoints compressed by ``local_breakpoints(w, sub, m, sc)`` (:func:`choose_direction`
    does both once for all candidates). The multiple-try estimate Ẑ stays unbiased whatever the selection
    scores are (the selected direction's Z is computed exactly on all points), so only the quality of the
    choice depends on this approximation (docs/algorithm.md §3.2).

    Cost O(m + B + L) for L = m B' breakpoints: per-bin sums give every boundary's children without
    ordering the points; with the tilt, a child's rank loss needs the increments of the points left of the
    boundary whose breakpoints lie below the child's value, and the 2 (B - 1) such queries are answered in
    one sweep over the breakpoints in their sorted order, with per-bin sums of the increments passed so far.
    """
    if m < 2:
        return -np.inf
    sx = sc.sx
    zmin = np.inf
    zmax = -np.inf
    for i in range(m):
        z = c * sx[d1, i] + s * sx[d2, i]
        sc.z[i] = z
        zmin = min(zmin, z)
        zmax = max(zmax, z)
    width = zmax - zmin
    if not width > 0.0:
        return -np.inf
    B = SCORE_BINS
    scale = B / width
    mo = SS.shape[0]
    tilt = w.rk_kappa > 0.0
    cnt = sc.bcnt
    bsum = sc.bsum
    for k in range(B):
        cnt[k] = 0
        for o in range(mo):
            bsum[k, o] = 0.0
    for i in range(m):
        bi = int((sc.z[i] - zmin) * scale)
        if bi >= B:
            bi = B - 1
        sc.idx[i] = bi
        cnt[bi] += 1
        for o in range(mo):
            bsum[bi, o] += sc.sy[i, o]
    lo = max(min_child, 1)
    nb = w.rk_pos.shape[1]
    L = m * nb if tilt else 0
    vals = sc.lk_val[:L]
    r_parent = 0.0
    if tilt:
        r_parent = sc.fen_a[count_below(vals, L, post_mean(m, SS[0], w.tau2[0], w.sigma2[0]), 0)]
    for o in range(mo):
        sc.SL[o] = 0.0
    j = 0
    il = 0
    ir = L
    nq = 0
    for k in range(1, B):
        j += cnt[k - 1]
        for o in range(mo):
            sc.SL[o] += bsum[k - 1, o]
        if j < lo or m - j < lo:
            sc.blw[k] = -np.inf
            continue
        for o in range(mo):
            sc.SR[o] = SS[o] - sc.SL[o]
        sc.blw[k] = leaf_g(j, sc.SL, w.lgn, w.qcoef) + leaf_g(m - j, sc.SR, w.lgn, w.qcoef) - g_sub
        if tilt:
            # the change in rank loss: the increments below the children's values (left: of the points in
            # bins < k; right: of all points minus those) against the parent's (the t0 terms cancel, as in
            # direction_logz); the left points' parts are queries of the sweep below
            il = count_below(vals, L, post_mean(j, sc.SL[0], w.tau2[0], w.sigma2[0]), il)
            ir = count_below(vals, L, post_mean(m - j, sc.SR[0], w.tau2[0], w.sigma2[0]), ir)
            sc.blw[k] -= w.rk_kappa * (sc.fen_a[ir] - r_parent)
            sc.q_k[nq] = k
            sc.q_at[nq] = il
            sc.q_sign[nq] = -1.0  # + κ Σ_left(below v_L) enters r_l: lowers log ρ
            sc.q_k[nq + 1] = k
            sc.q_at[nq + 1] = ir
            sc.q_sign[nq + 1] = 1.0  # − Σ_left(below v_R) enters r_r
            nq += 2
    if nq > 0:
        # the queries in order of their breakpoint position (a stable insertion sort: 2 (B - 1) queries, where a
        # counting sort passed over all L + 2 positions), then one sweep: before passing position r, answer
        # the queries at r with the per-bin sums of the increments below r
        q_at = sc.q_at
        q_ord = sc.q_ord
        for q in range(nq):
            t = q_at[q]
            i = q
            while i > 0 and q_at[q_ord[i - 1]] > t:
                q_ord[i] = q_ord[i - 1]
                i -= 1
            q_ord[i] = q
        acc_b = sc.bacc
        for k in range(B):
            acc_b[k] = 0.0
        r = 0
        for qi in range(nq):
            q = sc.q_ord[qi]
            t = sc.q_at[q]
            while r < t:
                acc_b[sc.idx[sc.pos_pt[r]]] += sc.pos_dlt[r]
                r += 1
            tot = 0.0
            for bb in range(sc.q_k[q]):
                tot += acc_b[bb]
            sc.blw[sc.q_k[q]] += sc.q_sign[q] * w.rk_kappa * tot
    best = -np.inf
    for k in range(1, B):
        if sc.blw[k] > best:
            best = sc.blw[k]
    if best == -np.inf:
        return -np.inf
    acc = 0.0
    for k in range(1, B):
        if sc.blw[k] != -np.inf:
            acc += np.exp(sc.blw[k] - best)
    return best + np.log(acc / B)
