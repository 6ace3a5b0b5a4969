"""Falsification and cell-exact reachable sets: long-horizon verdicts against dense simulation."""
from fractions import Fraction

import numpy as np
import pytest

from qbsp_rl.model.flat import FlatForest
from qbsp_rl.verify import cartpole_linearization, simulate_linear, verify_cartpole, verify_horizons, verify_linear

THETA_C = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, -1.0, 0.0]])


def balancer(w=(1.0, 0.3), b=0.0):
    """Push right (1) iff w0 theta + w1 theta_dot >= b: a bang-bang pole balancer in one cut."""
    return FlatForest(
        n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[2, 0, 0], f2=[3, 0, 0],
        w1=[w[0], 0, 0], w2=[w[1], 0, 0], b=[b, 0, 0], value=[[0, 0], [1.0, 0.0], [0.0, 1.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.full(4, -0.2), scale=np.full(4, 0.4), tree_kind=("shared",),
        tree_action=[-1],
    )


def derived_balancer(D, w=(1.0, 0.0), feats=(4, 4), b=0.0):
    """The one-cut balancer through a derived feature z = D . s: push right iff w0 x[f0] + w1 x[f1] >= b."""
    return FlatForest(
        n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[feats[0], 0, 0], f2=[feats[1], 0, 0],
        w1=[w[0], 0, 0], w2=[w[1], 0, 0], b=[b, 0, 0], value=[[0, 0], [1.0, 0.0], [0.0, 1.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.full(5, -0.2), scale=np.full(5, 0.4), tree_kind=("shared",),
        tree_action=[-1], directions=[list(D)],
    )


def first_violations(forest, lo, hi, horizon, rad, n=20_000, seed=0):
    """Batch float64 simulation of n uniform starts plus the box corners: first violating step (-1: none)."""
    A, B = cartpole_linearization()
    rng = np.random.default_rng(seed)
    corners = np.array(np.meshgrid(*[[lo, hi]] * 4, indexing="ij")).reshape(4, -1).T
    X = np.vstack([corners, rng.uniform(lo, hi, (n, 4))])
    first = np.full(X.shape[0], -1)
    for t in range(horizon + 1):
        first[(np.abs(X[:, 2]) > rad) & (first < 0)] = t
        if t < horizon:
            X = X @ A.T + B[:, forest.act(X)].T
    return first


def test_safe_balancer_is_proved_at_long_horizons_and_simulation_agrees():
    forest = balancer()
    res = verify_cartpole(forest, horizon=16, max_angle_deg=10, strategy="reach")
    assert res.verified and res.method == "reach" and res.stats["nodes"] > 1
    assert np.all(first_violations(forest, -0.05, 0.05, 16, np.radians(10)) < 0)


def test_unsafe_controller_is_refuted_with_a_replayable_trajectory():
    """A controller that reacts too weakly to the angular velocity lets the pole drift out after some steps."""
    forest = balancer(w=(1.0, -0.05))
    first = first_violations(forest, -0.05, 0.05, 30, np.radians(10))
    assert np.any(first > 0)  # simulation says unsafe, and not already at t = 0
    A, B = cartpole_linearization()
    for strategy in ("auto", "reach"):
        res = verify_cartpole(forest, horizon=30, max_angle_deg=10, strategy=strategy)
        assert res.status == "counterexample"
        states, actions = simulate_linear(forest, A, B, res.counterexample[0], 30)
        np.testing.assert_array_equal(states, res.counterexample)
        np.testing.assert_array_equal(actions, res.actions)
        t = res.violation_step
        assert abs(states[t, 2]) > np.radians(10) and np.all(np.abs(states[:t, 2]) <= np.radians(10))
        assert np.all(np.abs(states[0]) <= 0.05)


def test_reach_alone_refutes_without_sampling():
    """With no samples the cell propagation must find the counterexample itself (its violating vertex)."""
    forest = balancer(w=(1.0, -0.05))
    res = verify_linear(forest, *cartpole_linearization(), init_low=-0.05, init_high=0.05, safe_C=THETA_C,
                        safe_d=[np.radians(10)] * 2, horizon=30, strategy="reach", n_samples=0)
    assert res.status == "counterexample" and res.method == "reach"


def test_local_search_finds_a_counterexample_sampling_misses():
    """Action 1 (a push of +1 on s0, unsafe beyond 1.5) only on the thin band 0.5 <= s0 + s1 < 0.52, which
    no corner of the box touches and 20 samples miss; the search around the best starts finds it."""
    forest = FlatForest(
        n_features=2, n_actions=2, tree_offset=[0, 5], left=[1, -1, 3, -1, -1], f1=[0, 0, 0, 0, 0],
        f2=[1, 0, 1, 0, 0], w1=[1.0, 0, 1.0, 0, 0], w2=[1.0, 0, 1.0, 0, 0], b=[0.5, 0, 0.52, 0, 0],
        value=[[0, 0], [1.0, 0], [0, 0], [0, 1.0], [1.0, 0]], bias=[0.0, 0.0], n_samples=np.ones(5),
        sse=np.zeros(5), lo=[-1.0, -1.0], scale=[2.0, 2.0], tree_kind=("shared",), tree_action=[-1])
    A, B = np.eye(2), np.array([[0.0, 1.0], [0.0, 0.0]])
    res = verify_linear(forest, A, B, init_low=[-1.0, -1.0], init_high=[1.0, 1.0], safe_C=[[1.0, 0.0]],
                        safe_d=[1.5], horizon=2, strategy="falsify", n_samples=20, seed=3)
    assert res.status == "counterexample" and 0.5 <= res.counterexample[0].sum() < 0.52
    assert res.stats["falsify_sampled_violations"] == 0 and "local search" in res.stats["falsify_phase"]
    proof = verify_linear(forest, A, B, init_low=[-1.0, -1.0], init_high=[1.0, 1.0], safe_C=[[1.0, 0.0]],
                          safe_d=[1.5], horizon=2, strategy="reach", n_samples=0)
    assert proof.status == "counterexample" and 0.5 <= proof.counterexample[0].sum() < 0.52


def test_verify_horizons_is_monotone_and_matches_simulation():
    forest = balancer(w=(1.0, 0.0))  # no damping: the pole leaves 6 degrees after 16 steps from some starts
    rad = np.radians(6)
    hs = [2, 5, 10, 14, 18, 24]
    A, B = cartpole_linearization(exact=True)
    res = verify_horizons(forest, A, B, init_low=Fraction(-1, 50), init_high=Fraction(1, 50), safe_C=THETA_C,
                          safe_d=[rad, rad], horizons=hs)
    statuses = [r.status for r in res]
    assert "verified" in statuses and "counterexample" in statuses
    k = statuses.index("counterexample")
    assert set(statuses[:k]) == {"verified"} and set(statuses[k:]) == {"counterexample"}
    first = first_violations(forest, -0.02, 0.02, 24, rad)
    for h, r in zip(hs, res):
        if r.verified:
            assert not np.any((first >= 0) & (first <= h))
        else:
            assert r.violation_step <= h
    assert all(a.seconds <= b.seconds for a, b in zip(res, res[1:]))


def test_reach_and_smt_agree_on_a_distilled_forest():
    from qbsp_rl.model.forest import QBSPForest

    rng = np.random.default_rng(0)
    X = rng.uniform(-0.3, 0.3, (600, 4))
    pref = X[:, 2] + 0.3 * X[:, 3]
    forest = QBSPForest(2, max_leaves=8, n_particles=4, n_stages=3, window=600, seed=0).partial_fit(X, np.stack([-pref, pref], 1))
    for deg in (4, 10):
        a = verify_cartpole(forest, horizon=6, max_angle_deg=deg, strategy="reach", init_low=-0.02, init_high=0.02)
        b = verify_cartpole(forest, horizon=6, max_angle_deg=deg, strategy="smt", init_low=-0.02, init_high=0.02)
        assert a.status == b.status


@pytest.mark.parametrize("w,horizon", [((1.0, 0.3), 16), ((1.0, -0.05), 30)])
def test_a_cut_through_a_derived_feature_verifies_as_its_raw_twin(w, horizon):
    """theta + w1 theta_dot < 0 as a raw pair and as 0.5 z for z = 2 theta + 2 w1 theta_dot: the same policy
    (bit for bit in float64, equal in exact arithmetic), so every strategy returns the same verdict and the same
    counterexample."""
    raw = balancer(w=w)
    twin = derived_balancer([0.0, 0.0, 2.0, 2.0 * w[1]], w=(0.5, 0.0))
    X = np.random.default_rng(0).uniform(-0.2, 0.2, (5000, 4))
    np.testing.assert_array_equal(raw.act(X), twin.act(X))
    for strategy in ("reach", "smt", "auto"):
        h = min(horizon, 8) if strategy == "smt" else horizon
        a = verify_cartpole(raw, horizon=h, max_angle_deg=10, strategy=strategy)
        b = verify_cartpole(twin, horizon=h, max_angle_deg=10, strategy=strategy)
        assert (a.status, a.method, a.violation_step) == (b.status, b.method, b.violation_step)
        if a.status == "counterexample":
            np.testing.assert_array_equal(a.counterexample, b.counterexample)
        if a.method == "reach":  # the same cells
            assert a.stats["nodes"] == b.stats["nodes"]


@pytest.mark.parametrize("D", [(0.05, 0.1, 1.0, 0.3), (0.5, 0.5, 1.0, -0.3), (0.2, -0.3, 1.0, 0.1)])
def test_derived_balancers_agree_with_simulation(D):
    """A cut on a derived feature that reads every raw feature: the reach verdict matches dense simulation."""
    forest = derived_balancer(D, w=(1.0, 0.2), feats=(4, 3))  # z + 0.2 theta_dot: a pair of derived and raw
    res = verify_cartpole(forest, horizon=12, max_angle_deg=10, strategy="reach")
    first = first_violations(forest, -0.05, 0.05, 12, np.radians(10))
    if res.verified:
        assert np.all(first < 0)
    else:
        assert res.status == "counterexample" and np.any(first >= 0)
        A, B = cartpole_linearization()
        states, _ = simulate_linear(forest, A, B, res.counterexample[0], 12)
        np.testing.assert_array_equal(states, res.counterexample)


def test_a_reach_proof_covers_the_kernels_rounding_of_a_derived_feature():
    """x0 - z < 0 with z = x0 + 1e-20 x1: exactly -1e-20 x1 < 0 (left, action 0, safe, for x1 > 0), but float64
    rounds z to x0 and goes right (action 1, which pushes x1 out of the safe set). The dense row W = [0, -1e-20]
    alone would decide the cut; its tolerance is relative to the un-cancelled |x0| + |z|, so set propagation
    does not claim a proof the float64 simulation contradicts. Z3 proves the exact system safe."""
    forest = FlatForest(
        n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0], f2=[2, 0, 0],
        w1=[1.0, 0, 0], w2=[-1.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1.0, 0.0], [0.0, 1.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.zeros(3), scale=np.ones(3), tree_kind=("shared",),
        tree_action=[-1], directions=[[1.0, 1e-20]],
    )
    X = np.random.default_rng(0).uniform(0.4, 0.6, (1000, 2))
    assert np.all(forest.act(X) == 1)
    kw = dict(init_low=[0.4, 0.4], init_high=[0.6, 0.6], safe_C=[[0.0, 1.0]], safe_d=[1.0], horizon=1)
    A, B = np.eye(2), np.array([[0.0, 0.0], [0.0, 1.0]])
    res = verify_linear(forest, A, B, strategy="reach", **kw)
    assert res.status == "unknown" and not res.verified
    res = verify_linear(forest, A, B, strategy="smt", **kw)
    assert res.verified


def test_strategy_and_samples_are_validated():
    with pytest.raises(ValueError, match="'strategy' must be one of 'auto', 'smt', 'reach', 'falsify'"):
        verify_cartpole(balancer(), strategy="z3")
    with pytest.raises(ValueError, match="'n_samples' must be an int >= 0"):
        verify_linear(balancer(), *cartpole_linearization(), init_low=-0.05, init_high=0.05, safe_C=THETA_C,
                      safe_d=[0.2, 0.2], horizon=3, n_samples=-1)
    with pytest.raises(ValueError, match="'horizons' must hold at least one horizon"):
        verify_horizons(balancer(), *cartpole_linearization(), init_low=-0.05, init_high=0.05, safe_C=THETA_C,
                        safe_d=[0.2, 0.2], horizons=[])
