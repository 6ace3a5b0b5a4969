"""Feature influence: pairwise-cut GI, permutation MDA, Integrated Gradients, ranks and the table."""
import numpy as np
import pytest

from qbsp_rl.model.flat import FlatForest
from qbsp_rl.explain.importance import (
    feature_influence,
    gini_importance,
    ig_importance,
    importance_ranks,
    integrated_gradients,
    permutation_importance,
    relative_importance,
    spearman,
)

torch = pytest.importorskip("torch")
pytest.importorskip("captum")


# ------------------------------------------------------------------------------------------ helpers
def one_cut(f1, f2, w1, w2, *, sse=(10.0, 3.0, 1.0), scale=(1.0, 1.0, 1.0), kind="shared", rows=None):
    rows = [[0, 0], [1.0, 0.0], [0.0, 1.0]] if rows is None else rows
    d = len(scale)
    return dict(left=[1, -1, -1], f1=[f1, 0, 0], f2=[f2, 0, 0], w1=[w1, 0, 0], w2=[w2, 0, 0], b=[0.0, 0, 0],
                value=rows, n_samples=[10, 5, 5], sse=list(sse), kind=kind, d=d, scale=scale)


def forest_of(*trees):
    off, cols = [0], {k: [] for k in ("left", "f1", "f2", "w1", "w2", "b", "value", "n_samples", "sse")}
    for t in trees:
        left = np.where(np.array(t["left"]) >= 0, np.array(t["left"]) + off[-1], -1)
        cols["left"].append(left)
        for k in ("f1", "f2", "w1", "w2", "b", "value", "n_samples", "sse"):
            cols[k].append(np.asarray(t[k], dtype=float))
        off.append(off[-1] + len(left))
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    d = trees[0]["d"]
    return FlatForest(n_features=d, n_actions=2, tree_offset=off, bias=[0.0, 0.0], lo=np.zeros(d),
                      scale=np.asarray(trees[0]["scale"], dtype=float), tree_kind=tuple(t["kind"] for t in trees),
                      tree_action=[-1] * len(trees), **cat)


class Linear(torch.nn.Module):
    """An exact linear teacher: Q = X W^T + c."""

    def __init__(self, W, c=None):
        super().__init__()
        self.lin = torch.nn.Linear(W.shape[1], W.shape[0])
        with torch.no_grad():
            self.lin.weight.copy_(torch.as_tensor(W, dtype=torch.float32))
            self.lin.bias.copy_(torch.as_tensor(np.zeros(W.shape[0]) if c is None else c, dtype=torch.float32))

    def forward(self, x):
        return self.lin(x)


# ------------------------------------------------------------------------------------------ utilities
def test_spearman_matches_scipy_with_ties():
    stats = pytest.importorskip("scipy.stats")
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.integers(0, 4, 7).astype(float)
        b = rng.normal(size=7)
        if np.ptp(a) == 0:
            continue
        assert spearman(a, b) == pytest.approx(stats.spearmanr(a, b).statistic, abs=1e-12)
    assert np.isnan(spearman([1.0, 1.0, 1.0], [1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="same length"):
        spearman([1.0, 2.0], [1.0, 2.0, 3.0])


def test_relative_importance_and_ranks():
    r = relative_importance([2.0, -1.0, 6.0, 0.0])
    assert r.tolist() == [0.25, 0.0, 0.75, 0.0] and r.sum() == 1.0
    assert relative_importance([0.0, -1.0]).tolist() == [0.0, 0.0]
    assert importance_ranks([0.1, 0.4, 0.4, 0.05]).tolist() == [3, 1, 1, 4]
    with pytest.raises(ValueError, match="1-D vector"):
        relative_importance(np.ones((2, 2)))


# ------------------------------------------------------------------------------------------ GI
def test_gini_shares_each_gain_by_the_scaled_cut_direction():
    # gain = 10 - 3 - 1 = 6; scaled coefficients |1 * 2| and |1 * 0.5| -> shares 0.8 / 0.2
    flat = forest_of(one_cut(0, 2, 1.0, 1.0, scale=(2.0, 1.0, 0.5)))
    raw = gini_importance(flat, normalize=False)
    np.testing.assert_allclose(raw, [6 * 0.8, 0.0, 6 * 0.2])
    np.testing.assert_allclose(gini_importance(flat), [0.8, 0.0, 0.2])
    # units do not matter: rescaling feature 0 by 10 (w1 / 10, scale * 10) credits the same
    flat10 = forest_of(one_cut(0, 2, 0.1, 1.0, scale=(20.0, 1.0, 0.5)))
    np.testing.assert_allclose(gini_importance(flat10), [0.8, 0.0, 0.2])


def test_gini_sums_trees_and_skips_value_trees_on_request():
    policy = one_cut(0, 1, 1.0, 0.0, sse=(5.0, 1.0, 1.0))  # gain 3 to feature 0
    value = one_cut(1, 2, 0.0, -2.0, sse=(20.0, 4.0, 4.0), kind="value", rows=[[0, 0], [1.0, 1.0], [3.0, 3.0]])
    flat = forest_of(policy, value)  # value tree: gain 12 to feature 2
    np.testing.assert_allclose(gini_importance(flat, normalize=False), [3.0, 0.0, 12.0])
    np.testing.assert_allclose(gini_importance(flat, trees="policy"), [1.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="'trees' parameter of gini_importance must be one of \\('all', 'policy'\\)"):
        gini_importance(flat, trees="value")


def test_gini_clips_negative_gains_and_handles_one_feature_cuts():
    flat = forest_of(one_cut(1, 1, 0.5, 0.5, sse=(1.0, 2.0, 2.0)), one_cut(1, 1, 0.5, 0.5, sse=(4.0, 1.0, 1.0)))
    np.testing.assert_allclose(gini_importance(flat, normalize=False), [0.0, 2.0, 0.0])


def derived_forest(scale=(1.0, 2.0, 4.0, 0.5)):
    """Three raw features and one derived, z = x0 - 0.5 x1 + 0.25 x2: a root cutting on z alone (gain 7), a
    second level on (x1, z) (gain 2), and a tree on raw features (gain 3)."""
    left = [1, 3, -1, -1, -1, 6, -1, -1]
    f1 = [3, 1, 0, 0, 0, 0, 0, 0]
    f2 = [3, 3, 0, 0, 0, 2, 0, 0]
    w1 = [2.0, 1.0, 0, 0, 0, 1.0, 0, 0]
    w2 = [0.0, 1.0, 0, 0, 0, 0.25, 0, 0]
    sse = [10.0, 2.0, 1.0, 0.0, 0.0, 5.0, 1.0, 1.0]
    value = np.zeros((8, 2))
    value[[2, 3, 4]] = [[1.0, 0.0], [0.0, 1.0], [0.5, 0.5]]
    value[[6, 7]] = [[0.2, 0.0], [0.0, 0.2]]
    return FlatForest(n_features=3, n_actions=2, tree_offset=[0, 5, 8], left=left, f1=f1, f2=f2, w1=w1, w2=w2,
                      b=np.zeros(8), value=value, bias=[0.0, 0.0], n_samples=np.full(8, 5.0), sse=sse,
                      lo=np.zeros(4), scale=np.asarray(scale), tree_kind=("shared", "shared"), tree_action=[-1, -1],
                      directions=[[1.0, -0.5, 0.25]])


def test_gini_credits_derived_cuts_to_their_raw_features():
    flat = derived_forest()
    raw = gini_importance(flat, normalize=False)
    # root: W = 2 z = [2, -1, 0.5], scaled |W * scale| = [2, 2, 2]: gain 10 - 2 - 1 = 7 shared equally.
    # node 1: W = x1 + z = [1, 0.5, 0.25], scaled [1, 1, 1]: gain 2 - 0 - 0 = 2 shared equally.
    # tree 1: the raw pair rule, |1 * 1| and |0.25 * 4|: gain 3 shared equally by x0 and x2.
    np.testing.assert_allclose(raw, [7 / 3 + 2 / 3 + 1.5, 7 / 3 + 2 / 3, 7 / 3 + 2 / 3 + 1.5])
    assert raw.shape == (3,) and raw.sum() == pytest.approx(7 + 2 + 3)
    # units do not matter: feature 1 in units 10 times larger (D[:, 1] and node 1's w1 on it / 10, scale * 10)
    flat10 = derived_forest(scale=(1.0, 20.0, 4.0, 0.5))
    d10, w10 = flat10.directions.copy(), flat10.w1.copy()
    d10[0, 1] /= 10
    w10[1] /= 10
    flat10 = FlatForest(**{**{f: getattr(flat10, f) for f in flat10.__dataclass_fields__}, "directions": d10,
                           "w1": w10})
    np.testing.assert_allclose(gini_importance(flat10), gini_importance(flat))
    # a derived feature that ignores x1: nothing is credited to x1 by the derived cuts
    d0 = flat.directions.copy()
    d0[0, 1] = 0.0
    flat0 = FlatForest(**{**{f: getattr(flat, f) for f in flat.__dataclass_fields__}, "directions": d0})
    raw0 = gini_importance(flat0, normalize=False)
    assert raw0[1] == pytest.approx(2 * 1 / 2)  # only node 1's own x1 term: [1, 0, 0.25] scaled [1, 0, 1]
    assert raw0.sum() == pytest.approx(12.0)
    np.testing.assert_allclose(gini_importance(flat, trees="policy"), raw / raw.sum())


def test_permutation_importance_of_derived_cuts_sees_their_raw_features():
    """A policy that acts on z = x0 - x2 alone: permuting x0 or x2 matters, permuting x1 does not."""
    flat = FlatForest(n_features=3, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[3, 0, 0], f2=[3, 0, 0],
                      w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1.0, 0.0], [0.0, 1.0]],
                      bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.zeros(4), scale=np.ones(4),
                      tree_kind=("shared",), tree_action=[-1], directions=[[1.0, 0.0, -1.0]])
    X = np.random.default_rng(1).uniform(-1, 1, (400, 3))
    z = X[:, 0] - X[:, 2]
    Q = np.stack([-z, z], axis=1)
    pi = permutation_importance(flat, X, Q, n_repeats=4, seed=0)
    assert pi.baseline_agreement == 1.0
    assert pi.agreement_drop[0] > 0.1 and pi.agreement_drop[2] > 0.1 and pi.agreement_drop[1] == 0.0
    np.testing.assert_allclose(gini_importance(flat), [0.0, 0.0, 0.0])  # sse all zero: no gain
    flat_g = FlatForest(**{**{f: getattr(flat, f) for f in flat.__dataclass_fields__}, "sse": [4.0, 1.0, 1.0]})
    np.testing.assert_allclose(gini_importance(flat_g), [0.5, 0.0, 0.5])


# ------------------------------------------------------------------------------------------ MDA
def test_permutation_importance_sees_only_used_features():
    flat = forest_of(one_cut(0, 1, 1.0, 0.0))  # acts on the sign of x0 only
    X = np.random.default_rng(1).uniform(-1, 1, (400, 3))
    Q = np.stack([-X[:, 0], X[:, 0]], axis=1)
    pi = permutation_importance(flat, X, Q, n_repeats=4, seed=0)
    assert pi.baseline_agreement == 1.0
    assert 0.3 < pi.agreement_drop[0] <= 1.0 and pi.agreement_drop[1] == 0.0 and pi.agreement_drop[2] == 0.0
    assert pi.rmse_increase[0] > 0 and pi.rmse_increase[1] == 0.0 and pi.rmse_increase_std[1] == 0.0
    assert pi.n_repeats == 4
    again = permutation_importance(flat, X, Q, n_repeats=4, seed=0)
    np.testing.assert_array_equal(again.agreement_drop, pi.agreement_drop)
    # a teacher object gives the same labels as its Q array
    via_teacher = permutation_importance(flat, X, Linear(np.array([[-1.0, 0, 0], [1.0, 0, 0]])), n_repeats=4, seed=0)
    np.testing.assert_array_equal(via_teacher.agreement_drop, pi.agreement_drop)


def test_permutation_importance_errors():
    flat = forest_of(one_cut(0, 1, 1.0, 0.0))
    X = np.zeros((10, 3))
    with pytest.raises(ValueError, match=r"Q-values must have shape \(10, 2\)"):
        permutation_importance(flat, X, np.zeros((10, 3)))
    with pytest.raises(ValueError, match="'n_repeats' parameter of permutation_importance must be an int >= 1"):
        permutation_importance(flat, X, np.zeros((10, 2)), n_repeats=0)
    with pytest.raises(ValueError, match=r"Expected states of shape \(n, 3\)"):
        permutation_importance(flat, np.zeros((10, 2)), np.zeros((10, 2)))


# ------------------------------------------------------------------------------------------ IG
def test_ig_of_a_linear_teacher_is_exact():
    W = np.array([[2.0, 0.0, -0.5, 0.0], [-1.0, 0.0, 0.25, 3.0]])
    X = np.random.default_rng(2).uniform(-1, 1, (50, 4))
    teacher = Linear(W, c=np.array([0.1, -0.1]))
    attr, delta = integrated_gradients(teacher, X, baseline="mean", n_steps=20)
    a = np.argmax(X @ W.T + [0.1, -0.1], axis=1)
    np.testing.assert_allclose(attr, (X - X.mean(0)) * W[a], atol=1e-5)
    assert np.abs(delta).max() < 1e-4  # completeness: attributions sum to Q(x, a) - Q(base, a)
    attr0, _ = integrated_gradients(teacher, X, baseline="zeros", n_steps=20)
    np.testing.assert_allclose(attr0, X * W[a], atol=1e-5)
    base = np.array([0.5, 0.0, 0.0, 0.0])
    attrb, _ = integrated_gradients(teacher, X, baseline=base, n_steps=20)
    np.testing.assert_allclose(attrb, (X - base) * W[a], atol=1e-5)
    with pytest.raises(ValueError, match="'baseline' must be 'mean', 'zeros' or an array"):
        integrated_gradients(teacher, X, baseline="median")
    with pytest.raises(TypeError, match="differentiable teacher"):
        integrated_gradients(lambda s: s, X)


def test_ig_ranks_a_trained_mlp_teacher():
    """An MLP fitted to Q that depends on x0 (strongly) and x2 (weakly) only."""
    torch.manual_seed(0)
    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (1024, 4)).astype(np.float32)
    Q = np.stack([np.sin(2 * X[:, 0]) + 0.3 * X[:, 2], -np.sin(2 * X[:, 0]) - 0.3 * X[:, 2]], axis=1)
    net = torch.nn.Sequential(torch.nn.Linear(4, 32), torch.nn.Tanh(), torch.nn.Linear(32, 2))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    xt, qt = torch.as_tensor(X), torch.as_tensor(Q)
    for _ in range(400):
        opt.zero_grad()
        loss = ((net(xt) - qt) ** 2).mean()
        loss.backward()
        opt.step()
    assert loss.item() < 5e-3
    imp = ig_importance(net, X[:300], n_steps=20)
    assert imp.sum() == pytest.approx(1.0)
    assert importance_ranks(imp)[[0, 2]].tolist() == [1, 2]
    assert imp[0] > 0.6 and max(imp[1], imp[3]) < 0.05


def test_ig_through_sb3_and_vecnormalize():
    """An SB3 DQN teacher, with and without VecNormalize, gives the IG of the function of raw states."""
    sb3 = pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from qbsp_rl.online.teachers import SB3Teacher

    model = sb3.DQN("MlpPolicy", "CartPole-v1", device="cpu", seed=0, policy_kwargs={"net_arch": [16]})
    X = np.random.default_rng(4).uniform(-0.2, 0.2, (30, 4))
    direct, _ = integrated_gradients(model.q_net, X, n_steps=16)
    via_model, _ = integrated_gradients(model, X, n_steps=16)
    via_teacher, _ = integrated_gradients(SB3Teacher(model), X, n_steps=16)
    np.testing.assert_allclose(via_model, direct, atol=1e-6)
    np.testing.assert_allclose(via_teacher, direct, atol=1e-6)

    vn = VecNormalize(make_vec_env("CartPole-v1", n_envs=1), norm_reward=False)
    vn.obs_rms.mean = np.array([0.1, -0.2, 0.05, 0.0])
    vn.obs_rms.var = np.array([4.0, 1.0, 0.25, 9.0])
    teacher = SB3Teacher(model, vec_normalize=vn)
    std = np.sqrt(vn.obs_rms.var + vn.epsilon)

    class Composed(torch.nn.Module):
        def forward(self, x):
            z = (x - torch.as_tensor(vn.obs_rms.mean, dtype=torch.float32)) / torch.as_tensor(std, dtype=torch.float32)
            return model.q_net(torch.clamp(z, -vn.clip_obs, vn.clip_obs))

    np.testing.assert_allclose(integrated_gradients(teacher, X, n_steps=16)[0],
                               integrated_gradients(Composed(), X, n_steps=16)[0], atol=1e-6)
    # ... and the teacher's own Q-values agree with what IG differentiates
    with torch.no_grad():
        q = Composed()(torch.as_tensor(X, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(teacher.q_values(X), q, atol=1e-5)


# ------------------------------------------------------------------------------------------ end to end
@pytest.fixture(scope="module")
def synthetic():
    """A linear teacher whose Q depends on x0 (strongly) and x2 (weakly), and a real forest distilled from it."""
    from qbsp_rl.model.forest import QBSPForest

    W = np.array([[1.5, 0.0, 0.8, 0.0], [-1.5, 0.0, -0.8, 0.0]])
    teacher = Linear(W)
    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, (1500, 4))
    Q = X @ W.T
    forest = QBSPForest(2, max_leaves=16, n_particles=6, n_stages=4, window=1500, seed=0).partial_fit(X, Q)
    return teacher, forest, rng.uniform(-1, 1, (800, 4))


def test_ranks_come_out_right_for_forest_and_teacher(synthetic):
    teacher, forest, X = synthetic
    res = feature_influence(forest, teacher, X, feature_names=["a", "b", "c", "e"], n_repeats=3, n_steps=16, seed=0)
    for col in ("GI", "MDA", "MDA-Q", "IG"):
        v = res.columns()[col]
        assert v.sum() == pytest.approx(1.0)
        assert res.ranks[col][0] == 1, (col, v)
        assert set(np.argsort(-v)[:2]) == {0, 2}, (col, v)  # the two features the teacher uses lead
    assert res.ig[1] == 0.0 and res.ig[3] == 0.0  # exactly: the teacher ignores them
    assert res.spearman["GI"] > 0.5 and res.spearman["MDA"] > 0.5
    table = res.to_table(title="T")
    lines = table.splitlines()
    assert lines[0] == "T" and lines[1].split() == ["Feature", "GI", "MDA", "MDA-Q", "IG"]
    assert lines[2].startswith("a ") and "1 (" in lines[2]
    assert lines[6].startswith("Spearman vs IG")
    assert str(res) == res.to_table()


def test_feature_influence_checks_names(synthetic):
    teacher, forest, X = synthetic
    with pytest.raises(ValueError, match="Expected 4 feature names. Got 2"):
        feature_influence(forest, teacher, X, feature_names=["a", "b"])


def test_cli_importance(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    from qbsp_rl.cli import main
    from qbsp_rl.model.forest import QBSPForest

    rng = np.random.default_rng(0)
    X = rng.uniform(-0.2, 0.2, (400, 4))
    pref = X[:, 2] + 0.3 * X[:, 3]
    forest = QBSPForest(2, max_leaves=8, n_particles=4, n_stages=3, window=400, seed=0).partial_fit(
        X, np.stack([-pref, pref], axis=1))
    path = tmp_path / "f.qbsp"
    forest.save(path)
    rc = main(["importance", str(path), "--teacher", "CartPole-v1", "--states", "100", "--n-repeats", "2",
               "--n-steps", "8"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "Feature influence for CartPole-v1" in out and "Pole Angle" in out and "Spearman vs IG" in out
    assert main(["importance", str(path), "--teacher", str(tmp_path / "teacher.zip")]) == 2
    assert "--env is required" in capsys.readouterr().err
