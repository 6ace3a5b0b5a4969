"""Certified robustness of a forest beside a PGD attack on its teacher (docs/verification.md Sec. 7.3).

Run:  python -m benchmarks.verify_robustness FOREST --env LunarLander-v3 [--states 1000] [--json PATH]

The states are drawn without replacement from the bundled teacher's greedy episodes (episode k seeded
``--seed + k``), as ``qbsp-rl verify --robustness`` does. For each eps: the fraction of states whose
forest action is certified constant on the L-infinity ball (exact), and the success rate of PGD on the
teacher DQN at the same eps (a lower bound on how often its action can be flipped). Then the certified
radius of every state (bisection on the exact decision, to 1 %): mean, median, smallest. The load
average is recorded beside each measurement.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import numpy as np


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("forest")
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--states", type=int, default=1000)
    p.add_argument("--eps", default="0.001,0.01,0.05")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-radius", type=float, default=1.0)
    p.add_argument("--json", default=None)
    a = p.parse_args(argv)

    from qbsp_rl import zoo
    from qbsp_rl._cli.verify import _teacher_states
    from qbsp_rl.explain.export import load_forest
    from qbsp_rl.verify import pgd_attack, robustness

    flat = load_forest(a.forest).flat()
    teacher = zoo.load_teacher(a.env)
    X = _teacher_states(teacher, a.env, a.states, a.seed)
    agree = float(np.mean(flat.act(X) == np.array([int(teacher.predict(x, deterministic=True)[0]) for x in X])))
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                            cwd=os.path.dirname(__file__)).stdout.strip()
    out = {"forest": a.forest, "env": a.env, "states": a.states, "seed": a.seed, "commit": commit,
           "leaves": int(np.sum(flat.left < 0)), "agreement_on_states": agree, "load_start": os.getloadavg(),
           "rows": []}
    print(f"{a.env}: {a.states} teacher states, forest/teacher agreement {agree:.3f}", flush=True)
    for e in (float(v) for v in a.eps.split(",")):
        r = robustness(flat, X, e, radius=False)
        t0 = time.perf_counter()
        att = pgd_attack(teacher, X, e)
        row = {"eps": e, "forest_certified": r.fraction_certified, "forest_flipped": 1 - r.fraction_certified,
               "forest_seconds": r.seconds, "n_smt": r.n_smt, "teacher_pgd_success": att.success_rate,
               "attack_seconds": time.perf_counter() - t0, "load": os.getloadavg()}
        out["rows"].append(row)
        print(row, flush=True)
    def save():
        if a.json:
            with open(a.json + ".tmp", "w") as fh:
                json.dump(out, fh, indent=1)
            os.replace(a.json + ".tmp", a.json)

    save()
    # Radii in chunks of 100 states, saved after each (a partial result survives an interrupted run).
    radii, secs, n_smt = [], 0.0, 0
    for i in range(0, X.shape[0], 100):
        r0 = robustness(flat, X[i:i + 100], float(a.eps.split(",")[0]), radius=True, max_radius=a.max_radius,
                        rtol=1e-2)
        radii += r0.radius.tolist()
        secs += r0.seconds
        n_smt += r0.n_smt
        R = np.array(radii)
        out["radius"] = {"states": int(R.size), "mean": float(R.mean()), "median": float(np.median(R)),
                         "min": float(R.min()), "max": float(R.max()), "seconds": secs, "n_smt": n_smt,
                         "load": os.getloadavg()}
        print("radius", out["radius"], flush=True)
        save()
    out["load_end"] = os.getloadavg()
    save()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
