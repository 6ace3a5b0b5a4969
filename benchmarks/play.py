"""Play after distillation: ``qbsp_rl.distill`` per seed, then 100 episodes on two sets of env seeds.

The protocol of docs/algorithm.md §7.1's play tables: for every seed s, ``distill(teacher, env, seed=s,
forest_params=..., **distill_kwargs)`` on the teacher (``--teacher``, default the bundled zoo teacher; see
``benchmarks.teachers`` for the benchmark teachers; the library's defaults unless overridden),
then the returned forest plays ``--episodes`` episodes on env seeds 10,000 + k (the *first set*, the same
for every run) and on the run's final seeds 100,000 + s + k (what ``qbsp-rl distill --seed s`` reports).
Rewards do not depend on the machine's load; ``distill_s`` does. Prints one line per run, then the mean over
seeds and how many reach ``--floor``; ``--json`` writes every row.

Examples::

    python -m benchmarks.play --env LunarLander-v3 --seeds 0 1 2 3 4 5 6 7 8 9
    python -m benchmarks.play --env CartPole-v1 --seeds 0 1 2 --distill '{"mode": "teacher", "epsilon": 0.2}'
    python -m benchmarks.play --env LunarLander-v3 --seeds 0 1 --forest '{"leaf_values": "tilted"}'
    python -m benchmarks.play --teacher CartPole-v1/b2 --seeds 0 1 2 3 4 --floor 475
"""
from __future__ import annotations

import json
import time

import numpy as np

from benchmarks import _per_seed

FIRST_SET = 10_000


def parse_args(argv=None):
    p = _per_seed.parser(__doc__)
    p.add_argument("--distill", type=json.loads, default={}, help="other distill keyword arguments (JSON object)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--floor", type=float, default=None, help="count the runs whose first-set mean reaches this")
    args = p.parse_args(argv)
    _per_seed.require_objects(p, args, "forest", "distill")
    return args


def run_one(teacher, env_id: str, seed: int, args) -> dict:
    from qbsp_rl import distill, evaluate
    from qbsp_rl._defaults import final_seeds

    t = time.perf_counter()
    forest = distill(teacher, env_id, seed=seed, forest_params=dict(args.forest), progress=False, **args.distill)
    wall = time.perf_counter() - t
    view = forest.flat()
    first, _ = evaluate(view, env_id, n_episodes=args.episodes, seed=FIRST_SET, return_episode_rewards=True)
    final, _ = evaluate(view, env_id, n_episodes=args.episodes, seed=final_seeds(seed)[0], return_episode_rewards=True)
    return {"env": env_id, "seed": seed, "forest_params": args.forest, "distill_kwargs": args.distill,
            "first_set": [float(np.mean(first)), float(np.std(first))],
            "final_seeds": [float(np.mean(final)), float(np.std(final))],
            "leaves_per_action": np.asarray(forest.n_leaves, dtype=float).tolist(), "distill_s": wall}


def main(argv=None) -> dict:
    args = parse_args(argv)
    rows = _per_seed.run_seeds(args, run_one, lambda r: (
        f"{r['first_set'][0]:.1f} ± {r['first_set'][1]:.1f} (env seeds {FIRST_SET}+) / "
        f"{r['final_seeds'][0]:.1f} ± {r['final_seeds'][1]:.1f} (final seeds), leaves/action "
        f"{max(r['leaves_per_action']):g}, distill {r['distill_s']:.0f} s"))
    firsts = np.array([r["first_set"][0] for r in rows])
    finals = np.array([r["final_seeds"][0] for r in rows])
    summary = {"mean_first_set": float(firsts.mean()), "mean_final_seeds": float(finals.mean())}
    line = f"mean over {len(rows)} seeds: {summary['mean_first_set']:.1f} / {summary['mean_final_seeds']:.1f}"
    if args.floor is not None:
        summary["n_at_floor"] = int(np.sum(firsts >= args.floor))
        line += f"; first set >= {args.floor:g} on {summary['n_at_floor']} of {len(rows)}"
    return _per_seed.finish(args, rows, summary, line)


if __name__ == "__main__":
    main()
