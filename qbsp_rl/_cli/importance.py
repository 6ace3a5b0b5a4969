"""``qbsp-rl importance FOREST --teacher ...``: the paper's feature-influence table (Tables IV and V)."""
from __future__ import annotations

from .. import _defaults
from ._common import (HelpFormatter, UsageError, add_env_args, add_forest_arg, add_teacher_arg, add_vec_normalize_arg,
                      load_forest, resolve_env, resolve_teacher)


def add_parser(subparsers):
    p = subparsers.add_parser(
        "importance",
        help="compare the forest's feature importance (GI, MDA) with the teacher's Integrated Gradients",
        description=(
            "Collect --states states by letting the teacher play greedily (episode k seeded with SEED + k), "
            "then print, per feature, the rank and relative importance of: GI (impurity importance of the "
            "forest's cuts), MDA (permutation drop in greedy-action agreement with the teacher), MDA-Q "
            "(permutation rise in Q RMSE) and IG (the teacher's Integrated Gradients for its greedy action), "
            "with the Spearman correlation of each tree column with IG."
        ),
        formatter_class=HelpFormatter,
    )
    add_forest_arg(p)
    add_teacher_arg(p, required=True)
    add_vec_normalize_arg(p)
    p.add_argument("--env", default=None, help="environment id (default: the one the forest file records, else the "
                   "--teacher id when it is a bundled one)")
    add_env_args(p)
    p.add_argument("--states", type=int, default=2000, help="number of teacher-visited states")
    p.add_argument("--seed", type=int, default=_defaults.SEED, help="seed of the episodes and the permutations")
    p.add_argument("--n-repeats", type=int, default=5, help="permutations per feature")
    p.add_argument("--baseline", choices=("mean", "zeros"), default="mean", help="Integrated-Gradients baseline")
    p.add_argument("--n-steps", type=int, default=50, help="Integrated-Gradients integration points")
    p.add_argument("--trees", choices=("all", "policy"), default="all",
                   help="GI over all trees, or only those that can change the action (no value trees)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    import torch

    from .. import zoo
    from ..explain.export import KNOWN_FEATURE_NAMES, env_info_of
    from ..explain.importance import feature_influence
    from ..online.rollout import collect_states

    torch.set_num_threads(1)
    if args.states < 2:
        raise UsageError(f"--states must be >= 2. Got {args.states} instead.")
    forest = load_forest(args.forest)
    info = env_info_of(forest)
    env_id = args.env or info.env_id or (args.teacher if args.teacher in zoo.available() else None)
    if env_id is None:
        import os

        if not (os.sep in args.teacher or args.teacher.endswith((".zip", ".json", ".npz"))
                or os.path.exists(args.teacher)):
            resolve_teacher(args.teacher, None, args.vec_normalize)  # a misspelled bundled id is reported as such
        raise UsageError(f"--env is required: {args.forest} records no environment id and --teacher "
                         f"{args.teacher!r} is not a bundled environment id.")
    env = resolve_env(args, env_id)
    teacher = resolve_teacher(args.teacher, env_id, args.vec_normalize)
    e = env.arg()
    try:
        X, _ = collect_states(teacher, e, args.states, seed=args.seed)
    finally:
        if not isinstance(e, str):
            e.close()
    names = None if info.feature_names is not None else KNOWN_FEATURE_NAMES.get(env_id)
    if names is not None and len(names) != forest.n_features_in_:
        names = None
    res = feature_influence(forest, teacher, X, feature_names=names, n_repeats=args.n_repeats,
                            baseline=args.baseline, n_steps=args.n_steps, trees=args.trees, seed=args.seed)
    print(res.to_table(title=f"Feature influence for {env_id}: rank (relative importance)"))
    return 0
