"""Parts every ``qbsp-rl`` sub-command shares: the FOREST argument, ``--teacher``, the distill options,
the user-error rule, JSON output and tables.

A sub-command raises :class:`UsageError` (or lets a parameter error of the library through) for a mistake of
the user's; :func:`qbsp_rl.cli.main` prints it as one line and exits with status 2. Anything else is a bug and
keeps its traceback.
"""
from __future__ import annotations

import argparse
import json
import re

from .. import _defaults
from .._validation import InvalidParameterError

#: Forest constructor options exposed on the command line; unset ones keep QBSPForest's own defaults.
FOREST_OPTIONS = (
    ("--target", str, "regression target: advantage, shared or q"),
    ("--max-leaves", int, "leaf cap per tree (default: min(64, max(32, 8 x features)); leaf control aims the prior at it)"),
    ("--trees-per-action", int, "trees per role (averaged)"),
    ("--budget", float, "fixed budget B instead of per-window calibration"),
    ("--n-particles", int, "SMC particles R"),
    ("--n-stages", int, "SMC stages S"),
    ("--ranking-weight", float, "ranking weight alpha in [0, 1]"),
    ("--window", int, "rows of the forest's re-cutting window"),
    ("--min-leaf-samples", int, "a leaf with fewer points is never cut"),
    ("--n-jobs", int, "threads for growing particles"),
)

TEACHER_HELP = ("'zoo' (the bundled teacher of the environment), a bundled environment id, an SB3 DQN .zip, or a "
                "qbsp-rl teacher checkpoint")

# The library's one message form for a bad parameter (see qbsp_rl._validation).
_PARAM_MESSAGE = re.compile(r"^The '[^']+' parameter of \S+ must be ")


class UsageError(Exception):
    """A mistake of the user's: reported as one line, exit status 2."""


def is_user_error(exc: BaseException) -> bool:
    """Whether ``exc`` reports a user's mistake (bad argument or file) rather than a bug."""
    if isinstance(exc, (UsageError, InvalidParameterError, FileNotFoundError)):
        return True
    # parameter errors of modules that do not use qbsp_rl._validation yet still follow its message form
    return isinstance(exc, (ValueError, TypeError)) and bool(_PARAM_MESSAGE.match(str(exc)))


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows ``(default: X)`` once, and only for options that have a default worth showing."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, argparse.SUPPRESS) or not action.option_strings:
            return text
        return super()._get_help_string(action)


# ------------------------------------------------------------------------------------------ FOREST
def add_forest_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("forest", metavar="FOREST", help="a QBSPForest.save file or a FlatForest JSON file")


def load_forest(path: str):
    """The forest in ``path`` (either kind); a missing or unreadable file is a :class:`UsageError`."""
    from ..model._load import load

    try:
        return load(path)
    except FileNotFoundError as exc:
        raise UsageError(f"FOREST: {exc}") from None
    except ValueError as exc:
        raise UsageError(f"FOREST {path!r}: {exc}") from None


# ----------------------------------------------------------------------------------------- teacher
def add_teacher_arg(parser: argparse.ArgumentParser, *, required: bool = False, default: str | None = "zoo") -> None:
    parser.add_argument("--teacher", metavar="TEACHER", required=required, default=None if required else default,
                        help=TEACHER_HELP + ("" if required or default is None else f" (default: {default})"))


def add_vec_normalize_arg(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--vec-normalize", metavar="PATH", default=None,
        help="the VecNormalize statistics an SB3 .zip teacher was trained with: SB3's VecNormalize.save file (a "
             "pickle: only open files you trust) or qbsp-rl JSON statistics; 'none' if it was trained on raw "
             "observations (qbsp-rl teacher checkpoints carry their own)")


def resolve_teacher(spec: str | None, env_id: str | None, vec_normalize: str | None = None):
    """``zoo.resolve_teacher`` with its file and format errors turned into :class:`UsageError`.

    ``vec_normalize`` is the ``--vec-normalize`` value: a path, ``"none"`` (no statistics) or ``None`` (not given).
    """
    from .. import zoo

    vn = False if isinstance(vec_normalize, str) and vec_normalize.lower() == "none" else vec_normalize
    try:
        return zoo.resolve_teacher(spec, env_id, vec_normalize=vn)
    except FileNotFoundError as exc:
        flag = "--vec-normalize" if vn and str(vn) in str(exc) else "--teacher"
        raise UsageError(f"{flag} {vn if flag == '--vec-normalize' else spec!r}: {exc}") from None
    except (ValueError, TypeError) as exc:
        raise UsageError(f"--teacher {spec!r}: {exc}") from None


# -------------------------------------------------------------------------------------------- ENV
def add_env_args(parser: argparse.ArgumentParser) -> None:
    """``--env-module`` and ``--env-kwargs``: reach a user's own gymnasium environment."""
    g = parser.add_argument_group("your own environment")
    g.add_argument("--env-module", metavar="MODULE", action="append", default=None,
                   help="import MODULE first (e.g. my_pkg.envs), so the gymnasium.register calls it makes at import "
                        "time exist before gym.make; repeatable")
    g.add_argument("--env-kwargs", metavar="JSON", default=None,
                   help='keyword arguments for gym.make, as a JSON object, e.g. \'{"max_episode_steps": 300}\'')


class EnvSpec:
    """What ENV means on the command line: a gymnasium id and the ``gym.make`` keyword arguments.

    :meth:`arg` is what the library is given: the id itself when there are no keyword arguments (so
    ``qbsp-rl distill ID`` and ``qbsp_rl.distill(teacher, ID)`` give the same forest), else a fresh env.
    """

    def __init__(self, env_id: str, kwargs: dict | None = None):
        self.id = env_id
        self.kwargs = dict(kwargs or {})

    def make(self):
        import gymnasium as gym

        return gym.make(self.id, **self.kwargs)

    def arg(self):
        return self.id if not self.kwargs else self.make()

    def __repr__(self):
        return self.id if not self.kwargs else f"{self.id} {json.dumps(self.kwargs)}"


def import_env_modules(modules) -> None:
    import importlib

    for name in modules or ():
        try:
            importlib.import_module(name)
        except ImportError as exc:
            raise UsageError(f"--env-module {name!r}: cannot import it ({exc}). Give an importable module name "
                             "(on sys.path, e.g. installed or in the current directory), not a file path.") from None


def resolve_env(args, env_id: str | None) -> EnvSpec:
    """Import ``--env-module``, parse ``--env-kwargs`` and check that ``env_id`` can be made."""
    import_env_modules(getattr(args, "env_module", None))
    text = getattr(args, "env_kwargs", None)
    kwargs = {}
    if text is not None:
        try:
            kwargs = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UsageError(f"--env-kwargs must be a JSON object, e.g. '{{\"max_episode_steps\": 300}}'. Got {text!r} "
                             f"({exc}).") from None
        if not isinstance(kwargs, dict):
            raise UsageError(f"--env-kwargs must be a JSON object. Got {type(kwargs).__name__} {text!r} instead.")
    if env_id is None:
        raise UsageError("ENV is required: the forest file carries no environment id.")
    import gymnasium as gym

    from ..env_info import ensure_registered

    try:
        gym.spec(ensure_registered(env_id))
    except gym.error.Error as exc:
        hint = "" if getattr(args, "env_module", None) else (
            " If it is your own environment, pass the module that registers it: --env-module MODULE.")
        raise UsageError(f"ENV {env_id!r} is not a registered gymnasium environment: {exc}{hint}") from None
    spec = EnvSpec(env_id, kwargs)
    if kwargs:
        try:
            spec.make().close()
        except TypeError as exc:
            raise UsageError(f"--env-kwargs {text!r}: gym.make({env_id!r}, ...) refused them: {exc}") from None
    return spec


# --------------------------------------------------------------------------------- distill options
def add_forest_args(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("forest (unset options keep QBSPForest's own defaults)")
    for flag, typ, help_ in FOREST_OPTIONS:
        group.add_argument(flag, type=typ, default=None, help=help_)


def forest_kwargs(args) -> dict:
    """The forest options the user set, and only those."""
    out = {}
    for flag, _, _ in FOREST_OPTIONS:
        name = flag[2:].replace("-", "_")
        value = getattr(args, name, None)
        if value is not None:
            out[name] = value
    return out


def add_distill_args(parser: argparse.ArgumentParser, *, modes: bool = True) -> None:
    """The options ``distill`` and ``demo`` share; their defaults are ``qbsp_rl.distill``'s (one source)."""
    d = _defaults.DISTILL
    g = parser.add_argument_group("distillation (defaults: those of qbsp_rl.distill)")
    if modes:
        g.add_argument("--mode", choices=("dagger", "teacher"), default=d["mode"],
                       help="dagger: the forest acts after the first batch; teacher: the teacher acts (the paper)")
        g.add_argument("--beta", type=float, default=None,
                       help="dagger: probability that the forest acts at a step (default: 1)")
        g.add_argument("--epsilon", type=float, default=d["epsilon"], help="random-action probability while collecting")
    g.add_argument("--n-transitions", type=int, default=None,
                   help=f"labelled transitions (default: {d['n_transitions']:,}; "
                        f"{min(_defaults.ENV_N_TRANSITIONS.values()):,} on highway-env)")
    g.add_argument("--batch-size", type=int, default=d["batch_size"], help="transitions per partial_fit")
    g.add_argument("--eval-every", type=int, default=d["eval_every"],
                   help="evaluate the forest every N transitions (0: never)")
    g.add_argument("--eval-episodes", type=int, default=d["eval_episodes"], help="episodes per periodic evaluation")
    g.add_argument("--eval-holdout", type=int, default=d["holdout"],
                   help="held-out teacher states scored at each periodic evaluation")
    g.add_argument("--select-best", action=argparse.BooleanOptionalAction, default=None,
                   help="return the best of the top-3 evaluated forests, replayed on fresh episodes, "
                        "instead of the last (default: on when --eval-every is not 0)")
    g.add_argument("--seed", type=int, default=_defaults.SEED,
                   help=f"seeds the run and the forest; the library's distill(seed=) gives the same forest "
                        f"(default: {_defaults.SEED})")
    f = parser.add_argument_group("final comparison with the teacher")
    f.add_argument("--episodes", type=int, default=_defaults.FINAL_EPISODES,
                   help="teacher-vs-forest episodes (0: skip)")
    f.add_argument("--holdout", type=int, default=_defaults.FINAL_HOLDOUT,
                   help="held-out teacher states for the final MAE / RMSE / agreement (0: skip)")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_forest_args(parser)


def distill_kwargs(args) -> dict:
    """``qbsp_rl.distill`` keyword arguments from parsed :func:`add_distill_args` options."""
    kw = {"n_transitions": args.n_transitions, "batch_size": args.batch_size,
          "eval_every": args.eval_every or None, "eval_episodes": args.eval_episodes, "holdout": args.eval_holdout,
          "select_best": args.select_best, "progress": not args.no_progress, "seed": args.seed,
          "forest_params": forest_kwargs(args)}
    for name in ("mode", "beta", "epsilon"):
        if hasattr(args, name):
            kw[name] = getattr(args, name)
    return kw


def selects_best(args) -> bool:
    """What ``qbsp_rl.distill`` does with ``select_best=None``: select whenever there are evaluations."""
    return bool(args.eval_every) if args.select_best is None else bool(args.select_best)


# ------------------------------------------------------------------------------------ comparison
def format_table(headers, rows) -> str:
    """A plain-text table with aligned columns."""
    cells = [[str(h) for h in headers]] + [[str(c) for c in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]

    def line(r):
        return "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths)))

    sep = "  ".join("-" * w for w in widths)
    return "\n".join([line(cells[0]), sep] + [line(r) for r in cells[1:]])


def compare(teacher, forest, env, *, episodes: int, holdout: int, seed: int) -> dict:
    """Teacher vs forest on the final-comparison protocol of a run seeded with ``seed``.

    Reward on the same episodes for both, fidelity on held-out teacher states, leaves. The episode and
    holdout seeds come from :func:`qbsp_rl._defaults.final_seeds`, so ``distill``, ``demo`` and ``evaluate``
    with the same ``--seed`` report the same numbers for the same forest.
    """
    from ..online.metrics import fidelity
    from ..online.rollout import collect_states, evaluate
    from ..online.teachers import as_teacher

    episode_seed, holdout_seed = _defaults.final_seeds(seed)
    teacher = as_teacher(teacher)
    spec = env if isinstance(env, EnvSpec) else EnvSpec(env)

    def run(fn, policy, *a, **kw):
        e = spec.arg()
        try:
            return fn(policy, e, *a, **kw)
        finally:
            if not isinstance(e, str):
                e.close()

    result = {"env": spec.id, "episodes": episodes, "eval_seed": episode_seed, "seed": seed}
    if spec.kwargs:
        result["env_kwargs"] = spec.kwargs
    if episodes:
        result["teacher_reward"] = run(evaluate, teacher, n_episodes=episodes, seed=episode_seed)
        result["forest_reward"] = run(evaluate, forest, n_episodes=episodes, seed=episode_seed)
    if holdout:
        X, Q = run(collect_states, teacher, holdout, seed=holdout_seed)
        result["holdout"] = holdout
        result["holdout_seed"] = holdout_seed
        result.update(fidelity(Q, forest.predict(X)))
    result["leaves_per_action"] = [float(v) for v in forest.n_leaves]
    result["leaves_total"] = int(forest.n_leaves_total)
    return result


def comparison_table(res) -> str:
    def rew(key):
        if key not in res:
            return "-"
        mean, std = res[key]
        return f"{mean:.1f} ± {std:.1f}"

    def fid(k, fmt):
        return format(res[k], fmt) if k in res else "-"

    leaves = res["leaves_per_action"]
    rows = [
        ["teacher (DQN)", rew("teacher_reward"), "0", "0", "1.000", "-"],
        ["forest (Q-BSP)", rew("forest_reward"), fid("mae", ".4f"), fid("rmse", ".4f"), fid("agreement", ".3f"),
         " / ".join(f"{v:g}" for v in leaves) + f"  (total {res['leaves_total']})"],
    ]
    head = [f"{res['env']}", f"reward ({res['episodes']} ep.)", "MAE", "RMSE", "agreement", "leaves per action"]
    return format_table(head, rows)


# ------------------------------------------------------------------------------------------ output
def write_json(path, obj) -> None:
    """Write ``obj`` as indented JSON, atomically (a crash never leaves half a file)."""
    from .._io import atomic_write

    text = json.dumps(obj, indent=2) + "\n"
    atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))


def write_text(path, text: str) -> None:
    from .._io import atomic_write

    atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))
