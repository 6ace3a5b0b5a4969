"""``qbsp-rl importance FOREST --teacher ...``: the paper's feature-influence table (Tables IV and V)."""
from __future__ import annotations

import argparse
import sys


def add_parser(subparsers) -> argparse.ArgumentParser:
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
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("forest", metavar="FOREST", help="a QBSPForest.save file or a FlatForest JSON file")
    p.add_argument("--teacher", required=True,
                   help="an environment id with a bundled teacher (e.g. CartPole-v1), 'zoo', an SB3 DQN .zip, "
                        "or a qbsp-rl teacher checkpoint")
    p.add_argument("--env", default=None, help="environment id (default: the --teacher id)")
    p.add_argument("--states", type=int, default=2000, help="number of teacher-visited states")
    p.add_argument("--seed", type=int, default=0, help="seed of the episodes and the permutations")
    p.add_argument("--n-repeats", type=int, default=5, help="permutations per feature")
    p.add_argument("--baseline", choices=("mean", "zeros"), default="mean", help="Integrated-Gradients baseline")
    p.add_argument("--n-steps", type=int, default=50, help="Integrated-Gradients integration points")
    p.add_argument("--trees", choices=("all", "policy"), default="all",
                   help="GI over all trees, or only those that can change the action (no value trees)")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    try:
        return _run(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"qbsp-rl importance: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    import torch

    from .. import zoo
    from ..distill import collect_states
    from ..export import KNOWN_FEATURE_NAMES, load_forest
    from ..importance import feature_influence
    from .distill import load_teacher

    torch.set_num_threads(1)
    if args.states < 2:
        raise ValueError(f"--states must be >= 2. Got {args.states} instead.")
    env_id = args.env
    spec = args.teacher
    if spec in zoo.available():
        env_id = env_id or spec
        spec = "zoo"
    if env_id is None:
        raise ValueError("--env is required when --teacher is a file.")
    forest = load_forest(args.forest)
    teacher = load_teacher(spec, env_id)
    X, _ = collect_states(teacher, env_id, args.states, seed=args.seed)
    names = KNOWN_FEATURE_NAMES.get(env_id)
    flat = forest.flat() if hasattr(forest, "flat") else forest
    if names is not None and len(names) != flat.n_features:
        names = None
    res = feature_influence(forest, teacher, X, feature_names=names, n_repeats=args.n_repeats,
                            baseline=args.baseline, n_steps=args.n_steps, trees=args.trees, seed=args.seed)
    print(res.to_table(title=f"Feature influence for {env_id}: rank (relative importance)"))
    return 0
