"""The ranking tilt (docs/algorithm.md §3.6) and the tilted leaf values (§3.7): the ranking tables, the
rank and argmax-cost step functions against every point's rank term, the tilted interval and selection
scores and the tilted leaf values against brute force, the value groups and count_below searches of the
rank kernel, the tilt's unit, and what the tilt buys on a target whose variance hides the action."""
import numpy as np
import pytest

from qbsp_rl.model import _ranking, _smc
from qbsp_rl.model._kernels import direction as dk
from qbsp_rl.model._kernels import grow as gk
from qbsp_rl.model._kernels import layout as _lay
from qbsp_rl.model._kernels import rank as rk
from qbsp_rl.model._ranking import ranking_table
from tests._support import _closed_form_logm


def _ranked(X, y, base, trank, action, *, kappa, K=2, tau2=0.5, sigma2=0.2):
    N, m = base.shape
    amapw = np.zeros((1, m))
    amapw[0, action] = 1.0
    return _smc.TreeData(X=np.ascontiguousarray(X), Y=np.ascontiguousarray(y.reshape(N, 1)),
                         pairs=np.array([(i, j) for i in range(X.shape[1]) for j in range(i + 1, X.shape[1])],
                                        np.int64),
                         m0=np.zeros(1), tau2=np.array([tau2]), sigma2=np.array([sigma2]), min_leaf=2,
                         max_leaves=10_000, use_rank=True, base=base, amapw=amapw, trank=trank, n_candidates=K,
                         rank_tilt=kappa)


def _teacher_ranks(Q):
    gt = (Q[:, None, :] > Q[:, :, None]).sum(axis=2)
    eq = (Q[:, None, :] == Q[:, :, None]).sum(axis=2) - 1
    return (1.0 + gt + 0.5 * eq).astype(np.float64)


def _rank_term(i, v, base, action, trank, mode=0):
    pred = np.array([[v]])
    amapw = np.zeros((1, base.shape[1]))
    amapw[0, action] = 1.0
    m = base.shape[1]
    return gk.point_rank_term(0, pred, base[i:i + 1], amapw, trank[i:i + 1], mode, np.empty(m), np.empty(m))


@pytest.mark.parametrize("m", [2, 3, 4])
def test_rank_breakpoints_reproduce_every_point_rank_term(m):
    """The step function (t0, breakpoints, increments) equals point_rank_term at any value of the tree."""
    rng = np.random.default_rng(m)
    N = 60
    base = rng.normal(size=(N, m))
    base[:5] = 0.0  # ties among the other actions
    trank = _teacher_ranks(rng.normal(size=(N, m)))
    for action in range(m):
        amapw = np.zeros((1, m))
        amapw[0, action] = 1.0
        t0, pos, val, dlt = _ranking.rank_breakpoints(base, amapw, trank)
        assert np.all(np.diff(val) >= 0) and sorted(pos.ravel().tolist()) == list(range(N * (m - 1)))
        for v in rng.normal(scale=2.0, size=25):
            for i in range(N):
                step = t0[i] + dlt[i][val[pos[i]] < v].sum()
                if np.any(val[pos[i]] == v):
                    continue
                assert step == _rank_term(i, v, base, action, trank)


@pytest.mark.parametrize("m", [2, 3, 4])
@pytest.mark.parametrize("loss", ["top1", "regret"])
def test_cost_breakpoints_reproduce_every_argmax_cost(m, loss):
    """Mode 1 (top1 / regret): one breakpoint per point, and the step function equals the argmax's cost."""
    rng = np.random.default_rng(10 + m)
    N = 60
    base = rng.normal(size=(N, m))
    base[:5] = 0.0  # ties among the other actions: their cost is averaged
    Q = rng.normal(size=(N, m))
    Q[5:8] = 1.0  # teacher ties
    cost, mode = ranking_table(Q, loss)
    assert mode == 1
    for action in range(m):
        amapw = np.zeros((1, m))
        amapw[0, action] = 1.0
        t0, pos, val, dlt = _ranking.rank_breakpoints(base, amapw, cost, mode=1)
        assert pos.shape == (N, 1) and np.all(np.diff(val) >= 0)
        for v in rng.normal(scale=2.0, size=25):
            for i in range(N):
                if np.any(val[pos[i]] == v):
                    continue
                step = t0[i] + dlt[i][val[pos[i]] < v].sum()
                assert step == pytest.approx(_rank_term(i, v, base, action, cost, mode=1), abs=1e-12)


def test_ranking_tables_values_and_two_action_agreement():
    Q = np.array([[1.0, 3.0, 2.0], [0.0, 0.0, -1.0], [5.0, 1.0, 1.0]])
    ranks, mode = ranking_table(Q, "rank")
    assert mode == 0 and np.array_equal(ranks, [[3, 1, 2], [1.5, 1.5, 3], [1, 2.5, 2.5]])
    top1, mode = ranking_table(Q, "top1")
    assert mode == 1 and np.array_equal(top1, 3 * np.array([[1, 0, 1], [0, 0, 1], [0, 1, 1]]))
    regret, _ = ranking_table(Q, "regret")
    r = Q.max(axis=1, keepdims=True) - Q
    np.testing.assert_allclose(regret, 3 * r / (r.mean() * 3 / 2))
    # a uniformly random action costs on average what it costs under top1 with distinct Q-values
    assert regret.mean() == pytest.approx(2.0)
    # two actions, no ties: top1 puts 2 on the wrong argmax, and the rank loss is 2 for a wrong order
    rng = np.random.default_rng(0)
    Q2 = rng.normal(size=(200, 2))
    top1, _ = ranking_table(Q2, "top1")
    ranks, _ = ranking_table(Q2, "rank")
    for q in rng.normal(size=(50, 2)):
        wrong = (q.argmax() != Q2.argmax(axis=1)).astype(float)
        pred = np.tile(q, (200, 1))
        rank_loss = ((ranks - ranking_table(pred, "rank")[0]) ** 2).sum(axis=1)
        np.testing.assert_array_equal(top1[np.arange(200), q.argmax()], 2 * wrong)
        np.testing.assert_array_equal(rank_loss, 2 * wrong)
    # a window whose teacher is indifferent everywhere costs nothing
    assert not ranking_table(np.ones((4, 3)), "regret")[0].any()


@pytest.mark.parametrize("m,loss", [(2, "rank"), (4, "rank"), (4, "top1"), (3, "regret")])
def test_tilted_leaf_values_minimise_the_tilted_objective(m, loss):
    """Each leaf's value minimises (v - μ)² / (2 s²) + κ R(v) against a dense grid of v (brute force), sits
    inside an interval of the step function (no point tied), and never raises the leaf's ranking loss."""
    rng = np.random.default_rng(20 + m)
    N = 300
    Q = rng.normal(size=(N, m))
    table, mode = ranking_table(Q, loss)
    base = np.round(rng.normal(scale=0.3, size=(N, m)), 1)  # piecewise-constant other trees: shared breakpoints
    amapw = np.zeros((1, m))
    amapw[0, 1] = 1.0
    leaf = rng.integers(0, 5, size=N)
    Y = (Q[:, 1] - base[:, 1] + rng.normal(scale=0.5, size=N))[:, None]
    tau2, sigma2, kappa = np.array([4.0]), np.array([0.5]), 2.0
    groups = _ranking.LeafGroups(leaf, Y, tau2, sigma2)
    ids, vals = groups.ids, _ranking.tilted_leaf_values(groups, base, amapw, table, mode, kappa)
    assert sorted(ids.tolist()) == sorted(set(leaf.tolist()))
    for lid, v in zip(ids, vals):
        idx = np.flatnonzero(leaf == lid)
        prec = 1 / tau2[0] + idx.size / sigma2[0]
        mu, sd = Y[idx, 0].sum() / sigma2[0] / prec, prec ** -0.5

        def R(x):
            return sum(_rank_term(i, x, base, 1, table, mode) for i in idx)

        def J(x):
            return (x - mu) ** 2 / (2 * sd * sd) + kappa * R(x)

        # v lies in the best interval between the leaf's breakpoints, a quarter of it (a quarter s.d. on the
        # unbounded ends) away from its ends: J(v) less what that margin costs beats every v on a dense grid
        def breakpoints(i):
            others = np.delete(base[i], 1) - base[i, 1]  # where Q̂_1 = base_1 + v meets another action
            return [others.max()] if mode == 1 else others

        cs = np.unique(np.round(np.concatenate([breakpoints(i) for i in idx]), 9))  # base is on a 0.1 grid
        lo = cs[cs < v].max() if np.any(cs < v) else -np.inf
        hi = cs[cs > v].min() if np.any(cs > v) else np.inf
        mg = 0.25 * sd if not np.isfinite(hi - lo) else 0.25 * (hi - lo)
        ideal = min(max(mu, lo), hi)
        assert abs(v - ideal) <= mg + 1e-12
        margin_cost = ((v - mu) ** 2 - (ideal - mu) ** 2) / (2 * sd * sd)
        grid = np.linspace(mu - 6 * sd, mu + 6 * sd, 601)
        assert J(v) - margin_cost <= min(J(x) for x in grid) + 1e-9
        assert R(v) <= R(mu)
        q = base[idx] + 0.0
        q[:, 1] += v
        assert not np.any(np.isclose(q[:, 1:2], np.delete(q, 1, axis=1), rtol=0, atol=1e-12))


def test_rank_breakpoints_are_off_for_trees_feeding_several_actions():
    base = np.zeros((4, 3))
    trank = np.ones((4, 3))
    assert _ranking.rank_breakpoints(base, np.ones((1, 3)), trank) is None
    assert _ranking.rank_breakpoints(base, np.eye(3), trank) is None


def _tilted_problem(m, N, seed):
    """A ranked tree on 2-D states for action 1 of m, with the tilt on: (X, y, base, trank, action, κ, data)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(size=(N, 2))
    Q = rng.normal(size=(N, m)) + 2.0 * X[:, [0]] * np.arange(m)
    action = 1
    y = Q[:, action] - Q.mean()
    base = Q.copy()
    base[:, action] = 0.0
    trank = _teacher_ranks(Q)
    kappa = 0.7
    return X, y, base, trank, action, kappa, _ranked(X, y, base, trank, action, kappa=kappa)


@pytest.mark.parametrize("m", [2, 4])
def test_tilted_interval_scores_equal_brute_force(m):
    """With the tilt, log w_j = log ρ_j - κ (R(L_j) + R(R_j) - R(parent)), R the summed rank terms with
    each child at its posterior mean — checked interval by interval on a small leaf, and again after another
    leaf's pass used the same scratch."""
    N = 40
    X, y, base, trank, action, kappa, data = _tilted_problem(m, N, seed=10 + m)
    flat = _ranked(X, y, base, trank, action, kappa=0.0)
    sc = data.scratch(16)
    perm = np.arange(N, dtype=np.int64)
    S = np.array([y.sum()])
    g_par = gk.leaf_g(N, S, data.win.lgn, data.win.qcoef)
    c, s = np.cos(0.4), np.sin(0.4)
    lz = dk.direction_logz(data.win, perm, 0, N, 0, 1, c, s, S, g_par, 1, sc)
    lw = sc.lw[:N].copy()
    order = sc.order[:N].copy()
    # nothing carries over in the scratch: another leaf's pass in between, then the same pass again
    dk.direction_logz(data.win, perm, 3, N - 5, 0, 1, s, c, np.array([y[perm[3:N - 5]].sum()]), g_par, 1, sc)
    assert dk.direction_logz(data.win, perm, 0, N, 0, 1, c, s, S, g_par, 1, sc) == lz
    np.testing.assert_array_equal(sc.lw[:N], lw)
    sc0 = flat.scratch(16)
    dk.direction_logz(flat.win, perm, 0, N, 0, 1, c, s, S, g_par, 1, sc0)
    tau2, sigma2 = data.tau2[0], data.sigma2[0]

    def rank_of(idx):
        v = gk.post_mean(len(idx), y[idx].sum(), tau2, sigma2)
        return sum(_rank_term(i, v, base, action, trank) for i in idx)

    r_par = rank_of(order)
    for j in range(1, N):
        if not np.isfinite(sc0.lw[j]):
            assert lw[j] == -np.inf
            continue
        want = sc0.lw[j] - kappa * (rank_of(order[:j]) + rank_of(order[j:]) - r_par)
        assert lw[j] == pytest.approx(want, rel=1e-9, abs=1e-9)
    assert np.isfinite(lz)


@pytest.mark.parametrize("m", [2, 4])
def test_tilted_selection_score_equals_brute_force(m):
    """The binned selection score with the tilt: log Σ_k (1/B) ρ_k e^(-κ ΔR_k), ΔR_k the change in summed rank
    terms (children at their posterior means) when the bins below k go left. On a subsample that repeats points
    (drawn with replacement, as the kernel draws it), compressed once and scored for several directions."""
    N = 300
    X, y, base, trank, action, kappa, data = _tilted_problem(m, N, seed=20 + m)
    sc = data.scratch(16)
    sub = np.random.default_rng(30 + m).integers(0, N, size=120).astype(np.int64)
    n = sub.shape[0]
    SS = np.array([y[sub].sum()])
    g_sub = gk.leaf_g(n, SS, data.win.lgn, data.win.qcoef)
    rk.local_breakpoints(data.win, sub, n, sc)
    dk.gather_subsample(data.win, sub, n, sc)
    tau2, sigma2 = data.tau2[0], data.sigma2[0]

    def logm_rank(idx):
        ys = y[idx]
        v = gk.post_mean(len(idx), ys.sum(), tau2, sigma2)
        return _closed_form_logm(ys, tau2, sigma2), sum(_rank_term(i, v, base, action, trank) for i in idx)

    lm_p, r_p = logm_rank(sub)
    B = _lay.SCORE_BINS
    for theta in (0.3, 1.1, 2.5):
        c, s = np.cos(theta), np.sin(theta)
        got = dk.direction_score(data.win, sub, n, 0, 1, c, s, SS, g_sub, 1, sc)
        z = c * X[sub, 0] + s * X[sub, 1]
        bins = np.minimum(((z - z.min()) * (B / np.ptp(z))).astype(int), B - 1)
        terms = []
        for k in range(1, B):
            left = bins < k
            if 1 <= left.sum() <= n - 1:
                lm_l, r_l = logm_rank(sub[left])
                lm_r, r_r = logm_rank(sub[~left])
                terms.append(lm_l + lm_r - lm_p - kappa * (r_l + r_r - r_p))
        assert got == pytest.approx(np.logaddexp.reduce(terms) - np.log(B), rel=1e-9)


def test_rank_tilt_raises_agreement_where_the_likelihood_ignores_it():
    """A target whose variance sits in a few large values and whose sign (the action) flips elsewhere: the
    likelihood-driven cuts follow the large values, the tilted ones also find the sign change."""
    from qbsp_rl import QBSPForest
    import qbsp_rl.model._fitting as fitting

    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(3000, 2))
    adv = 0.05 * np.sign(X[:, 1] - 0.3 * X[:, 0]) + 8.0 * (X[:, 0] > 0.9) * X[:, 0]
    Q = np.stack([adv, -adv], axis=1)
    default = fitting._RANK_TILT
    agree = {0.0: [], default: []}
    for seed in range(20):
        for tilt in (0.0, default):
            old = fitting._RANK_TILT
            fitting._RANK_TILT = tilt
            try:
                # four angles per leaf, as measured below: with the 16 of n_candidates="auto" for two
                # features the untilted trees find the sign change too (mean 0.972, tilted 0.991)
                f = QBSPForest(2, max_leaves=8, n_particles=2, n_stages=4, window=3000, seed=seed, n_candidates=4)
                for i in range(0, 3000, 500):
                    f.partial_fit(X[i:i + 500], Q[i:i + 500])
            finally:
                fitting._RANK_TILT = old
            agree[tilt].append(np.mean(f.act(X) == Q.argmax(1)))
    # measured (session 14): the default tilt (a reversed state costs e^-30) mean 0.987 over the 20 seeds, no
    # seed below 0.957; the earlier κ = η / m (_RANK_TILT = 1) 0.969; untilted 0.732. An untilted tree finds the
    # sign change on some seeds too and a tilted one can miss it, so per seed this is a lottery with good
    # odds; over twenty seeds the tilt must be far better on average and win or tie on most of them
    as_good = np.array(agree[default]) >= np.array(agree[0.0]) - 0.02
    assert as_good.mean() >= 0.75, (agree, as_good)
    assert np.mean(agree[default]) > 0.9 and np.mean(agree[default]) > np.mean(agree[0.0]) + 0.1


def test_value_groups_partition_the_sorted_breakpoints_by_value():
    """value_groups: one group per distinct value, in order; the groups below v (count_below on the group values)
    hold exactly the breakpoints below v, whatever the runs of equal values."""
    N = 60
    *_, data = _tilted_problem(3, N, seed=41)
    sc = data.scratch(16)
    vals = np.sort(np.random.default_rng(5).integers(0, 7, size=40).astype(float) / 4.0)
    L = vals.size
    G = rk.value_groups(vals, L, sc)
    distinct = np.unique(vals)
    assert G == distinct.size
    np.testing.assert_array_equal(sc.g_val[:G], distinct)
    np.testing.assert_array_equal(sc.g_start[:G + 1], np.append(np.searchsorted(vals, distinct), L))
    np.testing.assert_array_equal(sc.g_of[:L], np.searchsorted(distinct, vals))
    assert np.all(sc.g_sum[:G] == 0.0)
    for v in (-1.0, 0.0, 0.3, 0.75, 1.5, 9.0):
        g = rk.count_below(sc.g_val[:G], G, v, G // 2)
        assert sc.g_start[g] == np.searchsorted(vals, v)


def test_count_below_is_searchsorted_left_from_any_guess():
    """count_below(vals, L, v, h) = np.searchsorted(vals[:L], v) whatever the guess h in [0, L]: runs of equal
    values, v on a value, between values and outside the range, and only the first L entries read."""
    rng = np.random.default_rng(3)
    for L in (0, 1, 2, 7, 64, 301):
        vals = np.sort(rng.integers(0, max(L // 3, 1) + 1, size=L).astype(float))
        padded = np.concatenate([vals, np.full(5, -1e300)])  # entries past L that a wrong search would hit
        for v in np.concatenate([np.unique(vals), np.unique(vals) + 0.5, [-np.inf, -1.0, 1e9]]):
            want = int(np.searchsorted(vals, v))
            for h in range(L + 1):
                assert rk.count_below(padded, L, v, h) == want, (L, v, h)


@pytest.mark.parametrize("m", [2, 3, 4, 5])
def test_the_tilt_unit_is_the_largest_ranking_term_of_one_state(m):
    """worst_term (the unit of κ) is the largest value a state's ranking term takes over every order the forest
    can give its actions (brute force over the permutations, distinct teacher values): the reversed order under
    "rank", a wrong argmax under "top1"; with two actions both are 2."""
    import itertools

    q = np.arange(m, dtype=np.float64)[None, ::-1].copy()  # teacher Q-values, action 0 best
    for loss in ("rank", "top1"):
        table, mode = ranking_table(q, loss)
        worst = 0.0
        for order in itertools.permutations(range(m)):
            forest_q = np.array(order, dtype=np.float64)[None, :]
            if mode == 0:
                ranks = ranking_table(forest_q, "rank")[0]
                worst = max(worst, float(np.sum((table - ranks) ** 2)))
            else:
                worst = max(worst, float(table[0, int(np.argmax(forest_q))]))
        assert _ranking.worst_term(loss, m) == worst
    assert _ranking.worst_term("rank", 2) == _ranking.worst_term("top1", 2) == 2.0
