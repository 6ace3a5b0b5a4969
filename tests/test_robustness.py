"""Robustness certificates against brute-force sampling of the ball, flips replayed, the PGD attack."""
import numpy as np
import pytest

from qbsp_rl.model.flat import FlatForest
from qbsp_rl.verify import certify_ball, pgd_attack, robustness


def random_forest(seed, d=2, m=2, depth=3, n_trees=2, value_scale=1.0, n_dir=0):
    """Complete trees of random oblique cuts; per-action trees when m == n_trees, shared rows otherwise; with
    ``n_dir`` derived features (random directions) the cuts range over the raw and the derived features."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(0, 1, (n_dir, d)) if n_dir else None
    nf = d + n_dir
    parts = {k: [] for k in ("left", "f1", "f2", "w1", "w2", "b", "value")}
    off, kinds, tacts = [0], [], []
    for t in range(n_trees):
        n_int = 2**depth - 1
        n = 2 * n_int + 1
        left = np.full(n, -1)
        left[:n_int] = 2 * np.arange(n_int) + 1 + off[-1]
        f1 = rng.integers(0, nf, n)
        f2 = (f1 + rng.integers(1, nf, n)) % nf
        th = rng.uniform(0, np.pi, n)
        value = np.zeros((n, m))
        leaves = left < 0
        if m == n_trees:
            value[leaves, t] = rng.normal(0, value_scale, leaves.sum())
            kinds.append("advantage")
            tacts.append(t)
        else:
            value[leaves] = rng.normal(0, value_scale, (leaves.sum(), m))
            kinds.append("shared")
            tacts.append(-1)
        for k, v in zip(parts, (left, f1, f2, np.cos(th), np.sin(th), rng.normal(0, 0.3, n), value)):
            parts[k].append(v)
        off.append(off[-1] + n)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    N = off[-1]
    return FlatForest(n_features=d, n_actions=m, tree_offset=off, bias=np.zeros(m), n_samples=np.ones(N),
                      sse=np.zeros(N), lo=np.full(nf, -1.0), scale=np.full(nf, 2.0), tree_kind=tuple(kinds),
                      tree_action=tacts, directions=directions, **cat)


def ball_samples(rng, x, r, n):
    d = x.shape[0]
    corners = np.array(np.meshgrid(*[[-1.0, 1.0]] * d, indexing="ij")).reshape(d, -1).T
    return x + r * np.vstack([corners, rng.uniform(-1, 1, (n, d))])


@pytest.mark.parametrize("seed,m,n_trees,n_dir", [(0, 2, 2, 0), (1, 2, 2, 0), (2, 3, 3, 0), (3, 3, 2, 0),
                                                  (4, 2, 2, 1), (5, 3, 3, 2)])
def test_verdicts_agree_with_brute_force(seed, m, n_trees, n_dir):
    """A certified ball has no flipping sample among 1e5; every flip replays and lies in the ball (also with
    cuts on derived features)."""
    forest = random_forest(seed, m=m, n_trees=n_trees, n_dir=n_dir)
    rng = np.random.default_rng(seed)
    X = rng.uniform(-0.8, 0.8, (10, 2))
    eps = 0.2
    res = robustness(forest, X, eps, rtol=1e-2)
    assert 0 < res.certified.sum() < len(X)  # both verdicts occur, else the test says little
    for i, x in enumerate(X):
        a0 = forest.act(x)
        assert res.actions[i] == a0
        if res.certified[i]:
            assert np.all(forest.act(ball_samples(rng, x, eps, 100_000)) == a0)
            assert np.isnan(res.flips[i]).all() and res.flip_actions[i] == -1
        else:
            f = res.flips[i]
            assert np.max(np.abs(f - x)) <= eps and forest.act(f) == res.flip_actions[i] != a0
        # The radius interval: constant on the inner ball (sampled), a flip found at the outer one.
        lo, hi = res.radius[i], res.radius_upper[i]
        assert lo <= hi and hi - lo <= 1e-2 * hi
        assert np.all(forest.act(ball_samples(rng, x, lo, 20_000)) == a0)
        assert (lo >= eps) == bool(res.certified[i]) or np.isclose(lo, eps, rtol=1e-2)


def test_radius_of_a_single_cut_is_the_distance_to_it():
    """One cut x0 + x1 < 0.2: the L-inf distance from x to the line is |x0 + x1 - 0.2| / 2."""
    forest = FlatForest(
        n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0], f2=[1, 0, 0],
        w1=[1.0, 0, 0], w2=[1.0, 0, 0], b=[0.2, 0, 0], value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[-1.0, -1.0], scale=[2.0, 2.0], tree_kind=("shared",),
        tree_action=[-1],
    )
    X = np.array([[0.0, 0.0], [0.5, 0.3], [-0.4, 0.1], [0.1, 0.15]])
    res = robustness(forest, X, 0.05, rtol=1e-4)
    true = np.abs(X.sum(axis=1) - 0.2) / 2
    np.testing.assert_allclose(res.radius, true, rtol=2e-4)
    assert res.certified.tolist() == (true > 0.05).tolist()


def test_exact_ties_go_to_z3_and_are_certified():
    """Equal Q-values everywhere: the action is always 0 (lowest index); only exact arithmetic sees that."""
    forest = FlatForest(
        n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0], f2=[0, 0, 0],
        w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1.0, 1.0], [2.0, 2.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1],
    )
    pytest.importorskip("z3")
    res = robustness(forest, [[0.01]], 0.5, radius=False)
    assert res.certified.tolist() == [True] and res.n_smt >= 1


def test_certify_ball_and_errors():
    forest = random_forest(5)
    x = np.array([0.1, -0.2])
    ok, flip = certify_ball(forest, x, 2.0)  # a ball this large holds every leaf
    assert not ok and forest.act(flip) != forest.act(x)
    assert certify_ball(forest, x, 0.0) == (True, None)
    with pytest.raises(ValueError, match="'norm' must be one of 'inf'"):
        robustness(forest, [x], 0.1, norm="2")
    with pytest.raises(ValueError, match="'eps' must be a finite number >= 0"):
        robustness(forest, [x], -1.0)
    with pytest.raises(ValueError, match=r"'states' must have shape \(n, 2\)"):
        robustness(forest, np.zeros((3, 3)), 0.1)


def test_pgd_attack_finds_the_known_flip_and_replays():
    torch = pytest.importorskip("torch")
    net = torch.nn.Sequential(torch.nn.Linear(2, 2))
    with torch.no_grad():
        net[0].weight.copy_(torch.tensor([[-1.0, 0.0], [1.0, 0.0]]))
        net[0].bias.zero_()
    # Q = (-x0, x0): the action flips at x0 = 0, so a flip exists iff eps > |x0|.
    X = np.array([[-0.3, 0.0], [-0.05, 0.1], [0.2, 0.0]])
    res = pgd_attack(net, X, 0.1)
    assert res.success.tolist() == [False, True, False]
    adv = res.adversarial[1]
    assert np.max(np.abs(adv - X[1])) <= 0.1 + 1e-6 and adv[0] > 0
    with pytest.raises(TypeError, match="needs a differentiable teacher"):
        pgd_attack(lambda x: x, X, 0.1)


@pytest.mark.slow
def test_cli_robustness(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("gymnasium")
    from qbsp_rl.cli import main
    from qbsp_rl.explain.export import to_json

    forest = FlatForest(  # push right iff theta + 0.3 theta_dot >= 0
        n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[2, 0, 0], f2=[3, 0, 0],
        w1=[1.0, 0, 0], w2=[0.3, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1.0, 0.0], [0.0, 1.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.full(4, -0.2), scale=np.full(4, 0.4), tree_kind=("shared",),
        tree_action=[-1],
    )
    path = tmp_path / "balancer.json"
    to_json(forest, path)
    assert main(["verify", str(path), "--robustness", "--states", "10", "--eps", "0.001,0.01", "--no-attack"]) == 0
    out = capsys.readouterr().out
    assert "certified radius mean" in out and "teacher PGD success" in out and out.count("0.0") >= 2
    assert main(["verify", str(path), "--robustness", "--eps", "-1"]) == 2
    assert "--eps must list radii > 0" in capsys.readouterr().err
