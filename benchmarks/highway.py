"""highway-env end to end (docs/highway.md): a highway-fast-v0 DQN distilled with ``qbsp_rl.distill``'s defaults,
side by side with CART, a VIPER-style classifier and river's Hoeffding tree, and its safety properties.

Run::

    python -m benchmarks.highway                                  # the protocol of docs/highway.md
    python -m benchmarks.highway --n-transitions 5000 --episodes 30 --out /tmp/hw.json   # shorter

Protocol. The teacher (default: the bundled one) and every student play the same ``--episodes`` episodes
(episode ``k`` reset with ``--seed + 100000 + k``), greedily; each episode's return and whether it ended in a
collision (``info["crashed"]``) are recorded. Q-BSP is ``qbsp_rl.distill(teacher, "highway-fast-v0", seed=...)``
with the library defaults (only ``--n-transitions`` and ``--max-leaves`` can change it), timed end to end; the
simulator's share is measured by timing highway-env's ``step`` / ``reset`` in this process. The peers learn from
the same teacher: ``--n-transitions`` teacher-played states with their Q-vectors (``collect_states``), CART
(one regressor per action) and river's ``HoeffdingTreeRegressor`` (FIMT-DD style, one per action) on them, and
VIPER (``benchmarks.peers.viper``: Q-gap-weighted classifier, DAgger, best iterate) starting from them. CART
and VIPER get ``max_leaf_nodes`` = Q-BSP's mean leaves per action (``benchmarks/paper.py``'s rule). Agreement is
the fraction of ``--holdout`` fresh teacher-played states on which a student picks the teacher's action.
Then every property of :func:`qbsp_rl.verify.properties.highway_properties` is decided on the Q-BSP forest;
a refuted one is measured in simulation (``property_in_simulation``) and its counterexample's nearest visited
state replayed.

Prints one table and writes everything (per-episode returns and crashes too) to ``--out`` as JSON.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

ENV = "highway-fast-v0"
FLAT_ENV = "qbsp-bench/highway-fast-flat-v0"  # the same env behind FlattenObservation, for benchmarks.peers.viper


def _register_flat():
    import gymnasium as gym

    import highway_env  # noqa: F401  (registers highway-fast-v0)

    if FLAT_ENV not in gym.registry:
        # viper() stores each observation in a flat row, so it gets the flattened view of the same env
        gym.register(FLAT_ENV, entry_point=lambda **kw: gym.wrappers.FlattenObservation(gym.make(ENV, **kw)),
                     disable_env_checker=True)


class SimClock:
    """Seconds spent inside highway-env's ``step`` and ``reset`` in this process (timing the class methods,
    so ``distill`` is called exactly as a user would: with the env id)."""

    def __init__(self):
        from highway_env.envs.common.abstract import AbstractEnv

        self.seconds, self.steps = 0.0, 0
        clock = self
        for name in ("step", "reset"):
            orig = getattr(AbstractEnv, name)

            def timed(env, *a, _orig=orig, _name=name, **kw):
                t = time.perf_counter()
                try:
                    return _orig(env, *a, **kw)
                finally:
                    clock.seconds += time.perf_counter() - t
                    clock.steps += _name == "step"
            setattr(AbstractEnv, name, timed)


def episodes(act, n: int, seed: int) -> dict:
    """``n`` greedy episodes of highway-fast-v0 (episode k reset with seed + k): return, crash, length each."""
    import gymnasium as gym

    env = gym.make(ENV)
    rewards, crashed, lengths = [], [], []
    try:
        for k in range(n):
            obs, _ = env.reset(seed=seed + k)
            done, ret, t, info = False, 0.0, 0, {}
            while not done:
                a = int(np.asarray(act(np.asarray(obs, dtype=np.float64).reshape(1, -1))).reshape(-1)[0])
                obs, r, term, trunc, info = env.step(a)
                ret, t, done = ret + float(r), t + 1, term or trunc
            rewards.append(ret), crashed.append(bool(info.get("crashed", False))), lengths.append(t)
    finally:
        env.close()
    return {"mean_return": float(np.mean(rewards)), "std_return": float(np.std(rewards)),
            "crash_rate": float(np.mean(crashed)), "returns": rewards, "crashed": crashed, "lengths": lengths}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--teacher", default="zoo", help="'zoo' (bundled) or a teacher checkpoint / SB3 .zip")
    p.add_argument("--n-transitions", type=int, default=None, help="distill's n_transitions (default: its own)")
    p.add_argument("--max-leaves", default=None, help="forest max_leaves (default: the forest's own)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--holdout", type=int, default=2000, help="teacher-played states scoring agreement")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--viper-iterations", type=int, default=5)
    p.add_argument("--peers", nargs="*", default=["cart", "viper", "hoeffding"])
    p.add_argument("--sim-episodes", type=int, default=30, help="episodes for a refuted property's frequencies")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--save-forest", default=None, help="save the Q-BSP forest here")
    args = p.parse_args(argv)

    import torch

    torch.set_num_threads(1)
    _register_flat()
    import qbsp_rl
    from benchmarks.peers import CARTPerAction, RiverPerAction, viper
    from qbsp_rl import _defaults, zoo
    from qbsp_rl.online.rollout import collect_states
    from qbsp_rl.online.teachers import as_teacher
    from qbsp_rl.verify.properties import check_property, highway_properties, property_in_simulation

    clock = SimClock()
    model = zoo.resolve_teacher(args.teacher, ENV)
    teacher = as_teacher(model)
    ep_seed = args.seed + 100_000
    out = {"command": " ".join([os.path.basename(sys.executable), "-m", "benchmarks.highway"] + (argv or sys.argv[1:])),
           "load_before": os.getloadavg(), "teacher": args.teacher, "episodes": args.episodes, "seed": args.seed}
    rows = []

    def row(name, act, leaves, seconds, sim_s=None, agreement=None):
        ev = episodes(act, args.episodes, ep_seed)
        rows.append({"system": name, "leaves_per_action": leaves, "seconds": seconds, "sim_seconds": sim_s,
                     "agreement": agreement, **ev})
        print(f"{name:10s} return {ev['mean_return']:6.2f} ± {ev['std_return']:5.2f}  crash {100 * ev['crash_rate']:5.1f} %"
              f"  leaves/action {leaves}  {seconds:7.1f} s  agreement {agreement}", flush=True)

    Xh, Qh = collect_states(teacher, ENV, args.holdout, seed=args.seed + 300_000)
    greedy_h = Qh.argmax(axis=1)

    def agreement(act):
        return float(np.mean(np.asarray(act(Xh)).reshape(-1) == greedy_h))

    row("teacher", lambda X: teacher.q_values(X).argmax(axis=1), None, 0.0, agreement=1.0)

    kwargs = {} if args.n_transitions is None else {"n_transitions": args.n_transitions}
    fp = {} if args.max_leaves is None else {"max_leaves": int(args.max_leaves)}
    s0, t0 = clock.seconds, time.perf_counter()
    forest = qbsp_rl.distill(model, ENV, seed=args.seed, forest_params=fp or None, progress=False, **kwargs)
    secs, sim = time.perf_counter() - t0, clock.seconds - s0
    if args.save_forest:
        forest.save(args.save_forest)
    leaves = [float(v) for v in forest.n_leaves]
    row("Q-BSP", forest.act, leaves, secs, sim, agreement(forest.act))
    L = max(2, int(round(float(np.mean(leaves)))))
    n_peer = int(kwargs.get("n_transitions", _defaults.n_transitions_for(ENV)))  # what distill collected

    if args.peers:
        s0, t0 = clock.seconds, time.perf_counter()
        X, Q = collect_states(teacher, ENV, n_peer, seed=args.seed)
        collect_s, collect_sim = time.perf_counter() - t0, clock.seconds - s0
        out["peer_data"] = {"states": n_peer, "seconds": collect_s, "sim_seconds": collect_sim}
    if "cart" in args.peers:
        t0 = time.perf_counter()
        cart = CARTPerAction(teacher.n_actions, L, args.seed).fit(X, Q)
        row("CART", cart.act, cart.leaves()["per_action"], collect_s + time.perf_counter() - t0, collect_sim,
            agreement(cart.act))
    if "hoeffding" in args.peers:
        t0 = time.perf_counter()
        ht = RiverPerAction("hoeffding", teacher.n_actions, X.shape[1], args.seed).partial_fit(X, Q)
        row("Hoeffding", ht.act, ht.leaves()["per_action"], collect_s + time.perf_counter() - t0, collect_sim,
            agreement(ht.act))
    if "viper" in args.peers:
        s0, t0 = clock.seconds, time.perf_counter()
        per = max(1, n_peer // args.viper_iterations)
        clf, info = viper(teacher, FLAT_ENV, X[:per], Q[:per], max_leaf_nodes=L, n_iterations=args.viper_iterations,
                          states_per_iteration=per, seed=args.seed)
        out["viper"] = info
        row("VIPER", clf.act, [clf.leaves()["total"]], collect_s * per / n_peer + time.perf_counter() - t0,
            clock.seconds - s0, agreement(clf.act))
    out["systems"] = rows

    props, domain = highway_properties()
    verdicts = []
    for prop in props:
        r = check_property(forest, prop, domain=domain, timeout=60)
        v = {"property": prop.name, "description": prop.description, "status": r.status, "seconds": r.seconds,
             "reason": r.reason}
        fnames = forest.env_info.feature_names
        shown = None if r.region_index is None else [n for n in fnames if n.startswith(("vehicle 0 ", f"vehicle {r.region_index + 1} "))]
        line = r.describe(fnames, forest.env_info.action_names, only=shown)
        if r.status == "refuted":
            v["counterexample"] = dict(zip(fnames, r.counterexample.tolist()))
            v["action"] = forest.env_info.action_names[r.action]
            v["simulation"] = property_in_simulation(forest, ENV, prop, n_episodes=args.sim_episodes,
                                                     seed=ep_seed, counterexample=r.counterexample)
            sim = v["simulation"]
            line += (f"\n    in simulation ({sim['episodes']} episodes, {sim['states']} states): {sim['in_region']} "
                     f"states in the region, {sim['forbidden']} with a forbidden action, in "
                     f"{sim['episodes_forbidden']} episodes, {sim['forbidden_then_crash']} of them crashing within "
                     f"3 steps; nearest visited state to the counterexample: episode {sim['nearest']['episode']} "
                     f"step {sim['nearest']['step']} (distance {sim['nearest']['distance']:.3f}, "
                     f"{'in' if sim['nearest']['in_region'] else 'outside'} the region), replay "
                     f"{'reproduced' if sim['nearest']['replay_matches'] else 'DID NOT reproduce'} it; forcing "
                     f"{v['action']} there {'crashed' if sim['nearest']['forced_crashed'] else 'did not crash'}")
        print(line, flush=True)
        verdicts.append(v)
    out["properties"] = verdicts
    out["load_after"] = os.getloadavg()
    out["qbsp_commit"] = _git_head()
    if args.out:
        from qbsp_rl._io import atomic_write

        text = json.dumps(out, indent=1) + "\n"
        atomic_write(args.out, lambda fh: fh.write(text.encode("utf-8")))
    print(f"load average before {out['load_before']}, after {out['load_after']}")
    return 0


def _git_head():
    import subprocess

    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=os.path.dirname(__file__)).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


if __name__ == "__main__":
    raise SystemExit(main())
