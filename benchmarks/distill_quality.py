"""Distillation quality per environment and mode: teacher vs forest, the paper's protocol.

For every environment and mode (``teacher``: the paper's teacher-played stream; ``dagger``: the forest
plays after the first batch) and every seed:

1. distill the bundled zoo teacher online on 30,000 transitions (batches of 1,000) -- the paper's
   "trees trained over 30,000 consecutive transitions";
2. score the forest on 10,000 held-out teacher-played states (fresh episodes, other seeds): MAE and RMSE
   exactly as eqs. (3)-(4), and greedy-action agreement;
3. play teacher and forest for 100 episodes on the same seeds (episode k reset with 100000 + k);
4. record leaves per action and the wall time of the distillation.

Prints a table and writes JSON. ``--quick`` shrinks everything for a smoke run. Forest settings can be
overridden (``--target``, ``--ranking-weight``, ``--max-leaves``, ``--window``, ...) to compare defaults.

Examples::

    python benchmarks/distill_quality.py                       # all three envs, both modes, 1 seed
    python benchmarks/distill_quality.py --envs CartPole-v1 --modes dagger --seeds 0 1 2
    python benchmarks/distill_quality.py --quick --out /tmp/q.json
    python benchmarks/distill_quality.py --envs MountainCar-v0 --target shared --max-leaves 64
"""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import numpy as np

ENVS = ("CartPole-v1", "MountainCar-v0", "LunarLander-v3")
#: The issue's targets: (reward floor or "teacher", leaves per action).
TARGETS = {"CartPole-v1": (500.0, 32), "MountainCar-v0": ("teacher", 45), "LunarLander-v3": (200.0, 128)}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("Examples::")[1])
    p.add_argument("--envs", nargs="+", default=list(ENVS), choices=ENVS)
    p.add_argument("--modes", nargs="+", default=["teacher", "dagger"], choices=["teacher", "dagger"])
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--n-transitions", type=int, default=30_000)
    p.add_argument("--batch-size", type=int, default=1_000)
    p.add_argument("--holdout", type=int, default=10_000)
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--eval-every", type=int, default=None, help="periodic evaluation during distillation")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--select-best", action="store_true", help="keep the best evaluated iterate (needs --eval-every)")
    p.add_argument("--teacher", action="append", default=[], metavar="ENV=PATH",
                   help="use this teacher (SB3 .zip or zoo checkpoint) instead of the bundled one")
    p.add_argument("--quick", action="store_true",
                   help="smoke run: 5,000 transitions, 2,000 held-out states, 20 episodes")
    p.add_argument("--out", default="distill_quality.json", help="JSON results file")
    p.add_argument("--no-progress", action="store_true")
    for flag, typ in (("--target", str), ("--ranking-weight", float), ("--ranking-loss", str),
                      ("--max-leaves", int), ("--window", int), ("--n-particles", int), ("--n-stages", int), ("--trees-per-action", int),
                      ("--min-leaf-samples", int), ("--budget", float)):
        p.add_argument(flag, type=typ, default=None, help="forest setting (default: the library's)")
    args = p.parse_args(argv)
    if args.quick:
        args.n_transitions, args.holdout, args.episodes = 5_000, 2_000, 20
    return args


def forest_kwargs(args) -> dict:
    names = ("target", "ranking_weight", "ranking_loss", "max_leaves", "window", "n_particles", "n_stages",
             "trees_per_action", "min_leaf_samples", "budget")
    return {n: getattr(args, n) for n in names if getattr(args, n) is not None}


def load_teachers(args):
    from qbsp_rl.zoo import resolve_teacher

    overrides = {}
    for spec in args.teacher:
        env_id, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"--teacher expects ENV=PATH, got {spec!r}")
        overrides[env_id] = path
    return {env_id: resolve_teacher(overrides.get(env_id), env_id) for env_id in args.envs}


def run_one(teacher, env_id, mode, seed, args, teacher_reward, holdout):
    from qbsp_rl import distill
    from qbsp_rl.model.forest import QBSPForest
    from qbsp_rl import evaluate, fidelity

    forest = QBSPForest(int(teacher.action_space.n), seed=seed, **forest_kwargs(args))
    t0 = time.perf_counter()
    forest = distill(teacher, env_id, forest, n_transitions=args.n_transitions, batch_size=args.batch_size,
                     mode=mode, eval_every=args.eval_every, eval_episodes=args.eval_episodes,
                     select_best=args.select_best, seed=seed, progress=not args.no_progress)
    wall = time.perf_counter() - t0
    X, Q = holdout
    fid = fidelity(Q, forest.predict(X))
    rewards, _ = evaluate(forest.flat(), env_id, n_episodes=args.episodes, seed=100_000, return_episode_rewards=True)
    leaves = np.asarray(forest.n_leaves, dtype=float)
    return {
        "env": env_id, "mode": mode, "seed": seed,
        "teacher_reward": teacher_reward,
        "forest_reward": [float(np.mean(rewards)), float(np.std(rewards))],
        "forest_episode_rewards": [float(r) for r in rewards],
        **fid,
        "leaves_per_action": leaves.tolist(), "leaves_per_action_max": float(leaves.max()),
        "leaves_total": int(forest.n_leaves_total),
        "distill_seconds": wall, "n_batches": int(forest.n_batches_),
        "forest_params": forest.get_params(),
    }


def meets_target(row) -> str:
    floor, max_leaves = TARGETS[row["env"]]
    floor = row["teacher_reward"][0] if floor == "teacher" else floor
    ok = row["forest_reward"][0] >= floor - 1e-9 and row["leaves_per_action_max"] <= max_leaves
    return "yes" if ok else "no"


def table(rows) -> str:
    from qbsp_rl._cli._common import format_table

    head = ["env", "mode", "seed", "teacher reward", "forest reward", "MAE", "RMSE", "agree", "leaves/action (max)",
            "wall s", "target"]
    body = []
    for r in rows:
        t, f = r["teacher_reward"], r["forest_reward"]
        body.append([r["env"], r["mode"], r["seed"], f"{t[0]:.1f} ± {t[1]:.1f}", f"{f[0]:.1f} ± {f[1]:.1f}",
                     f"{r['mae']:.3f}", f"{r['rmse']:.3f}", f"{r['agreement']:.3f}",
                     " / ".join(f"{v:g}" for v in r["leaves_per_action"]) + f" ({r['leaves_per_action_max']:g})",
                     f"{r['distill_seconds']:.0f}", meets_target(r)])
    return format_table(head, body)


def main(argv=None) -> int:
    import torch

    torch.set_num_threads(1)
    from qbsp_rl import collect_states
    from qbsp_rl import evaluate

    args = parse_args(argv)
    teachers = load_teachers(args)
    rows = []
    for env_id in args.envs:
        teacher = teachers[env_id]
        t_rewards, _ = evaluate(teacher, env_id, n_episodes=args.episodes, seed=100_000, return_episode_rewards=True)
        teacher_reward = [float(np.mean(t_rewards)), float(np.std(t_rewards))]
        holdout = collect_states(teacher, env_id, args.holdout, seed=200_000)
        for mode in args.modes:
            for seed in args.seeds:
                row = run_one(teacher, env_id, mode, seed, args, teacher_reward, holdout)
                rows.append(row)
                print(table([row]).splitlines()[-1], flush=True)
    print()
    print(table(rows))
    meta = {
        "protocol": {"n_transitions": args.n_transitions, "batch_size": args.batch_size, "holdout": args.holdout,
                     "holdout_seed": 200_000, "episodes": args.episodes, "episode_seeds": "100000 + k",
                     "eval_every": args.eval_every, "select_best": args.select_best},
        "forest_overrides": forest_kwargs(args),
        "targets": {k: list(v) for k, v in TARGETS.items()},
        "python": sys.version.split()[0], "platform": platform.platform(),
        "command": " ".join(sys.argv),
    }
    with open(args.out, "w") as fh:
        json.dump({"meta": meta, "results": rows}, fh, indent=2)
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
