"""The frozen flat view: packed kernels against a plain-Python oracle, validation, and forest variants."""
import numpy as np
import pytest

from qbsp_rl import FlatForest, QBSPForest

SMALL = dict(max_leaves=10, n_particles=4, n_stages=3, window=500)


def _oracle_predict(flat, X):
    out = np.tile(flat.bias, (len(X), 1))
    for t in range(flat.n_trees):
        for i, x in enumerate(X):
            k = int(flat.tree_offset[t])
            while flat.left[k] >= 0:
                go_right = flat.w1[k] * x[flat.f1[k]] + flat.w2[k] * x[flat.f2[k]] >= flat.b[k]
                k = int(flat.left[k]) + int(go_right)
            out[i] += flat.value[k]
    return out


def _toy(n, d=3, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    Q = np.stack([X[:, 0] - X[:, -1], X[:, -1] * 0.5, np.sin(X[:, 0])], axis=1)
    return X, Q


@pytest.mark.parametrize("kw", [dict(target="advantage"), dict(target="shared", trees_per_action=2),
                                dict(target="q", trees_per_action=2)])
def test_kernels_match_python_oracle(kw):
    X, Q = _toy(800)
    f = QBSPForest(3, seed=3, **SMALL, **kw).partial_fit(X[:400], Q[:400]).partial_fit(X[400:], Q[400:])
    flat = f.flat()
    Xt, _ = _toy(300, seed=1)
    ref = _oracle_predict(flat, Xt)
    np.testing.assert_allclose(f.predict(Xt), ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(flat.predict(Xt, n_jobs=2), ref, rtol=0, atol=1e-12)
    assert [f.act(x) for x in Xt] == list(np.argmax(ref, axis=1))
    expected_trees = {"advantage": 1 + 3, "shared": 2 + 2, "q": 6}[kw["target"]]
    assert flat.n_trees == expected_trees
    leaves = flat.apply(Xt)
    assert leaves.shape == (300, expected_trees)
    for t in range(flat.n_trees):
        rows = flat.tree_nodes(t)
        assert np.all(flat.left[rows][leaves[:, t]] < 0)  # apply lands on leaves


def test_averaging_weights_and_leaf_counts():
    X, Q = _toy(600)
    f = QBSPForest(3, target="q", trees_per_action=2, seed=0, **SMALL).partial_fit(X, Q)
    flat = f.flat()
    assert flat.tree_kind == ("q",) * 6
    assert sorted(flat.tree_action.tolist()) == [0, 0, 1, 1, 2, 2]
    per_tree = flat.n_leaves_per_tree()
    for a in range(3):
        assert f.n_leaves[a] == pytest.approx(per_tree[flat.tree_action == a].mean())
    # each of the M = 2 trees of an action carries half of that action's prediction
    np.testing.assert_allclose(f.predict(X).mean(axis=0), Q.mean(axis=0), atol=0.25)


def test_one_feature_states():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, size=(500, 1))
    Q = np.hstack([X, -X])
    f = QBSPForest(2, seed=0, **SMALL).partial_fit(X, Q)
    assert np.mean(f.act(X) == (X[:, 0] < 0).astype(int)) > 0.95


def test_flat_forest_validation():
    ok = dict(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0], f2=[1, 0, 0],
              w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1, 0], [0, 1]], bias=[0, 0],
              n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[0, 0], scale=[1, 1], tree_kind=("q",), tree_action=[-1])
    flat = FlatForest(**ok)
    assert flat.act(np.array([-1.0, 0.0])) == 0 and flat.act(np.array([1.0, 0.0])) == 1
    with pytest.raises(ValueError, match=r"value must have shape \(3, 2\)"):
        FlatForest(**{**ok, "value": [[0, 0]]})
    with pytest.raises(ValueError, match="f1 must index features"):
        FlatForest(**{**ok, "f1": [5, 0, 0]})
    with pytest.raises(ValueError, match="points past the last node"):
        FlatForest(**{**ok, "left": [2, -1, -1]})
    with pytest.raises(ValueError, match="not a tree"):
        FlatForest(**{**ok, "left": [1, 1, -1]})
    with pytest.raises(ValueError, match=r"states of shape \(n, 2\)"):
        flat.predict(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="finite"):
        flat.act(np.array([np.nan, 0.0]))


def test_flat_view_reads_like_the_forest():
    """FlatForest offers the read-only policy interface of QBSPForest (n_leaves, n_features_in_, flat)."""
    from qbsp_rl import QBSPForest

    rng = np.random.default_rng(3)
    X = rng.uniform(-1, 1, (300, 3))
    Q = np.stack([X[:, 0], -X[:, 1], X[:, 2] * X[:, 0]], axis=1)
    for target in ("q", "advantage", "shared"):
        f = QBSPForest(3, target=target, max_leaves=8, n_particles=3, n_stages=3, seed=1).partial_fit(X, Q)
        flat = f.flat()
        np.testing.assert_array_equal(flat.n_leaves, f.n_leaves)
        assert flat.n_leaves_total == f.n_leaves_total
        assert flat.n_features_in_ == 3
        assert flat.flat() is flat
        np.testing.assert_array_equal(flat.act(X), f.act(X))
