"""The frozen flat view: packed kernels against a plain-Python oracle, validation, and forest variants."""
import numpy as np
import pytest

from qbsp_rl import FlatForest, QBSPForest

SMALL = dict(max_leaves=10, n_particles=4, n_stages=3, window=500)


@pytest.fixture(autouse=True)
def threaded_kernels_on_small_batches(monkeypatch):
    """``n_jobs=2`` reaches the threaded kernels here at any batch size (they start at 8,192 rows)."""
    import qbsp_rl.model.flat as flat_module
    monkeypatch.setattr(flat_module, "_PARALLEL_ROWS", 1)


def _python_cut_x(flat, x):
    """The raw state then its derived features, each summed in feature order (what the kernels compute)."""
    z = []
    for row in flat.directions:
        acc = 0.0
        for j in range(len(x)):
            acc += row[j] * x[j]
        z.append(acc)
    return np.concatenate([np.asarray(x, dtype=np.float64), z])


def _oracle_predict(flat, X):
    out = np.tile(flat.bias, (len(X), 1))
    X = [_python_cut_x(flat, x) for x in X]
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


# ---------------------------------------------------------------------------- prediction kernels (issue 9)
def _python_leaf(flat, t, x):
    """Reference traversal of the public arrays: left child iff w1 x[f1] + w2 x[f2] < b, right = left + 1."""
    k = int(flat.tree_offset[t])
    x = _python_cut_x(flat, x)
    while flat.left[k] >= 0:
        k = int(flat.left[k]) + (0 if flat.w1[k] * x[flat.f1[k]] + flat.w2[k] * x[flat.f2[k]] < flat.b[k] else 1)
    return k


def _python_q(flat, x, trees):
    q = flat.bias.copy()
    for t in trees:
        q += flat.value[_python_leaf(flat, t, x)]
    return q


def _random_forest(n_leaves, n_trees=3, d=4, m=2, seed=0, depth_first=True, ties=False, n_dir=0):
    """A hand-made FlatForest: unbalanced trees (the deepest leaf is split most of the time), dyadic cuts
    so that grid states land exactly on cut lines, and leaf values from a small set (frequent Q ties,
    including ties broken by the last bit; the same bias for every action). Tree 0 is a value tree (a constant row per node)."""
    rng = np.random.default_rng(seed)
    cols = {k: [] for k in ("left", "f1", "f2", "w1", "w2", "b")}
    values, offsets, kinds, actions = [], [0], [], []
    ulp = np.nextafter(0.25, 1.0) - 0.25
    pool = np.array([0.0, 0.25, 0.25 + ulp, 0.5, -0.25, 0.25 - ulp])
    if ties:
        pool = np.array([0.25, 0.25 + ulp, 0.25 - ulp])
    for t in range(n_trees):
        left, depth = [-1], [0]
        while sum(1 for c in left if c < 0) < n_leaves[t]:
            leaves = [k for k, c in enumerate(left) if c < 0]
            k = max(leaves, key=lambda i: depth[i]) if depth_first and rng.random() < 0.8 else rng.choice(leaves)
            left[k] = len(left)
            left += [-1, -1]
            depth += [depth[k] + 1] * 2
        n = len(left)
        cols["left"] += left
        f1 = rng.integers(0, d + n_dir, n)
        f2 = rng.integers(0, d + n_dir, n)
        cols["f1"] += f1.tolist()
        cols["f2"] += f2.tolist()
        cols["w1"] += rng.choice([1.0, -1.0, 0.5, 2.0], n).tolist()
        cols["w2"] += np.where(rng.random(n) < 0.3, 0.0, rng.choice([1.0, -0.5, 0.25], n)).tolist()
        cols["b"] += rng.choice([0.0, 0.25, -0.5, 0.75], n).tolist()
        if t == 0:
            values.append(np.repeat(rng.choice(pool, (n, 1)), m, axis=1) * 3.0)
            kinds.append("value")
            actions.append(-1)
        else:
            v = np.zeros((n, m))
            a = (t - 1) % m
            v[:, a] = rng.choice(pool, n)
            values.append(v)
            kinds.append("advantage")
            actions.append(a)
        offsets.append(offsets[-1] + n)
    glob = np.array(cols["left"])
    for t in range(n_trees):  # local child indices -> concatenated rows
        s = slice(offsets[t], offsets[t + 1])
        glob[s] = np.where(glob[s] >= 0, glob[s] + offsets[t], -1)
    n = offsets[-1]
    directions = rng.choice([0.0, 0.5, -1.0, 0.25], (n_dir, d))  # dyadic: derived features of grid states are exact
    return FlatForest(n_features=d, n_actions=m, tree_offset=offsets, left=glob, f1=cols["f1"], f2=cols["f2"],
                      w1=cols["w1"], w2=cols["w2"], b=cols["b"], value=np.vstack(values),
                      bias=np.full(m, 0.125), n_samples=np.ones(n), sse=np.zeros(n), lo=np.zeros(d + n_dir),
                      scale=np.ones(d + n_dir), tree_kind=tuple(kinds), tree_action=actions, directions=directions)


def _grid_states(n, d, seed):
    rng = np.random.default_rng(seed)
    return rng.integers(-6, 7, (n, d)) * 0.125  # dyadic: w1 x1 + w2 x2 is exact, often exactly b


@pytest.mark.parametrize("n_leaves, m, bitvector, k", [
    ((1, 32, 32), 2, True, 0),        # CartPole-sized, a one-leaf value tree
    ((64, 64, 7, 64), 3, True, 0),    # 64 leaves: the last bit of the mask is a leaf
    ((20, 100, 30), 2, False, 0),     # > 64 leaves: the traversal kernels
    ((1, 48, 40), 2, True, 2),        # cuts on two derived features as well
    ((20, 100, 30), 3, False, 1),
])
def test_kernels_match_a_python_traversal_on_unbalanced_trees(n_leaves, m, bitvector, k):
    flat = _random_forest(n_leaves, n_trees=len(n_leaves), m=m, seed=len(n_leaves) + m, n_dir=k)
    assert flat.n_directions == k
    assert (flat._qs is not None) == bitvector
    depths = flat._tinfo[:, 1]
    assert depths.max() >= 12  # unbalanced and deep
    X = np.vstack([_grid_states(3000, 4, 1), np.random.default_rng(2).normal(size=(1001, 4))])
    Xc = flat.cut_features(X)
    on_a_cut = [flat.w1[j] * x[flat.f1[j]] + flat.w2[j] * x[flat.f2[j]] == flat.b[j]
                for x in Xc[:200] for j in np.flatnonzero(flat.left >= 0)]
    assert np.mean(on_a_cut) > 0.02  # many (state, cut) pairs sit exactly on the line
    ref = np.array([_python_q(flat, x, range(flat.n_trees)) for x in X])
    np.testing.assert_array_equal(flat.predict(X), ref)  # bit for bit, summed in tree order
    np.testing.assert_array_equal(flat.predict(X, n_jobs=2), ref)
    np.testing.assert_array_equal(flat.predict(X[:77]), ref[:77])  # a partial block
    leaves = np.array([[_python_leaf(flat, t, x) - flat.tree_offset[t] for t in range(flat.n_trees)] for x in X])
    np.testing.assert_array_equal(flat.apply(X), leaves)


@pytest.mark.parametrize("n_leaves, k", [((1, 32, 32), 0), ((16, 64, 64), 0), ((8, 90, 70), 0), ((1, 32, 32), 3),
                                         ((8, 90, 70), 1)])
def test_batch_act_is_single_state_act_bit_for_bit_at_near_ties(n_leaves, k):
    flat = _random_forest(n_leaves, seed=sum(n_leaves), ties=True, n_dir=k)
    X = np.vstack([_grid_states(4000, 4, 3), np.random.default_rng(4).normal(size=(500, 4))])
    act_trees = [t for t in range(flat.n_trees) if flat.tree_kind[t] != "value"]
    q = np.array([_python_q(flat, x, act_trees) for x in X])
    want = np.argmax(q, axis=1)
    # the test is about near-ties: many states have Q-values equal or 1 ulp apart
    gap = np.abs(q[:, 0] - q[:, 1])
    assert np.mean(gap == 0) > 0.05 and np.mean((gap > 0) & (gap < 1e-15)) > 0.05
    single = np.array([flat.act(x) for x in X])
    np.testing.assert_array_equal(single, want)
    np.testing.assert_array_equal(flat.act(X), want)
    np.testing.assert_array_equal(flat.act(X, n_jobs=2), want)
    assert [flat.act(list(x)) for x in X[:50]] == want[:50].tolist()  # non-array input
    assert [flat.act(x.astype(np.float32)) for x in X[:50]] == want[:50].tolist()  # grid values are exact in f32
    assert all(isinstance(flat.act(x), int) for x in X[:5])


def test_act_and_predict_on_a_trained_forest_agree_in_every_form():
    X, Q = _toy(900)
    f = QBSPForest(3, seed=2, **SMALL).partial_fit(X[:450], Q[:450]).partial_fit(X[450:], Q[450:])
    flat = f.flat()
    Xt = np.vstack([_toy(700, seed=5)[0], X[:300]])
    single = [f.act(x) for x in Xt]
    assert single == flat.act(Xt).tolist() == f.act(Xt).tolist()
    assert single == [flat.act(np.asfortranarray(Xt)[i]) for i in range(len(Xt))]  # a strided row
    np.testing.assert_array_equal(flat.predict(Xt), _oracle_predict(flat, Xt))
    np.testing.assert_array_equal(flat.predict(Xt, n_jobs=2), flat.predict(Xt))


@pytest.mark.parametrize("n_leaves", [(1, 32, 32), (8, 90, 70)])
def test_non_finite_states_are_refused_in_every_block(n_leaves):
    flat = _random_forest(n_leaves)
    X = _grid_states(300, 4, 0)
    for i, bad in [(0, np.nan), (150, np.inf), (299, -np.inf)]:
        Xb = X.copy()
        Xb[i, 3] = bad
        for call in (lambda: flat.predict(Xb), lambda: flat.predict(Xb, n_jobs=2), lambda: flat.act(Xb),
                     lambda: flat.act(Xb[i]), lambda: flat.predict(Xb[i])):
            with pytest.raises(ValueError, match="finite"):
                call()
    with pytest.raises(ValueError, match=r"states of shape \(n, 4\)"):
        flat.act(np.zeros(5))


def test_states_wider_than_the_one_state_buffer_take_the_batch_path():
    """The one-state buffer packs feature indices in 16 bits; wider states still act and predict exactly."""
    d = 70_000
    flat = FlatForest(n_features=d, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[d - 1, 0, 0],
                      f2=[3, 0, 0], w1=[1.0, 0, 0], w2=[0.5, 0, 0], b=[0.25, 0, 0], value=[[0, 0], [1, 0], [0, 1]],
                      bias=[0, 0], n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.zeros(d), scale=np.ones(d),
                      tree_kind=("q",), tree_action=[-1])
    X = np.zeros((3, d))
    X[:, d - 1] = [0.0, 0.25, 1.0]
    X[:, 3] = [0.0, 0.0, -2.0]
    want = [0, 1, 0]  # 0 < 0.25, 0.25 >= 0.25, 1 - 1 < 0.25
    assert [flat.act(x) for x in X] == want
    assert flat.act(X).tolist() == want
    np.testing.assert_array_equal(flat.predict(X), flat.value[[1, 2, 1]])


def test_in_place_edits_of_value_and_bias_reach_every_kernel_and_copies_keep_working():
    import copy
    import pickle

    for n_leaves in [(1, 32, 32), (8, 90, 70)]:
        flat = _random_forest(n_leaves, seed=7)
        X = _grid_states(500, 4, 8)
        flat.value[flat.tree_offset[1]:] *= -1.0  # what tests of verify do to a frozen view
        flat.bias[1] += 0.0625
        act_trees = [t for t in range(flat.n_trees) if flat.tree_kind[t] != "value"]
        want = np.argmax([_python_q(flat, x, act_trees) for x in X], axis=1)
        np.testing.assert_array_equal(flat.predict(X), [_python_q(flat, x, range(flat.n_trees)) for x in X])
        assert [flat.act(x) for x in X] == flat.act(X).tolist() == want.tolist()
        for other in (copy.deepcopy(flat), pickle.loads(pickle.dumps(flat))):
            np.testing.assert_array_equal(other.predict(X), flat.predict(X))
            other.bias[0] += 10.0
            assert [other.act(x) for x in X[:20]] == other.act(X[:20]).tolist() == [0] * 20
            assert flat.act(X[:20]).tolist() == want[:20].tolist()  # the original is untouched


def test_serial_and_parallel_kernels_cache_apart():
    """numba keys its on-disk cache by function name and bytecode, not by ``parallel=``: twins compiled
    from one function shared one cache entry, and the serial kernel loaded the parallel one's code
    (2-3x slower batch prediction). Each twin must have its own cache files and its own options."""
    from qbsp_rl.model._kernels import predict as pk

    for name in ("qs_predict", "predict", "apply"):
        serial, parallel = getattr(pk, name + "_serial"), getattr(pk, name + "_parallel")
        assert serial.targetoptions.get("parallel", False) is False
        assert parallel.targetoptions.get("parallel") is True
        assert serial._cache._cache_file._index_path != parallel._cache._cache_file._index_path
        assert serial.py_func.__code__.co_code == parallel.py_func.__code__.co_code  # one source


def test_threaded_predictions_from_several_threads_under_the_workqueue_layer(tmp_path):
    """numba's workqueue threading layer (no TBB, no OpenMP) aborts the process when two threads launch a
    parallel kernel at once; batch predictions from a thread pool must still work and agree."""
    import subprocess
    import sys

    f = QBSPForest(2, seed=0, **SMALL).partial_fit(*_toy(400, d=4)[:1], _toy(400, d=4)[1][:, :2])
    path = tmp_path / "f.qbsp"
    f.save(path)
    code = f"""
import numpy as np, numba
from concurrent.futures import ThreadPoolExecutor
from qbsp_rl import QBSPForest
f = QBSPForest.load({str(path)!r}).flat()
X = np.random.default_rng(0).normal(size=(40000, 4))
ref = f.predict(X)
with ThreadPoolExecutor(4) as pool:
    outs = list(pool.map(lambda i: f.predict(X, n_jobs=2) if i % 2 else f.act(X, n_jobs=2), range(16)))
assert numba.threading_layer() == "workqueue", numba.threading_layer()
for i, o in enumerate(outs):
    assert np.array_equal(o, ref if i % 2 else np.argmax(ref, axis=1)), i
print("ok")
"""
    import os

    env = {**os.environ, "NUMBA_THREADING_LAYER": "workqueue", "NUMBA_NUM_THREADS": "2"}
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and r.stdout.strip() == "ok", (r.returncode, r.stdout[-2000:], r.stderr[-2000:])


def test_derived_features_are_validated_carried_and_read_as_raw_inequalities():
    """``directions`` must be (k, n_features) and finite, with lo / scale covering the d + k cut features; the
    arrays round trip carries them; ``cut_weights`` routes every state as the kernels do (dyadic grid: exact)."""
    flat = _random_forest((1, 40, 40), n_dir=2, seed=9)
    X = _grid_states(2000, 4, 8)
    W, b = flat.cut_weights()
    internal = np.flatnonzero(flat.left >= 0)
    Xc = flat.cut_features(X)
    pair = flat.w1[internal] * Xc[:, flat.f1[internal]] + flat.w2[internal] * Xc[:, flat.f2[internal]]
    np.testing.assert_array_equal(X @ W[internal].T < b[internal], pair < flat.b[internal])
    assert np.all(W[flat.left < 0] == 0)
    meta, arrays = flat.to_arrays()
    back = FlatForest.from_arrays(meta, arrays)
    np.testing.assert_array_equal(back.directions, flat.directions)
    np.testing.assert_array_equal(back.predict(X), flat.predict(X))
    plain = _random_forest((1, 8, 8), seed=9)
    assert "directions" not in plain.to_arrays()[1] and plain.n_directions == 0
    assert plain.cut_features(X) is not None and np.array_equal(plain.cut_features(X), X)
    kw = {name: arrays[name] for name in arrays}
    with pytest.raises(ValueError, match=r"directions must be a finite \(k, 4\) array. Got shape \(2, 3\)"):
        FlatForest(n_features=4, n_actions=2, tree_kind=tuple(meta["tree_kind"]),
                   **{**kw, "directions": np.ones((2, 3))})
    with pytest.raises(ValueError, match=r"lo must have shape \(6,\) \(the 4 features and 2 derived ones\)"):
        FlatForest(n_features=4, n_actions=2, tree_kind=tuple(meta["tree_kind"]), **{**kw, "lo": np.zeros(4)})
    with pytest.raises(ValueError, match=r"f1 must index features 0..3"):
        FlatForest(n_features=4, n_actions=2, tree_kind=tuple(meta["tree_kind"]),
                   **{**kw, "directions": np.zeros((0, 4)), "lo": np.zeros(4), "scale": np.ones(4)})
