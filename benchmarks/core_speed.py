"""Core speed: act latency, batch predict throughput and partial_fit cost, side by side with
sklearn's DecisionTreeRegressor and river's HoeffdingTreeRegressor on the same data.

Run:  python -m benchmarks.core_speed [--quick] [--envs ENV ...] [--forest JSON ...] [--json PATH]

Data: CartPole-shaped (d = 4, m = 2) and LunarLander-shaped (d = 8, m = 4) streams. When the bundled
zoo teacher for the environment is available, the stream is that teacher's own play (states and full
Q-vectors); otherwise a smooth synthetic Q-function of the same shape (said in the output).
Targets (issue 2): act <= 5 µs; batch >= 20 M states/s per core for a 2-action forest of <= 64
leaves; a 30,000-transition CartPole stream distilled with the defaults no slower than river.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np


def _stream(env_id: str, n: int, seed: int = 0):
    """(states, q_values, source) for n consecutive transitions."""
    try:
        import gymnasium as gym
        import torch

        from qbsp_rl import zoo

        torch.set_num_threads(1)
        model = zoo.load_teacher(env_id)
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed)
        S = np.empty((n, env.observation_space.shape[0]))
        ep = 0
        for i in range(n):
            S[i] = obs
            with torch.no_grad():
                q = model.q_net(torch.as_tensor(obs[None], dtype=torch.float32)).numpy()[0]
            obs, _, term, trunc, _ = env.step(int(np.argmax(q)))
            if term or trunc:
                ep += 1
                obs, _ = env.reset(seed=seed + ep)
        with torch.no_grad():
            Q = model.q_net(torch.as_tensor(S, dtype=torch.float32)).numpy().astype(np.float64)
        return S, Q, f"{env_id} bundled teacher"
    except Exception as exc:  # no zoo / box2d: the same shapes, synthetic
        d, m = (4, 2) if env_id.startswith("CartPole") else (8, 4)
        rng = np.random.default_rng(seed)
        S = np.cumsum(rng.normal(scale=0.05, size=(n, d)), axis=0) % 2.0 - 1.0
        W = rng.normal(size=(d, m))
        Q = np.tanh(S @ W) + 0.2 * np.sin(3 * S[:, :1]) + 10.0
        return S, Q, f"synthetic {d}-D / {m}-action stream ({type(exc).__name__})"


def _time(fn, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _qbsp_stream_s(S, Q, batch: int, params: dict) -> tuple[float, float, object]:
    """(wall s, CPU s of every thread, forest) for the stream learnt batch by batch."""
    from qbsp_rl import QBSPForest

    t, c = time.perf_counter(), time.process_time()
    forest = QBSPForest(Q.shape[1], seed=0, **params)
    for i in range(0, S.shape[0], batch):
        forest.partial_fit(S[i:i + batch], Q[i:i + batch])
    return time.perf_counter() - t, time.process_time() - c, forest


def bench_env(env_id: str, n_stream: int, batch: int, quick: bool, alternatives=()) -> dict:
    from sklearn.tree import DecisionTreeRegressor

    from qbsp_rl import QBSPForest

    S, Q, source = _stream(env_id, n_stream)
    m = Q.shape[1]
    out = {"env": env_id, "source": source, "n_stream": n_stream, "batch": batch}

    # --- Q-BSP: distil the whole stream with the defaults, batch by batch
    # numba compilation (or cache loading) on a fresh clone, outside the timing, on a forest of its own: a
    # first window of 3 batches grows trees whose leaves are prepared side by side (groups of >= 2,048
    # points), the next batch also extends and truncates them and grows the calibration in the pool. With
    # only two batches of 1,000 here, a fresh clone's CartPole stream still compiled inside the timing
    # (7.1 s against 3.6 s warm, the same code).
    warm = QBSPForest(m, seed=0)
    warm.partial_fit(S[:3 * batch], Q[:3 * batch]).partial_fit(S[3 * batch:4 * batch], Q[3 * batch:4 * batch])
    out["qbsp_stream_s"], out["qbsp_stream_cpu_s"], forest = _qbsp_stream_s(S, Q, batch, {})
    out["qbsp_n_jobs"] = forest.n_jobs
    out["qbsp_fit_per_1k_s"] = out["qbsp_stream_s"] / (n_stream / 1000)
    out["qbsp_leaves_per_action"] = float(forest.n_leaves.mean())

    x = np.ascontiguousarray(S[123], dtype=np.float64)
    forest.act(x)
    n_act = 20_000 if quick else 200_000
    t = time.perf_counter()
    for _ in range(n_act):
        forest.act(x)
    out["qbsp_act_us"] = (time.perf_counter() - t) / n_act * 1e6
    Xb = np.ascontiguousarray(np.tile(S, (max(1, (200_000 if quick else 2_000_000) // n_stream), 1)))
    flat = forest.flat()  # one core: the frozen view's predict runs single-threaded by default
    flat.predict(Xb[:10])
    out["qbsp_predict_Mps"] = Xb.shape[0] / _time(lambda: flat.predict(Xb)) / 1e6

    # --- sklearn CART per action, same leaf count, fitted offline on the whole stream
    L = max(2, int(round(out["qbsp_leaves_per_action"])))
    t = time.perf_counter()
    carts = [DecisionTreeRegressor(max_leaf_nodes=L, random_state=0).fit(S, Q[:, a]) for a in range(m)]
    out["cart_fit_stream_s"] = time.perf_counter() - t
    carts[0].predict(x[None])
    t = time.perf_counter()
    for _ in range(n_act // 10):
        int(np.argmax([c.predict(x[None])[0] for c in carts]))
    out["cart_act_us"] = (time.perf_counter() - t) / (n_act // 10) * 1e6
    out["cart_predict_Mps"] = Xb.shape[0] / _time(lambda: [c.predict(Xb) for c in carts], 1) / 1e6

    # --- other forest settings on the same stream, in the same process (ratios against river below)
    out["qbsp_alternatives"] = []
    for p in alternatives:
        wall, cpu, _ = _qbsp_stream_s(S, Q, batch, dict(p))
        out["qbsp_alternatives"].append({"params": dict(p), "stream_s": wall, "stream_cpu_s": cpu})

    # --- river HoeffdingTreeRegressor per action, online over the same stream
    try:
        from river import tree

        keys = [f"x{i}" for i in range(S.shape[1])]
        models = [tree.HoeffdingTreeRegressor() for _ in range(m)]
        t, c = time.perf_counter(), time.process_time()
        for s, q in zip(S, Q):
            xd = dict(zip(keys, s))
            for a in range(m):
                models[a].learn_one(xd, float(q[a]))
        out["river_stream_s"] = time.perf_counter() - t
        out["river_stream_cpu_s"] = time.process_time() - c
        xd = dict(zip(keys, x))
        t = time.perf_counter()
        n_r = n_act // 20
        for _ in range(n_r):
            int(np.argmax([mm.predict_one(xd) for mm in models]))
        out["river_act_us"] = (time.perf_counter() - t) / n_r * 1e6
        n_p = min(20_000, Xb.shape[0])
        t = time.perf_counter()
        for s in Xb[:n_p]:
            xd = dict(zip(keys, s))
            [mm.predict_one(xd) for mm in models]
        out["river_predict_Mps"] = n_p / (time.perf_counter() - t) / 1e6
    except ImportError:
        out["river_stream_s"] = float("nan")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="a short stream (CI smoke)")
    ap.add_argument("--batch", type=int, default=1000, help="transitions per partial_fit (default 1000)")
    ap.add_argument("--json", help="write the results here")
    ap.add_argument("--forest", action="append", default=[], metavar="JSON", type=json.loads,
                    help="also time the stream with these QBSPForest parameters (repeatable), e.g. "
                         "'{\"window\": 10000}'")
    ap.add_argument("--envs", nargs="+", default=None,
                    help="environments (default: CartPole-v1 and LunarLander-v3; CartPole-v1 with --quick)")
    args = ap.parse_args(argv)
    n = 3000 if args.quick else 30_000
    envs = args.envs or (["CartPole-v1"] if args.quick else ["CartPole-v1", "LunarLander-v3"])
    rows = [bench_env(e, n, min(args.batch, n), args.quick, args.forest) for e in envs]
    print(f"cpu count {os.cpu_count()}, python {sys.version.split()[0]}")
    hdr = (f"{'env':<16}{'system':<26}{'act µs':>9}{'predict M/s':>13}{'fit s / 1k':>12}{'stream s':>10}"
           f"{'CPU s':>8}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        nk = r["n_stream"] / 1000
        print(f"{r['env']:<16}{'Q-BSP (defaults)':<26}{r['qbsp_act_us']:>9.2f}{r['qbsp_predict_Mps']:>13.2f}"
              f"{r['qbsp_fit_per_1k_s']:>12.3f}{r['qbsp_stream_s']:>10.1f}{r['qbsp_stream_cpu_s']:>8.1f}")
        for alt in r["qbsp_alternatives"]:
            label = "Q-BSP " + ", ".join(f"{k}={v}" for k, v in alt["params"].items())
            print(f"{'':<16}{label[:25]:<26}{'':>9}{'':>13}{alt['stream_s'] / nk:>12.3f}{alt['stream_s']:>10.1f}"
                  f"{alt['stream_cpu_s']:>8.1f}")
        print(f"{'':<16}{'sklearn CART (offline)':<26}{r['cart_act_us']:>9.2f}{r['cart_predict_Mps']:>13.2f}"
              f"{r['cart_fit_stream_s'] / nk:>12.3f}{r['cart_fit_stream_s']:>10.1f}")
        if np.isfinite(r.get("river_stream_s", np.nan)):
            print(f"{'':<16}{'river HoeffdingTree':<26}{r['river_act_us']:>9.2f}{r['river_predict_Mps']:>13.3f}"
                  f"{r['river_stream_s'] / nk:>12.3f}{r['river_stream_s']:>10.1f}{r['river_stream_cpu_s']:>8.1f}")
        print(f"{'':<16}data: {r['source']}; batch {r['batch']}; Q-BSP leaves/action "
              f"{r['qbsp_leaves_per_action']:.1f}; Q-BSP n_jobs={r['qbsp_n_jobs']} (predict on one core)")
        if np.isfinite(r.get("river_stream_s", np.nan)):
            ratios = [("defaults", r["qbsp_stream_s"])] + [(json.dumps(a["params"]), a["stream_s"])
                                                           for a in r["qbsp_alternatives"]]
            print(f"{'':<16}stream time / river's: " + "; ".join(f"{k} {v / r['river_stream_s']:.2f}x"
                                                               for k, v in ratios))
    print(f"load average at the end: {os.getloadavg()[0]:.2f}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
