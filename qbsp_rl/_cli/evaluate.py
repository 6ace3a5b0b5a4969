"""``qbsp-rl evaluate FOREST ENV``: reward of a saved forest, optionally next to its teacher."""
from __future__ import annotations

from .. import _defaults
from ._common import (HelpFormatter, add_env_args, add_forest_arg, add_teacher_arg, add_vec_normalize_arg, compare,
                      comparison_table, format_table, load_forest, resolve_env, resolve_teacher, write_json)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate",
        help="play a saved forest and report its reward (and fidelity to a teacher)",
        description="Play a saved forest greedily on the final-comparison protocol of a run seeded with --seed "
                    "(the episodes and held-out states `qbsp-rl distill --seed SEED` and `qbsp-rl demo --seed SEED` "
                    "report). With --teacher, also play the teacher on the same episodes and score the forest's "
                    "Q-values on held-out teacher states.",
        formatter_class=HelpFormatter,
    )
    add_forest_arg(p)
    p.add_argument("env", metavar="ENV", nargs="?", default=None,
                   help="gymnasium environment id (default: the one the forest file records)")
    p.add_argument("--episodes", type=int, default=_defaults.FINAL_EPISODES, help="evaluation episodes")
    p.add_argument("--seed", type=int, default=_defaults.SEED,
                   help="the run's seed: episode k is seeded 100000 + SEED + k, the held-out states 200000 + SEED "
                        f"(default: {_defaults.SEED})")
    add_teacher_arg(p, default=None)
    add_vec_normalize_arg(p)
    add_env_args(p)
    p.add_argument("--holdout", type=int, default=_defaults.FINAL_HOLDOUT, help="held-out teacher states (with --teacher)")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the result as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..online.rollout import evaluate

    from ..explain.export import env_info_of

    forest = load_forest(args.forest)
    env = resolve_env(args, args.env or env_info_of(forest).env_id)
    if args.teacher is not None:
        import torch

        torch.set_num_threads(1)
        teacher = resolve_teacher(args.teacher, env.id, args.vec_normalize)
        res = compare(teacher, forest, env, episodes=args.episodes, holdout=args.holdout, seed=args.seed)
        print(comparison_table(res))
    else:
        episode_seed, _ = _defaults.final_seeds(args.seed)
        e = env.arg()
        try:
            mean, std = evaluate(forest, e, n_episodes=args.episodes, seed=episode_seed)
        finally:
            if not isinstance(e, str):
                e.close()
        leaves = [float(v) for v in forest.n_leaves]
        res = {"env": env.id, "episodes": args.episodes, "eval_seed": episode_seed, "seed": args.seed,
               "forest_reward": (mean, std), "leaves_per_action": leaves, "leaves_total": int(forest.n_leaves_total)}
        print(format_table([env.id, f"reward ({args.episodes} ep.)", "leaves per action"],
                           [["forest (Q-BSP)", f"{mean:.1f} ± {std:.1f}", " / ".join(f"{v:g}" for v in leaves)]]))
    if args.json:
        write_json(args.json, res)
    return 0
