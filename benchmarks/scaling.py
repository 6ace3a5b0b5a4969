"""Cost of one partial_fit (a batch of 1,000) once the window is full, against the window size and the number
of features, on synthetic data; fits the exponent of a power law to each sweep.

Run:  python -m benchmarks.scaling [--windows 1000 3000 10000 30000] [--dims 4 8 16] [--json PATH]
      python -m benchmarks.scaling --wide 4 8 16 32 64 128 [--wide-window 10000] [--json PATH]

Data: states uniform in [-1, 1]^d, two actions, Q(s, 0) = sin(3 s_0) + s_1^2 + s_2 s_3, Q(s, 1) = -Q(s, 0)
+ s_0 (only the first four features matter; the others are distractors). The window sweep uses d = 4, the
feature sweep a window of 3,000 (d = 16 has 120 dimension pairs). The forests cut the raw features only
(``n_directions=0``): the sweep measures the cost of d raw features; the defaults add one derived feature for
two actions from six features on, i.e. the cost of d + 1 here. Each point is the median of 3 timed batches
after the window has been filled.

``--wide``: the library's defaults on wide states (issue 31's sweep). States uniform in [-1, 1]^d, three
actions, six features matter (:func:`_wide_data`; for d < 6 all do), window 10,000, batches of 1,000: each d runs
in a fresh process (its peak RSS is its own), fills the window, then times 3 batches (median), and scores the
forest on 5,000 held-out states against one sklearn ``DecisionTreeRegressor(max_leaf_nodes=L)`` per action, L the
forest's mean leaves per action. Prints seconds per batch, peak RSS, leaves per action, RMSE against CART's, the
split rate and candidates in use, and the exponent of seconds against d.
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np


def _data(n, d, seed=0):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, d))
    q0 = np.sin(3 * X[:, 0]) + X[:, 1] ** 2 + X[:, 2] * X[:, 3 % d]
    return X, np.stack([q0, -q0 + X[:, 0]], axis=1)


def cost_per_batch(window: int, d: int, repeats: int = 3) -> float:
    from qbsp_rl import QBSPForest

    X, Q = _data(window + 1000 * repeats, d)
    f = QBSPForest(2, window=window, seed=0, n_directions=0)
    f.partial_fit(X[:window], Q[:window])
    times = []
    for r in range(repeats):
        sl = slice(window + 1000 * r, window + 1000 * (r + 1))
        t = time.perf_counter()
        f.partial_fit(X[sl], Q[sl])
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _wide_data(n, d, seed=0):
    """Six of d features matter (indices spread over the state), three actions."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, d))
    a, b, c, e, f, g = (np.array([0, 1, 2, 3, 4, 5]) * max(d // 6, 1)) % d
    q0 = np.sin(3 * X[:, a]) + X[:, b] ** 2
    q1 = X[:, c] * X[:, e] + 0.5 * X[:, a]
    q2 = np.cos(2 * X[:, f]) - X[:, g]
    return X, np.stack([q0, q1, q2], axis=1)


def wide_point(d: int, window: int = 10_000, repeats: int = 3, forest_params: dict | None = None) -> dict:
    """One point of the ``--wide`` sweep, in this process (call it in a fresh one for its peak RSS)."""
    import resource

    from sklearn.tree import DecisionTreeRegressor

    from qbsp_rl import QBSPForest

    X, Q = _wide_data(window + 1000 * repeats + 5000, d)
    Xt, Qt = X[-5000:], Q[-5000:]
    f = QBSPForest(3, window=window, seed=0, **(forest_params or {}))
    t0 = time.perf_counter()
    for i in range(0, window, 1000):
        f.partial_fit(X[i:i + 1000], Q[i:i + 1000])
    fill_s = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        sl = slice(window + 1000 * r, window + 1000 * (r + 1))
        t = time.perf_counter()
        f.partial_fit(X[sl], Q[sl])
        times.append(time.perf_counter() - t)
    leaves = float(np.mean(f.n_leaves))
    rmse = float(np.sqrt(np.mean((f.predict(Xt) - Qt) ** 2)))
    Xw, Qw = X[repeats * 1000:window + repeats * 1000], Q[repeats * 1000:window + repeats * 1000]
    cart = np.stack([DecisionTreeRegressor(max_leaf_nodes=max(2, int(round(leaves))), random_state=0)
                     .fit(Xw, Qw[:, a]).predict(Xt) for a in range(3)], axis=1)
    return {"d": d, "window": window, "seconds": float(np.median(times)), "fill_seconds": fill_s,
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
            "leaves_per_action": leaves, "rmse": rmse, "rmse_cart": float(np.sqrt(np.mean((cart - Qt) ** 2))),
            "split_rate": f.split_rate_, "n_candidates": f.n_candidates_, "max_leaves": f.max_leaves_}


def _wide_child(args):
    return wide_point(*args)


def _exponent(x, y):
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", type=int, nargs="+", default=[1000, 3000, 10000, 30000])
    ap.add_argument("--dims", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--wide", type=int, nargs="+", default=None, help="the wide-state sweep over these d")
    ap.add_argument("--wide-window", type=int, default=10_000)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.wide:
        return wide_main(args)
    cost_per_batch(1000, 4, repeats=1)  # numba compilation out of the way
    out = {"load_avg_start": os.getloadavg()[0], "window_sweep": [], "feature_sweep": []}
    for w in args.windows:
        s = cost_per_batch(w, 4)
        out["window_sweep"].append({"window": w, "d": 4, "seconds": s})
        print(f"window {w:6d}  d  4  {s:7.3f} s per batch", flush=True)
    for d in args.dims:
        s = cost_per_batch(3000, d)
        out["feature_sweep"].append({"window": 3000, "d": d, "pairs": d * (d - 1) // 2, "seconds": s})
        print(f"window   3000  d {d:2d}  {s:7.3f} s per batch ({d * (d - 1) // 2} pairs)", flush=True)
    out["exponent_window"] = _exponent([r["window"] for r in out["window_sweep"]],
                                       [r["seconds"] for r in out["window_sweep"]])
    out["exponent_d"] = _exponent([r["d"] for r in out["feature_sweep"]], [r["seconds"] for r in out["feature_sweep"]])
    out["load_avg_end"] = os.getloadavg()[0]
    print(f"cost ~ window^{out['exponent_window']:.2f} (d = 4); cost ~ d^{out['exponent_d']:.2f} (window 3,000); "
          f"load average {out['load_avg_start']:.1f} -> {out['load_avg_end']:.1f}")
    if args.json:
        from qbsp_rl._io import atomic_write

        atomic_write(args.json, lambda fh: fh.write(json.dumps(out, indent=1).encode()))
    return out


if __name__ == "__main__":
    main()


def wide_main(args) -> dict:
    import multiprocessing as mp

    out = {"load_avg_start": os.getloadavg()[0], "wide_sweep": []}
    ctx = mp.get_context("spawn")
    for d in args.wide:
        with ctx.Pool(1) as pool:  # a fresh process per d: its own peak RSS (numba's cache keeps compile out)
            r = pool.apply(_wide_child, ((d, args.wide_window),))
        out["wide_sweep"].append(r)
        print(f"d {d:4d}  {r['seconds']:7.3f} s per batch  peak RSS {r['peak_rss_mb']:7.0f} MB  "
              f"{r['leaves_per_action']:5.1f} leaves/action (max {r['max_leaves']})  RMSE {r['rmse']:.3f} "
              f"vs CART {r['rmse_cart']:.3f} ({r['rmse'] / r['rmse_cart']:.2f}x)  {r['split_rate']}, "
              f"{r['n_candidates']} candidates", flush=True)
    ds = [r["d"] for r in out["wide_sweep"]]
    if len(ds) >= 2:
        out["exponent_d"] = _exponent(ds, [r["seconds"] for r in out["wide_sweep"]])
        print(f"cost ~ d^{out['exponent_d']:.2f}")
    out["load_avg_end"] = os.getloadavg()[0]
    print(f"load average {out['load_avg_start']:.1f} -> {out['load_avg_end']:.1f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out
