"""The exports that run outside this library (qbsp_rl.deploy): ONNX in onnxruntime, C99 compiled by the system
compiler, pure Python under ``python -I -S``. Each must act as ``forest.act`` does on every state, ties and cut
lines included, and give ``forest.predict``'s Q-values (to 1e-9; in practice bit for bit)."""
import ctypes
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from qbsp_rl.cli import main
from qbsp_rl.deploy import export_c, export_onnx, export_python
from qbsp_rl.deploy._program import program_of
from qbsp_rl.model.flat import FlatForest
from qbsp_rl.model.forest import NotFittedError, QBSPForest

N_STATES = 100_000
CC = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc") or shutil.which("clang")


def _teacher_q(X, m, seed):
    """Smooth synthetic Q-vectors with a state-dependent best action (a stand-in for a DQN's)."""
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(X.shape[1], m))
    V = X[:, 0] - 0.5 * X[:, 1] ** 2
    return V[:, None] + np.sin(X @ W)


def _fit(d, m, n_directions, max_leaves, seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(3000, d)) * rng.uniform(0.2, 3.0, d)
    f = QBSPForest(m, n_directions=n_directions, max_leaves=max_leaves, seed=0, n_jobs=1)
    return f.partial_fit(X, _teacher_q(X, m, seed + 1))


@pytest.fixture(scope="module")
def cartpole():
    return _fit(4, 2, 0, 32, 0)


@pytest.fixture(scope="module")
def lunar():
    f = _fit(8, 4, 2, 48, 1)
    flat = f.flat()
    assert flat.n_directions == 2 and flat.derived_cuts().sum() >= 5  # cuts that read derived features
    return f


@pytest.fixture(scope="module", params=["cartpole", "lunar"])
def forest(request):
    return request.getfixturevalue(request.param)


def _on_cut_states(flat, base, rng):
    """States placed on the cut lines of raw-feature cuts: x[f1] solved from w1 x[f1] + w2 x[f2] = b, then moved
    by -2..2 ulps, so some land exactly on the line (v == b: the right child) and others one ulp either side."""
    d = flat.n_features
    ks = np.flatnonzero((flat.left >= 0) & (flat.f1 < d) & (flat.f2 < d) & (flat.w1 != 0))
    out = base.copy()
    k = rng.choice(ks, out.shape[0])
    rows = np.arange(out.shape[0])
    f1, f2 = flat.f1[k], flat.f2[k]
    sol = (flat.b[k] - flat.w2[k] * out[rows, f2]) / flat.w1[k]
    for _ in range(3):  # (f1 == f2 cuts: re-solve against the moved value)
        same = f1 == f2
        sol[same] = flat.b[k[same]] / (flat.w1[k[same]] + flat.w2[k[same]])
    steps = rng.integers(-2, 3, out.shape[0])
    for s in (-2, -1, 1, 2):
        sel = steps == s
        for _ in range(abs(s)):
            sol[sel] = np.nextafter(sol[sel], np.inf if s > 0 else -np.inf)
    out[rows, f1] = sol
    return out


def _states(forest, n=N_STATES, seed=0):
    """n states: the forest's window, uniform inside and far outside the range it learned on, states on its
    cut lines, and huge ones whose cut sums overflow (inf - inf = NaN: the left child, in every kernel)."""
    rng = np.random.default_rng(seed)
    flat = forest.flat()
    W = forest._window.states
    lo, hi = W.min(0), W.max(0)
    q = n // 5
    inside = rng.uniform(lo, hi, (q, W.shape[1]))
    outside = rng.uniform(lo - 10 * (hi - lo), hi + 10 * (hi - lo), (q, W.shape[1]))
    huge = rng.choice([-1.0, 1.0], (n // 50, W.shape[1])) * 10.0 ** rng.uniform(150, 308, (n // 50, W.shape[1]))
    window = W[rng.integers(0, W.shape[0], q)]
    rest = n - 3 * q - huge.shape[0]
    on_cut = _on_cut_states(flat, W[rng.integers(0, W.shape[0], rest)], rng)
    X = np.vstack([window, inside, outside, huge, on_cut])
    assert X.shape == (n, flat.n_features) and np.all(np.isfinite(X))
    Xc = flat.cut_features(on_cut)
    internal = flat.left >= 0
    V = flat.w1[internal] * Xc[:, flat.f1[internal]] + flat.w2[internal] * Xc[:, flat.f2[internal]]
    assert np.sum(np.any(V == flat.b[internal], axis=1)) > rest // 10  # many states exactly on a cut line
    return X


def _tied(forest):
    """The forest with every leaf value rounded to a multiple of 1/4: many states then tie exactly between two
    actions, and the tie rule (the lowest index) decides."""
    meta, arrays = forest.flat().to_arrays()
    arrays = dict(arrays)
    arrays["value"] = np.round(arrays["value"] * 4) / 4
    arrays["bias"] = np.round(arrays["bias"] * 4) / 4
    return FlatForest.from_arrays(meta, arrays)


def _check(forest, X, acts, q):
    np.testing.assert_array_equal(acts, forest.act(X))
    np.testing.assert_allclose(q, forest.predict(X), rtol=0, atol=1e-9)


def _count_ties(flat, X):
    Q = flat.predict(X)
    top = np.sort(Q, axis=1)
    return int(np.sum(top[:, -1] == top[:, -2]))


# ---------------------------------------------------------------------------- a forest whose act differs from
# the argmax of predict: the value tree's constant row (3.0) rounds action 1's lead of one ulp away, so the sum
# over every tree ties (argmax 0) while act, which leaves the value tree out as the kernels do, picks 1
def _rounding_forest():
    ulp = np.nextafter(1.0, 2.0) - 1.0
    return FlatForest(n_features=2, n_actions=2, tree_offset=[0, 1, 4], left=[-1, 2, -1, -1], f1=[0, 0, 0, 0],
                      f2=[0, 1, 0, 0], w1=[0.0, 1.0, 0, 0], w2=[0.0, 0.0, 0, 0], b=[0.0, 0.5, 0, 0],
                      value=[[3.0, 3.0], [0.0, 0.0], [1.0, 1.0 + ulp], [1.0, 1.0 - ulp]], bias=[0.0, 0.0],
                      n_samples=np.ones(4), sse=np.zeros(4), lo=np.zeros(2), scale=np.ones(2),
                      tree_kind=("value", "advantage"), tree_action=[-1, 1])


def test_the_rounding_forest_separates_act_from_the_argmax_of_predict():
    flat = _rounding_forest()
    X = np.array([[0.0, 0.0], [1.0, 0.0]])
    assert flat.predict(X)[0, 0] == flat.predict(X)[0, 1]  # a tie in the full sum ...
    assert flat.act(X).tolist() == [1, 0] and flat.act(X[0]) == 1  # ... that act does not see
    p = program_of(flat)
    assert p.act_trees.tolist() == [1] and p.depths.tolist() == [0, 1] and p.leaf_value.shape == (3, 2)


# ---------------------------------------------------------------------------- Python
_PY_DRIVER = r"""
import importlib.util, sys
from array import array
spec = importlib.util.spec_from_file_location("policy", sys.argv[1])
policy = importlib.util.module_from_spec(spec)
spec.loader.exec_module(policy)
assert "numpy" not in sys.modules and "qbsp_rl" not in sys.modules
d, m = policy.N_FEATURES, policy.N_ACTIONS
x = array("d")
with open(sys.argv[2], "rb") as fh:
    x.frombytes(fh.read())
n = len(x) // d
acts = array("q", (policy.act(x[i * d:(i + 1) * d]) for i in range(n)))
q = array("d")
for i in range(int(sys.argv[3])):
    q.extend(policy.q_values(x[i * d:(i + 1) * d]))
errors = []
for bad in ([float("nan")] * d, [float("inf")] + [0.0] * (d - 1), [0.0] * (d + 1)):
    try:
        policy.act(bad)
    except ValueError as exc:
        errors.append(str(exc))
with open(sys.argv[4], "wb") as fh:
    fh.write(acts.tobytes())
with open(sys.argv[5], "wb") as fh:
    fh.write(q.tobytes())
print("\n".join(errors))
"""


def _run_python_module(src, X, n_q, tmp_path):
    mod, driver = tmp_path / "policy.py", tmp_path / "driver.py"
    mod.write_text(src)
    driver.write_text(_PY_DRIVER)
    X = np.ascontiguousarray(X, np.float64)
    (tmp_path / "x.bin").write_bytes(X.tobytes())
    out = subprocess.run([sys.executable, "-I", "-S", str(driver), str(mod), str(tmp_path / "x.bin"), str(n_q),
                          str(tmp_path / "a.bin"), str(tmp_path / "q.bin")], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    acts = np.frombuffer((tmp_path / "a.bin").read_bytes(), np.int64)
    q = np.frombuffer((tmp_path / "q.bin").read_bytes(), np.float64).reshape(n_q, -1)
    return acts, q, out.stdout.splitlines()


def test_python_module_reproduces_act_and_predict_under_isolated_mode(forest, tmp_path):
    X = _states(forest)
    path = tmp_path / "out" / "policy.py"
    src = export_python(forest, path)
    assert path.read_text() == src and "import numpy" not in src
    # act on every state; Q-values on the first fifth (pure Python is slow; q_values walks the same code)
    acts, q, errors = _run_python_module(src, X, N_STATES // 5, tmp_path)
    np.testing.assert_array_equal(acts, forest.act(X))
    np.testing.assert_array_equal(q, forest.predict(X[:N_STATES // 5]))  # bit for bit
    assert errors == ["States must be finite. Got NaN or inf."] * 2 + [
        f"Expected a state of {forest.flat().n_features} numbers. Got {forest.flat().n_features + 1} instead."]


def test_python_module_follows_the_tie_rule_and_the_act_trees(lunar):
    tied = _tied(lunar)
    X = _states(lunar, 20_000, seed=3)
    assert _count_ties(tied, X) > 2000
    policy = {}
    exec(export_python(tied), policy)
    np.testing.assert_array_equal([policy["act"](x) for x in X], tied.act(X))
    rounding = _rounding_forest()
    exec(export_python(rounding), policy)
    assert [policy["act"](x) for x in ([0.0, 0.0], [1.0, 0.0])] == [1, 0]
    assert policy["q_values"](np.float32([0.0, 0.0])) == rounding.predict(np.zeros(2)).tolist()
