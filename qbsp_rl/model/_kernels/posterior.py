"""The posterior ("locally optimal") cut proposal of docs/algorithm.md §3 and growth with it.

A leaf's candidates: K prior angles per dimension pair from one hull per pair, selection scores on a
subsample (binned, with the ranking tilt), the selected direction's exact integral over the offset and
an offset drawn from its interval posterior (:func:`choose_direction`); the per-leaf split / no-split
decisions of a stage, best first (:func:`grow_stage_posterior`). One direction's exact pass, offset and
selection score are in :mod:`.direction`; the leaf statistics, the prior proposal and the global-clock growth
they share are in :mod:`.grow`.
"""
import numpy as np
from numba import njit

from .direction import direction_logz, direction_score, gather_subsample, sample_offset
from .geometry import edge_lengths, sample_cut, sample_theta_lengths
from .grow import gather_node, gathered_hull, leaf_g, node_perimeters, pair_hull, split_leaf
from .rank import local_breakpoints
from .rng import categorical, node_stream, uniform
from .screen import _screened_candidates
from .thin import (box_rate, first_hit, first_hit_given_hit, hits, leaf_box, pair_index, pilot_rate, propose_line,
                   split_weight_estimate, survival_estimate)


@njit(cache=True, nogil=True)
def _hull_candidates(w, cfg, perm, a, b, pe_row, need_pe, fixed_p, fixed_c, fixed_s, rng, sc):
    """The exact rate's candidates: one hull per pair gives the pair's perimeter (written to ``pe_row`` when
    ``need_pe``, else read from it) and K angles θ ∝ l_p(θ) (stratified over pairs, M = K P candidates);
    candidate j's ``sc.cand_w`` is the log prior-to-proposal factor a_j = P PE_p / Σ PE (-inf for a pair
    with no perimeter). Returns Σ PE. A root (it holds the whole window: a fresh particle's in window
    order, a reference's in its own) reads the batch's window hulls: the hull of a point set does not depend
    on the order of its points."""
    P = w.pairs.shape[0]
    K = cfg.n_candidates
    n = b - a
    tot_pe = 0.0
    j = 0
    shared = n == w.X.shape[0] and w.wh_off.shape[0] == P + 1
    if not shared:
        gather_node(w.X, perm, a, b, sc)
    for p in range(P):
        if need_pe or pe_row[p] > 0.0:
            if shared:
                o = w.wh_off[p]
                h = w.wh_off[p + 1] - o
                for i in range(h):
                    sc.hx[i] = w.wh_x[o + i]
                    sc.hy[i] = w.wh_y[o + i]
            else:
                h = gathered_hull(n, w.pairs[p, 0], w.pairs[p, 1], sc)
            tot_len = edge_lengths(sc.hx, sc.hy, h, sc.hlen)  # the perimeter, and the angles' edge weights
            if need_pe:
                pe_row[p] = tot_len
        for i in range(K):
            sc.cand_p[j] = p
            if pe_row[p] > 0.0:
                if fixed_p >= 0 and p == fixed_p and i == 0:
                    sc.cand_c[j] = fixed_c
                    sc.cand_s[j] = fixed_s
                else:
                    theta = sample_theta_lengths(sc.hx, sc.hy, h, sc.hlen, rng)
                    sc.cand_c[j] = np.cos(theta)
                    sc.cand_s[j] = np.sin(theta)
            j += 1
        tot_pe += pe_row[p]
    if tot_pe > 0.0:
        for j in range(K * P):
            pe = pe_row[sc.cand_p[j]]
            sc.cand_w[j] = np.log(P * pe / tot_pe) if pe > 0.0 else -np.inf
    return tot_pe


@njit(cache=True, nogil=True)
def _thinned_candidates(w, cfg, perm, a, b, fixed_p, fixed_c, fixed_s, rng, sc):
    """The thinned rate's candidates (docs/algorithm.md §8.2): M = ``cfg.n_candidates`` accepted box lines'
    (pair, θ), exact draws from the prior's direction law (pair and θ ∝ l_p(θ)), so every a_j = 1
    (``sc.cand_w`` = 0). With ``fixed_p >= 0`` the given direction takes slot 0. The leaf's feature box is
    left in ``sc.blo``, ``sc.bhi``; returns Σ_i w_i (0: the points are all equal)."""
    M = cfg.n_candidates
    d = w.X.shape[1]
    W = leaf_box(w.X, perm, a, b, sc.blo, sc.bhi)
    if not W > 0.0:
        return 0.0
    j = 0
    if fixed_p >= 0:
        sc.cand_p[0] = fixed_p
        sc.cand_c[0] = fixed_c
        sc.cand_s[0] = fixed_s
        sc.cand_w[0] = 0.0
        j = 1
    while j < M:
        i1, i2, c, s, u = propose_line(sc.blo, sc.bhi, W, rng)
        if hits(w.X, perm, a, b, i1, i2, c, s, u):
            sc.cand_p[j] = pair_index(i1, i2, d)
            sc.cand_c[j] = c
            sc.cand_s[j] = s
            sc.cand_w[j] = 0.0
            j += 1
    return W


@njit(cache=True, nogil=True)
def _subsample(w, cfg, perm, a, b, S_row, g_parent, rng, sc):
    """The leaf's scoring subsample (with replacement) of m <= ``cfg.subsample`` points, gathered into scratch with
    its sufficient statistics ``sc.SS`` (and its breakpoints with the ranking tilt); returns (m, g of the
    subsample)."""
    n = b - a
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
    if w.rk_kappa > 0.0:
        local_breakpoints(w, sc.sub, m, sc)
    gather_subsample(w, sc.sub, m, sc)
    return m, g_sub


@njit(cache=True, nogil=True)
def _select(w, cfg, perm, a, b, S_row, g_parent, M, fixed_slot, rng, sc, m=0, g_sub=0.0):
    """Score the M candidates in ``sc.cand_*`` on a subsample, select one, compute its exact Z and draw its
    offset; returns (pair, c, s, u, log Ẑ, log Z).

    Candidate j (log prior-to-proposal factor ``sc.cand_w[j]``) is selected with probability
    π_j ∝ a_j exp((n / m) log Z̃_j), Z̃ the :func:`direction_score` on a random subsample of m <= ``cfg.subsample``
    points; then Ẑ = a_k Z_k / (M π_k), an unbiased estimate of E_prior[ρ] whatever the selection scores
    (multiple-try importance sampling, docs/algorithm.md §3.2). With ``fixed_slot >= 0`` that candidate is
    the one returned (the reference particle's cut: §3.4). ``m > 0``: the subsample is already drawn
    (:func:`_subsample`, with its ``g_sub``)."""
    n = b - a
    if m <= 0:
        m, g_sub = _subsample(w, cfg, perm, a, b, S_row, g_parent, rng, sc)
    beta = n / m
    for j in range(M):
        la = sc.cand_w[j]
        if la == -np.inf:
            sc.cand_lz[j] = -np.inf
            continue
        p = sc.cand_p[j]
        lzs = direction_score(w, sc.sub, m, w.pairs[p, 0], w.pairs[p, 1], sc.cand_c[j], sc.cand_s[j], sc.SS,
                              g_sub, cfg.min_child, sc)
        sc.cand_lz[j] = la + beta * lzs  # log of the unnormalised selection probability
    best = -np.inf
    for i in range(M):
        best = max(best, sc.cand_lz[i])
    if best == -np.inf:
        if fixed_slot < 0:
            return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf
        best = 0.0
    tot = 0.0
    for i in range(M):
        tot += np.exp(sc.cand_lz[i] - best)
    if fixed_slot >= 0:
        k = fixed_slot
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
        return pp, c, s, 0.0, -np.inf, -np.inf
    log_pi = sc.cand_lz[k] - best - np.log(tot)
    la_k = sc.cand_w[k]
    lz_k = direction_logz(w, perm, a, b, w.pairs[pp, 0], w.pairs[pp, 1], c, s, S_row, g_parent, cfg.min_child, sc)
    if lz_k == -np.inf:
        return pp, c, s, 0.0, -np.inf, lz_k
    u = sample_offset(n, lz_k, rng, sc)
    return pp, c, s, u, la_k + lz_k - np.log(M) - log_pi, lz_k


@njit(cache=True, nogil=True)
def choose_direction(w, cfg, perm, a, b, S_row, g_parent, pe_row, need_pe, fixed_p, fixed_c, fixed_s, rng, sc):
    """Draw the leaf's candidate directions, select one, draw its offset; returns
    (pair, c, s, u, log Ẑ, log Z, rate).

    ``cfg.thinned`` False (the exact rate): :func:`_hull_candidates`, rate = Σ PE. True: the thinned
    candidates (:func:`_thinned_candidates`, no hull, ``pe_row`` unused) and rate = the leaf's pilot rate
    estimate (:func:`qbsp_rl.model._kernels.thin.pilot_rate`), which steers the split decision. With
    ``fixed_p >= 0`` the given direction takes the selected slot (the reference particle's cut: §3.4) and is
    the one returned.
    """
    n = b - a
    if cfg.thinned:
        if n < 2:
            return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf, 0.0
        if cfg.screen:
            W = leaf_box(w.X, perm, a, b, sc.blo, sc.bhi)
            if not W > 0.0:
                return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf, 0.0
            rate = pilot_rate(w.X, perm, a, b, sc.blo, sc.bhi, W, rng)
            m, g_sub = _subsample(w, cfg, perm, a, b, S_row, g_parent, rng, sc)
            _screened_candidates(w, cfg, perm, a, b, m, fixed_p, fixed_c, fixed_s, rate, rng, sc)
            pp, c, s, u, lzh, lz = _select(w, cfg, perm, a, b, S_row, g_parent, cfg.n_candidates,
                                           0 if fixed_p >= 0 else -1, rng, sc, m, g_sub)
            return pp, c, s, u, lzh, lz, rate
        W = _thinned_candidates(w, cfg, perm, a, b, fixed_p, fixed_c, fixed_s, rng, sc)
        if not W > 0.0:
            return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf, 0.0
        rate = pilot_rate(w.X, perm, a, b, sc.blo, sc.bhi, W, rng)
        pp, c, s, u, lzh, lz = _select(w, cfg, perm, a, b, S_row, g_parent, cfg.n_candidates,
                                       0 if fixed_p >= 0 else -1, rng, sc)
        return pp, c, s, u, lzh, lz, rate
    P = w.pairs.shape[0]
    if n < 2:
        if need_pe:
            for p in range(P):
                pe_row[p] = 0.0
        return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf, 0.0
    tot_pe = _hull_candidates(w, cfg, perm, a, b, pe_row, need_pe, fixed_p, fixed_c, fixed_s, rng, sc)
    if not tot_pe > 0.0:
        return -1, 0.0, 0.0, 0.0, -np.inf, -np.inf, tot_pe
    pp, c, s, u, lzh, lz = _select(w, cfg, perm, a, b, S_row, g_parent, cfg.n_candidates * P,
                                   fixed_p * cfg.n_candidates if fixed_p >= 0 else -1, rng, sc)
    return pp, c, s, u, lzh, lz, tot_pe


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
    need_pe = p.rate[k] < 0.0 or cfg.thinned  # thinned: rate is the pilot estimate, drawn with the candidates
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
                    if cfg.thinned:
                        tot = box_rate(leaf_box(w.X, p.perm, p.start[q], p.end[q], sc.blo, sc.bhi), w.X.shape[1])
                    else:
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
        if prior_cuts and cfg.thinned:
            # the prior's first cut of the leaf after tb by thinning: its time and its line, exactly
            W = leaf_box(w.X, p.perm, p.start[k], p.end[k], sc.blo, sc.bhi)
            t, i1, i2, c, s, u = first_hit(w.X, p.perm, p.start[k], p.end[k], sc.blo, sc.bhi, W, tb, t1, rng)
            if not t <= t1:
                p.tsplit[k] = t1
                continue
            p.st[3] += split_leaf(w, cfg, p, k, pair_index(i1, i2, w.X.shape[1]), c, s, u, t, sc)
            p.zhat[p.left[k]] = np.nan
            p.tsplit[p.left[k]] = t
            p.tsplit[p.right[k]] = t
            continue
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
        if cfg.thinned:
            # r is the leaf's pilot estimate: the decision is drawn from it, and the weight is the target over
            # the proposal with unbiased estimates of e^{-r dt} and 1 - e^{-r dt} (docs/algorithm.md §8.3)
            a = p.start[k]
            b = p.end[k]
            W = leaf_box(w.X, p.perm, a, b, sc.blo, sc.bhi)
            if not uniform(rng) < np.exp(l_sp - lw):
                e = survival_estimate(w.X, p.perm, a, b, sc.blo, sc.bhi, W, dt, rng)
                p.st[3] += (np.log(e) if e > 0.0 else -np.inf) - (l_no - lw)
                p.tsplit[k] = t1
                continue
            q_sp = split_weight_estimate(w.X, p.perm, a, b, sc.blo, sc.bhi, W, dt, r, cfg.screen, rng)
            p.st[3] += (np.log(q_sp) if q_sp > 0.0 else -np.inf) + p.zhat[k] - (l_sp - lw)
            t = first_hit_given_hit(w.X, p.perm, a, b, sc.blo, sc.bhi, W, tb, t1, rng)
            pp, c, s, u = cut_from_candidates(w, cfg, p, k, rng, sc)
            split_leaf(w, cfg, p, k, pp, c, s, u, t, sc)
            p.tsplit[p.left[k]] = t
            p.tsplit[p.right[k]] = t
            continue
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
