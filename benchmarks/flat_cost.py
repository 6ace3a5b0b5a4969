"""Cost and memory per batch once the window is full: partial_fit time and peak RSS per batch of 1,000.

Run:  python -m benchmarks.flat_cost [--env Acrobot-v1] [--batches N] [--window W] [--json PATH]

The stream is the environment played by an epsilon-greedy policy on a fixed random Q-network (a
smooth stand-in for a teacher: the point is the state distribution, e.g. Acrobot's cos/sin features
whose points all lie on their pair's hull, not the teacher's quality). A bundled zoo teacher is used
instead when one exists for the environment. Prints per-batch seconds and peak RSS, and the ratio of the
mean time of the last 10 batches to the first 10 once the window is full (batches 11-20 for a window of
10,000: the issue's flatness criterion, <= 1.2).
"""
from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np


def _stream(env_id: str, n: int, seed: int = 0):
    import gymnasium as gym

    env = gym.make(env_id)
    d = env.observation_space.shape[0]
    m = env.action_space.n
    rng = np.random.default_rng(seed)
    try:
        import torch

        from qbsp_rl import zoo

        model = zoo.load_teacher(env_id)

        def qf(s):
            with torch.no_grad():
                return model.q_net(torch.as_tensor(s, dtype=torch.float32)).numpy().astype(np.float64)
        source = f"{env_id} bundled teacher"
    except Exception:
        W1 = rng.normal(size=(d, 32))
        W2 = rng.normal(size=(32, m))

        def qf(s):
            return np.tanh(np.atleast_2d(s) @ W1) @ W2
        source = f"{env_id}, fixed random Q-network (no bundled teacher)"
    S = np.empty((n, d))
    obs, _ = env.reset(seed=seed)
    ep = 0
    for i in range(n):
        S[i] = obs
        a = int(np.argmax(qf(obs[None])[0])) if rng.random() > 0.3 else int(rng.integers(m))
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            ep += 1
            obs, _ = env.reset(seed=seed + ep)
    return S, qf(S), source


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--env", default="Acrobot-v1")
    ap.add_argument("--batches", type=int, default=None,
                    help="batches of 1,000 (default: the window's batches + 20)")
    ap.add_argument("--window", type=int, default=None, help="default: the library's")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from qbsp_rl import QBSPForest

    import inspect

    if args.window is None:
        args.window = inspect.signature(QBSPForest).parameters["window"].default
    full = -(-args.window // 1000)  # batches until the window is full
    if args.batches is None:
        args.batches = full + 20
    S, Q, source = _stream(args.env, 1000 * args.batches)
    forest = QBSPForest(Q.shape[1], window=args.window, seed=0)
    rows = []
    for b in range(args.batches):
        t = time.perf_counter()
        forest.partial_fit(S[1000 * b:1000 * (b + 1)], Q[1000 * b:1000 * (b + 1)])
        rows.append({"batch": b + 1, "seconds": time.perf_counter() - t, "peak_rss_mb": _peak_rss_mb(),
                     "leaves": float(np.mean(forest.n_leaves))})
        print(f"batch {b + 1:3d}  {rows[-1]['seconds']:7.2f} s  peak RSS {rows[-1]['peak_rss_mb']:7.1f} MB  "
              f"leaves/action {rows[-1]['leaves']:.1f}", flush=True)
    sec = np.array([r["seconds"] for r in rows])
    out = {"env": args.env, "source": source, "window": args.window, "rows": rows}
    if args.batches >= full + 20:
        # the criterion: the last 10 batches against the first 10 once the window is full
        # (batches 11-20 for a window of 10,000)
        out["first_full_batches"] = [full + 1, full + 10]
        out["ratio_last10_vs_first10_full"] = float(sec[-10:].mean() / sec[full:full + 10].mean())
        print(f"time per batch, last 10 / batches {full + 1}-{full + 10}: "
              f"{out['ratio_last10_vs_first10_full']:.2f}")
    print(f"peak RSS {rows[-1]['peak_rss_mb']:.0f} MB ({source})")
    if args.json:
        from qbsp_rl._io import atomic_write

        atomic_write(args.json, lambda fh: fh.write(json.dumps(out, indent=1).encode()))
    return out


if __name__ == "__main__":
    main()
