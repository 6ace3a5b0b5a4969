"""Soak: a long teacher-labelled stream through ``QBSPForest.partial_fit``, memory and time per batch recorded.

Run (what ``docs/scale.md`` reports; niced, the machine is shared)::

    nice -n 15 python -m benchmarks.soak --env CartPole-v1 --transitions 1000000 \\
        --json benchmarks/results/soak_cartpole.json
    nice -n 15 python -m benchmarks.soak --env LunarLander-v3 --transitions 200000 \\
        --json benchmarks/results/soak_lunarlander.json
    python -m benchmarks.soak --plot benchmarks/results/soak_cartpole.json --out docs/figures/soak_cartpole.png

The stream: the bundled zoo teacher plays 8 copies of its environment ε-greedily (``--epsilon``, default
0.05, so the stream is not one orbit; ``--n-envs``) and every visited state is labelled with the teacher's full
Q-vector, one batch of ``--batch`` states at a time, generated as the soak goes (the stream is never held whole
in memory). The
forest has the library's defaults (window 30,000 since the one-particle default; 10,000 before) unless overridden.

Every ``--every`` batches a checkpoint records: the process's current RSS (``/proc/self/statm``) and peak
RSS, tracemalloc's current and peak bytes (tracemalloc traces NumPy and numba's allocations), the wall and
CPU (``time.thread_time``: this thread only, so other jobs on the machine do not count) seconds of each
``partial_fit`` since the last checkpoint, the forest's size, fidelity on a fixed held-out set (the teacher
playing greedily from other seeds) and the load average. The JSON is rewritten atomically at each
checkpoint, so an interrupted soak keeps what it measured.

The summary (also in the JSON) states the slopes the issue asks for:

- ``rss_growth``: (RSS at the end - RSS at 100,000 transitions) / RSS at 100,000,
- ``time_ratio_wall`` / ``time_ratio_cpu``: mean seconds of the last 10 batches over the first 10 batches
  after the window is full (``_median100`` variants: medians of 100 batches, less sensitive to load spikes),
- ``cpu_slope_per_100k``: least-squares slope of CPU seconds per batch against transitions after the window
  is full, as a fraction of the mean per 100,000 transitions,
- the final held-out MAE, RMSE and action agreement.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import tracemalloc

import numpy as np

__all__ = ["Stream", "soak", "summarize", "plot", "main"]


def _rss_bytes() -> int:
    """Current resident set size of this process (Linux ``/proc/self/statm``; falls back to the peak)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):  # pragma: no cover - not Linux
        from benchmarks.memory import peak_rss_bytes

        return peak_rss_bytes()


def _peak_rss_bytes() -> int:
    from benchmarks.memory import peak_rss_bytes

    return peak_rss_bytes()


class Stream:
    """The teacher playing ``n_envs`` copies of ``env_id`` ε-greedily, handing out labelled batches.

    The copies step together (a gymnasium ``SyncVectorEnv`` that resets an ended episode in the same
    step), so the teacher is called once per vector step; a batch is the visited states of consecutive
    vector steps, each labelled with the teacher's full Q-vector.

    Parameters
    ----------
    env_id : str
        A bundled zoo environment (``qbsp_rl.zoo.available()``).
    epsilon : float
        Probability of a uniformly random action at each step of each copy.
    seed : int
        Seeds the episodes and the ε draws.
    n_envs : int
        Copies stepped together.
    """

    def __init__(self, env_id: str, *, epsilon: float, seed: int, n_envs: int = 8, teacher=None):
        import gymnasium as gym
        import torch

        from qbsp_rl import zoo

        torch.set_num_threads(1)
        self.model = zoo.resolve_teacher(env_id) if teacher is None else teacher
        self.q_net = self.model.policy.q_net
        self.q_net.eval()
        self.env = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n_envs)],
                                            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
        self.n_actions = int(self.env.single_action_space.n)
        self.epsilon = float(epsilon)
        self.rng = np.random.default_rng(seed)
        self.obs, _ = self.env.reset(seed=int(self.rng.integers(2**31 - 1)))
        self.episodes = 0

    def q_values(self, X: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            return self.q_net(torch.as_tensor(np.asarray(X), dtype=torch.float32)).numpy().astype(np.float64)

    def batch(self, n: int, *, greedy: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """``n`` visited states (consecutive vector steps) and their teacher Q-vectors."""
        rows, have = [], 0
        while have < n:
            x = np.asarray(self.obs, dtype=np.float64)
            rows.append(x)
            have += len(x)
            a = np.argmax(self.q_values(x), axis=1)
            if not greedy and self.epsilon > 0:
                explore = self.rng.random(len(a)) < self.epsilon
                a = np.where(explore, self.rng.integers(self.n_actions, size=len(a)), a)
            self.obs, _, term, trunc, _ = self.env.step(a)
            self.episodes += int(np.sum(term | trunc))
        X = np.concatenate(rows)[:n]
        return X, self.q_values(X)

    def close(self) -> None:
        self.env.close()


def _atomic_json(path: str, obj) -> None:
    from qbsp_rl._io import atomic_write

    atomic_write(path, lambda fh: fh.write(json.dumps(obj, indent=1).encode()))


def summarize(record: dict) -> dict:
    """The slopes and final fidelity of a soak record (see the module docstring)."""
    cps = record["checkpoints"]
    wall = np.array([s for c in cps for s in c["fit_wall"]])
    cpu = np.array([s for c in cps for s in c["fit_cpu"]])
    batch, window = record["batch"], record["forest_params"].get("window", 10_000)
    full = -(-window // batch)  # batches until the window is full
    out: dict = {"n_transitions": int(cps[-1]["n"]) if cps else 0, "n_batches": int(len(wall)),
                 "window_full_after_batches": int(full)}
    after_w, after_c = wall[full:], cpu[full:]
    if len(after_w) >= 20:
        out["time_ratio_wall"] = float(after_w[-10:].mean() / after_w[:10].mean())
        out["time_ratio_cpu"] = float(after_c[-10:].mean() / after_c[:10].mean())
        out["first10_after_window_cpu_s"] = float(after_c[:10].mean())
        out["last10_cpu_s"] = float(after_c[-10:].mean())
    if len(after_w) >= 200:
        out["time_ratio_wall_median100"] = float(np.median(after_w[-100:]) / np.median(after_w[:100]))
        out["time_ratio_cpu_median100"] = float(np.median(after_c[-100:]) / np.median(after_c[:100]))
    if len(after_c) >= 3:
        n = (np.arange(len(after_c)) + full + 1) * batch
        slope = np.polyfit(n, after_c, 1)[0]
        out["cpu_slope_per_100k"] = float(slope * 100_000 / after_c.mean())
    at = [c for c in cps if c["n"] >= 100_000]
    if at:
        ref, last = at[0], cps[-1]
        out["rss_at_100k_mb"] = ref["rss"] / 2**20
        out["rss_end_mb"] = last["rss"] / 2**20
        out["rss_growth"] = (last["rss"] - ref["rss"]) / ref["rss"]
        out["traced_at_100k_mb"] = ref["traced"] / 2**20
        out["traced_end_mb"] = last["traced"] / 2**20
        out["traced_growth"] = (last["traced"] - ref["traced"]) / ref["traced"]
        if len(at) >= 3:
            n = np.array([c["n"] for c in at], dtype=float)
            out["rss_slope_mb_per_100k"] = float(np.polyfit(n, [c["rss"] for c in at], 1)[0] * 1e5 / 2**20)
    if cps:
        out["final"] = {k: cps[-1][k] for k in ("holdout_mae", "holdout_rmse", "holdout_agreement", "n_leaves",
                                                "n_leaves_total")}
        loads = [c["load1"] for c in cps]
        out["load1_min_mean_max"] = [float(min(loads)), float(np.mean(loads)), float(max(loads))]
    return out


def soak(env_id: str, *, transitions: int, batch: int = 1000, every: int = 10, holdout: int = 5000,
         epsilon: float = 0.05, seed: int = 0, n_envs: int = 8, forest_params: dict | None = None,
         json_path: str | None = None,
         trace: bool = True, progress: bool = True, teacher=None) -> dict:
    """Run the soak; returns the record (``{"checkpoints": [...], "summary": {...}, ...}``)."""
    from qbsp_rl import QBSPForest
    from qbsp_rl.online.metrics import fidelity, leaf_counts

    forest_params = dict(forest_params or {})
    stream = Stream(env_id, epsilon=epsilon, seed=seed, n_envs=n_envs, teacher=teacher)
    hold_stream = Stream(env_id, epsilon=0.0, seed=seed + 10_000, n_envs=n_envs, teacher=stream.model)
    Xh, Qh = hold_stream.batch(holdout, greedy=True)
    hold_stream.close()
    forest = QBSPForest(stream.n_actions, seed=seed, **forest_params)
    record = {"env": env_id, "transitions": transitions, "batch": batch, "every": every, "holdout": holdout,
              "epsilon": epsilon, "seed": seed, "n_envs": n_envs, "forest_params": forest.get_params(), "trace": trace,
              "cpu_count": os.cpu_count(), "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "stream": "bundled zoo teacher, epsilon-greedy play, full Q-vector labels",
              "checkpoints": []}
    if trace:
        tracemalloc.start()
    t_start = time.perf_counter()
    n, k = 0, 0
    wall, cpu = [], []
    try:
        while n < transitions:
            X, Q = stream.batch(min(batch, transitions - n))
            t0, c0 = time.perf_counter(), time.thread_time()
            forest.partial_fit(X, Q)
            cpu.append(time.thread_time() - c0)
            wall.append(time.perf_counter() - t0)
            n += len(X)
            k += 1
            del X, Q
            if k % every == 0 or n >= transitions:
                traced, traced_peak = tracemalloc.get_traced_memory() if trace else (0, 0)
                if trace:
                    tracemalloc.reset_peak()
                cp = {"n": n, "batches": k, "rss": _rss_bytes(), "rss_peak": _peak_rss_bytes(), "traced": traced,
                      "traced_peak": traced_peak, "fit_wall": wall, "fit_cpu": cpu,
                      "elapsed": time.perf_counter() - t_start, "load1": os.getloadavg()[0],
                      "episodes": stream.episodes,
                      **{f"holdout_{m}": v for m, v in fidelity(Qh, forest.predict(Xh)).items()},
                      **leaf_counts(forest)}
                cp = {key: (float(v) if isinstance(v, np.floating) else v) for key, v in cp.items()}
                record["checkpoints"].append(cp)
                wall, cpu = [], []
                if progress:
                    print(f"{env_id} n={n:>8} rss={cp['rss'] / 2**20:7.1f}MB traced={traced / 2**20:6.1f}MB "
                          f"cpu/batch={np.mean(cp['fit_cpu']):.3f}s wall/batch={np.mean(cp['fit_wall']):.3f}s "
                          f"mae={cp['holdout_mae']:.3f} agree={cp['holdout_agreement']:.3f} "
                          f"load={cp['load1']:.2f}", flush=True)
                if json_path:
                    record["summary"] = summarize(record)
                    _atomic_json(json_path, record)
    finally:
        if trace:
            tracemalloc.stop()
        stream.close()
    record["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    record["summary"] = summarize(record)
    if json_path:
        _atomic_json(json_path, record)
    return record


def plot(record: dict, out: str) -> None:
    """Four panels against transitions: RSS and tracemalloc, CPU and wall seconds per batch, held-out fidelity."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cps = record["checkpoints"]
    n = np.array([c["n"] for c in cps]) / 1000
    s = record.get("summary") or summarize(record)
    fig, ax = plt.subplots(1, 3, figsize=(14, 3.8))
    ax[0].plot(n, [c["rss"] / 2**20 for c in cps], label="RSS")
    ax[0].plot(n, [c["traced"] / 2**20 for c in cps], label="tracemalloc current")
    ax[0].plot(n, [c["traced_peak"] / 2**20 for c in cps], label="tracemalloc peak (per 10 batches)", alpha=0.6)
    ax[0].set_ylabel("MiB")
    ax[0].set_title(f"memory (RSS growth 100k->end {100 * s.get('rss_growth', float('nan')):+.1f} %)")
    ax[0].legend(fontsize=7)
    ax[1].plot(n, [np.mean(c["fit_cpu"]) for c in cps], label="CPU s / batch (this thread)")
    ax[1].plot(n, [np.mean(c["fit_wall"]) for c in cps], label="wall s / batch", alpha=0.6)
    ax[1].set_ylim(bottom=0)
    ax[1].set_title(f"partial_fit per batch of {record['batch']} (CPU last10/first10 "
                    f"{s.get('time_ratio_cpu', float('nan')):.2f})")
    ax[1].legend(fontsize=7)
    ax[2].plot(n, [c["holdout_mae"] for c in cps], label="held-out MAE")
    ax[2].plot(n, [c["holdout_rmse"] for c in cps], label="held-out RMSE")
    ax3 = ax[2].twinx()
    ax3.plot(n, [c["holdout_agreement"] for c in cps], color="C2", label="agreement")
    ax3.set_ylim(0, 1.01)
    ax3.set_ylabel("action agreement")
    ax[2].set_title("fidelity on a fixed held-out set")
    ax[2].legend(fontsize=7, loc="center right")
    for a in ax:
        a.set_xlabel("transitions (thousands)")
        a.grid(alpha=0.3)
    load = s.get("load1_min_mean_max", [float("nan")] * 3)
    fig.suptitle(f"{record['env']} soak, window {record['forest_params'].get('window')}, "
                 f"load average {load[0]:.1f}-{load[2]:.1f} (shared 2-core machine)", fontsize=10)
    fig.tight_layout()
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _forest_params(args) -> dict:
    params = {}
    for name in ("window", "max_leaves", "n_particles", "n_stages"):
        v = getattr(args, name)
        if v is not None:
            params[name] = v
    return params


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description="Soak QBSPForest.partial_fit on a long teacher-labelled stream.")
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--every", type=int, default=10, help="batches between checkpoints")
    p.add_argument("--holdout", type=int, default=5000)
    p.add_argument("--epsilon", type=float, default=0.05)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-envs", type=int, default=8, help="env copies the teacher plays")
    p.add_argument("--window", type=int)
    p.add_argument("--max-leaves", type=int)
    p.add_argument("--n-particles", type=int)
    p.add_argument("--n-stages", type=int)
    p.add_argument("--no-trace", action="store_true", help="switch tracemalloc off")
    p.add_argument("--json", help="write the record here (rewritten at every checkpoint)")
    p.add_argument("--plot", nargs="+", metavar="JSON", help="plot these records instead of running")
    p.add_argument("--out", help="figure path for --plot (one JSON) or a directory (several)")
    p.add_argument("--quiet", action="store_true")
    args = p.parse_args(argv)
    if args.plot:
        for path in args.plot:
            with open(path) as fh:
                record = json.load(fh)
            if args.out and len(args.plot) == 1:
                out = args.out
            else:
                stem = os.path.splitext(os.path.basename(path))[0]
                out = os.path.join(args.out or "docs/figures", stem + ".png")
            plot(record, out)
            print(out)
        return {}
    if args.transitions < 1 or args.batch < 1 or args.every < 1 or args.holdout < 1 or args.n_envs < 1:
        p.error("--transitions, --batch, --every, --holdout and --n-envs must be >= 1")
    record = soak(args.env, transitions=args.transitions, batch=args.batch, every=args.every,
                  holdout=args.holdout, epsilon=args.epsilon, seed=args.seed, n_envs=args.n_envs,
                  forest_params=_forest_params(args),
                  json_path=args.json, trace=not args.no_trace, progress=not args.quiet)
    print(json.dumps(record["summary"], indent=1))
    return record


if __name__ == "__main__":
    main()
    sys.exit(0)
