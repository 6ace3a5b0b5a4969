"""Prediction speed: batch predict (1 core and all cores) and single-state act, new kernels against
the previous traversal kernel measured in the same process.

    python -m benchmarks.predict_speed [--env CartPole-v1] [--target advantage] [--forest PATH]
                                       [--states FILE.npz]

States: ``--states`` (an .npz with ``S`` states and ``Q`` q-values), else the stream of
:func:`benchmarks.core_speed._stream` (the bundled zoo teacher's play, or a synthetic stream of the same
shape). With derived features the old kernels read them as extra columns, computed first. A forest with the
defaults (and ``--target``) is trained on the fly on 10 batches of 1000 of those transitions (~20 s) when
``--forest`` does not exist yet, and saved there. The load average is printed beside every figure: the machine
may be shared. Targets (issue 9): >= 20 M states/s on one core for CartPole, act <= 3 µs.
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np
from numba import njit

_BLOCK = 16


@njit(cache=True, nogil=True)
def _old_predict(X, node_i, node_f, value, tinfo, bias, out):
    """The traversal kernel before issue 9 (fixed-depth descent, blocks of 16), for reference."""
    n = X.shape[0]
    m = value.shape[1]
    n_blocks = (n + _BLOCK - 1) // _BLOCK
    for blk in range(n_blocks):
        i0 = blk * _BLOCK
        i1 = min(n, i0 + _BLOCK)
        nb = i1 - i0
        ks = np.empty(_BLOCK, np.int64)
        for j in range(nb):
            for a in range(m):
                out[i0 + j, a] = bias[a]
        for t in range(tinfo.shape[0]):
            root = tinfo[t, 0]
            for j in range(nb):
                ks[j] = root
            for _ in range(tinfo[t, 1]):
                for j in range(nb):
                    k = ks[j]
                    v = node_f[k, 0] * X[i0 + j, node_i[k, 1]] + node_f[k, 1] * X[i0 + j, node_i[k, 2]]
                    ks[j] = node_i[k, 0] + (1 if v >= node_f[k, 2] else 0)
            for j in range(nb):
                k = ks[j]
                for a in range(m):
                    out[i0 + j, a] += value[k, a]


@njit(cache=True, nogil=True)
def _old_act_one(x, node_i, node_f, value, tinfo, bias):
    """The single-state kernel before issue 9 (6 array arguments, fixed depth), for reference."""
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            return -1
    m = value.shape[1]
    q = bias.copy()
    for t in range(tinfo.shape[0]):
        k = tinfo[t, 0]
        for _ in range(tinfo[t, 1]):
            v = node_f[k, 0] * x[node_i[k, 1]] + node_f[k, 1] * x[node_i[k, 2]]
            k = node_i[k, 0] + (1 if v >= node_f[k, 2] else 0)
        for a in range(m):
            q[a] += value[k, a]
    best = 0
    for a in range(1, m):
        if q[a] > q[best]:
            best = a
    return best


def _old_predict_flat(flat, X):
    X = np.ascontiguousarray(X, dtype=np.float64)
    if not np.all(np.isfinite(X)):
        raise ValueError("States must be finite.")
    X = flat.cut_features(X)  # (the old kernel reads derived features as extra columns)
    out = np.empty((X.shape[0], flat.n_actions))
    _old_predict(X, flat._node_i, flat._node_f, flat.value, flat._tinfo, flat.bias, out)
    return out


def _best(fns, repeat):
    """Best wall time of every function, the functions taking turns (a shared machine's load then
    weighs on all of them alike)."""
    best = [np.inf] * len(fns)
    for _ in range(repeat):
        for i, fn in enumerate(fns):
            t = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t)
    return best


def _load(path: str, states: str | None, env: str, target: str):
    from qbsp_rl import QBSPForest

    if states:
        z = np.load(states)
        S, Q = z["S"], z["Q"]
    else:
        from benchmarks.core_speed import _stream

        S, Q, source = _stream(env, 10_000)
        print(f"states: {source}")
    if not os.path.exists(path):
        f = QBSPForest(Q.shape[1], target=target, seed=0)
        for i in range(0, min(10_000, len(S)), 1000):
            f.partial_fit(S[i:i + 1000], Q[i:i + 1000])
        f.save(path)
    return QBSPForest.load(path), np.ascontiguousarray(S, dtype=np.float64)


def _la() -> str:
    return "load %.2f" % os.getloadavg()[0]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="CartPole-v1")
    ap.add_argument("--target", default="advantage", help="target of the forest trained when --forest is new")
    ap.add_argument("--forest", default=None, help="saved forest (default: one per env and target in the temp dir)")
    ap.add_argument("--states", default=None, help=".npz with S (states) and Q (q-values)")
    ap.add_argument("--n", type=int, default=2_000_000, help="batch size (tiled teacher states)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--n-act", type=int, default=200_000)
    args = ap.parse_args(argv)

    if args.forest is None:
        import tempfile

        args.forest = os.path.join(tempfile.gettempdir(), f"qbsp_predict_speed_{args.env}_{args.target}.qbsp")
    forest, S = _load(args.forest, args.states, args.env, args.target)
    flat = forest.flat()
    print(f"forest {args.forest}: trees {list(flat.tree_kind)}, leaves {flat.n_leaves_per_tree().tolist()}, "
          f"depths {flat._tinfo[:, 1].tolist()}, bit-vector kernel {'yes' if flat._qs is not None else 'no'}")
    X = np.ascontiguousarray(np.tile(S, (-(-args.n // len(S)), 1))[:args.n])
    Xs = X[:32768].copy()  # cache-resident batch: the kernels' own speed

    ref = _old_predict_flat(flat, X)
    assert np.array_equal(forest.predict(X), ref), "new and old kernels disagree"
    assert np.array_equal(flat.predict(X, n_jobs=-1), ref), "serial and parallel kernels disagree"

    rows = [
        ("batch predict, 1 core, %d states" % len(X), lambda: _old_predict_flat(flat, X),
         lambda: flat.predict(X), len(X)),
        ("batch predict, 1 core, 32768 states", lambda: _old_predict_flat(flat, Xs),
         lambda: flat.predict(Xs), len(Xs)),
        ("forest.predict (n_jobs=%s), %d states" % (forest.n_jobs, len(X)), None,
         lambda: forest.predict(X), len(X)),
        ("batch predict, n_jobs=-1, %d states" % len(X), None, lambda: flat.predict(X, n_jobs=-1), len(X)),
        ("batch act, 1 core, %d states" % len(X), None, lambda: flat.act(X), len(X)),
    ]
    print(f"{'':<44}{'old M/s':>10}{'new M/s':>10}{'ratio':>8}")
    for name, old, new, n in rows:
        if old is None:
            tn, = _best([new], args.repeat)
            to = np.nan
        else:
            to, tn = _best([old, new], args.repeat)
        print(f"{name:<44}{n / to / 1e6:>10.2f}{n / tn / 1e6:>10.2f}{to / tn:>8.2f}   {_la()}")

    x = np.ascontiguousarray(S[123])
    xc = np.ascontiguousarray(flat.cut_features(x))  # the old one-state kernel reads derived features as columns
    assert forest.act(x) == _old_act_one(xc, flat._node_i, flat._node_f, flat.value, flat._tinfo_act, flat.bias)
    node_i, node_f, value, tinfo, bias = flat._node_i, flat._node_f, flat.value, flat._tinfo_act, flat.bias
    act1, buf = flat._act1, flat._act_buf
    n_call = 2000

    def old_kernel():
        for _ in range(n_call):
            _old_act_one(xc, node_i, node_f, value, tinfo, bias)

    def new_kernel():
        for _ in range(n_call):
            act1(x, buf)

    def flat_act():
        for _ in range(n_call):
            flat.act(x)

    def forest_act():  # as benchmarks.core_speed times it
        for _ in range(n_call):
            forest.act(x)

    fns = [old_kernel, new_kernel, flat_act, forest_act]
    for fn in fns:
        fn()
    t_old_k, t_new_k, t_flat, t_forest = (t / n_call * 1e6 for t in _best(fns, max(1, args.n_act // n_call)))
    print(f"act kernel call alone: old {t_old_k:.2f} µs, new {t_new_k:.2f} µs   {_la()}")
    print(f"FlatForest.act(x): {t_flat:.2f} µs; QBSPForest.act(x): {t_forest:.2f} µs   {_la()}")


if __name__ == "__main__":
    main()
