"""Z3 verification cross-checked by simulation, and the CartPole linearisation against gymnasium."""
from fractions import Fraction

import numpy as np
import pytest

pytest.importorskip("z3")

from qbsp_rl.model.flat import FlatForest  # noqa: E402
from qbsp_rl.verify import (  # noqa: E402
    cartpole_linearization,
    simulate_linear,
    verify_cartpole,
    verify_linear,
)

RAD10 = np.radians(10.0)
THETA_C = np.array([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, -1.0, 0.0]])


# ------------------------------------------------------------------------------------------ fixtures
def constant_forest(d, m, action):
    """One single-leaf tree that always prefers ``action``."""
    value = np.zeros((1, m))
    value[0, action] = 1.0
    return FlatForest(
        n_features=d, n_actions=m, tree_offset=[0, 1], left=[-1], f1=[0], f2=[0], w1=[0.0], w2=[0.0], b=[0.0],
        value=value, bias=np.zeros(m), n_samples=[1], sse=[0.0], lo=np.full(d, -1.0), scale=np.full(d, 2.0),
        tree_kind=("shared",), tree_action=[-1],
    )


def one_cut_controller(w=(1.0, 0.3), feats=(2, 3), b=0.0):
    """Push right (1) iff w . s[feats] >= b: a bang-bang pole balancer in one cut."""
    return FlatForest(
        n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[feats[0], 0, 0], f2=[feats[1], 0, 0],
        w1=[w[0], 0, 0], w2=[w[1], 0, 0], b=[b, 0, 0], value=[[0, 0], [1.0, 0.0], [0.0, 1.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.full(4, -0.2), scale=np.full(4, 0.4), tree_kind=("shared",),
        tree_action=[-1],
    )


def random_tree(rng, d, m, depth, kind, action, scale, value_scale=1.0):
    """A complete tree of the given depth: random oblique cuts (raw units), random leaf rows."""
    n_internal = 2**depth - 1
    n = 2 * n_internal + 1
    left = np.full(n, -1)
    left[:n_internal] = 2 * np.arange(n_internal) + 1  # heap layout: children of k are 2k+1, 2k+2 (side by side)
    f1 = rng.integers(0, d, n)
    f2 = (f1 + rng.integers(1, d, n)) % d if d > 1 else f1
    theta = rng.uniform(0, np.pi, n)
    w1 = np.cos(theta) / scale[f1]
    w2 = np.sin(theta) / scale[f2]
    b = rng.normal(0, 0.3, n)
    value = np.zeros((n, m))
    leaves = left < 0
    if action >= 0:
        value[leaves, action] = rng.normal(0, value_scale, leaves.sum())
    else:
        value[leaves] = rng.normal(0, value_scale, (leaves.sum(), m))
    return dict(left=left, f1=f1, f2=f2, w1=w1, w2=w2, b=b, value=value, kind=kind, action=action)


def concat(trees, d, m, scale, bias=None, directions=None):
    off, parts = [0], {k: [] for k in ("left", "f1", "f2", "w1", "w2", "b", "value")}
    for t in trees:
        left = np.where(t["left"] >= 0, t["left"] + off[-1], -1)
        parts["left"].append(left)
        for k in ("f1", "f2", "w1", "w2", "b", "value"):
            parts[k].append(t[k])
        off.append(off[-1] + len(left))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    n = off[-1]
    return FlatForest(
        n_features=d, n_actions=m, tree_offset=off, bias=np.zeros(m) if bias is None else bias, n_samples=np.ones(n),
        sse=np.zeros(n), lo=-scale / 2, scale=scale, tree_kind=tuple(t["kind"] for t in trees),
        tree_action=[t["action"] for t in trees], directions=directions, **cat,
    )


def violates(states, C, d):
    return bool(np.any(states @ C.T > d))


def sample_box(rng, lo, hi, n):
    lo, hi = np.broadcast_to(lo, hi.shape), np.asarray(hi)
    corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi)])).reshape(len(lo), -1).T
    return np.vstack([corners, rng.uniform(lo, hi, (n, len(lo)))])


def simulated_violation(forest, A, B, C, d, starts, horizon):
    for s0 in starts:
        states, _ = simulate_linear(forest, A, B, s0, horizon)
        if violates(states, C, d):
            return s0
    return None


def check_counterexample(res, forest, A, B, C, d):
    """The returned trajectory is what float64 replay produces, and it leaves the safe set."""
    assert res.status == "counterexample" and not res.verified
    horizon = res.horizon
    states, actions = simulate_linear(forest, A, B, res.counterexample[0], horizon)
    np.testing.assert_array_equal(states, res.counterexample)
    np.testing.assert_array_equal(actions, res.actions)
    assert violates(states, C, d)
    t = res.violation_step
    assert np.any(C @ states[t] > d) and not np.any(states[:t] @ C.T > d)


# ------------------------------------------------------------------------------------------ CartPole model
def test_linearization_matches_gymnasium_jacobian():
    """A and B are the derivative of gymnasium's actual Euler step at the upright rest state."""
    gym = pytest.importorskip("gymnasium")
    env = gym.make("CartPole-v1").unwrapped
    env.reset(seed=0)

    def step(s, a):
        env.state = np.array(s, dtype=np.float64)
        obs, *_ = env.step(a)
        return np.array(env.state, dtype=np.float64)

    A, B = cartpole_linearization()
    eps = 1e-6
    for a in (0, 1):
        np.testing.assert_allclose(step(np.zeros(4), a), B[:, a], rtol=1e-12, atol=1e-12)
        for j in range(4):
            e = np.zeros(4)
            e[j] = eps
            col = (step(e, a) - step(-e, a)) / (2 * eps)
            np.testing.assert_allclose(col, A[:, j], rtol=1e-6, atol=1e-8)


def test_linearization_exact_rounds_to_float():
    Ae, Be = cartpole_linearization(exact=True)
    A, B = cartpole_linearization()
    assert all(isinstance(v, Fraction) for v in Ae.flat)
    np.testing.assert_array_equal(Ae.astype(float), A)
    np.testing.assert_array_equal(Be.astype(float), B)
    assert Ae[0, 1] == Fraction(1, 50) and Be[1, 1] == -Be[1, 0] > 0  # pushing right accelerates the cart right
    assert Be[3, 1] < 0  # ... and tips the pole left


# ------------------------------------------------------------------------------------------ verdicts vs simulation
@pytest.mark.parametrize("strategy", ["smt", "auto"])
def test_always_left_gives_replayable_counterexample(strategy):
    forest = constant_forest(4, 2, 0)
    res = verify_cartpole(forest, horizon=8, max_angle_deg=10, strategy=strategy)
    A, B = cartpole_linearization()
    check_counterexample(res, forest, A, B, THETA_C, np.array([RAD10, RAD10]))
    assert (res.actions == 0).all()
    assert np.all(np.abs(res.counterexample[0]) <= 0.05)
    assert res.seconds > 0
    assert res.solver_seconds > 0 if strategy == "smt" else res.method == "falsify"


def test_always_right_counterexample_leans_the_other_way():
    forest = constant_forest(4, 2, 1)
    res = verify_cartpole(forest, horizon=8, max_angle_deg=10)
    A, B = cartpole_linearization()
    check_counterexample(res, forest, A, B, THETA_C, np.array([RAD10, RAD10]))
    assert res.counterexample[res.violation_step, 2] < -RAD10


def test_balancer_verified_and_no_simulated_violation():
    forest = one_cut_controller()
    res = verify_cartpole(forest, horizon=8, max_angle_deg=10)
    assert res.verified and res.status == "verified" and res.counterexample is None
    A, B = cartpole_linearization()
    starts = sample_box(np.random.default_rng(0), np.full(4, -0.05), np.full(4, 0.05), 3000)
    assert simulated_violation(forest, A, B, THETA_C, np.array([RAD10, RAD10]), starts, 8) is None


def test_balancer_fails_a_tighter_bound_and_the_counterexample_is_real():
    forest = one_cut_controller()
    rad = np.radians(2.9)  # the box already reaches 2.86 degrees; one step of drift crosses 2.9
    res = verify_cartpole(forest, horizon=8, max_angle_deg=2.9)
    A, B = cartpole_linearization()
    check_counterexample(res, forest, A, B, THETA_C, np.array([rad, rad]))


def test_wrong_sign_controller_fails():
    forest = one_cut_controller(w=(-1.0, -0.3))  # pushes the way the pole falls
    res = verify_cartpole(forest, horizon=8)
    A, B = cartpole_linearization()
    check_counterexample(res, forest, A, B, THETA_C, np.array([RAD10, RAD10]))


def random_case(seed):
    """A random oblique two-tree forest on a random contracting rotation of the plane."""
    rng = np.random.default_rng(seed)
    scale = np.array([2.0, 2.0])
    forest = concat([random_tree(rng, 2, 2, 2, "advantage", a, scale) for a in range(2)], 2, 2, scale)
    theta = rng.uniform(-0.3, 0.3)
    A = 0.95 * np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    B = rng.normal(0, 0.1, (2, 2))
    box = (np.array([-0.3, -0.3]), np.array([0.3, 0.3]))
    C = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]])
    dd = np.full(3, 0.65)
    return rng, forest, A, B, box, C, dd


@pytest.mark.parametrize("strategy", ["smt", "auto", "reach"])
@pytest.mark.parametrize("seed", range(6))
def test_random_forests_agree_with_brute_force(seed, strategy):
    """Random oblique forests on random 2-D plants: every strategy's verdict agrees with dense simulation."""
    agrees_with_simulation(random_case(seed), strategy, horizon=4)


def agrees_with_simulation(case, strategy, horizon):
    """``verify_linear``'s verdict on ``case`` agrees with dense simulation through forest.act, and every
    counterexample replays in float64 (only "reach" may stop short of a decision: it has no Z3)."""
    rng, forest, A, B, (lo, hi), C, dd = case
    res = verify_linear(forest, A, B, init_low=lo, init_high=hi, safe_C=C, safe_d=dd, horizon=horizon,
                        strategy=strategy, n_samples=0 if strategy == "reach" else 2000)
    if res.status == "unknown":
        assert strategy == "reach"
        return
    found = simulated_violation(forest, A, B, C, dd, sample_box(rng, lo, hi, 4000), horizon)
    if res.verified:
        assert found is None
    else:
        check_counterexample(res, forest, A, B, C, dd)


def test_brute_force_cases_cover_every_verdict_kind():
    """The random cases above are not all one verdict, else they would not test much."""
    kinds = set()
    for seed in range(6):
        _, forest, A, B, (lo, hi), C, dd = random_case(seed)
        res = verify_linear(forest, A, B, init_low=lo, init_high=hi, safe_C=C, safe_d=dd, horizon=4, strategy="smt")
        kinds.add((res.status, res.method))
    assert {("verified", "smt"), ("verified", "interval"), ("counterexample", "smt")} <= kinds


def derived_case(seed):
    """A random two-tree forest whose cuts range over a 3-D state and two derived features of it, on a random
    contracting 3-D plant."""
    rng = np.random.default_rng(500 + seed)
    d, k, m = 3, 2, 2
    D = rng.normal(0, 0.7, (k, d))
    scale = np.full(d + k, 2.0)
    forest = concat([random_tree(rng, d + k, m, 2, "advantage", a, scale) for a in range(m)], d, m, scale,
                    directions=D)
    R, _ = np.linalg.qr(rng.normal(size=(d, d)))
    A = 0.9 * R
    B = rng.normal(0, 0.15, (d, m))
    box = (np.full(d, -0.3), np.full(d, 0.3))
    C = np.vstack([np.eye(d), -np.eye(d)[:1]])
    dd = np.full(4, 0.5)
    return rng, forest, A, B, box, C, dd


@pytest.mark.parametrize("strategy", ["smt", "auto", "reach"])
@pytest.mark.parametrize("seed", range(4))
def test_derived_feature_forests_agree_with_brute_force(seed, strategy):
    """Cuts on derived features (linear forms of the raw state): every strategy's verdict agrees with dense
    simulation through forest.act, and every counterexample replays in float64."""
    case = derived_case(seed)
    forest = case[1]
    assert np.any(forest.f1[forest.left >= 0] >= 3)  # some cut reads a derived feature
    agrees_with_simulation(case, strategy, horizon=3)


def test_derived_feature_cases_cover_both_verdicts():
    kinds = set()
    for seed in range(4):
        _, forest, A, B, (lo, hi), C, dd = derived_case(seed)
        res = verify_linear(forest, A, B, init_low=lo, init_high=hi, safe_C=C, safe_d=dd, horizon=3, strategy="smt")
        kinds.add(res.status)
    assert kinds == {"verified", "counterexample"}


@pytest.mark.parametrize("seed", range(3))
def test_three_actions_many_trees_real_encoding(seed):
    """Three actions, four varying trees (so the Real If-chain encoding of the argmax runs) and a bias."""
    rng = np.random.default_rng(100 + seed)
    d, m, horizon = 2, 3, 3
    scale = np.array([2.0, 2.0])
    trees = [random_tree(rng, d, m, 2, "shared", -1, scale) for _ in range(3)]
    trees.append(random_tree(rng, d, m, 1, "advantage", 1, scale))
    forest = concat(trees, d, m, scale, bias=np.array([0.1, -0.2, 0.0]))
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = rng.normal(0, 0.2, (d, m))
    lo, hi = np.array([-0.2, -0.2]), np.array([0.2, 0.2])
    C = np.array([[1.0, 1.0], [-1.0, 0.0]])
    dd = np.array([0.6, 0.6])
    res = verify_linear(forest, A, B, init_low=lo, init_high=hi, safe_C=C, safe_d=dd, horizon=horizon)
    found = simulated_violation(forest, A, B, C, dd, sample_box(rng, lo, hi, 3000), horizon)
    if res.verified:
        assert found is None
    else:
        check_counterexample(res, forest, A, B, C, dd)


def action_probe(forest, lo, hi, action):
    """verify_linear as an oracle for "does the policy take ``action`` somewhere in the box?".

    With A = 0 and B[:, a] = 10 v_a for distinct directions v_a (+e_0, +e_1, -e_0, -e_1), s_1 = 10 v_{a_0},
    so the property v_action . s <= 5 (which every s_0 in a box inside [-1, 1]^2 satisfies) fails
    exactly where the greedy action is ``action``.
    """
    d, m = forest.n_features, forest.n_actions
    dirs = np.vstack([np.eye(d), -np.eye(d)])[:m]  # in 2-D: +e_0, +e_1, -e_0, -e_1
    B = 10.0 * dirs.T
    return verify_linear(forest, np.zeros((d, d)), B, init_low=lo, init_high=hi, safe_C=dirs[action][None, :],
                         safe_d=[5.0], horizon=1, strategy="smt")


@pytest.mark.parametrize("case", ["two-trees", "one-tree", "three-actions", "derived"])
def test_encoding_reproduces_act_on_small_boxes(case):
    """On many small boxes the solver finds the action iff dense sampling of forest.act does (the
    sampled states are a subset, so 'sampled but not found' is a bug; 'found' is replayed). Leaf values
    are small so that many reachable leaf combinations are near ties, where an off-by-a-little
    threshold in the argmax encoding would show."""
    rng = np.random.default_rng(7)
    scale = np.array([2.0, 2.0])
    if case == "two-trees":  # order encoding of Q_0 >= Q_1 over two varying trees
        forest = concat([random_tree(rng, 2, 2, 3, "advantage", a, scale, 0.05) for a in range(2)], 2, 2, scale)
    elif case == "one-tree":  # the argmax read off one shared tree's leaves
        forest = concat([random_tree(rng, 2, 2, 3, "shared", -1, scale, 0.05)], 2, 2, scale, bias=np.array([0.01, 0.0]))
    elif case == "three-actions":  # three actions, three varying trees: Real If-chain sums
        trees = [random_tree(rng, 2, 3, 2, "shared", -1, scale, 0.05) for _ in range(3)]
        forest = concat(trees, 2, 3, scale, bias=np.array([0.0, 0.02, -0.01]))
    else:  # cuts over a 3-D state and two derived features of it
        scale = np.full(5, 2.0)
        trees = [random_tree(rng, 5, 3, 3, "shared", -1, scale, 0.05) for _ in range(2)]
        forest = concat(trees, 3, 3, scale, bias=np.array([0.0, 0.01, -0.01]), directions=rng.normal(0, 0.7, (2, 3)))
    d = forest.n_features
    n_found = n_missing = 0
    for _ in range(60):
        centre = rng.uniform(-0.8, 0.8, d)
        half = np.exp(rng.uniform(np.log(0.02), np.log(0.5), d))
        lo, hi = centre - half, centre + half
        acts = forest.act(sample_box(rng, lo, hi, 400))
        for action in range(forest.n_actions):
            res = action_probe(forest, lo, hi, action)
            if res.verified:
                assert not np.any(acts == action)
                n_missing += 1
            else:
                assert res.status == "counterexample" and res.violation_step == 1 and res.actions[0] == action
                assert forest.act(res.counterexample[0]) == action
                n_found += 1
    assert n_found >= 5 and n_missing >= 5


def test_ties_go_to_the_lowest_action():
    """Two actions with equal Q everywhere: the policy is action 0, and the encoding must say so."""
    forest = FlatForest(
        n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0], f2=[0, 0, 0],
        w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1.0, 1.0], [2.0, 2.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1],
    )
    A, B = [[1.0]], [[-0.1, 0.1]]
    # Action 0 (the tie winner) drives s down: s >= -0.25 fails after 3 steps from s0 = 0.05 ... 0.1.
    res = verify_linear(forest, A, B, init_low=[0.0], init_high=[0.1], safe_C=[[-1.0]], safe_d=[0.25], horizon=3)
    check_counterexample(res, forest, np.array(A), np.array(B), np.array([[-1.0]]), np.array([0.25]))
    assert (res.actions == 0).all()
    # ... while s <= 0.15 is never violated, because action 1 never happens.
    res = verify_linear(forest, A, B, init_low=[0.0], init_high=[0.1], safe_C=[[1.0]], safe_d=[0.15], horizon=3)
    assert res.verified


def test_interval_pass_proves_easy_properties_without_the_solver():
    forest = one_cut_controller()
    res = verify_cartpole(forest, horizon=2, max_angle_deg=20, strategy="smt")
    assert res.verified and res.method == "interval" and res.solver_seconds == 0.0


def test_horizon_zero_checks_only_the_box():
    forest = constant_forest(4, 2, 0)
    assert verify_cartpole(forest, horizon=0, max_angle_deg=10).verified
    res = verify_cartpole(forest, horizon=0, max_angle_deg=2.0)
    assert res.status == "counterexample" and res.violation_step == 0


@pytest.mark.parametrize("strategy", ["smt", "auto"])
def test_boundary_counterexample_that_float64_cannot_reproduce(strategy):
    """Exactly on a cut the exact and the float64 policy differ; the result says so."""
    # 0.1 * 3 is 0.3000000000000000166... exactly but rounds to 0.30000000000000004 (= b) in float64,
    # so at s = 3 the exact policy goes left (action 1) and float64 goes right (action 0).
    b = 0.1 * 3
    forest = FlatForest(
        n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0], f2=[0, 0, 0],
        w1=[0.1, 0, 0], w2=[0.0, 0, 0], b=[b, 0, 0], value=[[0, 0], [0.0, 1.0], [1.0, 0.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[0.0], scale=[4.0], tree_kind=("shared",), tree_action=[-1],
    )
    assert forest.act([3.0]) == 0
    res = verify_linear(forest, [[1.0]], [[0.0, 1.0]], init_low=[3.0], init_high=[3.0], safe_C=[[1.0]],
                        safe_d=[3.5], horizon=1, strategy=strategy)
    assert res.status == "counterexample" and not res.verified
    assert res.margin == float("inf") and "exact arithmetic only" in res.reason
    assert res.actions.tolist() == [1]


@pytest.mark.parametrize("strategy", ["smt", "auto"])
def test_boundary_counterexample_of_a_derived_feature(strategy):
    """The kernel rounds a derived feature before the cut: z = 0.1 * 1 + 0.2 * 1 is 0.3000000000000000166...
    exactly but 0.30000000000000004 (= b) in float64, so at s = (1, 1) the exact policy goes left (action 1)
    and float64 right (action 0). The verifier reads z exactly and says the counterexample is exact-only."""
    b = 0.1 + 0.2
    forest = FlatForest(
        n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[2, 0, 0], f2=[2, 0, 0],
        w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[b, 0, 0], value=[[0, 0], [0.0, 1.0], [1.0, 0.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[0.0, 0.0, 0.0], scale=[4.0, 4.0, 4.0], tree_kind=("shared",),
        tree_action=[-1], directions=[[0.1, 0.2]],
    )
    assert forest.act([1.0, 1.0]) == 0 and forest.act([1.0, 1.0 - 1e-15]) == 1
    A, B = np.eye(2), [[0.0, 1.0], [0.0, 0.0]]  # action 1 moves x0 by +1
    res = verify_linear(forest, A, B, init_low=[1.0, 1.0], init_high=[1.0, 1.0], safe_C=[[1.0, 0.0]],
                        safe_d=[1.5], horizon=1, strategy=strategy)
    assert res.status == "counterexample" and res.margin == float("inf") and "exact arithmetic only" in res.reason
    assert res.actions.tolist() == [1]
    # a box around it: the float64 policy takes action 1 just below the boundary, a real counterexample
    res = verify_linear(forest, A, B, init_low=[0.9, 0.9], init_high=[1.0, 1.0], safe_C=[[1.0, 0.0]],
                        safe_d=[1.5], horizon=1, strategy=strategy)
    check_counterexample(res, forest, A, np.array(B), np.array([[1.0, 0.0]]), np.array([1.5]))


def test_accepts_a_forest_object_with_flat():
    class Wrapper:
        def __init__(self, flat):
            self._flat = flat

        def flat(self):
            return self._flat

    res = verify_cartpole(Wrapper(constant_forest(4, 2, 0)), horizon=8)
    assert res.status == "counterexample"


def test_real_forest_verdict_matches_simulation():
    from qbsp_rl.model.forest import QBSPForest

    rng = np.random.default_rng(0)
    X = rng.uniform(-0.3, 0.3, (600, 4))
    pref = X[:, 2] + 0.3 * X[:, 3]  # a balancing teacher: push right when the pole leans / falls right
    Q = np.stack([-pref, pref], axis=1)
    forest = QBSPForest(2, max_leaves=8, n_particles=4, n_stages=3, window=600, seed=0).partial_fit(X, Q)
    res = verify_cartpole(forest, horizon=6, max_angle_deg=10)
    A, B = cartpole_linearization()
    found = simulated_violation(forest, A, B, THETA_C, np.array([RAD10, RAD10]),
                                sample_box(rng, np.full(4, -0.05), np.full(4, 0.05), 1000), 6)
    if res.verified:
        assert found is None
    else:
        check_counterexample(res, forest, A, B, THETA_C, np.array([RAD10, RAD10]))


# ------------------------------------------------------------------------------------------ input errors
def test_bad_inputs_raise_clear_errors():
    forest = constant_forest(4, 2, 0)
    A, B = cartpole_linearization()
    kw = dict(init_low=-0.05, init_high=0.05, safe_C=THETA_C, safe_d=[RAD10, RAD10], horizon=3)
    with pytest.raises(ValueError, match=r"'A' must have shape \(4, 4\)"):
        verify_linear(forest, A[:3], B, **kw)
    with pytest.raises(ValueError, match=r"'B' must have shape \(4, 2\)"):
        verify_linear(forest, A, B[:, :1], **kw)
    with pytest.raises(ValueError, match="'init_low' must be <= 'init_high'"):
        verify_linear(forest, A, B, **{**kw, "init_low": 0.1})
    with pytest.raises(ValueError, match="'horizon' must be an int >= 0"):
        verify_linear(forest, A, B, **{**kw, "horizon": -1})
    with pytest.raises(ValueError, match="must be finite"):
        verify_linear(forest, A, B, **{**kw, "safe_d": [np.inf, 1.0]})
    with pytest.raises(ValueError, match="'timeout' must be None or a number"):
        verify_linear(forest, A, B, **kw, timeout=0)
    with pytest.raises(TypeError, match="Expected a QBSPForest or a FlatForest"):
        verify_linear("forest", A, B, **kw)
    with pytest.raises(ValueError, match="4 features and 2 actions"):
        verify_cartpole(constant_forest(3, 2, 0))
    with pytest.raises(ValueError, match="'max_angle_deg' must be a number"):
        verify_cartpole(forest, max_angle_deg=-1)


# ------------------------------------------------------------------------------------------ CLI
def test_cli_verify_exit_codes(tmp_path, capsys):
    from qbsp_rl.cli import main
    from qbsp_rl.explain.export import to_json

    bad, good = tmp_path / "left.json", tmp_path / "balancer.json"
    to_json(constant_forest(4, 2, 0), bad)
    to_json(one_cut_controller(), good)
    assert main(["verify", str(good), "--env", "CartPole-v1", "--horizon", "8", "--max-angle-deg", "10"]) == 0
    assert "result: verified" in capsys.readouterr().out
    assert main(["verify", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "result: counterexample" in out and "<- violation" in out and out.count("  t=") == 9
    assert main(["verify", str(good), "--env", "MountainCar-v0"]) == 2
    assert "no bundled linearisation" in capsys.readouterr().err
