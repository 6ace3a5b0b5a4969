"""Cost of one partial_fit (a batch of 1,000) once the window is full, against the window size and the number
of features, on synthetic data; fits the exponent of a power law to each sweep.

Run:  python -m benchmarks.scaling [--windows 1000 3000 10000 30000] [--dims 4 8 16] [--json PATH]

Data: states uniform in [-1, 1]^d, two actions, Q(s, 0) = sin(3 s_0) + s_1^2 + s_2 s_3, Q(s, 1) = -Q(s, 0)
+ s_0 (only the first four features matter; the others are distractors). The window sweep uses d = 4, the
feature sweep a window of 3,000 (d = 16 has 120 dimension pairs). The forests cut the raw features only
(``n_directions=0``): the sweep measures the cost of d raw features; the defaults add one derived feature for
two actions from six features on, i.e. the cost of d + 1 here. Each point is the median of 3 timed batches
after the window has been filled.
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


def _exponent(x, y):
    return float(np.polyfit(np.log(x), np.log(y), 1)[0])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", type=int, nargs="+", default=[1000, 3000, 10000, 30000])
    ap.add_argument("--dims", type=int, nargs="+", default=[4, 8, 16])
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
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
