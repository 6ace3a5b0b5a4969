"""``qbsp-rl train-teacher ENV``: train a DQN teacher from its zoo recipe and save it pickle-free."""
from __future__ import annotations

import argparse
import os

from ._common import HelpFormatter


def add_parser(subparsers) -> argparse.ArgumentParser:
    from .. import zoo

    known = ", ".join(zoo.recipes())
    p = subparsers.add_parser(
        "train-teacher",
        help="train a DQN teacher from its rl-zoo recipe",
        description=(
            "Train a Stable-Baselines3 DQN from the recipe in qbsp_rl/zoo/recipes.json (rl-baselines3-zoo "
            "hyper-parameters, seed, steps), evaluate it over 100 seeded episodes and save it as "
            "<OUT>.npz (Q-network weights) + <OUT>.json (recipe, reward, versions). With the default --steps "
            "and --seed this reproduces the bundled teacher exactly."
        ),
        formatter_class=HelpFormatter,
    )
    p.add_argument("env", metavar="ENV", choices=zoo.recipes(), help=f"environment id, one of: {known}")
    p.add_argument("--steps", type=int, default=None, help="environment steps (default: the recipe's)")
    p.add_argument("--seed", type=int, default=None, help="training seed (default: the recipe's)")
    p.add_argument("--out", default=None, help="checkpoint stem to write (default: ./ENV -> ENV.npz, ENV.json)")
    p.add_argument(
        "--eval-episodes", type=int, default=None, help="evaluation episodes after training (default: 100; 0 skips)"
    )
    p.add_argument("--checkpoint-every", type=int, default=None,
                   help="also save the network every N steps to OUT-partial (a cut-off run leaves a teacher)")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop after N steps of the --steps schedule (default: the recipe's, if any)")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from .. import zoo

    rec = zoo.recipe(args.env)
    out = args.out if args.out is not None else args.env
    steps = rec["steps"] if args.steps is None else args.steps
    seed = rec["seed"] if args.seed is None else args.seed
    print(f"training DQN on {args.env}: {steps} steps, seed {seed}, hyper-parameters {rec['hyperparams']}")
    _, meta = zoo._train(
        args.env,
        steps=args.steps,
        seed=args.seed,
        out=out,
        progress=not args.no_progress,
        eval_episodes=args.eval_episodes,
        checkpoint_every=args.checkpoint_every,
        stop_after=args.stop_after,
    )
    print(f"trained in {meta['training']['wall_time_s']:.1f} s")
    ev = meta["evaluation"]
    if ev is not None:
        print(
            f"reward over {ev['n_episodes']} episodes (seed {ev['seed']}, deterministic): "
            f"{ev['mean_reward']:.1f} +- {ev['std_reward']:.1f}"
            + (f", crashed in {100 * ev['crash_rate']:.0f} %" if "crash_rate" in ev else "")
        )
    stem = zoo._stem(out)
    for suffix in (".npz", ".json"):
        path = stem.with_suffix(suffix)
        print(f"wrote {path} ({os.path.getsize(path)} bytes)")
    return 0
