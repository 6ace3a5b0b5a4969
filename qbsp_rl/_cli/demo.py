"""``qbsp-rl demo``: distill the bundled CartPole-v1 teacher online and show what came out.

It runs the whole loop a user would: load the bundled DQN, distill it with DAgger (the forest plays
after the first batch, the teacher labels every state; the forest that scores best at the periodic
evaluations is kept), compare teacher and forest (reward over 100 episodes on the same seeds, other seeds
than the periodic evaluations; MAE / RMSE / agreement on held-out teacher states; leaves per action),
print the forest's rules, and leave TensorBoard logs, the saved forest, the rules and a JSON summary in
the output directory.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

ENV_ID = "CartPole-v1"


def add_parser(subparsers) -> None:
    from .distill import add_forest_args

    p = subparsers.add_parser(
        "demo",
        help="distill the bundled CartPole-v1 teacher and show teacher vs forest (a few minutes)",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", default="qbsp_demo", help="output directory (TensorBoard logs, forest, rules, JSON)")
    p.add_argument("--teacher", metavar="PATH", default=None,
                   help="use this SB3 .zip / teacher checkpoint instead of the bundled CartPole teacher")
    p.add_argument("--n-transitions", type=int, default=20_000, help="labelled transitions")
    p.add_argument("--batch-size", type=int, default=1_000, help="transitions per partial_fit")
    p.add_argument("--eval-every", type=int, default=2_000, help="periodic evaluation (TensorBoard curve)")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes per periodic evaluation")
    p.add_argument("--select-best", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the evaluated forest with the best reward (VIPER's rule) instead of the last "
                        "(default: on when --eval-every is not 0)")
    p.add_argument("--episodes", type=int, default=100, help="final comparison episodes")
    p.add_argument("--holdout", type=int, default=10_000, help="held-out teacher states for MAE / RMSE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-rules", action="store_true", help="do not print the rules (they are still saved)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_forest_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        return _run(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"qbsp-rl demo: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import torch

    torch.set_num_threads(1)
    from ..distill import distill
    from ..forest import QBSPForest
    from .distill import _select_best, compare, comparison_table, forest_kwargs, load_teacher

    os.makedirs(args.out, exist_ok=True)
    logdir = os.path.join(args.out, "tensorboard")
    forest_path = os.path.join(args.out, "forest.qbsp")
    print(f"qbsp-rl demo: distilling the {'bundled ' if args.teacher is None else ''}{ENV_ID} DQN teacher into a "
          f"Q-BSP forest, online (DAgger: the forest plays after the first batch, the teacher labels every state).")
    teacher = load_teacher(args.teacher, ENV_ID)
    forest = QBSPForest(int(teacher.action_space.n), seed=args.seed, **forest_kwargs(args))
    t0 = time.perf_counter()
    forest = distill(
        teacher, ENV_ID, forest, n_transitions=args.n_transitions, batch_size=args.batch_size, mode="dagger",
        eval_every=args.eval_every or None, eval_episodes=args.eval_episodes, logger=logdir,
        select_best=_select_best(args), progress=not args.no_progress, seed=args.seed,
    )
    wall = time.perf_counter() - t0
    forest.save(forest_path)
    print(f"distilled {args.n_transitions} transitions in {wall:.1f} s; evaluating teacher and forest on "
          f"{args.episodes} episodes with the same seeds...")
    res = compare(teacher, forest, ENV_ID, episodes=args.episodes, seed=100_000 + args.seed,
                  holdout=args.holdout, holdout_seed=200_000 + args.seed)
    res.update({"mode": "dagger", "n_transitions": args.n_transitions, "distill_seconds": wall,
                "select_best": _select_best(args),
                "forest": forest_path, "forest_params": forest.get_params()})
    print()
    print(comparison_table(res))
    print()

    rules = _rules(forest)
    if rules is not None:
        with open(os.path.join(args.out, "rules.txt"), "w") as fh:
            fh.write(rules + "\n")
        if not args.no_rules:
            print("The forest's rules (Q-values add up over the trees; the action is the argmax):")
            print(rules)
            print()
    with open(os.path.join(args.out, "results.json"), "w") as fh:
        json.dump(res, fh, indent=2)
    print(f"Wrote {forest_path}, {os.path.join(args.out, 'rules.txt')}, {os.path.join(args.out, 'results.json')}")
    print(f"TensorBoard curves: tensorboard --logdir {logdir}")
    print(f"Re-evaluate:        qbsp-rl evaluate {forest_path} {ENV_ID} --teacher {args.teacher or 'zoo'}")
    return 0


def _rules(forest):
    from ..export import KNOWN_ACTION_NAMES, KNOWN_FEATURE_NAMES, export_text

    return export_text(forest, feature_names=KNOWN_FEATURE_NAMES[ENV_ID], action_names=KNOWN_ACTION_NAMES[ENV_ID])
