"""``qbsp-rl verify FOREST``: prove a bounded safety property of a CartPole forest with Z3."""
from __future__ import annotations

import argparse
import sys

_CARTPOLE_IDS = ("CartPole-v1", "CartPole-v0")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "verify",
        help="prove with Z3 that a CartPole forest keeps the pole within ±N degrees for T steps",
        description=(
            "Check that the forest's greedy policy keeps |pole angle| <= --max-angle-deg for --horizon steps "
            "from every start state in the box [--init-low, --init-high]^4, under gymnasium's CartPole dynamics "
            "linearised about the upright state (small-angle assumption, Euler step tau = 0.02; see "
            "docs/verification.md). Exit status: 0 verified, 1 counterexample found, 3 solver gave up "
            "(timeout), 2 usage error."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("forest", metavar="FOREST", help="a QBSPForest.save file or a FlatForest JSON file")
    p.add_argument("--env", default="CartPole-v1", help=f"environment; supported: {', '.join(_CARTPOLE_IDS)}")
    p.add_argument("--horizon", type=int, default=8, help="steps T (the property is checked at t = 0..T)")
    p.add_argument("--max-angle-deg", type=float, default=10.0, help="bound on |pole angle| in degrees")
    p.add_argument("--init-low", type=float, default=-0.05, help="lower bound of every start-state variable")
    p.add_argument("--init-high", type=float, default=0.05, help="upper bound of every start-state variable")
    p.add_argument("--timeout", type=float, default=None, help="seconds per solver call")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    try:
        return _run(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"qbsp-rl verify: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    from fractions import Fraction

    import numpy as np

    from ..export import load_forest
    from ..verify import verify_cartpole

    if args.env not in _CARTPOLE_IDS:
        raise ValueError(f"--env {args.env!r} has no bundled linearisation; supported: {', '.join(_CARTPOLE_IDS)}. "
                         "For other systems call qbsp_rl.verify.verify_linear from Python.")
    forest = load_forest(args.forest)
    # The decimal the user typed, exactly (so -0.05 means -1/20, gymnasium's start box).
    lo, hi = Fraction(repr(args.init_low)), Fraction(repr(args.init_high))
    res = verify_cartpole(forest, horizon=args.horizon, max_angle_deg=args.max_angle_deg, init_low=lo,
                          init_high=hi, timeout=args.timeout)
    print(f"property: |pole angle| <= {args.max_angle_deg:g} deg for t = 0..{args.horizon}, "
          f"start box [{args.init_low:g}, {args.init_high:g}]^4, linearised {args.env}")
    print(f"result: {res.status} (method: {res.method}; solver {res.solver_seconds:.2f} s, total {res.seconds:.2f} s)")
    if res.status == "counterexample":
        if res.reason:
            print(f"note: {res.reason}")
        print("trajectory (x, x_dot, theta, theta_dot; theta in degrees; action 0 = left, 1 = right):")
        for t, s in enumerate(res.counterexample):
            a = f"  action {res.actions[t]}" if t < len(res.actions) else ""
            mark = "  <- violation" if t == res.violation_step else ""
            print(f"  t={t:2d}  {s[0]: .6f} {s[1]: .6f} {np.degrees(s[2]): .4f} {s[3]: .6f}{a}{mark}")
        return 1
    if res.status == "unknown":
        print(f"reason: {res.reason}")
        return 3
    return 0
