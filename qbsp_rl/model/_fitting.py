"""The fitting engine behind :meth:`QBSPForest.partial_fit`: one batch on copies of the forest's trees.

:func:`fit_batch` adds the batch to the window, calibrates the budget from prior trees' split times
(docs/algorithm.md §3.3) and calls :func:`fit_window`, which extends every stored tree online with the
batch (Alg. 2) and re-cuts the window with Ordered SMC (Alg. 3): the action trees Gauss-Seidel in slot
order, the value trees beside them, then the tilted leaf values when asked for (§3.7). Both work on the
``slots`` and ``window`` they are given and change nothing else of the forest, which commits the result
(``partial_fit`` is transactional). The constants below are the learner's fixed settings; each cites
where it was measured.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from . import _ranking, _smc
from ._kernels.rng import make_state

# Prior mean leaf count aimed at by leaf control, as a fraction of max_leaves (max_leaves is also a hard
# cap and the stage quotas share it out): the posterior proposal fills the leaves the data support.
_PRIOR_LEAF_FRACTION = 1.0
_CALIBRATION_REPLICATES = 10
_CALIBRATION_FRESH = 2   # prior trees grown per batch once a calibration exists (the rest are the last batches')
# SMC selection by the realised gain in log marginal likelihood (docs/algorithm.md §3.5: the
# normaliser weights picked clones that left their largest leaf whole on 2 of 8 CartPole fits)
_WEIGHTING = "realised"
# share of a ranked tree's particles given prior cuts (docs/algorithm.md §7.1: 0.5 raised CartPole agreement
# on teacher states from 0.55 to 0.70 at an RMSE of 0.90x CART instead of 0.72x); not the default
_PRIOR_SHARE = 0.0
# weight of the rank loss in the posterior proposal's interval scores: κ = _RANK_TILT η / (the largest term one
# state can carry), so a state whose actions the tree puts in reverse order costs e^(-_RANK_TILT η) whatever m
# (docs/algorithm.md §3.6; 1 with κ = η / m before session 14); 0 = likelihood-only cuts
_RANK_TILT = 30.0
_LEAF_TILT_PASSES = 2    # coordinate passes over the ranked trees' leaf values (docs/algorithm.md §3.7)
_BART_K = 2.0            # τ = range / (2k)          (docs/bsp-process.md §2.4)
_SIGMA_SHAPE = 1.5       # σ² ~ IG(ν/2 = 1.5, b0)
_SIGMA_B0_FACTOR = 0.29219  # b0 = σ̂² · gammaincinv(1.5, 0.1): P(σ² <= σ̂²) = 0.9


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS reports it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def targets(kind, action, Q):
    """What a slot of this kind regresses: Q(s, a), the value mean_b Q(s, b), A(s, a) or all advantages."""
    if kind == "q":
        return Q[:, [action]]
    mean = Q.mean(axis=1, keepdims=True)
    if kind == "value":
        return mean
    A = Q - mean
    if kind == "advantage":
        return A[:, [action]]
    return A  # shared


def fit_batch(forest, X, Q, slots, window, first, max_leaves_cap):
    """Add the batch to ``window``, calibrate the budget and re-cut every tree of ``slots`` (in place); returns
    the state ``partial_fit`` commits (budget, insertions, the calibration's split times)."""
    entropy = forest._entropy
    # thinned stored trees extend against the window they were fitted on (rows in the same order)
    DX_prev = forest._scale_x(window.states) if (not first and forest._resolve_thinned(len(forest._lo))) else None
    window.add(X, Q)
    Xn = forest._scale_x(X)
    DX = forest._scale_x(window.states)
    DQ = window.q_values
    N = DX.shape[0]
    pairs = forest._pairs

    # contributions of every tree to Q̂ on the window, from the trees as they were (docs/bsp-process.md §6)
    contrib = []
    for s in slots:
        y = targets(s.kind, s.action, DQ)
        if first:
            vals = np.broadcast_to(y.mean(axis=0), y.shape)
        else:
            vals = s.tree.mu[s.tree.leaves_of(DX, pairs)]
        contrib.append(s.weight * (vals @ s.amap))
    total = np.sum(contrib, axis=0)

    max_leaves = max_leaves_cap if max_leaves_cap is not None else 2 * N + 1
    cap = int(min(max_leaves, 256))
    n_jobs = usable_cores() if forest.n_jobs == -1 else forest.n_jobs
    pool = ThreadPoolExecutor(n_jobs) if n_jobs > 1 else None
    # The budget calibration (docs/algorithm.md §3.3): split times of _CALIBRATION_REPLICATES prior trees.
    # The first batch (or a changed leaf cap) grows them all on the window before the fit; afterwards the
    # budget comes from the last batches' trees and this batch's _CALIBRATION_FRESH trees grow beside its
    # fits, for the next batch's calibration (off the critical path: they were 16 % of a CartPole batch).
    target = None if forest.budget is not None else max(1.0, _PRIOR_LEAF_FRACTION * max_leaves_cap)
    ccap = _smc.calibration_cap(target, cap)
    cal_ss = np.random.SeedSequence(entropy, spawn_key=forest._seed_key(1 << 21))
    previous = None if first else getattr(forest, "_calibration", None)
    lagged = previous is not None and previous.shape == (_CALIBRATION_REPLICATES, max(ccap - 1, 1))

    def grow_times(streams, in_pool):
        return _smc.prior_split_times(DX, pairs, min_leaf=forest.min_leaf_samples, cap=ccap, streams=streams,
                                      thinned=forest._resolve_thinned(DX.shape[1]),
                                      pool=pool if in_pool else None)

    try:
        if lagged:
            times = previous
            fresh = [(lambda ss=ss: grow_times([ss], False)) for ss in cal_ss.spawn(_CALIBRATION_FRESH)]
        else:
            times = grow_times(cal_ss.spawn(_CALIBRATION_REPLICATES), True)
            fresh = []
        budget, bounds = _smc.schedule_from_times(
            times, n_stages=int(forest.n_stages), target_leaves=target,
            budget=None if forest.budget is None else float(forest.budget))
        state = fit_window(forest, Xn, DX, DQ, slots, contrib, total, budget, bounds, max_leaves, first, pool,
                           background=fresh, DX_prev=DX_prev)
        fresh_times = state.pop("background")
        state["calibration"] = np.concatenate(fresh_times + [times])[:_CALIBRATION_REPLICATES] if lagged else times
        return state
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)  # an interrupted fit does not start queued trees


def fit_window(forest, Xn, DX, DQ, slots, contrib, total, budget, bounds, max_leaves, first, pool,
               background=(), DX_prev=None):
    """Extend every tree with the batch, then re-cut the window: the action trees Gauss-Seidel, the value
    trees beside them, and the ``background`` callables (results independent of the fits) in the pool
    while the action trees grow; returns their results under "background"."""
    entropy = forest._entropy
    pairs = forest._pairs
    N = DX.shape[0]
    m = forest.n_actions

    # online expansion of every stored tree (Alg. 2): the references of this batch's SMC. Trees are
    # extended independently (own arrays, own random stream), side by side with n_jobs > 1
    def extend(t):
        s = slots[t]
        ss = np.random.SeedSequence(entropy, spawn_key=forest._seed_key(t, 1 << 22))
        order = np.random.default_rng(ss).permutation(Xn.shape[0]).astype(np.int64)
        return s.tree.extend(Xn, order, budget, pairs, make_state(ss.spawn(1)[0]), Xold=DX_prev)

    todo = range(len(slots)) if not first else ()  # the first batch has no tree to extend
    extending = [(pool.submit(extend, t), t) for t in todo] if pool is not None else []
    # the window's hulls for every tree's root (the same points in the same order), here while the pool extends
    thinned = forest._resolve_thinned(DX.shape[1])
    hulls = _smc.window_hulls(DX, pairs) if forest.proposal == "posterior" and not thinned else None
    if pool is not None:
        n_inserted = int(sum(_smc.result_or_run(f, lambda t=t: extend(t)) for f, t in extending))
    else:
        n_inserted = int(sum(map(extend, todo)))

    trank, rank_mode = _ranking.ranking_table(DQ, forest.ranking_loss)
    ols = ols_design(DX)
    max_leaves = int(max_leaves)
    n_particles = forest._resolve_particles()
    n_cand = forest._resolve_candidates(DX.shape[1]) if forest.proposal == "posterior" else 0

    def fit(t, sweep, total, inner=None):
        """Ordered SMC for slot t against the other trees' contributions in ``total`` (``inner``: a pool for
        its reference truncation beside its clones); returns (tree, its contribution, σ²) and changes
        nothing shared."""
        s = slots[t]
        y = targets(s.kind, s.action, DQ)
        y_lo, y_hi = y.min(axis=0), y.max(axis=0)
        m0 = 0.5 * (y_lo + y_hi)
        tau = (y_hi - y_lo) / (2.0 * _BART_K)
        tau2 = np.maximum(tau * tau, 1e-12 * (1.0 + m0 * m0))
        sig_hat = ols_residual_variance(ols, y)
        sigma2_state = sig_hat.copy() if first and sweep == 0 else s.sigma2
        sigma2 = np.maximum(sigma2_state, 1e-12 * (1.0 + tau2))
        use_rank = s.kind != "value" and forest.ranking_weight > 0 and m > 1
        # particles predict y - m0 (shifted units): their m0 goes into the base
        base = np.ascontiguousarray(total - contrib[t] + s.weight * (m0 @ s.amap))
        data = _smc.TreeData(
            X=DX, Y=np.ascontiguousarray(y - m0), pairs=pairs, m0=m0, tau2=tau2, sigma2=sigma2,
            min_leaf=int(forest.min_leaf_samples), max_leaves=max_leaves, use_rank=use_rank,
            base=base, amapw=np.ascontiguousarray(s.weight * s.amap), trank=trank,
            n_candidates=n_cand, min_child=int(forest.min_child_samples),
            rank_tilt=(_RANK_TILT * float(forest.ranking_temperature) / _ranking.worst_term(forest.ranking_loss, m)
                       if use_rank else 0.0),
            rank_mode=rank_mode, hulls=hulls, thinned=thinned, screen=forest.candidate_pairs == "screened")
        winner = _smc.ordered_smc(
            data, s.tree, budget=budget, bounds=bounds, n_particles=n_particles,
            n_stages=forest.n_stages, weighting=_WEIGHTING, prior_share=_PRIOR_SHARE,
            ranking_weight=float(forest.ranking_weight), eta=float(forest.ranking_temperature),
            seed_key=forest._seed_key(t, sweep), entropy=entropy, pool=inner)
        tree = _smc.StoredTree.from_particle(winner, data)
        fitted = winner.pred + m0
        # σ² Gibbs step (docs/bsp-process.md §2.4): IG(a0 + N/2, b0 + SSR/2), b0 from this window's σ̂²
        ssr = np.sum((y - fitted) ** 2, axis=0)
        g = np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=forest._seed_key(t, sweep, 1 << 23)))
        rate = _SIGMA_B0_FACTOR * sig_hat + 0.5 * ssr
        if forest.leaf_values == "tilted" and use_rank and data.win.rk_kappa > 0:
            tilt_info[t] = (m0, tau2, sigma2, data.win.Y, float(data.win.rk_kappa))
        return tree, s.weight * (fitted @ s.amap), rate / g.gamma(_SIGMA_SHAPE + 0.5 * N, 1.0, size=rate.shape)

    tilt_info = {}

    for sweep in range(forest.n_sweeps):
        todo = [t for t, s in enumerate(slots) if not (s.kind == "value" and sweep > 0)]
        # The value trees have no ranking term, so nothing of the other trees enters their fit: they
        # grow side by side with the action trees when n_jobs > 1. The action trees go Gauss-Seidel in
        # slot order, each against the latest fits of the other action trees and the value trees' fits
        # from before the sweep (they add the same number to every action, so the ranks do not see
        # them), in both paths: the result does not depend on n_jobs (docs/algorithm.md §3.6).
        free = [t for t in todo if slots[t].kind == "value"]
        chain = [t for t in todo if slots[t].kind != "value"]
        snapshot = total
        jobs = [lambda t=t: fit(t, sweep, snapshot) for t in free]
        if sweep == 0:
            jobs += list(background)
        pending = [pool.submit(j) for j in jobs] if pool is not None else None
        for t in chain:
            slots[t].tree, contrib[t], slots[t].sigma2 = fit(t, sweep, total, pool)
            total = np.sum(contrib, axis=0)
        # a job no worker has started is done here (the pool may have been busy with the chain's work)
        results = [_smc.result_or_run(f, j) for f, j in zip(pending, jobs)] if pending is not None else [j() for j in jobs]
        if sweep == 0:
            done = results[len(free):]
            results = results[:len(free)]
        for t, (tree, c, sigma2) in zip(free, results):
            slots[t].tree, contrib[t], slots[t].sigma2 = tree, c, sigma2
        total = np.sum(contrib, axis=0)
    if tilt_info:
        total = _ranking.tilt_leaf_values(slots, contrib, total, tilt_info, DX, pairs, trank, rank_mode,
                                          _LEAF_TILT_PASSES)
    return {"budget": budget, "n_inserted": n_inserted, "background": done}


def ols_design(X):
    """The window's OLS design [1, x] and a pseudo-inverse of its Gram matrix (shared by all trees)."""
    A = np.hstack([np.ones((X.shape[0], 1)), X])
    return A, np.linalg.pinv(A.T @ A)


def ols_residual_variance(ols, y):
    """σ̂²: residual variance of an OLS fit of y on [1, x] (BART / BSP-forest default)."""
    A, gram_pinv = ols
    coef = gram_pinv @ (A.T @ y)
    res = y - A @ coef
    dof = max(A.shape[0] - A.shape[1], 1)
    var = np.sum(res * res, axis=0) / dof
    floor = 1e-6 * np.var(y, axis=0) + 1e-12
    return np.maximum(var, floor)
