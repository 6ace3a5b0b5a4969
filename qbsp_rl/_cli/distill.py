"""``qbsp-rl distill ENV``: distill a DQN teacher into a forest, online (and shared CLI helpers)."""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

#: Forest constructor options exposed on the command line; unset ones keep the library defaults.
_FOREST_OPTIONS = (
    ("--target", str, "regression target: advantage, shared or q"),
    ("--max-leaves", int, "leaf cap per tree (leaf control aims the prior at half of it)"),
    ("--trees-per-action", int, "trees per role (averaged)"),
    ("--budget", float, "fixed budget B instead of per-window calibration"),
    ("--n-particles", int, "SMC particles R"),
    ("--n-stages", int, "SMC stages S"),
    ("--ranking-weight", float, "ranking weight alpha in [0, 1]"),
    ("--window", int, "rows of the forest's re-cutting window"),
    ("--min-leaf-samples", int, "a leaf with fewer points is never cut"),
    ("--n-jobs", int, "threads for growing particles"),
)


def add_forest_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("forest (defaults: the library's QBSPForest defaults)")
    for flag, typ, help_ in _FOREST_OPTIONS:
        group.add_argument(flag, type=typ, default=None, help=help_)


def forest_kwargs(args) -> dict:
    out = {}
    for flag, _, _ in _FOREST_OPTIONS:
        name = flag[2:].replace("-", "_")
        value = getattr(args, name, None)
        if value is not None:
            out[name] = value
    return out


def load_teacher(spec: str | None, env_id: str):
    """A teacher model from ``--teacher``: ``None``/``"zoo"`` (bundled), an SB3 ``.zip``, or a zoo checkpoint."""
    if spec is None or spec == "zoo":
        from .. import zoo

        if env_id not in zoo.available():
            raise ValueError(
                f"No bundled teacher for {env_id!r} (bundled: {', '.join(zoo.available()) or 'none'}). "
                "Pass --teacher PATH (an SB3 DQN .zip or a qbsp-rl teacher checkpoint)."
            )
        return zoo.load_teacher(env_id)
    if not (os.path.exists(spec) or os.path.exists(spec + ".zip") or os.path.exists(spec + ".json")):
        raise ValueError(f"--teacher {spec!r}: no such file.")
    if spec.endswith(".zip") or os.path.exists(spec + ".zip") and not os.path.exists(spec + ".json"):
        from stable_baselines3 import DQN

        try:
            return DQN.load(spec, device="cpu")
        except (KeyError, ValueError, TypeError, AttributeError) as dqn_exc:
            try:
                from sb3_contrib import QRDQN
            except ImportError:
                raise ValueError(f"--teacher {spec!r} is not a loadable SB3 DQN: {dqn_exc}") from None
            return QRDQN.load(spec, device="cpu")
    from .. import zoo

    return zoo.load_checkpoint(spec)


def format_table(headers, rows) -> str:
    """A plain-text table with aligned columns."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    line = lambda r: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))
    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def compare(teacher, forest, env_id: str, *, episodes: int, seed: int, holdout: int, holdout_seed: int):
    """Teacher vs forest: reward on the same seeds, fidelity on held-out teacher states, leaves."""
    from ..distill import collect_states
    from ..metrics import evaluate, fidelity
    from ..teachers import as_teacher

    teacher = as_teacher(teacher)
    result = {"env": env_id, "episodes": episodes, "eval_seed": seed}
    if episodes:
        result["teacher_reward"] = evaluate(teacher, env_id, n_episodes=episodes, seed=seed)
        result["forest_reward"] = evaluate(forest.flat(), env_id, n_episodes=episodes, seed=seed)
    if holdout:
        X, Q = collect_states(teacher, env_id, holdout, seed=holdout_seed)
        result["holdout"] = holdout
        result.update(fidelity(Q, forest.predict(X)))
    result["leaves_per_action"] = [float(v) for v in np.asarray(forest.n_leaves)]
    result["leaves_total"] = int(forest.n_leaves_total)
    return result


def comparison_table(res) -> str:
    def rew(key):
        if key not in res:
            return "-"
        mean, std = res[key]
        return f"{mean:.1f} ± {std:.1f}"

    fid = lambda k, fmt: format(res[k], fmt) if k in res else "-"
    leaves = res["leaves_per_action"]
    rows = [
        ["teacher (DQN)", rew("teacher_reward"), "0", "0", "1.000", "-"],
        ["forest (Q-BSP)", rew("forest_reward"), fid("mae", ".4f"), fid("rmse", ".4f"), fid("agreement", ".3f"),
         " / ".join(f"{v:g}" for v in leaves) + f"  (total {res['leaves_total']})"],
    ]
    head = [f"{res['env']}", f"reward ({res['episodes']} ep.)", "MAE", "RMSE", "agreement", "leaves per action"]
    return format_table(head, rows)


def _select_best(args) -> bool:
    """--select-best defaults to on whenever there are evaluations to select from."""
    return bool(args.eval_every) if args.select_best is None else args.select_best


def default_out(env_id: str) -> str:
    return f"{env_id}.qbsp"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "distill",
        help="distill a DQN teacher into a Q-BSP forest (online)",
        description="Distill a DQN teacher into a Q-BSP forest online, save it, and compare it with the teacher.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("env", metavar="ENV", help="gymnasium environment id, e.g. CartPole-v1")
    p.add_argument("--teacher", metavar="PATH", default=None,
                   help="SB3 DQN .zip or qbsp-rl teacher checkpoint; default: the bundled zoo teacher")
    p.add_argument("--mode", choices=("dagger", "teacher"), default="dagger",
                   help="dagger: the forest acts after the first batch; teacher: the teacher acts (the paper)")
    p.add_argument("--out", metavar="FOREST", default=None, help="where to save the forest (default: ENV.qbsp)")
    p.add_argument("--n-transitions", type=int, default=30_000, help="labelled transitions")
    p.add_argument("--batch-size", type=int, default=1_000, help="transitions per partial_fit")
    p.add_argument("--beta", type=float, default=None, help="dagger: probability that the forest acts (default 1)")
    p.add_argument("--epsilon", type=float, default=0.0, help="random-action probability while collecting")
    p.add_argument("--eval-every", type=int, default=2_000, help="evaluate the forest every N transitions (0: never)")
    p.add_argument("--eval-episodes", type=int, default=10, help="episodes per periodic evaluation")
    p.add_argument("--select-best", action=argparse.BooleanOptionalAction, default=None,
                   help="keep the evaluated forest with the best reward instead of the last "
                        "(default: on when --eval-every is not 0)")
    p.add_argument("--episodes", type=int, default=100, help="final teacher-vs-forest comparison episodes (0: skip)")
    p.add_argument("--holdout", type=int, default=10_000, help="held-out teacher states for the final MAE/RMSE")
    p.add_argument("--logdir", default=None, help="TensorBoard log directory")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the comparison as JSON")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_forest_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    try:
        return _run(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"qbsp-rl distill: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import torch

    torch.set_num_threads(1)
    from ..distill import distill
    from ..forest import QBSPForest

    teacher = load_teacher(args.teacher, args.env)
    forest = QBSPForest(int(teacher.action_space.n), seed=args.seed, **forest_kwargs(args))
    t0 = time.perf_counter()
    forest = distill(
        teacher, args.env, forest, n_transitions=args.n_transitions, batch_size=args.batch_size, mode=args.mode,
        beta=args.beta, epsilon=args.epsilon, eval_every=args.eval_every or None, eval_episodes=args.eval_episodes,
        select_best=_select_best(args), logger=args.logdir, progress=not args.no_progress,
        seed=args.seed,
    )
    wall = time.perf_counter() - t0
    out = args.out or default_out(args.env)
    forest.save(out)
    res = compare(teacher, forest, args.env, episodes=args.episodes, seed=100_000 + args.seed,
                  holdout=args.holdout, holdout_seed=200_000 + args.seed)
    res.update({"mode": args.mode, "n_transitions": args.n_transitions, "distill_seconds": wall, "forest": out,
                "select_best": _select_best(args),
                "forest_params": forest.get_params()})
    print(comparison_table(res))
    print(f"distilled {args.n_transitions} transitions ({args.mode}) in {wall:.1f} s; forest saved to {out}")
    if args.logdir:
        print(f"TensorBoard: tensorboard --logdir {args.logdir}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=2)
    return 0
