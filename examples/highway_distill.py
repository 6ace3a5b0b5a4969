"""A driving policy you can read and check: highway-env's DQN distilled into a Q-BSP forest (docs/highway.md).

1. The bundled highway-fast-v0 teacher (a Stable-Baselines3 DQN on the raw (5, 5) Kinematics observation:
   5 vehicles x presence, x, y, vx, vy; vehicle 0 is the ego vehicle, the others are relative to it).
2. ``qbsp_rl.distill(teacher, "highway-fast-v0")``: highway-env's ids resolve without importing it, and the
   forest's features and actions carry highway-env's names (``vehicle 1 x``, ``FASTER``, ...).
3. Teacher and forest drive the same episodes; return and crash per episode.
4. The rules, with names, and a slice of the partition over (distance ahead, relative speed) of vehicle 1.
5. The natural safety properties decided exactly on the forest's regions, with a counterexample state when
   one fails, how often such states occur when the forest drives, and a replay of the nearest visited state.

Run:  python examples/highway_distill.py [--teacher zoo] [--n-transitions N] [--episodes 20] [--out DIR]

With the defaults (``distill``'s: 20,000 transitions on highway-env) the distillation takes about 12 minutes on
a 2-core machine, 97 % of it highway-env's simulator (docs/highway.md §4). ``--n-transitions 2000 --episodes 5`` is a quick look.
"""
from __future__ import annotations

import argparse
import os

import numpy as np


def drive(act, n, seed):
    """Return and crash of ``n`` greedy episodes (episode k reset with seed + k)."""
    import gymnasium as gym

    env = gym.make("highway-fast-v0")
    out = []
    for k in range(n):
        obs, _ = env.reset(seed=seed + k)
        done, ret, info = False, 0.0, {}
        while not done:
            obs, r, term, trunc, info = env.step(int(act(np.asarray(obs, dtype=np.float64).reshape(-1))))
            ret, done = ret + r, term or trunc
        out.append((ret, bool(info.get("crashed"))))
    env.close()
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="highway-env's DQN as a readable, checkable forest")
    p.add_argument("--teacher", default="zoo")
    p.add_argument("--n-transitions", type=int, default=None, help="default: distill's (20,000 on highway-env)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="highway_out")
    args = p.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)

    import qbsp_rl
    from qbsp_rl import zoo
    from qbsp_rl.explain import export_text, plot_partition
    from qbsp_rl.online.teachers import as_teacher
    from qbsp_rl.verify.properties import check_property, highway_properties, property_in_simulation

    model = zoo.resolve_teacher(args.teacher, "highway-fast-v0")
    forest = qbsp_rl.distill(model, "highway-fast-v0", n_transitions=args.n_transitions, seed=args.seed)
    forest.save(os.path.join(args.out, "highway.qbsp"))
    names, actions = forest.env_info.feature_names, forest.env_info.action_names
    print(f"forest: {forest.n_leaves.tolist()} leaves per action; features {names[5:10]} ...; actions {actions}")

    teacher = as_teacher(model)
    seed = args.seed + 100_000
    t_eps = drive(lambda x: int(teacher.q_values(x[None]).argmax()), args.episodes, seed)
    f_eps = drive(forest.act, args.episodes, seed)
    print("episode  teacher (return, crashed)  forest (return, crashed)")
    for k, (t, f) in enumerate(zip(t_eps, f_eps)):
        print(f"{k:7d}  {t[0]:7.2f} {'crash' if t[1] else '     '}            {f[0]:7.2f} {'crash' if f[1] else ''}")
    for who, eps in (("teacher", t_eps), ("forest", f_eps)):
        r, c = np.array([e[0] for e in eps]), np.array([e[1] for e in eps])
        print(f"{who}: return {r.mean():.2f} ± {r.std():.2f}, crashed in {100 * c.mean():.0f} % of {len(eps)} episodes")

    print("\n".join(export_text(forest).splitlines()[:40]))
    # vehicle 1 (the nearest other vehicle) in the ego lane, its distance ahead against its relative speed
    fixed = np.zeros(len(names))
    fixed[[0, 1, 2, 3]] = [1.0, 1.0, 0.33, 0.31]  # ego present, far along, middle lane, ~25 m/s
    fixed[5] = 1.0  # vehicle 1 present, same lane (y = 0)
    plot_partition(forest, (names.index("vehicle 1 x"), names.index("vehicle 1 vx")), fixed,
                   bounds=[(0.0, 0.3), (-0.2, 0.1)], path=os.path.join(args.out, "slice.png"),
                   title="vehicle 1 ahead in the ego lane: distance (x) against relative speed (vx)")

    props, domain = highway_properties()
    for prop in props:
        r = check_property(forest, prop, domain=domain, timeout=60)
        print(r.describe(names, actions, only=[n for n in names if n.startswith(("vehicle 0", "vehicle 1"))]))
        if r.status == "refuted":
            sim = property_in_simulation(forest, "highway-fast-v0", prop, n_episodes=args.episodes, seed=seed,
                                         counterexample=r.counterexample)
            near = sim["nearest"]
            print(f"  driving {sim['episodes']} episodes: {sim['in_region']} of {sim['states']} states in the region, "
                  f"{sim['forbidden']} with {prop.forbidden}, {sim['forbidden_then_crash']} episodes crashing within "
                  f"3 steps of one; nearest visited state: episode {near['episode']} step {near['step']}, forcing "
                  f"{actions[near['forced_action']]} there {'crashes' if near['forced_crashed'] else 'does not crash'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
