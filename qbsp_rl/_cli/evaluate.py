"""``qbsp-rl evaluate FOREST ENV``: reward of a saved forest, optionally next to its teacher."""
from __future__ import annotations

import argparse
import json
import sys


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="play a saved forest and report its reward (and fidelity to a teacher)",
        description="Play a saved forest greedily for N episodes with fixed seeds (episode k uses SEED + k). "
                    "With --teacher, also play the teacher on the same seeds and score the forest's Q-values "
                    "on held-out teacher states.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("forest", metavar="FOREST", help="a file written by QBSPForest.save (or export's JSON)")
    p.add_argument("env", metavar="ENV", help="gymnasium environment id")
    p.add_argument("--episodes", type=int, default=100, help="evaluation episodes")
    p.add_argument("--seed", type=int, default=100_000, help="seed of the first episode")
    p.add_argument("--teacher", metavar="PATH", default=None,
                   help="compare with a teacher: 'zoo' for the bundled one, an SB3 .zip, or a teacher checkpoint")
    p.add_argument("--holdout", type=int, default=10_000, help="held-out teacher states (with --teacher)")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the result as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        return _run(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"qbsp-rl evaluate: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    from ..export import load_forest
    from ..metrics import evaluate
    from .distill import compare, comparison_table, format_table, load_teacher

    forest = load_forest(args.forest)
    if args.teacher is not None:
        import torch

        torch.set_num_threads(1)
        teacher = load_teacher(args.teacher, args.env)
        if not hasattr(forest, "flat"):  # a FlatForest read from JSON is already the flat view
            raise ValueError("--teacher comparison needs a QBSPForest file (the JSON export has no n_leaves).")
        res = compare(teacher, forest, args.env, episodes=args.episodes, seed=args.seed, holdout=args.holdout,
                      holdout_seed=args.seed + 1_000_000)
        print(comparison_table(res))
    else:
        mean, std = evaluate(forest, args.env, n_episodes=args.episodes, seed=args.seed)
        leaves = getattr(forest, "n_leaves", None)
        if leaves is None:
            leaves = forest.n_leaves_per_tree()
        res = {"env": args.env, "episodes": args.episodes, "eval_seed": args.seed, "forest_reward": (mean, std),
               "leaves": [float(v) for v in leaves]}
        print(format_table([args.env, f"reward ({args.episodes} ep.)", "leaves"],
                           [["forest (Q-BSP)", f"{mean:.1f} ± {std:.1f}", " / ".join(f"{v:g}" for v in leaves)]]))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0
