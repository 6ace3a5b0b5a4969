"""Fidelity and play per teacher: the learner on every benchmark teacher and on the zoo's, against issue 31's targets.

For every teacher (the bundled zoo teacher of each environment, labelled ``ENV/zoo``, and every benchmark
teacher of ``benchmarks.teachers``), two measurements with the forest parameters ``--forest`` (default: the
library's defaults) and nothing else chosen by hand:

* **stream fidelity** (``benchmarks.stream_fidelity.run_one``): per seed the teacher plays greedily, the first
  ``--train`` transitions train a ``QBSPForest``, the next ``--test`` are scored; RMSE against one CART per
  action with as many leaves, and greedy agreement;
* **play** (``benchmarks.play.run_one``): per seed ``qbsp_rl.distill(teacher, env, seed=s)`` with the library's
  defaults, then ``--episodes`` greedy episodes on env seeds 10,000 + k (the first set, the same for every
  run and for the teacher) and on the run's final seeds 100,000 + s + k.

Targets (issue 31): RMSE <= 0.9x CART on CartPole, <= 1x CART on MountainCar and LunarLander (ratio of the
seed means); play on the first set >= 475 on CartPole, >= the teacher's own return on the same episodes on
MountainCar, >= 200 on LunarLander, on every seed. The teacher is also scored on the zoo's protocol (recorded
in its checkpoint). Writes ``--json`` (after every teacher, so an interrupted run keeps what it measured) and a
Markdown table next to it; prints each teacher's runtime. Figures do not depend on the machine's load;
runtimes do (the load average is recorded).

Examples::

    python -m benchmarks.per_teacher
    python -m benchmarks.per_teacher --env CartPole-v1 --fidelity-seeds 0 1 2 --play-seeds 0 1 2 3 4
    python -m benchmarks.per_teacher --teachers MountainCar-v0/b3 --forest '{"max_leaves": 64}' \\
        --json /tmp/mc.json --merge
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks import teachers as registry

RESULTS = Path(__file__).resolve().parent / "results" / "per_teacher.json"
FIRST_SET = 10_000

#: issue 31's targets: RMSE at most ``rmse_ratio`` x CART; play at least ``play_floor`` (``"teacher"``: the
#: teacher's own return on the same episodes) on every seed, with ``play_seeds`` seeds by default.
TARGETS = {
    "CartPole-v1": {"rmse_ratio": 0.9, "play_floor": 475.0, "play_seeds": 5},
    "MountainCar-v0": {"rmse_ratio": 1.0, "play_floor": "teacher", "play_seeds": 5},
    "LunarLander-v3": {"rmse_ratio": 1.0, "play_floor": 200.0, "play_seeds": 3},
}


def default_teachers(envs=None) -> list[str]:
    """``ENV/zoo`` then the benchmark teachers, environment by environment.

    Examples
    --------
    >>> default_teachers(["MountainCar-v0"])
    ['MountainCar-v0/zoo', 'MountainCar-v0/b3', 'MountainCar-v0/b4']
    """
    out = []
    for env_id in envs or registry.ENV_ORDER:
        out += [f"{env_id}/zoo"] + [n for n in registry.names() if n.split("/")[0] == env_id]
    return out


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("Examples::")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teachers", nargs="+", default=None, help="names (ENV/zoo, ENV/bN); default every teacher")
    p.add_argument("--env", nargs="+", default=None, choices=list(TARGETS), help="only these environments")
    p.add_argument("--cache", default=None, help="benchmark-teacher cache (see benchmarks.teachers)")
    p.add_argument("--forest", type=json.loads, default={}, help="QBSPForest parameters (JSON object)")
    p.add_argument("--distill", type=json.loads, default={},
                   help="other distill keyword arguments (JSON object) for smoke runs; the report uses none")
    p.add_argument("--fidelity-seeds", nargs="*", type=int, default=[0, 1, 2])
    p.add_argument("--play-seeds", nargs="*", type=int, default=None,
                   help="default 0..n-1 with n = 5 (CartPole, MountainCar) or 3 (LunarLander)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--train", type=int, default=30_000)
    p.add_argument("--test", type=int, default=10_000)
    p.add_argument("--batch", type=int, default=1_000)
    p.add_argument("--json", default=str(RESULTS), help="results file (a Markdown table is written beside it)")
    p.add_argument("--merge", action="store_true", help="keep the --json file's other teachers")
    args = p.parse_args(argv)
    for opt in ("forest", "distill"):
        if not isinstance(getattr(args, opt), dict):
            p.error(f"--{opt} must be a JSON object, got {getattr(args, opt)!r}")
    if min(args.train, args.test, args.batch, args.episodes) < 1:
        p.error("--train, --test, --batch and --episodes must be >= 1, got "
                f"{args.train}, {args.test}, {args.batch}, {args.episodes}")
    chosen = args.teachers or default_teachers(args.env)
    for name in chosen:
        env_id, _, short = name.partition("/")
        if env_id not in TARGETS or not short:
            p.error(f"--teachers expects names like CartPole-v1/zoo or CartPole-v1/b2 on {sorted(TARGETS)}, "
                    f"got {name!r}")
        if short != "zoo" and name not in _known():
            p.error(f"{name!r} is not a benchmark teacher: expected one of {registry.names()} (or a dropped one, "
                    f"{sorted(registry.DROPPED)})")
    chosen = [n for n in chosen if args.env is None or n.split("/")[0] in args.env]
    # A teacher not in the cache yet: an error when named, skipped (and said so) in the default list, so that
    # rerunning the report measures every teacher there is.
    missing = [n for n in chosen if not n.endswith("/zoo") and registry.metadata(n, args.cache, _known()) is None]
    if missing and args.teachers:
        p.error(f"not trained yet (in {registry.cache_dir(args.cache)}): {missing}; run "
                f"`python -m benchmarks.teachers train --only {' '.join(missing)}` first")
    if missing:
        print(f"skipping teachers not trained yet: {', '.join(missing)} "
              f"(python -m benchmarks.teachers train --only {' '.join(missing)})", flush=True)
    args.teachers = [n for n in chosen if n not in missing]
    return args


def _known() -> dict:
    """The registry and the dropped teachers: a dropped one is measured only when named (its row is marked)."""
    return {**registry.DROPPED, **registry.REGISTRY}


def _load(name, cache):
    env_id, short = name.split("/", 1)
    teacher, _, _ = registry.resolve(None if short == "zoo" else name, env_id, cache, _known())
    if short == "zoo":
        from qbsp_rl.zoo import info

        meta = info(env_id)
    else:
        meta = registry.metadata(name, cache, _known())
    return teacher, env_id, meta


def _mean_std(xs) -> list[float]:
    xs = np.asarray(xs, dtype=float)
    return [float(xs.mean()), float(xs.std())]


def measure(name: str, args, save=None) -> dict:
    """Fidelity and play of one teacher (see the module docstring); ``save(row)`` after each of the two."""
    from benchmarks import play, stream_fidelity
    from qbsp_rl import evaluate

    teacher, env_id, meta = _load(name, args.cache)
    target = TARGETS[env_id]
    ev = meta["evaluation"]
    out = {"teacher": name, "env": env_id,
           "teacher_zoo_protocol": [ev["mean_reward"], ev["std_reward"]],
           "recipe": {"seed": meta["recipe"]["seed"], "steps": meta["recipe"]["steps"],
                      "overrides": meta["recipe"].get("overrides", {})}}
    t0 = time.perf_counter()
    if args.fidelity_seeds:
        ns = argparse.Namespace(train=args.train, test=args.test, batch=args.batch, forest=dict(args.forest))
        rows = []
        for s in args.fidelity_seeds:
            r = stream_fidelity.run_one(teacher, env_id, s, ns)
            rows.append(r)
            print(f"  {name} fidelity seed {s}: RMSE {r['rmse']:.3f} (CART {r['cart_rmse']:.3f}), agreement "
                  f"{r['agreement']:.3f} (CART {r['cart_agreement']:.3f}), {r['leaves_per_action']} leaves",
                  flush=True)
        rmse = float(np.mean([r["rmse"] for r in rows]))
        cart = float(np.mean([r["cart_rmse"] for r in rows]))
        out["fidelity"] = {
            "seeds": list(args.fidelity_seeds), "train": args.train, "test": args.test, "batch": args.batch,
            "rows": rows, "mean_rmse": rmse, "mean_cart_rmse": cart, "ratio": rmse / cart,
            "ratios": [r["rmse"] / r["cart_rmse"] for r in rows],
            "mean_agreement": float(np.mean([r["agreement"] for r in rows])),
            "mean_cart_agreement": float(np.mean([r["cart_agreement"] for r in rows])),
            "leaves_per_action": [r["leaves_per_action"] for r in rows],
            "target_ratio": target["rmse_ratio"], "met": bool(rmse / cart <= target["rmse_ratio"]),
            "runtime_s": time.perf_counter() - t0}
        if save is not None:
            save(out)
    t1 = time.perf_counter()
    seeds = args.play_seeds if args.play_seeds is not None else list(range(target["play_seeds"]))
    if seeds:
        own, _ = evaluate(teacher, env_id, n_episodes=args.episodes, seed=FIRST_SET, return_episode_rewards=True)
        teacher_first = _mean_std(own)
        floor = teacher_first[0] if target["play_floor"] == "teacher" else float(target["play_floor"])
        ns = argparse.Namespace(forest=dict(args.forest), distill=dict(args.distill), episodes=args.episodes)
        rows = []
        for s in seeds:
            r = play.run_one(teacher, env_id, s, ns)
            rows.append(r)
            print(f"  {name} play seed {s}: {r['first_set'][0]:.1f} ± {r['first_set'][1]:.1f} (first set) / "
                  f"{r['final_seeds'][0]:.1f} ± {r['final_seeds'][1]:.1f} (final seeds), leaves/action "
                  f"{max(r['leaves_per_action']):g}, distill {r['distill_s']:.0f} s", flush=True)
        firsts = [r["first_set"][0] for r in rows]
        out["play"] = {
            "seeds": list(seeds), "episodes": args.episodes,
            "episode_seeds": {"first_set": f"{FIRST_SET} + k, k < {args.episodes}",
                              "final_seeds": f"100000 + seed + k, k < {args.episodes}"},
            "rows": rows, "teacher_first_set": teacher_first,
            "first_set": _mean_std(firsts), "final_seeds": _mean_std([r["final_seeds"][0] for r in rows]),
            "floor": floor, "floor_rule": str(target["play_floor"]),
            "n_at_floor": int(sum(f >= floor for f in firsts)), "n_seeds": len(seeds),
            "met": bool(all(f >= floor for f in firsts)),
            "max_leaves_per_action": max(max(r["leaves_per_action"]) for r in rows),
            "runtime_s": time.perf_counter() - t1}
    return out


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              cwd=Path(__file__).resolve().parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def markdown(doc: dict) -> str:
    """The per-teacher table of a results document (what ``--json`` holds)."""
    lines = [f"Last command: `{doc['command']}`  ", f"Date: {doc['date']}, commit {doc['commit']}, load average "
             f"{doc['load_start'][0]:.2f} at the start and {doc['load_end'][0]:.2f} at the end (1-min), forest "
             f"parameters {json.dumps(doc['forest'])}"
             + (f", distill arguments {json.dumps(doc['distill'])} (a smoke run, not the report)"
                if doc.get("distill") else "") + ".", "",
             "| teacher | teacher return (zoo protocol) | RMSE (CART) | ratio (target) | agreement (CART) "
             "| play, first set: mean ± std over seeds | floor | seeds at floor | runtime | measured at |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in doc["teachers"]:
        tz = f"{r['teacher_zoo_protocol'][0]:.1f} ± {r['teacher_zoo_protocol'][1]:.1f}"
        f = r.get("fidelity")
        if f:
            fid = (f"{f['mean_rmse']:.3f} ({f['mean_cart_rmse']:.3f})",
                   f"{f['ratio']:.2f} (≤ {f['target_ratio']:g}) {'met' if f['met'] else '**missed**'}",
                   f"{f['mean_agreement']:.3f} ({f['mean_cart_agreement']:.3f})")
        else:
            fid = ("not run",) * 3
        pl = r.get("play")
        if pl:
            rule = "teacher" if pl["floor_rule"] == "teacher" else ""
            play_cols = (f"{pl['first_set'][0]:.1f} ± {pl['first_set'][1]:.1f} ({len(pl['seeds'])} seeds; min "
                         f"{min(x['first_set'][0] for x in pl['rows']):.1f})",
                         f"{pl['floor']:.1f}{' (' + rule + ')' if rule else ''}",
                         f"{pl['n_at_floor']} of {pl['n_seeds']} {'met' if pl['met'] else '**missed**'}")
        else:
            play_cols = ("not run",) * 3
        m = r.get("measured", {})
        at = f"{m.get('commit', '?')}, load {m['load_start'][0]:.1f}-{m['load_end'][0]:.1f}" if m else "?"
        label = r["teacher"] + (" (dropped: does not solve its task)" if r["teacher"] in registry.DROPPED else "")
        lines.append(f"| {label} | {tz} | {' | '.join(fid)} | {' | '.join(play_cols)} | "
                     f"{r['runtime_s']:.0f} s | {at} |")
    return "\n".join(lines) + "\n"


def _write(doc: dict, path: Path) -> None:
    from qbsp_rl._io import atomic_write

    atomic_write(path, lambda fh: fh.write(json.dumps(doc, indent=2).encode()))
    atomic_write(path.with_suffix(".md"), lambda fh: fh.write(markdown(doc).encode()))


def main(argv=None) -> dict:
    args = parse_args(argv)
    import torch

    torch.set_num_threads(1)
    path = Path(args.json)
    kept = []
    if args.merge and path.is_file():
        kept = json.loads(path.read_text())["teachers"]
    from qbsp_rl import __version__

    doc = {"format": "qbsp-rl-per-teacher", "format_version": 1,
           "command": "python -m benchmarks.per_teacher " + " ".join(sys.argv[1:] if argv is None else argv),
           "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
           "commit": _commit(), "qbsp_rl": __version__, "forest": args.forest,
           "distill": args.distill,
           "load_start": list(os.getloadavg()), "load_end": list(os.getloadavg()), "teachers": list(kept)}
    order = {n: i for i, n in enumerate(default_teachers())}
    previous = {r["teacher"]: r for r in kept}

    def save(row):
        # Merged rows may come from other runs: each section keeps the commit, forest, date and load it was
        # measured at, and a section this run does not measure (no seeds) is kept from the file with --merge.
        stamp = {"date": doc["date"], "commit": doc["commit"], "forest": args.forest, "distill": args.distill,
                 "load_start": list(load), "load_end": list(os.getloadavg())}
        for section in ("fidelity", "play"):
            if section in row:
                row[section].setdefault("measured", stamp)
            elif section in previous.get(row["teacher"], {}):
                row[section] = previous[row["teacher"]][section]
        row["measured"] = stamp
        row["runtime_s"] = sum(row[k]["runtime_s"] for k in ("fidelity", "play") if k in row)
        doc["teachers"] = sorted([r for r in doc["teachers"] if r["teacher"] != row["teacher"]] + [row],
                                 key=lambda r: order.get(r["teacher"], len(order)))
        doc["load_end"] = list(os.getloadavg())
        _write(doc, path)

    for name in args.teachers:
        print(f"{name}:", flush=True)
        load = os.getloadavg()
        row = measure(name, args, save)
        save(row)
        print(f"{name}: {row['runtime_s']:.0f} s"
              + (f", RMSE {row['fidelity']['ratio']:.2f}x CART" if "fidelity" in row else "")
              + (f", play {row['play']['first_set'][0]:.1f} ({row['play']['n_at_floor']} of "
                 f"{row['play']['n_seeds']} at {row['play']['floor']:.1f})" if "play" in row else ""), flush=True)
    print(markdown(doc))
    return doc


if __name__ == "__main__":
    main()
