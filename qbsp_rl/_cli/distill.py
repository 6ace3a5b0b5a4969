"""``qbsp-rl distill ENV``: distill a DQN teacher into a forest, online, save it and compare it with the teacher."""
from __future__ import annotations

import time
import warnings

from .. import _defaults
from ._common import (HelpFormatter, add_distill_args, add_env_args, add_teacher_arg, add_vec_normalize_arg, compare,
                      comparison_table, distill_kwargs, format_table, resolve_env, resolve_teacher, selects_best,
                      write_json)

__all__ = ["add_parser", "run", "load_teacher", "format_table"]


def load_teacher(spec, env_id):
    """Deprecated: use :func:`qbsp_rl.zoo.resolve_teacher` (the one meaning of ``--teacher``)."""
    warnings.warn("qbsp_rl._cli.distill.load_teacher is deprecated; use qbsp_rl.zoo.resolve_teacher.",
                  DeprecationWarning, stacklevel=2)
    return resolve_teacher(spec, env_id)


def default_out(env_id: str) -> str:
    return f"{env_id}.qbsp"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "distill",
        help="distill a DQN teacher into a Q-BSP forest (online)",
        description="Distill a DQN teacher into a Q-BSP forest online (qbsp_rl.distill with the same defaults and "
                    "seed: the same forest), save it, and compare it with the teacher on held-out episodes and "
                    "states (`qbsp-rl evaluate FOREST ENV --teacher ... --seed SEED` reproduces the comparison).",
        formatter_class=HelpFormatter,
    )
    p.add_argument("env", metavar="ENV", help="gymnasium environment id, e.g. CartPole-v1 (your own: see --env-module)")
    add_teacher_arg(p)
    add_vec_normalize_arg(p)
    add_env_args(p)
    p.add_argument("--out", metavar="FOREST", default=None, help="where to save the forest (default: ENV.qbsp)")
    p.add_argument("--logdir", default=None, help="TensorBoard log directory")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the comparison as JSON")
    add_distill_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    import torch

    from ..online import distill

    torch.set_num_threads(1)
    env = resolve_env(args, args.env)
    if args.n_transitions is None:
        args.n_transitions = _defaults.n_transitions_for(args.env)  # what distill would pick for this env id
    teacher = resolve_teacher(args.teacher, args.env, args.vec_normalize)
    t0 = time.perf_counter()
    # with --env-kwargs the envs are made here (a separate one for the evaluations, as an id would give)
    eval_env = env.make() if env.kwargs else None
    forest = distill(teacher, env.arg(), eval_env=eval_env, logger=args.logdir, **distill_kwargs(args))
    wall = time.perf_counter() - t0
    out = args.out or default_out(args.env)
    forest.save(out)
    res = compare(teacher, forest, env, episodes=args.episodes, holdout=args.holdout, seed=args.seed)
    res.update({"mode": args.mode, "n_transitions": args.n_transitions, "distill_seconds": wall, "forest": out,
                "select_best": selects_best(args),
                "forest_params": forest.get_params()})
    print(f"distilled {args.n_transitions} transitions ({args.mode}) in {wall:.1f} s; forest saved to {out}")
    if args.logdir:
        print(f"TensorBoard: tensorboard --logdir {args.logdir}")
    if args.json:
        write_json(args.json, res)
    print(comparison_table(res))
    return 0
