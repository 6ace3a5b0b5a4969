"""``qbsp-rl verify FOREST``: prove a bounded safety property of a CartPole forest, or certify the
robustness of any forest's actions on teacher states (beside a PGD attack on the teacher)."""
from __future__ import annotations

import argparse
import sys

_CARTPOLE_IDS = ("CartPole-v1", "CartPole-v0")


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "verify",
        help="prove that a CartPole forest keeps the pole within ±N degrees for T steps, or certify robustness",
        description=(
            "Check that the forest's greedy policy keeps |pole angle| <= --max-angle-deg for --horizon steps "
            "from every start state in the box [--init-low, --init-high]^4, under gymnasium's CartPole dynamics "
            "linearised about the upright state (small-angle assumption, Euler step tau = 0.02; see "
            "docs/verification.md): falsification by simulation first, then cell-exact reachable sets, then Z3. "
            "Exit status: 0 verified, 1 counterexample found, 3 undecided (timeout), 2 usage error. "
            "With --robustness: collect --states states by letting the bundled --env teacher play, certify "
            "exactly whether the forest's action is constant on each L-infinity ball of radius --eps, report "
            "each state's certified radius, and attack the teacher with PGD at the same radii (exit status 0)."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("forest", metavar="FOREST", help="a QBSPForest.save file or a FlatForest JSON file")
    p.add_argument("--env", default=None,
                   help=f"environment: {', '.join(_CARTPOLE_IDS)} for the horizon property; any bundled zoo "
                   "teacher's environment with --robustness (default: the one the forest file records, else "
                   "CartPole-v1)")
    p.add_argument("--horizon", type=int, default=8, help="steps T (the property is checked at t = 0..T)")
    p.add_argument("--max-angle-deg", type=float, default=10.0, help="bound on |pole angle| in degrees")
    p.add_argument("--init-low", type=float, default=-0.05, help="lower bound of every start-state variable")
    p.add_argument("--init-high", type=float, default=0.05, help="upper bound of every start-state variable")
    p.add_argument("--timeout", type=float, default=None, help="wall-clock budget in seconds")
    p.add_argument("--strategy", default="auto", choices=("auto", "smt", "reach", "falsify"),
                   help="auto: falsify, then reachable sets, then Z3; smt: Z3 alone (the paper's way)")
    p.add_argument("--certificate", metavar="OUT", default=None,
                   help="write the result as a JSON certificate (forest hash, dynamics, property, verdict, tools)")
    p.add_argument("--check", metavar="CERT", default=None,
                   help="re-check a certificate against FOREST instead (exit 0 if it holds, 1 if not)")
    r = p.add_argument_group("robustness")
    r.add_argument("--robustness", action="store_true", help="certify robustness instead of the horizon property")
    r.add_argument("--eps", default="0.001,0.01,0.05", help="comma-separated L-infinity radii (raw units)")
    r.add_argument("--states", type=int, default=1000, help="teacher states to certify")
    r.add_argument("--seed", type=int, default=0, help="seed of the teacher's episodes and the state sample")
    r.add_argument("--max-radius", type=float, default=1.0, help="upper end of the certified-radius bisection")
    r.add_argument("--no-attack", action="store_true", help="skip the PGD attack on the teacher")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    try:
        return _run(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"qbsp-rl verify: error: {exc}", file=sys.stderr)
        return 2


def _teacher_states(teacher, env_id: str, n: int, seed: int):
    """``n`` states drawn without replacement from greedy teacher episodes (episode k seeded seed + k)."""
    import gymnasium as gym
    import numpy as np

    env = gym.make(env_id)
    pool, k = [], 0
    try:
        while len(pool) < 5 * n and k < 50:
            obs, _ = env.reset(seed=seed + k)
            done = False
            while not done:
                pool.append(np.asarray(obs, dtype=np.float64).ravel())
                action, _ = teacher.predict(obs, deterministic=True)
                obs, _, term, trunc, _ = env.step(int(action))
                done = term or trunc
            k += 1
    finally:
        env.close()
    pool = np.array(pool)
    if pool.shape[0] < n:
        raise ValueError(f"--states {n}: the teacher's episodes gave only {pool.shape[0]} states.")
    idx = np.random.default_rng(seed).choice(pool.shape[0], n, replace=False)
    return pool[np.sort(idx)]


def _run_robustness(args, forest) -> int:
    import numpy as np

    from .. import zoo
    from ..verify import pgd_attack, robustness

    try:
        eps = [float(v) for v in args.eps.split(",") if v.strip()]
    except ValueError:
        raise ValueError(f"--eps must be comma-separated numbers. Got {args.eps!r} instead.") from None
    if not eps or any(not e > 0 for e in eps):
        raise ValueError(f"--eps must list radii > 0. Got {args.eps!r} instead.")
    if args.states < 1:
        raise ValueError(f"--states must be >= 1. Got {args.states} instead.")
    teacher = zoo.load_teacher(args.env)
    X = _teacher_states(teacher, args.env, args.states, args.seed)
    flat = forest.flat()
    if X.shape[1] != flat.n_features:
        raise ValueError(f"The forest has {flat.n_features} features but {args.env} states have {X.shape[1]}.")
    first = robustness(flat, X, eps[0], radius=True, max_radius=args.max_radius, rtol=1e-2)
    print(f"{args.states} states of the {args.env} teacher's greedy episodes (seed {args.seed}); L-infinity balls "
          "in raw units")
    print(f"forest: certified radius mean {first.mean_radius:.4g}, median {np.median(first.radius):.4g}, "
          f"min {first.radius.min():.4g} (exact within 1%; {first.seconds:.1f} s)")
    print(f"{'eps':>8}  {'forest certified':>16}  {'forest flipped':>14}  {'teacher PGD success':>19}")
    for e in eps:
        res = first if e == eps[0] else robustness(flat, X, e, radius=False)
        att = "-" if args.no_attack else f"{pgd_attack(teacher, X, e).success_rate:.3f}"
        print(f"{e:>8g}  {res.fraction_certified:>16.3f}  {1 - res.fraction_certified:>14.3f}  {att:>19}")
    return 0


def _run(args) -> int:
    import math
    from fractions import Fraction

    import numpy as np

    from ..explain.export import env_info_of, load_forest
    from ..verify import verify_cartpole

    if args.env is None:
        args.env = env_info_of(load_forest(args.forest)).env_id or "CartPole-v1"
    if args.robustness:
        return _run_robustness(args, load_forest(args.forest))
    if args.check:
        from ..verify import check_certificate

        chk = check_certificate(args.check, load_forest(args.forest), timeout=args.timeout, strategy=args.strategy)
        print(f"certificate {'holds' if chk.ok else 'FAILS'}: {chk.message}")
        return 0 if chk.ok else 1

    if args.env not in _CARTPOLE_IDS:
        raise ValueError(f"--env {args.env!r} has no bundled linearisation; supported: {', '.join(_CARTPOLE_IDS)}. "
                         "For other systems call qbsp_rl.verify.verify_linear from Python (docs/own-dqn.md has a "
                         "worked example).")
    forest = load_forest(args.forest)
    # The decimal the user typed, exactly (so -0.05 means -1/20, gymnasium's start box).
    lo, hi = Fraction(repr(args.init_low)), Fraction(repr(args.init_high))
    res = verify_cartpole(forest, horizon=args.horizon, max_angle_deg=args.max_angle_deg, init_low=lo,
                          init_high=hi, timeout=args.timeout, strategy=args.strategy)
    if args.certificate:
        import json

        from ..verify import cartpole_linearization, make_certificate

        A, B = cartpole_linearization(exact=True)
        rad = math.radians(float(args.max_angle_deg))
        cert = make_certificate(res, forest, A, B, init_low=lo, init_high=hi, safe_C=[[0, 0, 1, 0], [0, 0, -1, 0]],
                                safe_d=[rad, rad])
        with open(args.certificate, "w", encoding="utf-8") as fh:
            json.dump(cert, fh, indent=1)
    print(f"property: |pole angle| <= {args.max_angle_deg:g} deg for t = 0..{args.horizon}, "
          f"start box [{args.init_low:g}, {args.init_high:g}]^4, linearised {args.env}")
    print(f"result: {res.status} (method: {res.method}; solver {res.solver_seconds:.2f} s, total {res.seconds:.2f} s)")
    if res.stats.get("nodes"):
        print(f"reachable sets: {res.stats['nodes']} cells")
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
