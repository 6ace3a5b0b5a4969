"""The reference particle of Ordered SMC (paper Alg. 3; docs/algorithm.md §3.4): the stored tree routed
through the window, its incremental weight per stage, and its truncation at a stage end.

Particles, windows and configurations are the named tuples of :mod:`.layout`; the leaf arithmetic and
the posterior proposal's scoring come from :mod:`.grow` (this module only reads it).
"""
import numpy as np
from numba import njit

from .grow import node_perimeters, partition_range, post_mean, rank_total, set_leaf
from .direction import direction_logz
from .posterior import _logaddexp, choose_direction
from .thin import leaf_box, pilot_rate, split_weight_estimate, survival_estimate


@njit(cache=True, nogil=True)
def materialize(w, r_left, r_right, r_pair, r_cc, r_ss, r_uu, r_tsplit, p):
    """Route the window through a stored tree (the reference), building a particle with all its nodes.

    Node arrays must have room for every node of the stored tree. Rates are left at 0: :func:`truncate`
    makes the particle that competes, and :func:`finish_rates` gives it rates.
    """
    N = w.X.shape[0]
    for i in range(N):
        p.perm[i] = i
    stack_src = np.empty(r_left.shape[0], np.int64)
    stack_dst = np.empty(r_left.shape[0], np.int64)
    stack_src[0] = 0
    stack_dst[0] = 0
    p.start[0] = 0
    p.end[0] = N
    nn = 1
    top = 1
    nleaves = 0
    while top > 0:
        top -= 1
        v = stack_src[top]
        k = stack_dst[top]
        set_leaf(k, w, p)
        p.rate[k] = -1.0
        p.zhat[k] = np.nan
        p.cand_s[k] = np.nan
        if r_left[v] < 0:
            p.left[k] = -1
            p.right[k] = -1
            p.pair[k] = -1
            p.tsplit[k] = np.inf
            nleaves += 1
            continue
        pp = r_pair[v]
        a = p.start[k]
        b = p.end[k]
        i = partition_range(p.perm, a, b, w.X, w.pairs[pp, 0], w.pairs[pp, 1], r_cc[v], r_ss[v], r_uu[v])
        L = nn
        R = nn + 1
        nn += 2
        p.left[k] = L
        p.right[k] = R
        p.pair[k] = pp
        p.cc[k] = r_cc[v]
        p.ss[k] = r_ss[v]
        p.uu[k] = r_uu[v]
        p.tsplit[k] = r_tsplit[v]
        p.start[L] = a
        p.end[L] = i
        p.start[R] = i
        p.end[R] = b
        stack_src[top] = r_right[v]
        stack_dst[top] = R
        top += 1
        stack_src[top] = r_left[v]
        stack_dst[top] = L
        top += 1
    p.ist[0] = nn
    p.ist[1] = nleaves


@njit(cache=True, nogil=True)
def own_cut_logz(w, cfg, f, v, sc):
    """log of (a / M) (gap / width) ρ for node v's own cut in particle f (-inf if it separates nothing)."""
    a = f.start[v]
    b = f.end[v]
    n = b - a
    pp = f.pair[v]
    P = w.pairs.shape[0]
    if cfg.thinned:
        la = 0.0  # prior candidates over all pairs: a = 1, M = n_candidates (docs/algorithm.md §8.2)
        M = cfg.n_candidates
        if n < 2:
            return -np.inf
    else:
        tot_pe = 0.0
        for q in range(P):
            tot_pe += f.pe[v, q]
        if n < 2 or not f.pe[v, pp] > 0.0:
            return -np.inf
        la = np.log(P * f.pe[v, pp] / tot_pe)
        M = cfg.n_candidates * P
    lz = direction_logz(w, f.perm, a, b, w.pairs[pp, 0], w.pairs[pp, 1], f.cc[v], f.ss[v], f.S[v], f.logm[v],
                        cfg.min_child, sc)
    if lz == -np.inf:
        return -np.inf
    u = f.uu[v]
    j = 0
    while j < n and sc.zs[j] < u:
        j += 1
    if j == 0 or j == n or sc.lw[j] == -np.inf:
        return -np.inf
    width = sc.zs[n - 1] - sc.zs[0]
    gap = sc.zs[j] - sc.zs[j - 1]
    return la - np.log(M) + np.log(gap / width) + sc.lw[j]


@njit(cache=True, nogil=True)
def reference_logw(w, cfg, f, b_prev, b_time, rng, sc):
    """The reference's log incremental weight for the stage (b_prev, b_time].

    Prior proposal: Σ log ρ over its cuts with split time in the stage. Posterior proposal: every node
    alive during the stage made a decision, weighed by 1 - p + p Ẑ as in :func:`grow_stage_posterior`.
    A node the reference cuts in the stage is scored by its own cut as a clone's selected candidate would
    be with that interval, (a / M)(gap / width) ρ (:func:`own_cut_logz`), so a reference keeps its cuts
    only when they are as good as fresh ones (docs/algorithm.md §3.4); a node left whole has fresh
    candidates, exactly as a clone's.
    Rates and Ẑ are drawn once per node and kept in ``f`` (rate < 0 / NaN = not yet). ``f`` is the
    materialised (full) reference.
    """
    total = 0.0
    K = cfg.n_candidates
    born = np.zeros(f.ist[0])
    for q in range(f.ist[0]):
        if f.left[q] >= 0:
            born[f.left[q]] = f.tsplit[q]
            born[f.right[q]] = f.tsplit[q]
    for v in range(f.ist[0]):
        L = f.left[v]
        if K <= 0:
            if L >= 0 and b_prev < f.tsplit[v] <= b_time:
                total += f.logm[L] + f.logm[f.right[v]] - f.logm[v]
            continue
        # alive in the stage: born before its end, not split before its start
        if f.tsplit[v] <= b_prev or born[v] > b_time:
            continue
        tb = max(b_prev, born[v])
        splits = L >= 0 and f.tsplit[v] <= b_time
        a = f.start[v]
        b = f.end[v]
        if f.rate[v] < 0.0:
            if cfg.thinned:  # the pilot rate, drawn once per node like a clone's (with its candidates)
                Wb = leaf_box(w.X, f.perm, a, b, sc.blo, sc.bhi)
                tot = pilot_rate(w.X, f.perm, a, b, sc.blo, sc.bhi, Wb, rng) if Wb > 0.0 else 0.0
            else:
                tot = node_perimeters(w.X, f.perm, a, b, w.pairs, f.pe[v], sc)
            f.rate[v] = tot if (b - a) >= cfg.min_leaf else 0.0
        r = f.rate[v]
        if r <= 0.0:
            if splits:  # a cut the prior could not make (an online insertion in a small node): ρ, as before
                total += f.logm[L] + f.logm[f.right[v]] - f.logm[v]
            continue
        dt = b_time - tb
        if dt <= 0.0:
            continue
        ps = -np.expm1(-r * dt)
        if splits:
            # the reference's own cut, scored like a clone's selected candidate with that cut's interval:
            # Z_own = (a / M) (gap / width) ρ, the interval's share of Ẑ (docs/algorithm.md §3.4)
            if np.isnan(f.cand_s[v]):
                f.cand_s[v] = own_cut_logz(w, cfg, f, v, sc)
            lzh = f.cand_s[v]
        else:
            # a node left whole: fresh candidates (auxiliary variables of the node, drawn once)
            if np.isnan(f.zhat[v]):
                f.zhat[v] = choose_direction(w, cfg, f.perm, a, b, f.S[v], f.logm[v], f.pe[v], False, -1, 0.0,
                                             0.0, rng, sc)[4]
            lzh = f.zhat[v]
        lw = _logaddexp(-r * dt, np.log(ps) + lzh)
        if cfg.thinned:
            # the decision a clone would have drawn from the pilot rate, weighed with unbiased estimates
            # (as in grow_stage_posterior: docs/algorithm.md §8.3)
            Wb = leaf_box(w.X, f.perm, a, b, sc.blo, sc.bhi)
            if splits:
                q_sp = split_weight_estimate(w.X, f.perm, a, b, sc.blo, sc.bhi, Wb, dt, r, cfg.screen, rng)
                total += (np.log(q_sp) if q_sp > 0.0 else -np.inf) + lzh - (np.log(ps) + lzh - lw)
            else:
                e = survival_estimate(w.X, f.perm, a, b, sc.blo, sc.bhi, Wb, dt, rng)
                total += (np.log(e) if e > 0.0 else -np.inf) - (-r * dt - lw)
            continue
        total += lw
    return total


@njit(cache=True, nogil=True)
def truncate(b_time, w, cfg, f, p, sc, const):
    """The materialised reference ``f`` truncated at time b (internal nodes with tsplit <= b kept)."""
    N = f.perm.shape[0]
    mo = f.S.shape[1]
    for i in range(N):
        p.perm[i] = f.perm[i]
    stack_src = np.empty(f.left.shape[0], np.int64)
    stack_dst = np.empty(f.left.shape[0], np.int64)
    stack_src[0] = 0
    stack_dst[0] = 0
    top = 1
    nn = 1
    nleaves = 0
    loglik = const
    while top > 0:
        top -= 1
        v = stack_src[top]
        k = stack_dst[top]
        p.start[k] = f.start[v]
        p.end[k] = f.end[v]
        for o in range(mo):
            p.S[k, o] = f.S[v, o]
        p.logm[k] = f.logm[v]
        p.rate[k] = -1.0
        p.zhat[k] = np.nan
        if f.left[v] < 0 or f.tsplit[v] > b_time:
            p.left[k] = -1
            p.right[k] = -1
            p.pair[k] = -1
            p.tsplit[k] = b_time  # every leaf's stay-whole decision is settled up to b (reference_logw)
            nleaves += 1
            loglik += p.logm[k]
            n = p.end[k] - p.start[k]
            for o in range(mo):
                mu = post_mean(n, p.S[k, o], w.tau2[o], w.sigma2[o])
                for i in range(p.start[k], p.end[k]):
                    p.pred[p.perm[i], o] = mu
            continue
        L = nn
        R = nn + 1
        nn += 2
        p.left[k] = L
        p.right[k] = R
        p.pair[k] = f.pair[v]
        p.cc[k] = f.cc[v]
        p.ss[k] = f.ss[v]
        p.uu[k] = f.uu[v]
        p.tsplit[k] = f.tsplit[v]
        stack_src[top] = f.right[v]
        stack_dst[top] = R
        top += 1
        stack_src[top] = f.left[v]
        stack_dst[top] = L
        top += 1
    p.st[0] = b_time
    p.st[1] = loglik
    p.st[2] = rank_total(w, p, sc) if cfg.use_rank else 0.0
    p.ist[0] = nn
    p.ist[1] = nleaves
