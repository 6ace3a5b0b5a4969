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


@pytest.fixture(scope="module")
def deep():
    """Trees of more than 64 leaves: the forest then predicts with the traversal kernels, not the bit-vector ones."""
    f = _fit(3, 3, 0, 100, 2)
    assert f.flat()._qs is None and f.flat().n_leaves_per_tree().max() > 64
    return f


@pytest.fixture(scope="module", params=["cartpole", "lunar", "deep"])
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
    same = f1 == f2  # (a cut on one feature: w1 x + w2 x = b)
    sol[same] = flat.b[k[same]] / (flat.w1[k[same]] + flat.w2[k[same]])
    steps = rng.integers(-2, 3, out.shape[0])
    for s in (-2, -1, 1, 2):
        sel = steps == s
        for _ in range(abs(s)):
            sol[sel] = np.nextafter(sol[sel], np.inf if s > 0 else -np.inf)
    out[rows, f1] = sol
    return out


def _states(forest, n=N_STATES, seed=0):
    """n states: the forest's window, uniform inside and far outside the range it learned on, huge ones (up to
    the largest double) and states on its cut lines."""
    rng = np.random.default_rng(seed)
    flat = forest.flat()
    W = forest._window.states
    lo, hi = W.min(0), W.max(0)
    q = n // 5
    inside = rng.uniform(lo, hi, (q, W.shape[1]))
    outside = rng.uniform(lo - 10 * (hi - lo), hi + 10 * (hi - lo), (q, W.shape[1]))
    huge = rng.choice([-1.0, 1.0], (n // 50, W.shape[1])) * 10.0 ** rng.uniform(300, 308.25, (n // 50, W.shape[1]))
    window = W[rng.integers(0, W.shape[0], q)]
    rest = n - 3 * q - huge.shape[0]
    on_cut = _on_cut_states(flat, W[rng.integers(0, W.shape[0], rest)], rng)
    X = np.vstack([window, inside, outside, huge, on_cut])
    assert X.shape == (n, flat.n_features) and np.all(np.isfinite(X))
    internal = flat.left >= 0

    def cut_sums(S):
        Xc = flat.cut_features(S)
        with np.errstate(over="ignore", invalid="ignore"):
            return flat.w1[internal] * Xc[:, flat.f1[internal]] + flat.w2[internal] * Xc[:, flat.f2[internal]]

    assert np.sum(np.any(cut_sums(on_cut) == flat.b[internal], axis=1)) > rest // 10  # exactly on a cut line
    return X


def _tied(forest):
    """The forest with every leaf value rounded to a multiple of 1/4: many states then tie exactly between two
    actions, and the tie rule (the lowest index) decides."""
    meta, arrays = forest.flat().to_arrays()
    arrays = dict(arrays)
    arrays["value"] = np.round(arrays["value"] * 4) / 4
    arrays["bias"] = np.round(arrays["bias"] * 4) / 4
    return FlatForest.from_arrays(meta, arrays)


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


def _overflow_forest():
    """One cut, 4 x0 - 4 x1 >= 0 -> action 1: at |x| = 1e308 both products overflow, and inf - inf is NaN, which
    every kernel sends left (``v >= b`` is false), not right (as ``not v < b`` would)."""
    return FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0], f2=[1, 0, 0],
                      w1=[4.0, 0, 0], w2=[-4.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1.0, 0], [0, 1.0]],
                      bias=[0.0, 0.0], n_samples=np.ones(3), sse=np.zeros(3), lo=np.zeros(2), scale=np.ones(2))


OVERFLOW_STATES = np.array([[1e308, 1e308], [1e308, -1e308], [-1e308, -1e308], [-1e308, 1e308], [1.0, 1.0]])


def test_the_overflow_forest_sends_nan_cut_sums_left():
    flat = _overflow_forest()
    assert flat.act(OVERFLOW_STATES).tolist() == [0, 1, 0, 0, 1]
    assert [flat.act(x) for x in OVERFLOW_STATES] == [0, 1, 0, 0, 1]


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
    exec(export_python(_overflow_forest()), policy)
    assert [policy["act"](x) for x in OVERFLOW_STATES] == [0, 1, 0, 0, 1]


# ---------------------------------------------------------------------------- C
_C_DRIVER = r"""
#include "policy.c"

void batch_act(const double *x, long n, int *out)
{
    long i;
    for (i = 0; i < n; ++i) out[i] = qbsp_act(x + i * QBSP_N_FEATURES);
}

void batch_q(const double *x, long n, double *q)
{
    long i;
    for (i = 0; i < n; ++i) qbsp_q_values(x + i * QBSP_N_FEATURES, q + i * QBSP_N_ACTIONS);
}
"""


def _needs_cc():
    if CC is None:
        pytest.skip("no C compiler on PATH (cc, gcc or clang; or set CC): the C export cannot be compiled here")


def _compile(src, tmp_path, flags=("-O2",)):
    """The source compiled alone (-c, warnings as errors) and, with a batch driver, as a shared library."""
    (tmp_path / "policy.c").write_text(src)
    (tmp_path / "driver.c").write_text(_C_DRIVER)
    alone = subprocess.run([CC, "-std=c99", "-Wall", "-Wextra", "-pedantic", "-Werror", *flags, "-c",
                            str(tmp_path / "policy.c"), "-o", str(tmp_path / "policy.o")], capture_output=True,
                           text=True)
    assert alone.returncode == 0, alone.stderr
    lib = tmp_path / f"libpolicy{abs(hash(flags))}.so"
    out = subprocess.run([CC, "-std=c99", "-Wall", "-Werror", *flags, "-shared", "-fPIC", "-o", str(lib),
                          str(tmp_path / "driver.c")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return ctypes.CDLL(str(lib))


def _c_run(lib, X, m):
    X = np.ascontiguousarray(X, np.float64)
    n = X.shape[0]
    acts = np.empty(n, np.intc)
    q = np.empty((n, m))
    ptr = lambda a, t: a.ctypes.data_as(ctypes.POINTER(t))  # noqa: E731
    lib.batch_act(ptr(X, ctypes.c_double), ctypes.c_long(n), ptr(acts, ctypes.c_int))
    lib.batch_q(ptr(X, ctypes.c_double), ctypes.c_long(n), ptr(q, ctypes.c_double))
    return acts, q


def _fma_flags():
    """Flags that let GCC or clang fuse a*b + c*d into a fused multiply-add where the CPU has one (the
    source's pragma must stop them); () if this compiler does not take them."""
    flags = ("-O3", "-march=native", "-ffp-contract=fast")
    probe = subprocess.run([CC, *flags, "-x", "c", "-c", "-o", os.devnull, "-"], input="int x;\n",
                           capture_output=True, text=True)
    return flags if probe.returncode == 0 else ()


def test_c_source_compiles_cleanly_and_reproduces_act_and_predict(forest, tmp_path):
    _needs_cc()
    X = _states(forest)
    src = export_c(forest, tmp_path / "out.c")
    assert (tmp_path / "out.c").read_text() == src
    for flags in {("-O0",), _fma_flags() or ("-O2",)}:
        lib = _compile(src, tmp_path, flags)
        acts, q = _c_run(lib, X, forest.flat().n_actions)
        np.testing.assert_array_equal(acts, forest.act(X))
        np.testing.assert_array_equal(q, forest.predict(X))  # bit for bit, FMA-capable flags or not


def test_the_states_catch_a_build_that_fuses_multiply_adds(cartpole, tmp_path):
    """Without the source's guard, a compiler allowed to contract a*b + c*d into a fused multiply-add (and a CPU
    that has one) rounds the cut sums differently, and the states on cut lines then act differently: the guard
    is what the bit-for-bit result rests on, and these states are sharp enough to show it."""
    _needs_cc()
    flags = _fma_flags()
    src = export_c(cartpole).replace('#pragma GCC optimize ("fp-contract=off")', "").replace(
        "#pragma STDC FP_CONTRACT OFF", "")
    (tmp_path / "probe.c").write_text(src)
    asm = subprocess.run([CC, "-std=c99", *flags, "-S", "-o", "-", str(tmp_path / "probe.c")], capture_output=True,
                         text=True).stdout
    if not flags or "fmadd" not in asm.lower():
        pytest.skip("this compiler or CPU does not fuse multiply-adds here: nothing to show")
    lib = _compile(src, tmp_path, flags)
    X = _states(cartpole)
    acts, q = _c_run(lib, X, 2)
    assert np.sum(acts != cartpole.act(X)) > 0 and np.sum(np.any(q != cartpole.predict(X), axis=1)) > 0


def test_c_functions_called_one_state_at_a_time(lunar, tmp_path):
    """The two public functions through ctypes: one state, the tie rule, the act trees, non-finite states."""
    _needs_cc()
    tied = _tied(lunar)
    X = _states(lunar, 5000, seed=4)
    assert _count_ties(tied, X) > 300
    lib = _compile(export_c(tied), tmp_path)
    lib.qbsp_act.restype = ctypes.c_int
    lib.qbsp_act.argtypes = [ctypes.POINTER(ctypes.c_double)]
    dp = ctypes.POINTER(ctypes.c_double)
    acts = [lib.qbsp_act(np.ascontiguousarray(x).ctypes.data_as(dp)) for x in X]
    np.testing.assert_array_equal(acts, tied.act(X))
    q = np.empty(4)
    for bad in (np.nan, np.inf, -np.inf):
        x = X[0].copy()
        x[3] = bad
        assert lib.qbsp_act(x.ctypes.data_as(dp)) == -1
        lib.qbsp_q_values(x.ctypes.data_as(dp), q.ctypes.data_as(dp))
        assert np.all(np.isnan(q))
    (tmp_path / "r").mkdir()
    rounding = _compile(export_c(_rounding_forest()), tmp_path / "r")
    got = [rounding.qbsp_act(np.ascontiguousarray(x, np.float64).ctypes.data_as(dp)) for x in ([0, 0], [1, 0])]
    assert got == [1, 0]
    (tmp_path / "o").mkdir()
    over = _compile(export_c(_overflow_forest()), tmp_path / "o")
    assert _c_run(over, OVERFLOW_STATES, 2)[0].tolist() == [0, 1, 0, 0, 1]


def test_c_refuses_builds_that_would_answer_differently(cartpole, tmp_path):
    _needs_cc()
    (tmp_path / "p.c").write_text(export_c(cartpole))
    out = subprocess.run([CC, "-std=c99", "-ffast-math", "-c", str(tmp_path / "p.c"), "-o", os.devnull],
                         capture_output=True, text=True)
    assert out.returncode != 0 and "must not be compiled with -ffast-math" in out.stderr


def test_c_prefix_names_every_definition(cartpole, tmp_path):
    _needs_cc()
    src = export_c(cartpole, prefix="cp")
    assert "int cp_act(const double *x)" in src and "#define CP_N_FEATURES 4" in src and "qbsp" not in \
        src.replace("qbsp-rl", "").replace("qbsp_rl", "")
    # two policies in one program: no clash
    (tmp_path / "a.c").write_text(src)
    (tmp_path / "b.c").write_text(export_c(cartpole))
    (tmp_path / "main.c").write_text('#include "a.c"\n#include "b.c"\nint main(void) { double x[4] = {0, 0, 0, 0};'
                                     ' return cp_act(x) != qbsp_act(x); }\n')
    exe = tmp_path / "main"
    out = subprocess.run([CC, "-std=c99", "-Wall", "-Werror", "-o", str(exe), str(tmp_path / "main.c")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert subprocess.run([str(exe)]).returncode == 0


# ---------------------------------------------------------------------------- ONNX
def test_onnx_model_reproduces_act_and_predict_in_onnxruntime(forest, tmp_path):
    ort = pytest.importorskip("onnxruntime")
    X = _states(forest)
    data = export_onnx(forest, tmp_path / "policy.onnx")
    assert (tmp_path / "policy.onnx").read_bytes() == data
    sess = ort.InferenceSession(str(tmp_path / "policy.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in sess.get_inputs()] == ["states"]
    q, acts = sess.run(["q_values", "action"], {"states": X})
    assert acts.dtype == np.int64 and q.dtype == np.float64
    np.testing.assert_array_equal(acts, forest.act(X))
    np.testing.assert_array_equal(q, forest.predict(X))  # bit for bit
    q1, a1 = sess.run(None, {"states": X[7:8]})  # one state
    assert a1.tolist() == [forest.act(X[7])] and q1[0].tolist() == forest.predict(X[7]).tolist()


def test_onnx_ties_float32_input_and_non_finite_rows(lunar):
    ort = pytest.importorskip("onnxruntime")
    tied = _tied(lunar)
    X = _states(lunar, 20_000, seed=5)
    assert _count_ties(tied, X) > 2000
    sess = ort.InferenceSession(export_onnx(tied), providers=["CPUExecutionProvider"])
    X[10, 2], X[11, 0], X[12, 7] = np.nan, np.inf, -np.inf
    q, acts = sess.run(None, {"states": X})
    good = np.ones(len(X), bool)
    good[10:13] = False
    np.testing.assert_array_equal(acts[good], tied.act(X[good]))
    np.testing.assert_array_equal(q[good], tied.predict(X[good]))
    assert acts[~good].tolist() == [-1, -1, -1] and np.all(np.isnan(q[~good]))
    # float32 states: cast to float64 inside the model, as the forest casts them
    X32 = X[good][np.all(np.abs(X[good]) < 1e38, axis=1)].astype(np.float32)  # (float32's range)
    assert len(X32) > 19_000
    s32 = ort.InferenceSession(export_onnx(lunar, dtype="float32"), providers=["CPUExecutionProvider"])
    q32, a32 = s32.run(None, {"states": X32})
    np.testing.assert_array_equal(a32, lunar.act(X32.astype(np.float64)))
    np.testing.assert_array_equal(q32, lunar.predict(X32))
    r = ort.InferenceSession(export_onnx(_rounding_forest()), providers=["CPUExecutionProvider"])
    assert r.run(["action"], {"states": np.array([[0.0, 0.0], [1.0, 0.0]])})[0].tolist() == [1, 0]
    o = ort.InferenceSession(export_onnx(_overflow_forest()), providers=["CPUExecutionProvider"])
    assert o.run(["action"], {"states": OVERFLOW_STATES})[0].tolist() == [0, 1, 0, 0, 1]


def test_onnx_graph_uses_no_op_that_could_reorder_a_sum():
    onnx = pytest.importorskip("onnx")
    model = onnx.load_from_string(export_onnx(_rounding_forest()))
    ops = {n.op_type for n in model.graph.node}
    assert not ops & {"MatMul", "Gemm", "ArgMax", "ReduceMax", "Einsum"}
    assert {"GatherElements", "GreaterOrEqual", "Where"} <= ops
    assert model.opset_import[0].domain == "" and model.opset_import[0].version == 17


# ---------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("export", [export_onnx, export_c, export_python])
def test_bad_input_is_a_clear_error_and_writes_nothing(export, cartpole, tmp_path):
    pytest.importorskip("onnx")
    with pytest.raises(TypeError, match="Expected a QBSPForest or a FlatForest. Got dict instead"):
        export({"left": [1]})
    with pytest.raises(NotFittedError, match="not fitted yet"):
        export(QBSPForest(2))
    with pytest.raises(ValueError, match="'path' must name a file to write. Got .* which is a directory"):
        export(cartpole, tmp_path)
    with pytest.raises(TypeError, match="'path' must be None, a str or a path-like object. Got int instead"):
        export(cartpole, 3)
    keep = tmp_path / "keep"
    keep.write_bytes(b"earlier export")
    with pytest.raises(TypeError, match="Expected a QBSPForest"):
        export(object(), keep)
    assert keep.read_bytes() == b"earlier export" and os.listdir(tmp_path) == ["keep"]


def test_explain_re_exports_the_three_exports():
    from qbsp_rl import explain
    from qbsp_rl.explain import export

    for name, fn in (("export_onnx", export_onnx), ("export_c", export_c), ("export_python", export_python)):
        assert getattr(export, name) is fn and getattr(explain, name) is fn
        assert name in export.__all__ and name in explain.__all__


def test_bad_options_are_clear_errors(cartpole):
    with pytest.raises(ValueError, match=r"'prefix' must be a C identifier .* Got '2fast' instead"):
        export_c(cartpole, prefix="2fast")
    with pytest.raises(ValueError, match=r"'prefix' must be a C identifier .* Got 'my-policy' instead"):
        export_c(cartpole, prefix="my-policy")
    with pytest.raises(ValueError, match=r"'dtype' must be one of \('float64', 'float32'\). Got 'int8' instead"):
        export_onnx(cartpole, dtype="int8")


# ---------------------------------------------------------------------------- CLI
def test_cli_writes_each_format(cartpole, tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    saved = tmp_path / "cp.qbsp"
    cartpole.save(saved)
    X = _states(cartpole, 2000, seed=6)
    for fmt, name in (("onnx", "p.onnx"), ("c", "p.c"), ("python", "p.py")):
        assert main(["export", str(saved), "--format", fmt, "--out", str(tmp_path / name)]) == 0
        assert f"wrote {tmp_path / name}" in capsys.readouterr().out
    import onnxruntime as ort

    acts = ort.InferenceSession(str(tmp_path / "p.onnx")).run(["action"], {"states": X})[0]
    np.testing.assert_array_equal(acts, cartpole.act(X))
    assert (tmp_path / "p.c").read_text() == export_c(cartpole)
    assert (tmp_path / "p.py").read_text() == export_python(cartpole)
    # c and python print to stdout without --out; onnx (binary) needs --out
    assert main(["export", str(saved), "--format", "python"]) == 0
    assert capsys.readouterr().out == export_python(cartpole)
    assert main(["export", str(saved), "--format", "onnx"]) == 2
    assert "--format onnx needs --out PATH" in capsys.readouterr().err
    assert main(["export", str(saved), "--format", "c", "--prefix", "9lives"]) == 2
    assert "'prefix' must be a C identifier" in capsys.readouterr().err
    assert main(["export", str(saved), "--format", "c", "--prefix", "cp"]) == 0
    assert "int cp_act(const double *x)" in capsys.readouterr().out
    assert main(["export", str(saved), "--format", "text"]) == 0  # the reading formats still work
    assert capsys.readouterr().out.startswith(f"Q-BSP forest: {cartpole.flat().n_trees} trees, 4 features")


def test_a_forest_of_single_leaves_exports_everywhere(tmp_path):
    """No cut at all (depth 0): the bias plus constant rows, and the tie between actions 0 and 1 goes to 0."""
    flat = FlatForest(n_features=3, n_actions=3, tree_offset=[0, 1], left=[-1], f1=[0], f2=[0], w1=[0.0], w2=[0.0],
                      b=[0.0], value=[[0.5, 0.5, 0.25]], bias=[0.0, 0.0, 0.125], n_samples=np.ones(1),
                      sse=np.zeros(1), lo=np.zeros(3), scale=np.ones(3))
    X = np.random.default_rng(0).normal(size=(5, 3))
    policy = {}
    exec(export_python(flat), policy)
    assert [policy["act"](x) for x in X] == [0] * 5 and policy["q_values"](X[0]) == [0.5, 0.5, 0.375]
    ort = pytest.importorskip("onnxruntime")
    q, acts = ort.InferenceSession(export_onnx(flat), providers=["CPUExecutionProvider"]).run(None, {"states": X})
    assert acts.tolist() == [0] * 5 and q.tolist() == [[0.5, 0.5, 0.375]] * 5
    _needs_cc()
    acts, q = _c_run(_compile(export_c(flat), tmp_path), X, 3)
    assert acts.tolist() == [0] * 5 and q.tolist() == [[0.5, 0.5, 0.375]] * 5
