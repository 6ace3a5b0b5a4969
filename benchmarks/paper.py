"""Reproduce the Q-BSP paper's Section V side by side with peers: one command, JSON + Markdown + PNG.

Run::

    python -m benchmarks.paper --quick            # CI smoke: CartPole only, tiny sizes, ~1 minute
    python -m benchmarks.paper --full             # the tables of docs/results.md (2 workers)
    python -m benchmarks.paper --full --resume    # continue an interrupted run from its cache

Protocol (the paper's, Sec. V-A): for every environment and seed, a teacher (the bundled zoo DQN) plays
greedily; its first 30,000 consecutive transitions (states + full Q-vectors) train every system and the
next 10,000 test it. Every system then plays 100 episodes on the same seeds (Table III's APER).
Systems: see :data:`benchmarks.fidelity.SYSTEMS`. CART and the two classifiers get ``max_leaf_nodes``
equal to the Q-BSP tree's mean leaves per action on the same environment and seed.

Outputs (``--out DIR``; default ``docs/`` + ``benchmarks/results/`` for ``--full``):
``results.md`` (tables, figures, the exact command), ``figures/*.png``, and a JSON with every run.
Every job runs in a fresh worker process (``--workers``, default 2), so each peak RSS is that job's own;
``--workers 0`` runs everything in this process (RSS figures are then not per job).
Teacher transitions and per-job results are cached under ``--cache`` (``--resume`` reuses them).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np

# The plan and scheduler, and the report, live in two private modules; every name stays importable from here.
from benchmarks._paper_jobs import (  # noqa: F401
    ACTIONS,
    COST,
    ENV_COST,
    FEATURES,
    FULL_SEEDS,
    Job,
    _match_leaves,
    build_plan,
    n_seeds,
    run_jobs,
)
from benchmarks._paper_report import (  # noqa: F401
    _DEFAULT_WINDOW,
    NOTES,
    ORDER,
    PUBLISHED,
    _library_default,
    _mib,
    _ms,
    _table,
    closing_note,
    make_figures,
    render,
    summarise,
)

ROOT = Path(__file__).resolve().parent.parent
ENVS = ("CartPole-v1", "MountainCar-v0", "LunarLander-v3")


def config(quick: bool) -> dict:
    if quick:
        tiny = {"window": 600, "n_particles": 4, "n_stages": 3, "max_leaves": 8}
        return {
            "mode": "quick", "envs": ["CartPole-v1"], "n_train": 1200, "n_test": 400, "batch": 300,
            "checkpoint": 600, "episodes": 3, "episode_seed": 100_000, "seeds": {k: {"*": 1} for k in FULL_SEEDS},
            "forest": tiny, "amf_train": 300,
            "viper": {"initial_states": 300, "iterations": 3, "states_per_iteration": 300, "eval_episodes": 2},
            "dagger_best": {"eval_every": 600, "eval_episodes": 2},
            "curve": {"env": "CartPole-v1", "runs": 2, "iterations": 4, "per_iteration": 50,
                      "systems": ["qbsp-tree", "hoeffding"]},
            "memory": {"env": "CartPole-v1", "n": 1200, "checkpoints": [600, 1200], "amf_checkpoints": [300],
                       "systems": ["qbsp-tree", "hoeffding", "cart", "qgap-cart"]},
            "speed": {"envs": ["CartPole-v1"], "n_stream": 1000, "batch": 500},
            "verify": {"horizon": 2, "max_angle_deg": 10.0, "timeout": 60},
            "importance_n": 300,
        }
    return {
        "mode": "full", "envs": list(ENVS), "n_train": 30_000, "n_test": 10_000, "batch": 1000,
        "checkpoint": 5000, "episodes": 100, "episode_seed": 100_000, "seeds": FULL_SEEDS, "forest": {},
        "amf_train": 10_000,
        "viper": {"initial_states": 3000, "iterations": 10, "states_per_iteration": 3000, "eval_episodes": 10},
        "dagger_best": {"eval_every": 3000, "eval_episodes": 10},
        "curve": {"env": "CartPole-v1", "runs": 5, "iterations": 100, "per_iteration": 100,
                  "systems": ["qbsp-tree", "hoeffding"]},
        "memory": {"env": "CartPole-v1", "n": 60_000,
                   "checkpoints": [2500, 5000, 10_000, 20_000, 30_000, 40_000, 50_000, 60_000],
                   "amf_checkpoints": [2500, 5000],
                   "systems": ["qbsp-tree", "hoeffding", "amf", "cart", "qgap-cart"]},
        "speed": {"envs": ["CartPole-v1", "LunarLander-v3"], "n_stream": 30_000, "batch": 1000},
        "verify": {"horizon": 8, "max_angle_deg": 10.0, "timeout": 600},
        "importance_n": 5000,
    }


# ------------------------------------------------------------------------------------------------ main
def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--quick", action="store_true", help="CI smoke run: CartPole only, tiny sizes")
    g.add_argument("--full", action="store_true", help="the full reproduction (docs/results.md)")
    p.add_argument("--out", help="write results.md, figures/ and results.json here "
                                 "(default for --full: docs/ and benchmarks/results/paper_full.json)")
    p.add_argument("--cache", help="teacher transitions, forests and per-job results "
                                   "(default /tmp/qbsp-rl-paper-<mode>)")
    p.add_argument("--resume", action="store_true", help="reuse finished jobs found in the cache")
    p.add_argument("--workers", type=int, default=2, help="worker processes (0: run in this process)")
    p.add_argument("--envs", nargs="+", choices=ENVS, help="subset of environments")
    p.add_argument("--teacher", action="append", default=[], metavar="ENV=PATH",
                   help="a qbsp-rl teacher checkpoint to use instead of the bundled one")
    args = p.parse_args(argv)
    if args.quick and args.out is None:
        p.error("--quick needs --out DIR (it must not overwrite the committed docs/results.md)")
    return args


def resolve_teachers(envs, overrides) -> tuple[dict, dict]:
    """{env: checkpoint path or None (bundled)} for the envs that have a teacher, and {env: reason} for the rest."""
    from qbsp_rl import zoo

    paths, missing = {}, {}
    over = {}
    for spec in overrides:
        env, _, path = spec.partition("=")
        if not path:
            raise SystemExit(f"--teacher expects ENV=PATH, got {spec!r}")
        over[env] = path
    bundled = zoo.available()
    for env in envs:
        if env in over:
            paths[env] = over[env]
        elif env in bundled:
            paths[env] = None
        else:
            missing[env] = f"no bundled teacher for {env} (qbsp_rl.zoo.available() = {bundled}); pass --teacher"
    return paths, missing


def main(argv=None) -> int:
    args = parse_args(argv)
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    cfg = config(args.quick)
    if args.envs:
        cfg["envs"] = [e for e in cfg["envs"] if e in args.envs] or list(args.envs)
    if args.out:
        out = Path(args.out).resolve()
        md_path, fig_dir, json_path = out / "results.md", out / "figures", out / "results.json"
    else:
        md_path, fig_dir = ROOT / "docs" / "results.md", ROOT / "docs" / "figures"
        json_path = ROOT / "benchmarks" / "results" / "paper_full.json"
    cache = Path(args.cache or f"/tmp/qbsp-rl-paper-{cfg['mode']}").resolve()
    if not args.resume and (cache / "results").exists():
        shutil.rmtree(cache / "results")
    (cache / "results").mkdir(parents=True, exist_ok=True)
    fig_dir.mkdir(parents=True, exist_ok=True)
    json_path.parent.mkdir(parents=True, exist_ok=True)
    # Worker processes inherit these: one thread each, so that 2 workers use 2 cores (with --workers 0 the
    # jobs run in this process, whose thread settings are left alone)
    if args.workers > 0:
        for var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
            os.environ.setdefault(var, "1")

    logf = open(cache / "log.txt", "a")

    def log(msg):
        print(msg, flush=True)
        logf.write(msg + "\n")
        logf.flush()

    teachers, missing = resolve_teachers(cfg["envs"], args.teacher)
    for env, why in missing.items():
        log(f"skipping {env}: {why}")
    jobs = build_plan(cfg, cache, teachers, fig_dir)
    log(f"{len(jobs)} jobs, {args.workers} workers, cache {cache}")
    results = run_jobs(jobs, args.workers, args.resume, log)
    summary = summarise(cfg, results)
    for env, why in missing.items():
        summary["errors"][f"env_{env}"] = why
    figs = make_figures(cfg, summary, fig_dir)
    wall = time.perf_counter() - t0
    inv_path = cache / "invocations.json"
    invocations = json.loads(inv_path.read_text()) if args.resume and inv_path.exists() else []
    invocations.append({"argv": sys.argv[1:] if argv is None else list(argv), "started": started, "wall_s": wall,
                        "jobs_run": sum(1 for r in results.values() if not r.get("resumed"))})
    inv_path.write_text(json.dumps(invocations, indent=1))
    command = "python -m benchmarks.paper " + " ".join(argv if argv is not None else sys.argv[1:])
    meta = {"command": command.strip(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "wall_s": wall, "workers": args.workers, "cpus": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "invocations": invocations,
            "job_cpu_s": float(sum(r.get("job_cpu_seconds", 0.0) for r in results.values())),
            "job_wall_s": float(sum(r.get("job_seconds", 0.0) for r in results.values())),
            "loadavg": _load_stats(results), "json_rel": os.path.relpath(json_path, ROOT)
            if str(json_path).startswith(str(ROOT)) else str(json_path),
            "teachers": {e: (p or "bundled") for e, p in teachers.items()}}
    text = render(cfg, summary, figs, meta, md_path)
    for path, write in ((json_path, lambda fh: json.dump({"meta": meta, "config": cfg, "summary": summary,
                                                           "runs": results}, fh, indent=1, default=_default)),
                        (md_path, lambda fh: fh.write(text))):
        tmp = Path(str(path) + ".tmp")
        with open(tmp, "w") as fh:
            write(fh)
        os.replace(tmp, path)
    log(f"wrote {md_path}, {json_path}, {len(figs) + len(summary['partition'])} figures in {fig_dir}; "
        f"wall {wall / 60:.1f} min; {len(summary['errors'])} failed jobs")
    logf.close()
    return 0 if not summary["errors"] else 1


def _load_stats(results):
    v = [r["loadavg_1min"] for r in results.values() if "loadavg_1min" in r] or [os.getloadavg()[0]]
    return [float(np.min(v)), float(np.max(v)), float(np.median(v))]


def _default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


if __name__ == "__main__":
    sys.exit(main())
