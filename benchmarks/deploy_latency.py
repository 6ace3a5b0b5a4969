"""Deployed policies side by side: file size and per-state latency of every export, measured in one run.

    python -m benchmarks.deploy_latency [--env CartPole-v1] [--forest PATH] [--states FILE.npz]
                                        [--n-single 3000] [--n-batch 100000] [--repeat 5] [--no-dqn]

States: ``--states`` (an .npz with ``S`` states and ``Q`` q-values), else the bundled zoo teacher's play
(:func:`benchmarks.core_speed._stream`). A forest with the defaults is trained on the fly on 10 batches of
1000 of those transitions when ``--forest`` does not exist yet, and saved there.

Rows: numba ``forest.act(x)`` one state at a time (the reference every ratio divides by) and on a batch; the C
export compiled with the system compiler (``-O2``), called through ctypes one state at a time and looping over
a batch inside C; the ONNX export in onnxruntime on a batch and on one state per ``run``; the pure-Python module
one state at a time; and the SB3 DQN teacher's ``predict`` one state at a time, for scale. Every row is checked
against ``forest.act`` before it is timed. Timings are the best of ``--repeat`` rounds in which the rows take
turns, so a shared machine's load weighs on all of them alike; the load average is printed with the table.
"""
from __future__ import annotations

import argparse
import ctypes
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

_DRIVER = r"""
#include "policy.c"

void batch_act(const double *x, long n, int *out)
{
    long i;
    for (i = 0; i < n; ++i) out[i] = qbsp_act(x + i * QBSP_N_FEATURES);
}
"""


def _best(fns, repeat):
    """Best wall time of every function, the functions taking turns."""
    best = [np.inf] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def _load(path, states, env):
    from qbsp_rl import QBSPForest

    if states:
        z = np.load(states)
        S, source = z["S"], f"states from {states}"
    else:
        from benchmarks.core_speed import _stream

        S, Q, source = _stream(env, 10_000)
    if not os.path.exists(path):
        if states:
            Q = z["Q"]
        f = QBSPForest(Q.shape[1], seed=0)
        for i in range(0, min(10_000, len(S)), 1000):
            f.partial_fit(S[i:i + 1000], Q[i:i + 1000])
        f.save(path)
    return QBSPForest.load(path), np.ascontiguousarray(S, dtype=np.float64), source


def _compile_c(src: str, work: Path):
    cc = shutil.which(os.environ.get("CC", "cc"))
    if cc is None:
        return None, None, "no C compiler"
    (work / "policy.c").write_text(src)
    (work / "driver.c").write_text(_DRIVER)
    obj = work / "policy.o"
    flags = ["-std=c99", "-Wall", "-Werror", "-O2"]
    subprocess.run([cc, *flags, "-c", str(work / "policy.c"), "-o", str(obj)], check=True)
    lib = work / "libpolicy.so"
    subprocess.run([cc, *flags, "-shared", "-fPIC", "-o", str(lib), str(work / "driver.c")], check=True)
    size = subprocess.run(["size", str(obj)], capture_output=True, text=True)
    # text + data of the object: what the policy adds to a program
    obj_bytes = int(size.stdout.splitlines()[1].split()[3]) if size.returncode == 0 else obj.stat().st_size
    return ctypes.CDLL(str(lib)), obj_bytes, f"{cc} {' '.join(flags)}"


def _on_cut_lines(flat, X, seed=0):
    """X with, in every row, one raw-feature cut's x[f1] solved from w1 x[f1] + w2 x[f2] = b and moved by -1..1
    ulp: states on and next to the cut lines, where a differently rounded cut sum flips the branch."""
    rng = np.random.default_rng(seed)
    d = flat.n_features
    ks = np.flatnonzero((flat.left >= 0) & (flat.f1 < d) & (flat.f2 < d) & (flat.f1 != flat.f2) & (flat.w1 != 0))
    X = X.copy()
    if ks.size == 0:
        return X
    k = rng.choice(ks, len(X))
    rows = np.arange(len(X))
    sol = (flat.b[k] - flat.w2[k] * X[rows, flat.f2[k]]) / flat.w1[k]
    step = rng.integers(-1, 2, len(X))
    sol = np.where(step > 0, np.nextafter(sol, np.inf), np.where(step < 0, np.nextafter(sol, -np.inf), sol))
    X[rows, flat.f1[k]] = sol
    return X


def _fused_build_disagreements(src: str, work: Path, X, forest):
    """How many of X the C source, stripped of its fp-contract guard and built with ``-O3 -march=native
    -ffp-contract=fast``, acts on differently from the forest (None if this compiler takes no such flags)."""
    cc = shutil.which(os.environ.get("CC", "cc"))
    src = src.replace('#pragma GCC optimize ("fp-contract=off")', "").replace("#pragma STDC FP_CONTRACT OFF", "")
    (work / "fused").mkdir(exist_ok=True)
    (work / "fused" / "policy.c").write_text(src)
    (work / "fused" / "driver.c").write_text(_DRIVER)
    lib = work / "fused" / "lib.so"
    out = subprocess.run([cc, "-std=c99", "-O3", "-march=native", "-ffp-contract=fast", "-shared", "-fPIC", "-o",
                          str(lib), str(work / "fused" / "driver.c")], capture_output=True)
    if out.returncode != 0:
        return None
    return int(np.sum(_c_acts(ctypes.CDLL(str(lib)), X) != forest.act(X)))


def _c_acts(lib, X):
    acts = np.empty(len(X), np.intc)
    lib.batch_act(ctypes.c_void_p(X.ctypes.data), ctypes.c_long(len(X)), ctypes.c_void_p(acts.ctypes.data))
    return acts


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--forest", default=None, help="a saved forest (trained and saved here if missing)")
    ap.add_argument("--states", default=None, help="an .npz with S (and Q, to train a missing --forest)")
    ap.add_argument("--n-single", type=int, default=3000, help="states timed one at a time")
    ap.add_argument("--n-batch", type=int, default=100_000, help="states in a batch")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--no-dqn", action="store_true", help="leave out the SB3 teacher's predict (no torch)")
    args = ap.parse_args(argv)

    from qbsp_rl.deploy import export_c, export_onnx, export_python

    work = Path(tempfile.mkdtemp(prefix="qbsp-deploy-"))
    path = args.forest or str(work / "forest.qbsp")
    forest, S, source = _load(path, args.states, args.env)
    flat = forest.flat()
    rng = np.random.default_rng(0)
    Xb = np.ascontiguousarray(S[rng.integers(0, len(S), args.n_batch)])
    Xs = np.ascontiguousarray(Xb[:args.n_single])
    rows_s = list(Xs)
    lists_s = [[float(v) for v in x] for x in Xs]
    ref_b, ref_s = forest.act(Xb), forest.act(Xs)
    sizes = {"forest file (.qbsp)": os.path.getsize(path)}

    fns, names, per = [], [], []

    def add(name, fn, n, check):
        assert np.array_equal(np.asarray(check()), ref_b if n == len(Xb) else ref_s), name
        names.append(name)
        fns.append(fn)
        per.append(n)

    add("numba forest.act(x), one state", lambda: [forest.act(x) for x in rows_s], len(Xs),
        lambda: [forest.act(x) for x in rows_s])
    add("numba forest.act(X), batch", lambda: forest.act(Xb), len(Xb), lambda: forest.act(Xb))

    src = export_c(forest)
    sizes["C source"] = len(src.encode())
    lib, obj_bytes, cc = _compile_c(src, work)
    if lib is not None:
        sizes["C object (text + data, -O2)"] = obj_bytes
        lib.qbsp_act.restype = ctypes.c_int
        lib.qbsp_act.argtypes = [ctypes.c_void_p]
        d = flat.n_features
        addrs = [Xs.ctypes.data + 8 * d * i for i in range(len(Xs))]
        out = np.empty(len(Xb), np.intc)
        xb_p, out_p = ctypes.c_void_p(Xb.ctypes.data), ctypes.c_void_p(out.ctypes.data)
        n_b = ctypes.c_long(len(Xb))

        def c_batch():
            lib.batch_act(xb_p, n_b, out_p)
            return out

        on_cut = _on_cut_lines(flat, Xb)
        assert np.array_equal(_c_acts(lib, on_cut), forest.act(on_cut)), "C on cut lines"
        fused = (_fused_build_disagreements(src, work, Xb, forest), _fused_build_disagreements(src, work, on_cut,
                                                                                                forest))
        add("C qbsp_act via ctypes, one state", lambda: [lib.qbsp_act(a) for a in addrs], len(Xs),
            lambda: [lib.qbsp_act(a) for a in addrs])
        add("C qbsp_act looped over a batch in C", c_batch, len(Xb), c_batch)

    fused = (None, None) if lib is None else fused
    onnx_note = ""
    try:
        import onnxruntime as ort

        model = export_onnx(forest)
        sizes["ONNX model"] = len(model)
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        sess = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
        singles = [x[None, :] for x in Xs]
        add("onnxruntime, batch", lambda: sess.run(["action"], {"states": Xb})[0], len(Xb),
            lambda: sess.run(["action"], {"states": Xb})[0])
        add("onnxruntime, one state per run", lambda: [sess.run(["action"], {"states": x})[0] for x in singles],
            len(Xs), lambda: [int(sess.run(["action"], {"states": x})[0][0]) for x in singles])
        onnx_note = f"onnxruntime {ort.__version__}, 1 thread"
    except ImportError:
        onnx_note = "onnxruntime not installed (pip install 'qbsp-rl[deploy]'): no ONNX rows"

    py_src = export_python(forest)
    sizes["Python module"] = len(py_src.encode())
    policy = {}
    exec(compile(py_src, "policy.py", "exec"), policy)
    py_act = policy["act"]
    add("pure-Python module act(x), one state", lambda: [py_act(x) for x in lists_s], len(Xs),
        lambda: [py_act(x) for x in lists_s])

    dqn_note = ""
    if not args.no_dqn:
        try:
            import torch

            from qbsp_rl import zoo

            torch.set_num_threads(1)
            model = zoo.load_teacher(args.env)
            names.append("SB3 DQN teacher predict(x), one state")
            fns.append(lambda: [model.predict(x.astype(np.float32), deterministic=True) for x in Xs])
            per.append(len(Xs))
            stem = zoo._bundled_stem(args.env)
            sizes["SB3 teacher (bundled .npz weights)"] = os.path.getsize(f"{stem}.npz")
            dqn_note = f"torch {torch.__version__}, 1 thread"
        except Exception as exc:  # no torch / no zoo entry for this env: the table goes on without the row
            dqn_note = f"no DQN row ({type(exc).__name__}: {exc})"

    # (not an export's doing: what rounding the states themselves to float32 does to the forest's actions)
    f32 = int(np.sum(forest.act(Xb.astype(np.float32).astype(np.float64)) != ref_b))
    f32_cut = int(np.sum(forest.act(on_cut.astype(np.float32).astype(np.float64)) != forest.act(on_cut))) \
        if lib is not None else None
    load_before = os.getloadavg()
    best = _best(fns, args.repeat)
    load_after = os.getloadavg()
    us = [1e6 * t / n for t, n in zip(best, per)]
    ref = us[0]
    print(f"states: {source}; forest: {flat.n_trees} trees, {flat.n_leaves_total} leaves, "
          f"{flat.n_features} features, {flat.n_actions} actions, {flat.n_directions} derived features")
    print(f"load average {load_before[0]:.2f} before, {load_after[0]:.2f} after (1 min); "
          f"best of {args.repeat}; {len(Xs)} single states, {len(Xb)} batch states")
    print(f"C: {cc if lib is not None else 'no compiler'}; {onnx_note}" + (f"; {dqn_note}" if dqn_note else ""))
    if lib is not None and fused[0] is not None:
        print(f"C without its fp-contract guard, built with -O3 -march=native -ffp-contract=fast: {fused[0]} of the "
              f"{len(Xb)} batch states and {fused[1]} of the same states moved onto a cut line act differently "
              f"(with the guard, at -O2: 0 and 0)")
    print(f"states rounded to float32 first: {f32} of the {len(Xb)} batch states"
          + ("" if f32_cut is None else f" and {f32_cut} of those on a cut line") + " change action (any export "
          "given the rounded states answers as forest.act on them)")
    print()
    print(f"| {'what':<42} | {'µs / state':>10} | {'× numba act(x)':>14} |")
    print(f"|{'-' * 44}|{'-' * 12}:|{'-' * 15}:|")
    for name, u in zip(names, us):
        print(f"| {name:<42} | {u:>10.3f} | {u / ref:>14.3f} |")
    print()
    print(f"| {'file':<42} | {'bytes':>10} |")
    print(f"|{'-' * 44}|{'-' * 11}:|")
    for name, b in sizes.items():
        print(f"| {name:<42} | {b:>10,} |")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
