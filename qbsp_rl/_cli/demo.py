"""``qbsp-rl demo``: distill the bundled CartPole-v1 teacher online and show what came out.

It runs the whole loop a user would: load the bundled DQN, distill it with the library's defaults (DAgger:
the forest plays after the first batch, the teacher labels every state; the forest that scores best at the
periodic evaluations is kept), compare teacher and forest (reward over 100 episodes on the same seeds, other
seeds than the periodic evaluations; MAE / RMSE / agreement on held-out teacher states; leaves per action),
and leave TensorBoard logs, the saved forest, its rules and a JSON summary in the output directory. The
results table is printed last, after a short summary of the policy.
"""
from __future__ import annotations

import os
import time

from .. import _defaults
from ._common import (HelpFormatter, add_distill_args, add_teacher_arg, compare, comparison_table, distill_kwargs,
                      resolve_teacher, selects_best, write_json, write_text)

ENV_ID = "CartPole-v1"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="distill the bundled CartPole-v1 teacher and show teacher vs forest (a few minutes)",
        description=__doc__.split("\n\n")[1].replace("\n", " "),
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", default="qbsp_demo", help="output directory (TensorBoard logs, forest, rules, JSON)")
    add_teacher_arg(p)
    p.add_argument("--rules", action="store_true", help="also print every rule (they are always saved to rules.txt)")
    add_distill_args(p, modes=False)
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ..online import distill

    torch.set_num_threads(1)
    logdir = os.path.join(args.out, "tensorboard")
    forest_path = os.path.join(args.out, "forest.qbsp")
    rules_path = os.path.join(args.out, "rules.txt")
    json_path = os.path.join(args.out, "results.json")
    bundled = args.teacher in (None, "zoo")
    if args.n_transitions is None:
        args.n_transitions = _defaults.n_transitions_for(ENV_ID)
    teacher = resolve_teacher(args.teacher, ENV_ID)
    os.makedirs(args.out, exist_ok=True)
    print(f"qbsp-rl demo: distilling the {'bundled ' if bundled else ''}{ENV_ID} DQN teacher into a Q-BSP forest, "
          "online (DAgger: the forest plays after the first batch, the teacher labels every state).")
    t0 = time.perf_counter()
    forest = distill(teacher, ENV_ID, logger=logdir, **distill_kwargs(args))
    wall = time.perf_counter() - t0
    forest.save(forest_path)
    print(f"distilled {args.n_transitions} transitions in {wall:.1f} s; evaluating teacher and forest on "
          f"{args.episodes} episodes with the same seeds...")
    res = compare(teacher, forest, ENV_ID, episodes=args.episodes, holdout=args.holdout, seed=args.seed)
    res.update({"mode": "dagger", "n_transitions": args.n_transitions, "distill_seconds": wall,
                "select_best": selects_best(args), "forest": forest_path, "forest_params": forest.get_params()})
    rules = _rules(forest)
    write_text(rules_path, rules + "\n")
    write_json(json_path, res)

    print()
    if args.rules:
        print("The forest's rules (Q-values add up over the trees; the action is the argmax):")
        print(rules)
        print()
    print(_policy_summary(forest, rules))
    print(f"Wrote {forest_path}, {rules_path}, {json_path}")
    print(f"TensorBoard curves: tensorboard --logdir {logdir}")
    teacher_arg = "zoo" if bundled else args.teacher
    print(f"Re-evaluate:        qbsp-rl evaluate {forest_path} {ENV_ID} --teacher {teacher_arg} --seed {args.seed} "
          f"--episodes {args.episodes} --holdout {args.holdout}")
    print()
    print(comparison_table(res))
    return 0


def _rules(forest) -> str:
    from ..explain.export import KNOWN_ACTION_NAMES, KNOWN_FEATURE_NAMES, export_text

    return export_text(forest, feature_names=KNOWN_FEATURE_NAMES[ENV_ID], action_names=KNOWN_ACTION_NAMES[ENV_ID])


def _policy_summary(forest, rules: str) -> str:
    """A few lines about the policy: its size and where the rules are (the rules themselves go to the file)."""
    flat = forest.flat()
    kinds = {}
    for k in flat.tree_kind:
        kinds[k] = kinds.get(k, 0) + 1
    trees = ", ".join(f"{n} {k}" for k, n in kinds.items())
    cuts = int((flat.left >= 0).sum())
    return (f"The policy: {flat.n_trees} trees ({trees}), {int(forest.n_leaves_total)} leaves, {cuts} cuts, each a "
            f"linear inequality in two raw features; {len(rules.splitlines())} lines of rules in rules.txt "
            "(--rules prints them).")
