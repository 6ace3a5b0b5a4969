"""Thinned rates in law (docs/algorithm.md §8): accepted box lines are the prior's lines, the rate and survival
estimates are unbiased, the thinned decision's weight is unbiased for the exact normaliser, τ² → 0 gives back the
prior, and a thinned forest does not depend on n_jobs."""
import numpy as np
import pytest
from scipy import stats

import qbsp_rl
from qbsp_rl.model import _smc, process
from qbsp_rl.model._kernels import thin as tk
from qbsp_rl.model._kernels.rng import make_state
from tests.test_posterior import TINY_TAU2, _brute_force_z


def _pairs(d):
    return np.array([(i, j) for i in range(d) for j in range(i + 1, d)], np.int64)


def _data(X, y, *, K, tau2=0.5, sigma2=0.2, min_leaf=2, thinned=True, max_leaves=10_000):
    N = X.shape[0]
    return _smc.TreeData(X=np.ascontiguousarray(X), Y=np.ascontiguousarray(y.reshape(N, -1)), pairs=_pairs(X.shape[1]),
                         m0=np.zeros(1), tau2=np.array([tau2]), sigma2=np.array([sigma2]), min_leaf=min_leaf,
                         max_leaves=max_leaves, use_rank=False, base=np.zeros((N, 2)), amapw=np.array([[1.0, 0.0]]),
                         trank=np.ones((N, 2)), n_candidates=K, thinned=thinned)


def _mixed_leaf(n=400, seed=0):
    """Continuous, binary, constant and heavy-tailed features side by side, and one that follows the first
    closely (a thin diagonal hull: a pair whose perimeter is far below its box's)."""
    rng = np.random.default_rng(seed)
    u = rng.uniform(size=n)
    return np.column_stack([u, rng.integers(0, 2, n).astype(float), np.full(n, 0.3),
                            rng.standard_cauchy(n) * 0.005, rng.normal(size=n), u + 0.01 * rng.normal(size=n)])


def _exact_pe(X):
    return np.array([process.perimeter(process.convex_hull(X[:, list(p)])) for p in _pairs(X.shape[1])])


def _accepted_lines(X, n_lines, seed):
    perm = np.arange(X.shape[0], dtype=np.int64)
    lo, hi = np.empty(X.shape[1]), np.empty(X.shape[1])
    W = tk.leaf_box(X, perm, 0, X.shape[0], lo, hi)
    rng = make_state(np.random.SeedSequence(seed))
    out, tried = [], 0
    while len(out) < n_lines:
        i, j, c, s, u = tk.propose_line(lo, hi, W, rng)
        tried += 1
        if tk.hits(X, perm, 0, X.shape[0], i, j, c, s, u):
            out.append((tk.pair_index(i, j, X.shape[1]), c, s, u))
    return out, tried, W


def test_pair_index_is_the_lexicographic_list():
    d = 7
    pairs = _pairs(d)
    assert [tk.pair_index(int(i), int(j), d) for i, j in pairs] == list(range(len(pairs)))


def test_accepted_lines_pick_pairs_in_proportion_to_their_perimeters():
    X = _mixed_leaf()
    pe = _exact_pe(X)
    lines, tried, W = _accepted_lines(X, 20_000, seed=1)
    counts = np.bincount([p for p, _, _, _ in lines], minlength=len(pe))
    live = pe > 0
    assert counts[~live].sum() == 0  # no line on a pair with no perimeter
    assert stats.chisquare(counts[live], pe[live] / pe.sum() * counts.sum()).pvalue > 1e-3
    # power: pairs picked in proportion to their boxes' perimeters (no accept step) are rejected
    d = X.shape[1]
    w = X.max(axis=0) - X.min(axis=0)
    box = np.array([2 * (w[i] + w[j]) for i, j in _pairs(d)])
    assert stats.chisquare(counts[live], box[live] / box[live].sum() * counts.sum()).pvalue < 1e-3
    # the acceptance rate is r / R_B, at least 1 / sqrt(2)
    rate = len(lines) / tried
    assert rate == pytest.approx(pe.sum() / (2 * (d - 1) * W), abs=0.01) and rate >= 1 / np.sqrt(2) - 0.01


def test_accepted_lines_have_the_prior_theta_and_offset_given_the_pair():
    X = _mixed_leaf(seed=2)
    lines, _, _ = _accepted_lines(X, 40_000, seed=3)
    i0, j0 = 0, 5  # the thin diagonal hull: its width law is far from its box's
    q = tk.pair_index(i0, j0, X.shape[1])
    sel = [(c, s, u) for p, c, s, u in lines if p == q]
    theta = np.array([np.arctan2(s, c) % np.pi for c, s, _ in sel])
    grid = np.linspace(0, np.pi, 2001)
    width = np.array([np.ptp(np.cos(t) * X[:, i0] + np.sin(t) * X[:, j0]) for t in grid])
    cdf_vals = np.concatenate([[0], np.cumsum(0.5 * (width[1:] + width[:-1]) * np.diff(grid))])
    cdf_vals /= cdf_vals[-1]
    assert stats.kstest(theta, lambda t: np.interp(t, grid, cdf_vals)).pvalue > 1e-3
    # the box's width law (what the proposals follow before the accept step) is rejected
    w0, w1 = np.ptp(X[:, i0]), np.ptp(X[:, j0])
    box_w = w0 * np.abs(np.cos(grid)) + w1 * np.abs(np.sin(grid))
    box_cdf = np.concatenate([[0], np.cumsum(0.5 * (box_w[1:] + box_w[:-1]) * np.diff(grid))])
    box_cdf /= box_cdf[-1]
    assert stats.kstest(theta, lambda t: np.interp(t, grid, box_cdf)).pvalue < 1e-3
    # u uniform on the points' projection given θ
    rel = np.array([(u - (c * X[:, i0] + s * X[:, j0]).min()) / np.ptp(c * X[:, i0] + s * X[:, j0])
                    for c, s, u in sel])
    assert stats.kstest(rel, "uniform").pvalue > 1e-3


@pytest.mark.parametrize("dt", [0.02, 0.3])
def test_rate_and_survival_estimates_are_unbiased(dt):
    X = _mixed_leaf(n=200, seed=4)
    r = _exact_pe(X).sum()
    perm = np.arange(X.shape[0], dtype=np.int64)
    lo, hi = np.empty(X.shape[1]), np.empty(X.shape[1])
    W = tk.leaf_box(X, perm, 0, X.shape[0], lo, hi)
    rng = make_state(np.random.SeedSequence(5))
    rates = np.array([tk.rate_estimate(X, perm, 0, 200, lo, hi, W, 4, rng)[0] for _ in range(4000)])
    surv = np.array([tk.survival_estimate(X, perm, 0, 200, lo, hi, W, dt, rng) for _ in range(4000)])
    split = np.array([tk.split_probability_estimate(X, perm, 0, 200, lo, hi, W, dt, r, rng) for _ in range(4000)])
    assert np.all((surv >= 0) & (surv <= 1)) and np.all(split >= 0)
    for draws, exact in ((rates, r), (surv, np.exp(-r * dt)), (split, -np.expm1(-r * dt))):
        se = draws.std(ddof=1) / np.sqrt(draws.size)
        assert abs(draws.mean() - exact) < 4 * se + 1e-12, (draws.mean(), exact, se)


def test_first_hit_given_a_hit_is_the_prior_split_time():
    """Given a cut in (0, dt], the prior's split time has density r e^{-r t} / (1 - e^{-r dt}) (on points near a
    diagonal, whose hulls are far from their boxes: r / R_B is about 1 / sqrt 2)."""
    rng0 = np.random.default_rng(6)
    u0 = rng0.uniform(size=150)
    X = np.column_stack([u0, u0 + 0.01 * rng0.normal(size=150), 1 - u0 + 0.01 * rng0.normal(size=150)])
    r = _exact_pe(X).sum()
    perm = np.arange(X.shape[0], dtype=np.int64)
    lo, hi = np.empty(X.shape[1]), np.empty(X.shape[1])
    W = tk.leaf_box(X, perm, 0, X.shape[0], lo, hi)
    rng = make_state(np.random.SeedSequence(7))
    dt = 3.0 / r
    t = np.array([tk.first_hit_given_hit(X, perm, 0, 150, lo, hi, W, 0.0, dt, rng) for _ in range(3000)])
    assert np.all((t > 0) & (t <= dt))
    assert stats.kstest(t, lambda x: np.expm1(-r * np.asarray(x)) / np.expm1(-r * dt)).pvalue > 1e-3
    # power: the box rate's law is rejected
    RB = 2 * (X.shape[1] - 1) * W
    assert stats.kstest(t, lambda x: np.expm1(-RB * np.asarray(x)) / np.expm1(-RB * dt)).pvalue < 1e-3


def test_the_thinned_decision_weight_is_unbiased_for_the_exact_normaliser():
    """One leaf decided over (0, dt] (quota 2: the stage stops at its first cut): E[exp(stage weight)] over every
    auxiliary draw is e^{-r dt} + (1 - e^{-r dt}) Z, Z = E_prior[ρ] by quadrature over pairs and angles with the
    closed-form marginal likelihood."""
    rng = np.random.default_rng(8)
    n = 12
    X = rng.uniform(size=(n, 3))
    y = 1.8 * (X[:, 0] > 0.5) + 0.3 * rng.normal(size=n)
    pe = _exact_pe(X)
    r = pe.sum()
    thetas = (np.arange(600) + 0.5) * np.pi / 600
    z = 0.0
    for q, (i, j) in enumerate(_pairs(3)):
        widths = np.array([np.ptp(np.cos(t) * X[:, i] + np.sin(t) * X[:, j]) for t in thetas])
        zt = np.array([_brute_force_z(X, y, i, j, np.cos(t), np.sin(t), 0.5, 0.2) for t in thetas])
        z += pe[q] / r * np.sum(widths * zt) / np.sum(widths)
    for dt in (0.05 / r, 1.0 / r):
        exact = np.exp(-r * dt) + (1 - np.exp(-r * dt)) * z
        data = _data(X, y, K=4)
        w = []
        for s in range(3000):
            p = _smc.Particle.root(data, 8)
            p.grow(data, dt, make_state(np.random.SeedSequence(s)), quota=2)
            w.append(np.exp(p.stage_logw))
        w = np.array(w)
        se = w.std(ddof=1) / np.sqrt(w.size)
        assert abs(w.mean() - exact) < 4 * se + 2e-3 * exact, (dt, w.mean(), exact, se)


def test_screened_candidates_weigh_the_prior_exactly_whatever_their_proposal():
    """The screened proposal q(p, θ) (pairs by screening weights, θ by the width law or an axis window) is
    corrected by each candidate's factor a = l_p(θ) / (r̂ q(p, θ)), so for every pair p and angle set A,
    E_q[r̂ a 1{p, θ ∈ A}] = ∫_A l_p(θ) dθ, and summed over all, Σ_p PE_p (Cauchy's formula): the exact rate.
    Checked on a leaf where 2 of 9 features matter, one is binary and one constant: the total, and per pair and
    per axis window for the pairs the screening proposes most, where a wrong density shows (checked: a pair law
    with one of its two draw orders left out fails, and so do axis windows weighed evenly while drawn by the
    features' weights)."""
    from qbsp_rl.model._kernels import posterior as pk
    from qbsp_rl.model._kernels import screen

    rng = np.random.default_rng(11)
    n, d = 300, 9
    X = rng.uniform(size=(n, d))
    X[:, 2] = 0.4  # constant: no line cuts it
    X[:, 5] = rng.integers(0, 2, n)  # binary
    y = 2.0 * (X[:, 0] > 0.5) + X[:, 7] ** 2 + 0.1 * rng.normal(size=n)
    pe = _exact_pe(X)
    data = _smc.TreeData(X=X, Y=y.reshape(n, 1), pairs=_pairs(d), m0=np.zeros(1), tau2=np.array([0.5]),
                         sigma2=np.array([0.2]), min_leaf=2, max_leaves=10_000, use_rank=False, base=np.zeros((n, 2)),
                         amapw=np.array([[1.0, 0.0]]), trank=np.ones((n, 2)), n_candidates=64, thinned=True,
                         screen=True)
    assert data.cfg.screen
    sc = data.scratch(16)
    perm = np.arange(n, dtype=np.int64)
    S_row = np.array([y.sum()])
    M = data.cfg.n_candidates
    pairs, thetas, vals = [], [], []
    for seed in range(400):
        st = make_state(np.random.SeedSequence(seed))
        tk.leaf_box(data.win.X, perm, 0, n, sc.blo, sc.bhi)
        m, _ = pk._subsample(data.win, data.cfg, perm, 0, n, S_row, 0.0, st, sc)
        screen._screened_candidates(data.win, data.cfg, perm, 0, n, m, -1, 0.0, 0.0, 1.0, st, sc)  # r̂ = 1
        pairs.append(sc.cand_p[:M].copy())
        thetas.append(np.arctan2(sc.cand_s[:M], sc.cand_c[:M]) % np.pi)
        vals.append(np.exp(sc.cand_w[:M]))
    pairs, thetas, vals = np.concatenate(pairs), np.concatenate(thetas), np.concatenate(vals)
    N = vals.size

    def check(mask, exact):
        v = np.where(mask, vals, 0.0)
        se = v.std(ddof=1) / np.sqrt(N)
        assert abs(v.mean() - exact) < 4 * se + 1e-3 * exact, (v.mean(), exact, se)
        return se / exact

    check(np.ones(N, bool), pe.sum())
    grid = (np.arange(4000) + 0.5) * np.pi / 4000
    for p in np.argsort(np.bincount(pairs, minlength=len(pe)))[-3:]:  # the three pairs proposed most
        i, j = _pairs(d)[p]
        assert check(pairs == p, pe[p]) < 0.05  # power: a 5 % error in the pair law is 2 standard errors
        for centre in (np.pi / 2, 0.0):  # the axis windows of x_j and of x_i
            off = np.abs((grid - centre + np.pi / 2) % np.pi - np.pi / 2)
            win = off <= screen.SCREEN_AXIS_HALF
            exact = np.sum([np.ptp(np.cos(t) * X[:, i] + np.sin(t) * X[:, j]) for t in grid[win]]) * np.pi / 4000
            in_win = np.abs((thetas - centre + np.pi / 2) % np.pi - np.pi / 2) <= screen.SCREEN_AXIS_HALF
            check((pairs == p) & in_win, exact)


@pytest.fixture(scope="module")
def dense_square():
    return np.random.default_rng(0).uniform(size=(3000, 2))


@pytest.mark.parametrize("mode", ["posterior", "prior_cuts", "global_clock"])
def test_thinned_growth_keeps_the_leaf_count_identity(dense_square, mode):
    """E[#leaves(B)] = 1 + 4B + πB² on the unit square: the thinned posterior proposal with τ² → 0 (every ρ = 1:
    the posterior is the prior), its per-node prior cuts, and the thinned global-clock prior."""
    budget = 0.8
    y = np.random.default_rng(1).normal(size=3000)
    if mode == "global_clock":
        data = _data(dense_square, y, K=0, min_leaf=1)
    else:
        data = _data(dense_square, y, K=3, tau2=TINY_TAU2 if mode == "posterior" else 1.0, min_leaf=1)
    counts = []
    for s in range(300):
        p = _smc.Particle.root(data, 16)
        p.grow(data, budget, make_state(np.random.SeedSequence(s)), prior_cuts=mode == "prior_cuts")
        counts.append(p.n_leaves)
    counts = np.array(counts)
    expected = 1 + 4 * budget + np.pi * budget ** 2
    se = counts.std(ddof=1) / np.sqrt(counts.size)
    assert abs(counts.mean() - expected) < 4 * se + 0.02 * expected, (mode, counts.mean(), expected, se)


def test_thinned_particles_keep_one_perimeter_column_whatever_the_pairs():
    X = np.random.default_rng(2).uniform(size=(50, 40))
    data = _data(X, X[:, 0], K=8)
    p = _smc.Particle.root(data, 8)
    assert data.pairs.shape[0] == 780 and p.a.pe.shape[1] == 1


def test_a_thinned_forest_does_not_depend_on_n_jobs_and_cuts_the_features_that_matter():
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (1500, 12))
    Q = np.stack([np.sin(3 * X[:, 2]) + X[:, 7], -np.sin(3 * X[:, 2])], 1)
    forests = []
    for n_jobs in (1, 2):
        f = qbsp_rl.QBSPForest(2, split_rate="thinned", max_leaves=12, window=1500, n_directions=0, seed=4,
                               n_jobs=n_jobs)
        f.partial_fit(X[:750], Q[:750]).partial_fit(X[750:], Q[750:])
        forests.append(f)
    assert forests[0].split_rate_ == "thinned" and forests[0].n_candidates_ == 96
    np.testing.assert_array_equal(forests[0].predict(X), forests[1].predict(X))
    flat = forests[0].flat()
    internal = flat.left >= 0
    # nearly every cut reads one of the two features that matter (by chance: 1 - (10/12)(9/11) = 32 % of cuts)
    share = np.mean(np.isin(flat.f1[internal], [2, 7]) | np.isin(flat.f2[internal], [2, 7]))
    assert share > 0.8, share


def test_split_rate_auto_switches_on_the_number_of_pairs_and_is_validated():
    rng = np.random.default_rng(5)
    for d, expected in ((11, "exact"), (12, "thinned")):
        X = rng.uniform(size=(200, d))
        f = qbsp_rl.QBSPForest(2, n_directions=0, max_leaves=4, seed=0).partial_fit(X, np.stack([X[:, 0], -X[:, 0]], 1))
        assert f.split_rate_ == expected
    with pytest.raises(ValueError, match="split_rate"):
        qbsp_rl.QBSPForest(2, split_rate="fast").partial_fit(X, np.stack([X[:, 0], -X[:, 0]], 1))


def _co_membership(labels_list):
    L = np.array(labels_list)
    return np.array([[np.mean(L[:, i] == L[:, j]) for j in range(L.shape[1])] for i in range(L.shape[1])])


@pytest.mark.parametrize("d", [2, 3])
def test_thinned_online_expansion_equals_batch_in_law(d):
    """A thinned prior tree on n points vs one on n - 1 points extended by the last (no hull anywhere: boxes,
    point ranges and separating lines by thinning), against the batch law; with power against no insertion."""
    rng = np.random.default_rng(2)
    n = 8
    X = rng.uniform(size=(n, d))
    X[-1] = 1.4  # outside the hull of the others, so the expansion must insert cuts above nodes
    budget = 1.5 if d == 2 else 1.0
    reps = 3000

    def prior_tree(Xfit, seed):
        data = _data(Xfit, np.zeros(Xfit.shape[0]), K=0, min_leaf=1)
        p = _smc.Particle.root(data, 16)
        p.grow(data, budget, make_state(np.random.SeedSequence(seed)))
        return _smc.StoredTree.from_particle(p, data), data.pairs

    batch, online, frozen = [], [], []
    for s in range(reps):
        t, pairs = prior_tree(X, s)
        assert t.thinned and t.hx.shape[1] == 0
        batch.append(t.leaves_of(X, pairs))
        t, pairs = prior_tree(X[:-1], reps + s)
        frozen.append(t.leaves_of(X, pairs))
        t.extend(X[-1:], np.zeros(1, np.int64), budget, pairs, make_state(np.random.SeedSequence(2 * reps + s)),
                 Xold=X[:-1])
        online.append(t.leaves_of(X, pairs))
    groups_b = np.array([len(np.unique(r)) for r in batch])
    groups_o = np.array([len(np.unique(r)) for r in online])
    se = np.sqrt(groups_b.var() / reps + groups_o.var() / reps)
    assert abs(groups_b.mean() - groups_o.mean()) < 4 * se
    cb, co, cf = _co_membership(batch), _co_membership(online), _co_membership(frozen)
    assert np.max(np.abs(cb - co)) < 4 * np.sqrt(0.5 / reps) + 1e-9
    assert np.max(np.abs(cb[-1] - cf[-1])) > 4 * np.sqrt(0.5 / reps)


def test_a_thinned_stored_tree_needs_the_rows_it_was_fitted_on():
    X = np.random.default_rng(4).uniform(size=(40, 3))
    data = _data(X, X[:, 0], K=0, min_leaf=1)
    p = _smc.Particle.root(data, 16)
    p.grow(data, 2.0, make_state(np.random.SeedSequence(0)))
    t = _smc.StoredTree.from_particle(p, data)
    with pytest.raises(ValueError, match="40 rows it was fitted on"):
        t.extend(X[:5], np.arange(5, dtype=np.int64), 2.0, data.pairs, make_state(np.random.SeedSequence(1)),
                 Xold=X[:30])


def test_a_thinned_expansion_that_restarts_stays_inside_its_entry_lists(monkeypatch):
    """Many insertions in one batch make the kernel stop and restart with more room; the room it asks for counts
    the batch's points routed in earlier calls too (a restart once sized a copied list by the points of the
    current call only and wrote past the entry arrays: this case did). The kernel and its list push run as
    Python here, so a write out of range is an IndexError."""
    from qbsp_rl.model._kernels import extend_thin

    rng = np.random.default_rng(2)
    n0, d, budget = 34, 2, 1.5447190019494315
    rng.integers(5, 40), rng.integers(2, 4), rng.uniform(0.5, 4)  # (the draws that chose them)
    X = rng.uniform(0.4, 0.6, size=(n0, d))
    nin, nfar = int(rng.integers(100, 600)), int(rng.integers(20, 200))
    # points inside the fitted cluster first (long entry lists near the root), then points far around it (cut
    # after cut inserted near the root, restarts for room, lists copied)
    Xnew = np.vstack([rng.uniform(0.4, 0.6, size=(nin, d)), rng.uniform(-2, 3, size=(nfar, d))])
    data = _data(X, np.zeros(n0), K=0, min_leaf=1)
    p = _smc.Particle.root(data, 16)
    p.grow(data, budget, make_state(np.random.SeedSequence(2)))
    t = _smc.StoredTree.from_particle(p, data)
    leaves_before = t.n_leaves
    calls = []
    kernel = extend_thin.extend_batch_thinned.py_func

    def counted(*args):
        out = kernel(*args)
        calls.append(out)
        return out

    monkeypatch.setattr(_smc._etk, "extend_batch_thinned", counted)
    monkeypatch.setattr(extend_thin, "_push", extend_thin._push.py_func)
    n_ins = t.extend(Xnew, np.arange(len(Xnew), dtype=np.int64), budget, data.pairs,
                     make_state(np.random.SeedSequence(3)), Xold=X)
    assert len(calls) >= 2 and calls[0][1] < len(Xnew)  # it did restart
    assert n_ins == sum(c[0] for c in calls) > 0
    assert t.n_leaves == leaves_before + n_ins  # each inserted cut adds one leaf
    assert len(np.unique(t.leaves_of(np.vstack([X, Xnew]), data.pairs))) == t.n_leaves  # every leaf holds a point


def test_a_thinned_forest_round_trips_and_both_copies_keep_learning_identically(tmp_path):
    rng = np.random.default_rng(6)
    X = rng.uniform(-1, 1, (900, 10))
    Q = np.stack([np.sin(3 * X[:, 1]) + X[:, 4], X[:, 1] - X[:, 4] ** 2], 1)
    f = qbsp_rl.QBSPForest(2, split_rate="thinned", max_leaves=8, window=400, seed=1, n_jobs=1)
    f.partial_fit(X[:300], Q[:300]).partial_fit(X[300:600], Q[300:600])  # the window has evicted rows
    path = tmp_path / "thin.qbsp"
    f.save(path)
    g = qbsp_rl.load(path)
    assert g.split_rate_ == "thinned"
    np.testing.assert_array_equal(f.predict(X), g.predict(X))
    f.partial_fit(X[600:], Q[600:])
    g.partial_fit(X[600:], Q[600:])
    np.testing.assert_array_equal(f.predict(X), g.predict(X))


def _saved_thinned(tmp_path):
    rng = np.random.default_rng(7)
    X = rng.uniform(-1, 1, (500, 12))
    Q = np.stack([X[:, 0] + X[:, 3] ** 2, -X[:, 0]], 1)
    f = qbsp_rl.QBSPForest(2, split_rate="thinned", max_leaves=6, window=300, seed=2, n_jobs=1)
    f.partial_fit(X[:250], Q[:250]).partial_fit(X[250:], Q[250:])
    path = tmp_path / "t.qbsp"
    f.save(path)
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("field, change, message", [
    ("slot1/pperm", lambda a: np.where(a == a[1], a[0], a), "a permutation of the 300 window rows"),
    ("slot1/pend", lambda a: a + 1000, "ranges 0 <= pstart <= pend <= 300"),
    ("slot1/bhi", lambda a: a + 1e6, "within the range of the scaled window"),
    ("slot1/pstart", None, r"slot1/pstart must be present \(the forest's split rate is thinned\)"),
])
def test_a_thinned_forest_file_with_bad_ranges_or_boxes_is_refused(tmp_path, field, change, message):
    arrays = _saved_thinned(tmp_path)
    if change is None:
        del arrays[field]
    else:
        arrays[field] = change(arrays[field])
    bad = tmp_path / "bad.qbsp"
    with open(bad, "wb") as fh:
        np.savez(fh, **arrays)
    with pytest.raises(ValueError, match=message):
        qbsp_rl.load(bad)
