"""QBSPForest fitting: learning the teacher, the window, the same forest whatever n_jobs (the calibration
beside the fits, leaves prepared side by side, node streams), SMC against prior trees, the ranking losses,
the tilted leaf values and the derived features. Its interface (shapes, validation, parameters, save/load
and file formats) is tested in test_forest_interface.py; both use SMALL and toy from _support.py."""
import os

import numpy as np
import pytest

from qbsp_rl import QBSPForest
from qbsp_rl.model import _smc
from qbsp_rl.model._kernels.rng import make_state
from tests._support import SMALL, toy


@pytest.mark.parametrize("target", ["advantage", "q", "shared"])
def test_learns_and_plays_the_teacher(target):
    X, Q = toy(1200, seed=2)
    f = QBSPForest(2, target=target, seed=0, ranking_weight=0.5, **SMALL)
    f.partial_fit(X[:600], Q[:600]).partial_fit(X[600:], Q[600:])
    Xt, Qt = toy(1000, seed=3)
    P = f.predict(Xt)
    rmse = np.sqrt(np.mean((P - Qt) ** 2))
    assert rmse < 0.75 * Qt.std()  # a constant predictor scores 1.0 * std
    assert np.mean(P.argmax(1) == Qt.argmax(1)) > 0.8
    assert np.all(f.n_leaves <= SMALL["max_leaves"])
    # predictions stay inside the range of the targets seen (posterior means shrink to mid-range)
    assert P.min() >= Q.min() - 1e-9 and P.max() <= Q.max() + 1e-9


def test_window_is_bounded_and_batch_window_reproduces_clearing():
    X, Q = toy(900)
    f = QBSPForest(2, seed=0, **{**SMALL, "window": 300})
    for i in range(3):
        f.partial_fit(X[300 * i:300 * (i + 1)], Q[300 * i:300 * (i + 1)])
        assert len(f._window) == 300
        np.testing.assert_array_equal(f._window.states, X[300 * i:300 * (i + 1)])


@pytest.mark.parametrize("n_particles, extra", [("auto", {}), (4, {}), ("auto", {"trees_per_action": 2}),
                                                ("auto", {"target": "shared", "n_sweeps": 2}),
                                                ("auto", {"n_directions": 1})])
def test_same_seed_same_forest_whatever_n_jobs(n_particles, extra):
    """Threads grow the calibration's prior trees (beside the fits from the second batch on, for the
    third), the value trees beside the action trees, particles beside the reference's truncation, and
    extend the trees side by side: same result."""
    X, Q = toy(800, seed=5)
    runs = []
    for n_jobs in (1, 2, 1):
        f = QBSPForest(2, seed=11, n_jobs=n_jobs, **{**SMALL, "n_particles": n_particles, **extra})
        f.partial_fit(X[:300], Q[:300]).partial_fit(X[300:550], Q[300:550]).partial_fit(X[550:], Q[550:])
        runs.append(f.predict(X))
    np.testing.assert_array_equal(runs[0], runs[1])
    np.testing.assert_array_equal(runs[0], runs[2])
    other = QBSPForest(2, seed=12, **SMALL).partial_fit(X[:400], Q[:400]).partial_fit(X[400:], Q[400:])
    assert not np.array_equal(other.predict(X), runs[0])


@pytest.mark.parametrize("n_jobs", [1, 2])
def test_calibration_grows_beside_the_fit_for_the_next_batch(n_jobs):
    """From the second batch on, a batch's budget comes from the calibration the previous batches left,
    and the batch adds its own fresh prior trees (grown on its window) at the head of the next one."""
    from qbsp_rl.model import _fitting as fmod

    X, Q = toy(900, seed=4)
    f = QBSPForest(2, seed=3, n_jobs=n_jobs, **SMALL)
    f.partial_fit(X[:300], Q[:300])
    c1 = f._calibration.copy()
    assert c1.shape[0] == fmod._CALIBRATION_REPLICATES
    f.partial_fit(X[300:600], Q[300:600])
    c2 = f._calibration.copy()
    k = fmod._CALIBRATION_FRESH
    B, _ = _smc.schedule_from_times(c1, n_stages=SMALL["n_stages"], target_leaves=SMALL["max_leaves"])
    assert f.budget_ == B  # batch 2 was calibrated on what batch 1 left
    np.testing.assert_array_equal(c2[k:], c1[:-k])  # the oldest rows drop out
    assert not np.array_equal(c2[:k], c1[:k])  # fresh trees, grown on batch 2's window
    # and they are prior trees on that window: the same streams grown directly give the same times
    ss = np.random.SeedSequence(f._entropy, spawn_key=(1, 1 << 21)).spawn(k)
    cap = _smc.calibration_cap(SMALL["max_leaves"], 0)
    again = _smc.prior_split_times(f._scale_x(f._window.states), f._pairs, min_leaf=f.min_leaf_samples, cap=cap,
                                   streams=ss)
    np.testing.assert_array_equal(c2[:k], again)


def test_a_queued_job_is_run_by_the_caller():
    """result_or_run: a future no worker has started is cancelled and its work done in the calling
    thread (the chain never waits behind background work); a started one is awaited."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    gate = threading.Event()
    with ThreadPoolExecutor(1) as pool:
        blocker = pool.submit(gate.wait, 10)
        queued = pool.submit(lambda: "pool")
        assert _smc.result_or_run(queued, lambda: threading.current_thread().name) == threading.current_thread().name
        assert queued.cancelled()
        gate.set()
        assert _smc.result_or_run(blocker, lambda: "caller") is True


@pytest.mark.parametrize("extra", [{}, {"trees_per_action": 2}])
def test_leaves_prepared_side_by_side_give_the_same_forest(monkeypatch, extra):
    """With a pool, leaves born together get their candidates in two threads (each leaf on its own
    stream): the forest is the one n_jobs=1 grows, and the handover really happened."""
    import qbsp_rl.model._smc as smc

    monkeypatch.setattr(smc, "_DEFER_POINTS", 2)  # hand over every group of leaves, however small
    calls = []
    original = smc.Particle._prepare_side_by_side

    def counted(self, data, ids, key, pool):
        calls.append(len(ids))
        return original(self, data, ids, key, pool)

    monkeypatch.setattr(smc.Particle, "_prepare_side_by_side", counted)
    X, Q = toy(800, seed=5)
    runs = []
    for n_jobs in (1, 2):
        f = QBSPForest(2, seed=11, n_jobs=n_jobs, **{**SMALL, **extra})
        f.partial_fit(X[:400], Q[:400]).partial_fit(X[400:], Q[400:])
        runs.append(f.predict(X))
        if n_jobs == 1:
            assert calls == []  # no pool, no handover
    assert len(calls) > 5 and max(calls) >= 2
    np.testing.assert_array_equal(runs[0], runs[1])


def test_node_streams_are_distinct_and_reproducible():
    from qbsp_rl.model._kernels import rng as R

    states = []
    for key, q in [(7, 0), (7, 1), (8, 0), (7, 0)]:
        s = np.empty(4, np.uint64)
        R.node_stream(np.uint64(key), q, s)
        states.append(s)
    np.testing.assert_array_equal(states[0], states[3])
    assert len({tuple(s) for s in states}) == 3
    draws = [R.uniform(states[0]) for _ in range(2000)]
    assert 0.45 < np.mean(draws) < 0.55 and min(draws) >= 0.0 and max(draws) < 1.0


def _tree_data(X, y, ranking, base=None, trank=None):
    N = X.shape[0]
    m = 2
    return _smc.TreeData(
        X=X, Y=np.ascontiguousarray(y[:, None] - y.mean()), pairs=np.array([(0, 1), (0, 2), (1, 2)], np.int64),
        m0=np.array([y.mean()]), tau2=np.array([np.var(y)]), sigma2=np.array([0.05]), min_leaf=6, max_leaves=40,
        use_rank=ranking, base=np.zeros((N, m)) if base is None else base,
        amapw=np.array([[1.0, 0.0]]), trank=np.ones((N, m)) if trank is None else trank)


def test_smc_without_ranking_beats_prior_trees_in_marginal_likelihood():
    X, Q = toy(600, seed=4)
    Xs = np.ascontiguousarray((X + 1) / 2)
    data = _tree_data(Xs, Q[:, 0], ranking=False)
    budget = 1.0
    prior = []
    for s in range(20):
        p = _smc.Particle.root(data, 16)
        p.grow(data, budget, make_state(np.random.SeedSequence(s)))
        prior.append(p.loglik)
    smc = [_smc.ordered_smc(data, None, budget=budget, n_particles=10, n_stages=5, ranking_weight=0.0,
                            eta=1.0, seed_key=(s,), entropy=7).loglik for s in range(5)]
    assert np.mean(smc) > np.percentile(prior, 90)


def test_two_action_ranking_loss_is_the_disagreement_rate():
    X, Q = toy(500, seed=6)
    Xs = np.ascontiguousarray((X + 1) / 2)
    base = np.zeros((500, 2))
    base[:, 1] = Q[:, 1] + np.random.default_rng(0).normal(scale=0.4, size=500)
    gt = (Q[:, None, :] > Q[:, :, None]).sum(2)
    trank = 1.0 + gt
    base[:, 0] = Q[:, 0].mean()  # the tree predicts targets shifted by m0; its m0 sits in the base
    data = _tree_data(Xs, Q[:, 0], ranking=True, base=base, trank=trank)
    p = _smc.Particle.root(data, 16)
    p.grow(data, 1.0, make_state(np.random.SeedSequence(0)))
    qhat = base.copy()
    qhat[:, 0] = p.pred[:, 0] + data.m0[0]
    disagree = np.mean(np.argmax(qhat, 1) != np.argmax(Q, 1))
    assert p.rank_sum / (500 * 2) == pytest.approx(disagree, abs=1e-12)
    assert 0.0 < disagree < 1.0


@pytest.mark.parametrize("loss", ["top1", "regret"])
def test_argmax_losses_learn_four_actions_and_survive_a_save(loss, tmp_path):
    """The argmax-cost ranking losses fit a 4-action problem at least as well as chance by a wide margin,
    and a saved forest reloads with its loss and continues exactly as the original."""
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (2400, 3))
    Q = np.stack([np.sin(2 * X[:, 0] + a) + 0.5 * a * X[:, 1] for a in range(4)], 1)
    f = QBSPForest(4, ranking_loss=loss, seed=0, **SMALL)
    f.partial_fit(X[:1200], Q[:1200])
    assert np.mean(f.act(X[1200:]) == Q[1200:].argmax(1)) > 0.6
    f.save(tmp_path / "f.qbsp")
    g = QBSPForest.load(tmp_path / "f.qbsp")
    assert g.ranking_loss == loss
    f.partial_fit(X[1200:], Q[1200:])
    g.partial_fit(X[1200:], Q[1200:])
    np.testing.assert_array_equal(f.predict(X), g.predict(X))


def test_top1_and_rank_losses_grow_the_same_two_action_forest():
    """With two actions both losses count 2 per state whose argmax is wrong: same seed, same forest."""
    X, Q = toy(800, seed=5)
    f = QBSPForest(2, ranking_loss="rank", seed=1, **SMALL).partial_fit(X, Q)
    g = QBSPForest(2, ranking_loss="top1", seed=1, **SMALL).partial_fit(X, Q)
    np.testing.assert_array_equal(f.predict(X), g.predict(X))


def _window_rank_loss(f, X, Q):
    from qbsp_rl.model._ranking import ranking_table

    ranks, _ = ranking_table(Q, "rank")
    return float(((ranks - ranking_table(f.predict(X), "rank")[0]) ** 2).sum())


@pytest.mark.parametrize("m", [2, 4])
def test_tilted_leaf_values_keep_the_cuts_and_lower_the_window_rank_loss(m):
    """On a first batch (no tree to extend, so both forests draw the same cuts) the tilted leaf values leave
    every cut and the value tree as they are, move leaves, and order the window's actions at least as well."""
    rng = np.random.default_rng(7)
    X = rng.uniform(-1, 1, (1500, 3))
    Q = np.stack([np.sin(2 * X[:, 0] + a) + 0.3 * a * X[:, 1] for a in range(m)], 1)
    Q += rng.normal(scale=0.3, size=Q.shape)
    kw = dict(max_leaves=12, window=1500, seed=2, n_candidates=4)  # the forests the figures below were measured on
    post = QBSPForest(m, leaf_values="posterior", **kw).partial_fit(X, Q)
    tilt = QBSPForest(m, leaf_values="tilted", **kw).partial_fit(X, Q)
    moved = 0
    for sp, st in zip(post._slots, tilt._slots):
        n = sp.tree.n_nodes
        for field in ("left", "right", "pair", "cc", "ss", "uu"):
            np.testing.assert_array_equal(getattr(sp.tree, field)[:n], getattr(st.tree, field)[:n])
        if sp.kind == "value":
            np.testing.assert_array_equal(sp.tree.mu[:n], st.tree.mu[:n])
        else:
            moved += int(np.sum(sp.tree.mu[:n] != st.tree.mu[:n]))
    assert moved > 0
    # coordinate descent on Σ (v - μ)² / (2 s²) + κ R from the posterior means: R cannot end higher
    loss_tilt, loss_post = _window_rank_loss(tilt, X, Q), _window_rank_loss(post, X, Q)
    assert loss_tilt <= loss_post
    if m == 4:  # the four posterior means leave orderings to repair here (1,856 against 1,892)
        assert loss_tilt < loss_post


def test_tilted_leaf_values_are_off_without_a_ranking_term():
    X, Q = toy(800, seed=8)
    a = QBSPForest(2, leaf_values="tilted", ranking_weight=0.0, seed=3, **SMALL).partial_fit(X, Q)
    b = QBSPForest(2, leaf_values="posterior", ranking_weight=0.0, seed=3, **SMALL).partial_fit(X, Q)
    np.testing.assert_array_equal(a.predict(X), b.predict(X))


def linear_policy(n, seed=0, d=6):
    """Advantages that switch on one linear form of every feature (as LunarLander's teacher steers)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, size=(n, d))
    w = np.array([1.0, -2.0, 0.5, 1.5, -1.0, 0.75])[:d]
    z = X @ w
    V = 1.0 + 0.5 * X[:, 0]
    return X, np.stack([V + z, V - z, V + 0.2 * X[:, 1]], axis=1), w


def test_derived_features_follow_the_linear_advantages_and_are_saved(tmp_path):
    """``n_directions="auto"`` (min(m - 1, d - 2) from six features on) appends derived features fitted at the
    first batch: here the
    advantages vary along w (actions 0 / 1) and along x_1 (action 2), so the two directions span those two
    vectors; the flat view computes them, batch and single-state ``act`` agree, and a save keeps them."""
    X, Q, w = linear_policy(1500)
    f = QBSPForest(3, seed=0, **{**SMALL, "window": 1500}).partial_fit(X[:800], Q[:800])
    D = f._directions
    assert D.shape == (2, 6) and f.flat().n_directions == 2 and f.n_directions_ == 2
    assert f._lo.shape == (8,) and f._pairs.shape == (28, 2)
    # w and e_1 lie in the span of the rows of D (in raw units): the least-squares residual is ~0
    for target in (w, np.eye(6)[1]):
        coef, *_ = np.linalg.lstsq(D.T, target, rcond=None)
        assert np.linalg.norm(D.T @ coef - target) < 1e-8 * np.linalg.norm(target)
    f.partial_fit(X[800:], Q[800:])
    flat = f.flat()
    np.testing.assert_array_equal(flat.cut_features(X)[:, :6], X)
    np.testing.assert_allclose(flat.cut_features(X)[:, 6:], X @ D.T, rtol=1e-12, atol=1e-12)
    batch = f.act(X[:400])
    assert [f.act(x) for x in X[:400]] == batch.tolist()
    assert [flat.act(x) for x in X[:400]] == batch.tolist()
    f.save(tmp_path / "derived.qbsp")
    again = QBSPForest.load(tmp_path / "derived.qbsp")
    np.testing.assert_array_equal(again._directions, D)
    np.testing.assert_array_equal(again.predict(X), f.predict(X))
    assert again.get_params()["n_directions"] == "auto"


def test_derived_features_cut_linear_policies_better_and_can_be_turned_off():
    """With the same leaves, trees that may cut the learnt linear form order the actions better than trees
    on the raw features alone; ``n_directions=0`` gives the raw-feature forest (no directions anywhere)."""
    X, Q, _ = linear_policy(2400, seed=1)
    Xt, Qt, _ = linear_policy(2000, seed=2)
    agree = {}
    for k in ("auto", 0):
        f = QBSPForest(3, seed=0, n_directions=k, **{**SMALL, "window": 2400})
        f.partial_fit(X[:1200], Q[:1200]).partial_fit(X[1200:], Q[1200:])
        agree[k] = np.mean(f.act(Xt) == Qt.argmax(1))
        assert f.flat().n_directions == (2 if k == "auto" else 0)
    assert agree["auto"] > agree[0] + 0.03, agree


def test_n_directions_is_validated_and_structural():
    X, Q, _ = linear_policy(300)
    with pytest.raises(ValueError, match=r"The 'n_directions' parameter of QBSPForest must be an int >= 0 or 'auto'. "
                                         r"Got 'some'"):
        QBSPForest(3, n_directions="some").partial_fit(X, Q)
    with pytest.raises(ValueError, match=r"The 'n_directions' parameter of QBSPForest must be an int >= 0. Got -1"):
        QBSPForest(3, n_directions=-1).partial_fit(X, Q)
    with pytest.raises(TypeError, match="n_directions"):
        QBSPForest(3, n_directions=1.5).partial_fit(X, Q)
    f = QBSPForest(3, seed=0, n_directions=1, **SMALL).partial_fit(X, Q)
    assert f._directions.shape == (1, 6)
    f.n_directions = 2
    with pytest.raises(ValueError, match="'n_directions' parameter of QBSPForest cannot change"):
        f.partial_fit(X, Q)
    # more directions asked than the fit has rank for: the rank decides (three actions: at most two)
    g = QBSPForest(3, seed=0, n_directions=4, **SMALL).partial_fit(X, Q)
    assert g._directions.shape == (2, 6)
    X4, Q4 = toy(300, d=4)
    assert QBSPForest(2, seed=0, **SMALL).partial_fit(X4, Q4).n_directions_ == 0  # "auto": none below six
