"""The posterior ("locally optimal") cut proposal of docs/algorithm.md §3 and growth with it.

A leaf's candidates: K prior angles per dimension pair from one hull per pair, selection scores on a
subsample (binned, with the ranking tilt), the selected direction's exact integral over the offset and
an offset drawn from its interval posterior (:func:`choose_direction`); the per-leaf split / no-split
decisions of a stage, best first (:func:`grow_stage_posterior`). The leaf statistics, the prior proposal
and the global-clock growth they share are in :mod:`.grow`.
"""
import numpy as np
from numba import njit

from .geometry import perimeter, sample_cut, sample_theta
from .grow import gather_node, gathered_hull, leaf_g, node_perimeters, pair_hull, post_mean, split_leaf
from .layout import SCORE_BINS
from .rng import categorical, node_stream, uniform, uniform_pos
from .rank import count_below, local_breakpoints, value_groups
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


@njit(cache=True, nogil=True)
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
        # the queries in order of their breakpoint position (a counting sort), then one sweep: before
        # passing position r, answer the queries at r with the per-bin sums of the increments below r
        qh = sc.q_hist
        for r in range(L + 2):
            qh[r] = 0
        for q in range(nq):
            qh[sc.q_at[q] + 1] += 1
        for r in range(L + 1):
            qh[r + 1] += qh[r]
        for q in range(nq):
            t = sc.q_at[q]
            sc.q_ord[qh[t]] = q
            qh[t] += 1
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


@njit(cache=True, nogil=True)
def choose_direction(w, cfg, perm, a, b, S_row, g_parent, pe_row, need_pe, fixed_p, fixed_c, fixed_s, rng, sc):
    """Draw the leaf's candidate directions, select one, draw its offset; returns
    (pair, c, s, u, log Ẑ, log Z, Σ PE).

    One hull per pair gives the pair's perimeter (written to ``pe_row`` when ``need_pe``, else read
    from it) and K angles θ ∝ l_p(θ) (stratified over pairs, M = K P candidates in all); candidate j
    carries the prior-to-proposal factor a_j = P PE_p / Σ PE. Each is scored by
    :func:`direction_score` on a random subsample of m <= ``cfg.subsample`` points, one is selected with
    probability π_j ∝ a_j exp((n / m) log Z̃_j), its Z on all n points is computed exactly, and
    Ẑ = a_k Z_k / (M π_k), an unbiased estimate of E_prior[ρ] whatever the selection scores
    (multiple-try importance sampling, docs/algorithm.md §3.2). The offset u is drawn from the selected
    direction's exact interval posterior. With ``fixed_p >= 0`` the given direction takes the selected
    slot (the reference particle's cut: §3.4) and is the one returned.
    """
    P = w.pairs.shape[0]
    K = cfg.n_candidates
    M = K * P
    n = b - a
    if n < 2:
        if need_pe:
            for p in range(P):
                pe_row[p] = 0.0
        return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf, 0.0
    # one hull per pair: its perimeter and K angles from the prior given the pair
    tot_pe = 0.0
    j = 0
    gather_node(w.X, perm, a, b, sc)
    for p in range(P):
        if need_pe or pe_row[p] > 0.0:
            h = gathered_hull(n, w.pairs[p, 0], w.pairs[p, 1], sc)
            if need_pe:
                pe_row[p] = perimeter(sc.hx, sc.hy, h)
        for i in range(K):
            sc.cand_p[j] = p
            if pe_row[p] > 0.0:
                if fixed_p >= 0 and p == fixed_p and i == 0:
                    sc.cand_c[j] = fixed_c
                    sc.cand_s[j] = fixed_s
                else:
                    theta = sample_theta(sc.hx, sc.hy, h, rng)
                    sc.cand_c[j] = np.cos(theta)
                    sc.cand_s[j] = np.sin(theta)
            j += 1
        tot_pe += pe_row[p]
    if not tot_pe > 0.0:
        return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf, tot_pe
    # the subsample (with replacement) and its sufficient statistics
    m = n if n <= cfg.subsample else cfg.subsample
    mo = S_row.shape[0]
    if m == n:
        for i in range(n):
            sc.sub[i] = perm[a + i]
        for o in range(mo):
            sc.SS[o] = S_row[o]
        g_sub = g_parent
    else:
        for o in range(mo):
            sc.SS[o] = 0.0
        for i in range(m):
            q = perm[a + int(uniform(rng) * n)]
            sc.sub[i] = q
            for o in range(mo):
                sc.SS[o] += w.Y[q, o]
        g_sub = leaf_g(m, sc.SS, w.lgn, w.qcoef)
    beta = n / m
    if w.rk_kappa > 0.0:
        local_breakpoints(w, sc.sub, m, sc)
    gather_subsample(w, sc.sub, m, sc)
    for j in range(M):
        p = sc.cand_p[j]
        if pe_row[p] <= 0.0:
            sc.cand_lz[j] = -np.inf
            sc.cand_w[j] = -np.inf
            continue
        la = np.log(P * pe_row[p] / tot_pe)
        lzs = direction_score(w, sc.sub, m, w.pairs[p, 0], w.pairs[p, 1], sc.cand_c[j], sc.cand_s[j], sc.SS,
                              g_sub, cfg.min_child, sc)
        sc.cand_lz[j] = la + beta * lzs  # log of the unnormalised selection probability
        sc.cand_w[j] = la
    best = -np.inf
    for i in range(M):
        best = max(best, sc.cand_lz[i])
    if best == -np.inf:
        if fixed_p < 0:
            return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf, tot_pe
        best = 0.0
    tot = 0.0
    for i in range(M):
        tot += np.exp(sc.cand_lz[i] - best)
    if fixed_p >= 0:
        k = fixed_p * K
    else:
        target = uniform(rng) * tot
        acc = 0.0
        k = -1
        for i in range(M):
            v = np.exp(sc.cand_lz[i] - best)
            if v > 0.0:
                k = i
                acc += v
                if target < acc:
                    break
    pp = sc.cand_p[k]
    c = sc.cand_c[k]
    s = sc.cand_s[k]
    if not tot > 0.0 or sc.cand_lz[k] == -np.inf:
        return pp, c, s, 0.0, -np.inf, -np.inf, tot_pe
    log_pi = sc.cand_lz[k] - best - np.log(tot)
    la_k = sc.cand_w[k]
    lz_k = direction_logz(w, perm, a, b, w.pairs[pp, 0], w.pairs[pp, 1], c, s, S_row, g_parent, cfg.min_child, sc)
    if lz_k == -np.inf:
        return pp, c, s, 0.0, -np.inf, lz_k, tot_pe
    u = sample_offset(n, lz_k, rng, sc)
    return pp, c, s, u, la_k + lz_k - np.log(M) - log_pi, lz_k, tot_pe


@njit(cache=True, nogil=True)
def posterior_cut(w, cfg, p, k, rng, sc):
    """Draw a cut of leaf k from the posterior proposal; returns (pair, c, s, u, log Ẑ) (pair -1 if the
    leaf cannot be cut). Leaf k's perimeters must be in p.pe[k]."""
    a = p.start[k]
    b = p.end[k]
    pp, c, s, u, lzh, lz, tot = choose_direction(w, cfg, p.perm, a, b, p.S[k], p.logm[k], p.pe[k], False, -1, 0.0,
                                                 0.0, rng, sc)
    if pp < 0 or lzh == -np.inf:
        return -1, 0.0, 0.0, 0.0, -np.inf
    return pp, c, s, u, lzh


@njit(cache=True, nogil=True)
def leaf_candidates(w, cfg, p, k, rng, sc):
    """The exact cut rate of leaf k and, once in the leaf's life, its selected candidate cut and log Ẑ
    (``p.zhat[k]``; -inf when the leaf cannot be cut). One hull per pair serves both."""
    a = p.start[k]
    b = p.end[k]
    if (b - a) < cfg.min_leaf:
        p.rate[k] = 0.0
        p.zhat[k] = -np.inf
        return
    need_pe = p.rate[k] < 0.0
    pp, c, s, u, lzh, lz, tot = choose_direction(w, cfg, p.perm, a, b, p.S[k], p.logm[k], p.pe[k], need_pe, -1,
                                                 0.0, 0.0, rng, sc)
    if need_pe:
        p.rate[k] = tot
    if p.rate[k] <= 0.0:
        p.zhat[k] = -np.inf
        return
    p.cand_p[k] = pp
    p.cand_c[k] = c
    p.cand_s[k] = s
    p.cand_u[k] = u
    p.zhat[k] = lzh


@njit(cache=True, nogil=True)
def cut_from_candidates(w, cfg, p, k, rng, sc):
    """(pair, c, s, u): leaf k's selected cut (direction and offset drawn with its candidates)."""
    return p.cand_p[k], p.cand_c[k], p.cand_s[k], p.cand_u[k]


@njit(cache=True, nogil=True, inline="always")
def _logaddexp(x, y):
    if x == -np.inf:
        return y
    if y == -np.inf:
        return x
    m = max(x, y)
    return m + np.log(np.exp(x - m) + np.exp(y - m))


@njit(cache=True, nogil=True)
def prior_cut_of(w, p, k, rng, sc):
    """(pair, c, s, u) from the prior for leaf k (pair ∝ PE, θ ∝ l(θ), u uniform); p.pe[k] must be exact."""
    P = w.pairs.shape[0]
    for q in range(P):
        sc.pair_w[q] = p.pe[k, q]
    pp = categorical(rng, sc.pair_w, P)
    h = pair_hull(w.X, p.perm, p.start[k], p.end[k], w.pairs[pp, 0], w.pairs[pp, 1], sc)
    theta, c, s, u = sample_cut(sc.hx, sc.hy, h, rng)
    return pp, c, s, u


@njit(cache=True, nogil=True)
def prepare_leaves(w, cfg, p, ids, key, sc):
    """:func:`leaf_candidates` for the leaves ``ids``, each on its own random stream (``key``, node id).

    A leaf's candidates depend only on its points and its stream, so leaves can be prepared in any
    order and by any thread (each with its own scratch ``sc``): they write nothing but their own rows.
    """
    nrng = np.empty(4, np.uint64)
    for i in range(ids.shape[0]):
        q = ids[i]
        node_stream(key, q, nrng)
        leaf_candidates(w, cfg, p, q, nrng, sc)


@njit(cache=True, nogil=True)
def grow_stage_posterior(w, cfg, p, t1, quota, rng, sc, prior_cuts, key, defer, pend):
    """Grow the particle up to time t1 with the posterior proposal (docs/algorithm.md §3.3).

    The per-node form of the process (§1.3b): a leaf whose no-split is settled up to ``tdec`` (its
    birth time, or the end of the stage where it last stayed whole) splits within (tdec, t1] with prior
    probability p = 1 - exp(-r (t1 - tdec)). The proposal decides split / no split ∝ (p Ẑ, 1 - p), Ẑ
    the leaf's candidate estimate of E_prior[ρ]; the split time follows the prior given a split, the cut
    the candidates' posterior. Each decision multiplies the particle's weight by its normaliser
    1 - p + p Ẑ (added to st[3] in logs). Leaves are decided best first (largest Ẑ), children as soon as
    they are born, until the tree holds ``quota`` leaves; leaves left undecided keep their ``tdec``.

    A leaf's candidates are drawn from its own stream (:func:`prepare_leaves`, ``key`` and the node id);
    the decisions from ``rng``, in the best-first order. When ``defer`` > 0 and at least two leaves with
    ``defer`` points between them wait for their candidates, their ids go to ``pend[1:1 + pend[0]]`` and
    the kernel returns 3: the caller prepares them (side by side) and calls again. The tree is the same
    either way.

    Returns 0 when every leaf is decided, 1 when the node arrays are full (the caller enlarges them and
    calls again: the state is in the particle), 2 when the quota stopped the stage, 3 (only with
    ``defer``) when leaves wait in ``pend``.

    With ``prior_cuts`` the particle follows the prior instead (the same per-node decisions with
    probability p, in node order, cuts from the prior, weight Σ log ρ): the paper's proposal in the
    per-node form, used for a share of the particles of trees with a ranking loss (docs/algorithm.md §3.6).
    """
    cap = p.left.shape[0]
    nrng = np.empty(4, np.uint64)
    ids = np.empty(cap, np.int64)
    while True:
        if p.ist[1] >= quota or p.ist[1] >= cfg.max_leaves:
            p.st[0] = t1
            return 2
        if p.ist[0] + 2 > cap:
            return 1
        if not prior_cuts:
            # the eligible leaves still without candidates: prepared here, or handed to the caller
            n_pend = 0
            tot = 0
            for q in range(p.ist[0]):
                if p.left[q] >= 0 or p.tsplit[q] >= t1 or p.end[q] - p.start[q] < cfg.min_leaf:
                    continue
                if p.rate[q] < 0.0 or np.isnan(p.zhat[q]):
                    ids[n_pend] = q
                    n_pend += 1
                    tot += p.end[q] - p.start[q]
            if defer > 0 and n_pend >= 2 and tot >= defer and pend.shape[0] > n_pend:
                pend[0] = n_pend
                for i in range(n_pend):
                    pend[1 + i] = ids[i]
                return 3
            for i in range(n_pend):
                q = ids[i]
                node_stream(key, q, nrng)
                leaf_candidates(w, cfg, p, q, nrng, sc)
        # the undecided eligible leaf with the largest Ẑ (the first one, for prior cuts)
        k = -1
        best = -np.inf
        for q in range(p.ist[0]):
            if p.left[q] >= 0 or p.tsplit[q] >= t1 or p.end[q] - p.start[q] < cfg.min_leaf:
                continue
            if prior_cuts:
                if p.rate[q] < 0.0:
                    tot = node_perimeters(w.X, p.perm, p.start[q], p.end[q], w.pairs, p.pe[q], sc)
                    p.rate[q] = tot
                if p.rate[q] <= 0.0:
                    p.tsplit[q] = np.inf
                    continue
                k = q
                break
            if p.rate[q] <= 0.0:
                p.tsplit[q] = np.inf  # can never be cut
                continue
            if k < 0 or p.zhat[q] > best:
                k = q
                best = p.zhat[q]
        if k < 0:
            p.st[0] = t1
            return 0
        tb = p.tsplit[k]
        r = p.rate[k]
        dt = t1 - tb
        ps = -np.expm1(-r * dt)
        if prior_cuts:
            if not uniform(rng) < ps:
                p.tsplit[k] = t1
                continue
            t = tb - np.log1p(-uniform(rng) * ps) / r
            if not t <= t1:
                t = t1
            pp, c, s, u = prior_cut_of(w, p, k, rng, sc)
            p.st[3] += split_leaf(w, cfg, p, k, pp, c, s, u, t, sc)
            p.zhat[p.left[k]] = np.nan
            p.tsplit[p.left[k]] = t
            p.tsplit[p.right[k]] = t
            continue
        l_no = -r * dt
        l_sp = np.log(ps) + p.zhat[k]
        lw = _logaddexp(l_no, l_sp)
        p.st[3] += lw
        if not uniform(rng) < np.exp(l_sp - lw):
            p.tsplit[k] = t1                                  # whole up to t1
            continue
        t = tb - np.log1p(-uniform(rng) * ps) / r             # the prior's split time given a split
        if not t <= t1:
            t = t1
        pp, c, s, u = cut_from_candidates(w, cfg, p, k, rng, sc)
        split_leaf(w, cfg, p, k, pp, c, s, u, t, sc)
        p.tsplit[p.left[k]] = t
        p.tsplit[p.right[k]] = t
