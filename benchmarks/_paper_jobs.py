"""The paper benchmark's plan and scheduler (private to :mod:`benchmarks.paper`, which re-exports every name).

Holds the environments' feature and action names, the seeds and cost estimates per system, :class:`Job`,
:func:`build_plan` (the jobs of one run and their dependencies) and :func:`run_jobs` (runs them, in worker
processes or in this one, longest chain first).
"""
from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

FEATURES = {
    "CartPole-v1": ["cart position", "cart velocity", "pole angle", "pole angular velocity"],
    "MountainCar-v0": ["position", "velocity"],
    "LunarLander-v3": ["x", "y", "vx", "vy", "angle", "angular velocity", "left leg", "right leg"],
}
ACTIONS = {"CartPole-v1": ["left", "right"], "MountainCar-v0": ["left", "none", "right"],
           "LunarLander-v3": ["noop", "left engine", "main engine", "right engine"]}

#: (seeds) per system and environment in --full. Expensive systems get fewer seeds to fit the 90-minute
#: budget on 2 cores; the tables print how many seeds every cell is over.
FULL_SEEDS = {
    "qbsp-tree": {"*": 5, "LunarLander-v3": 3},
    "qbsp-tree-q": {"*": 5, "LunarLander-v3": 1},
    "qbsp-forest": {"*": 3, "LunarLander-v3": 1},
    "qbsp-prior": {"*": 3, "LunarLander-v3": 1},
    "qbsp-dagger": {"*": 5, "LunarLander-v3": 3},
    "qbsp-dagger-best": {"*": 5, "LunarLander-v3": 3},
    "hoeffding": {"*": 5, "LunarLander-v3": 3},
    "amf": {"*": 2, "LunarLander-v3": 0},
    "cart": {"*": 5, "LunarLander-v3": 3},
    "qgap-cart": {"*": 5, "LunarLander-v3": 3},
    "viper": {"*": 5, "LunarLander-v3": 3},
}
#: Rough cost in seconds of one job on a loaded 2-core machine (for longest-first scheduling only).
COST = {"qbsp-tree": 60, "qbsp-tree-q": 55, "qbsp-forest": 180, "qbsp-prior": 150, "qbsp-dagger": 80, "qbsp-dagger-best": 100, "hoeffding": 15, "amf": 200,
        "cart": 3, "qgap-cart": 3, "viper": 60}
ENV_COST = {"CartPole-v1": 1.0, "MountainCar-v0": 1.1, "LunarLander-v3": 3.5}


def n_seeds(cfg, system, env) -> int:
    plan = cfg["seeds"][system]
    return int(plan.get(env, plan["*"]))


# ------------------------------------------------------------------------------------------- the plan
class Job:
    def __init__(self, jid, spec, deps=(), cost=1.0, finalize=None):
        self.id, self.spec, self.deps, self.cost, self.finalize = jid, spec, list(deps), cost, finalize


def build_plan(cfg, cache: Path, teachers: dict, fig_dir: Path) -> list[Job]:
    jobs: list[Job] = []
    data = lambda env, seed: str(cache / f"data_{env}_s{seed}.npz")
    res = lambda jid: str(cache / "results" / f"{jid}.json")
    base = {"n_train": cfg["n_train"], "n_test": cfg["n_test"], "batch": cfg["batch"],
            "checkpoint": cfg["checkpoint"], "episodes": cfg["episodes"], "episode_seed": cfg["episode_seed"]}
    mem = cfg["memory"]
    curve = cfg["curve"]
    envs = [e for e in cfg["envs"] if e in teachers]
    max_seeds = {e: max(n_seeds(cfg, s, e) for s in FULL_SEEDS) for e in envs}
    for env in envs:
        tp = teachers[env]
        seeds_needed = max(max_seeds[env], curve["runs"] if env == curve["env"] else 0)
        for seed in range(seeds_needed):
            n = cfg["n_train"] + cfg["n_test"]
            if env == mem["env"] and seed == 0:
                n = max(n, mem["n"])
            jobs.append(Job(f"data_{env}_s{seed}", {"kind": "data", "env": env, "seed": seed, "n": n,
                                                    "data": data(env, seed), "teacher_path": tp,
                                                    "result": res(f"data_{env}_s{seed}")},
                            cost=20 * ENV_COST[env]))
        jobs.append(Job(f"teacher_{env}", {"kind": "teacher", "env": env, "episodes": cfg["episodes"],
                                           "episode_seed": cfg["episode_seed"], "teacher_path": tp,
                                           "result": res(f"teacher_{env}")}, cost=10 * ENV_COST[env]))
        for system in FULL_SEEDS:
            for seed in range(n_seeds(cfg, system, env)):
                jid = f"{system}_{env}_s{seed}"
                spec = {"kind": "distill", "system": system, "env": env, "seed": seed, "data": data(env, seed),
                        "teacher_path": tp, "result": res(jid), **base, "params": {"forest": cfg["forest"]}}
                deps = [f"data_{env}_s{seed}"]
                if system.startswith("qbsp"):
                    spec["save"] = str(cache / f"forest_{jid}.qbsp")
                if system == "qbsp-dagger-best":
                    spec["params"].update(cfg["dagger_best"])
                if system == "amf" and cfg["amf_train"]:
                    spec["train_limit"] = cfg["amf_train"]
                fin = None
                if system in ("cart", "qgap-cart", "viper"):
                    deps.append(f"qbsp-tree_{env}_s{seed}")
                    if system == "viper":
                        spec["params"].update(cfg["viper"])
                    fin = _match_leaves(f"qbsp-tree_{env}_s{seed}")
                jobs.append(Job(jid, spec, deps, COST[system] * ENV_COST[env], fin))
    # Fig. 5: RMSE over 100 iterations, 80:20 split of each iteration's batch
    if curve["env"] in envs:
        env = curve["env"]
        for system in curve["systems"]:
            for seed in range(curve["runs"]):
                jid = f"curve_{system}_s{seed}"
                jobs.append(Job(jid, {"kind": "curve", "system": system, "env": env, "seed": seed,
                                      "data": data(env, seed), "iterations": curve["iterations"],
                                      "per_iteration": curve["per_iteration"], "test_start": cfg["n_train"],
                                      "n_test": cfg["n_test"], "params": {"forest": cfg["forest"]},
                                      "result": res(jid)},
                                [f"data_{env}_s{seed}"], cost=(100 if system.startswith("qbsp") else 10)))
    # memory against stream length, under tracemalloc, one fresh process per system
    if mem["env"] in envs:
        for system in mem["systems"]:
            cps = mem["amf_checkpoints"] if system == "amf" else mem["checkpoints"]
            jid = f"memory_{system}"
            jobs.append(Job(jid, {"kind": "memory", "system": system, "env": mem["env"], "seed": 0,
                                  "data": data(mem["env"], 0), "batch": cfg["batch"], "checkpoints": cps,
                                  "max_leaf_nodes": 32, "result": res(jid)},
                            [f"data_{mem['env']}_s0"], cost={"qbsp-tree": 150, "amf": 150}.get(system, 20)))
    # the lead's core speed benchmark (its own stream from the bundled teacher)
    for env in cfg["speed"]["envs"]:
        if env in envs:
            jid = f"speed_{env}"
            jobs.append(Job(jid, {"kind": "speed", "env": env, "n_stream": cfg["speed"]["n_stream"],
                                  "batch": cfg["speed"]["batch"], "quick": cfg["mode"] == "quick",
                                  "result": res(jid)}, cost=100 * ENV_COST[env]))
    # analyses of saved forests
    if "CartPole-v1" in envs:
        for system in ("qbsp-tree", "qbsp-dagger"):
            src = f"{system}_CartPole-v1_s0"
            forest = str(cache / f"forest_{src}.qbsp")
            jobs.append(Job(f"verify_{system}", {"kind": "verify", "forest": forest, **cfg["verify"],
                                                 "result": res(f"verify_{system}")}, [src], cost=60))
            jobs.append(Job(f"partition_{system}", {
                "kind": "partition", "forest": forest, "dims": [2, 3],
                "png": str(fig_dir / f"partition_cartpole_{system}.png"),
                "feature_names": FEATURES["CartPole-v1"], "action_names": ACTIONS["CartPole-v1"],
                "title": f"CartPole-v1, {system} (seed 0): slice at x = v = 0",
                "result": res(f"partition_{system}")}, [src], cost=5))
    for env in ("CartPole-v1", "MountainCar-v0"):
        if env in envs:
            src = f"qbsp-tree_{env}_s0"
            jobs.append(Job(f"importance_{env}", {
                "kind": "importance", "env": env, "forest": str(cache / f"forest_{src}.qbsp"),
                "data": data(env, 0), "n": cfg["importance_n"], "seed": 0, "teacher_path": teachers[env],
                "result": res(f"importance_{env}")}, [src], cost=30))
    return jobs


def _match_leaves(src_id):
    def finalize(spec, results):
        src = results.get(src_id)
        if not src or not src.get("ok"):
            raise RuntimeError(f"{src_id} failed: its leaf count is needed")
        spec["params"]["max_leaf_nodes"] = max(2, int(round(src["leaves"]["mean_per_action"])))
    return finalize


# --------------------------------------------------------------------------------------- the scheduler
def run_jobs(jobs: list[Job], workers: int, resume: bool, log) -> dict:
    """Run jobs respecting dependencies, longest first; returns {job id: result}."""
    from benchmarks.fidelity import run_job

    results: dict = {}
    pending = {j.id: j for j in jobs}
    for j in jobs:
        path = j.spec.get("result")
        if resume and path and os.path.exists(path):
            with open(path) as fh:
                r = json.load(fh)
            if r.get("ok"):
                r["resumed"] = True
                results[j.id] = r
                del pending[j.id]
    if results:
        log(f"resumed {len(results)} finished jobs from the cache")
    n_total = len(jobs)
    t_start = time.perf_counter()
    # critical-path priority: a job's own cost plus its most expensive chain of dependents, so that the
    # data jobs that unlock everything start first and long chains are not left for the end
    children: dict = {j.id: [] for j in jobs}
    for j in jobs:
        for d in j.deps:
            children.setdefault(d, []).append(j.id)
    by_id = {j.id: j for j in jobs}
    rank: dict = {}

    def bottom(jid):
        if jid not in rank:
            rank[jid] = by_id[jid].cost + max((bottom(c) for c in children.get(jid, [])), default=0.0)
        return rank[jid]

    for j in jobs:
        bottom(j.id)

    def ready():
        out = []
        for j in list(pending.values()):
            if any(d in pending or d in running_ids for d in j.deps):
                continue
            failed = [d for d in j.deps if d in results and not results[d].get("ok")]
            if failed:
                results[j.id] = {"ok": False, "error": f"skipped: dependency {failed[0]} failed", "spec": j.spec}
                del pending[j.id]
                continue
            out.append(j)
        return sorted(out, key=lambda j: -rank[j.id])

    def prepare(j):
        if j.finalize is not None:
            j.finalize(j.spec, results)

    def done(j, r):
        results[j.id] = r
        state = "ok" if r.get("ok") else "FAILED: " + r.get("error", "?")
        log(f"[{len(results):>3}/{n_total}] {j.id:<40} {r.get('job_seconds', 0):7.1f} s  {state}  "
            f"(elapsed {time.perf_counter() - t_start:6.0f} s)")

    running_ids: set = set()
    if workers <= 0:
        while pending:
            batch = ready()
            if not batch:
                break
            j = batch[0]
            del pending[j.id]
            try:
                prepare(j)
                r = run_job(j.spec, pin_threads=False)  # this process: its thread settings stay
            except Exception as exc:
                r = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "spec": j.spec}
            done(j, r)
        return results

    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, max_tasks_per_child=1) as pool:
        futures = {}
        while pending or futures:
            for j in ready():
                if len(futures) >= workers:
                    break
                del pending[j.id]
                try:
                    prepare(j)
                except Exception as exc:
                    done(j, {"ok": False, "error": f"{type(exc).__name__}: {exc}", "spec": j.spec})
                    continue
                futures[pool.submit(run_job, j.spec)] = j
                running_ids.add(j.id)
            if not futures:
                if pending:  # nothing runnable: unmet dependencies outside the plan
                    for jid in list(pending):
                        results[jid] = {"ok": False, "error": "unmet dependency", "spec": pending.pop(jid).spec}
                break
            finished, _ = cf.wait(futures, return_when=cf.FIRST_COMPLETED)
            for fut in finished:
                j = futures.pop(fut)
                running_ids.discard(j.id)
                try:
                    r = fut.result()
                except Exception as exc:  # the worker died (e.g. out of memory)
                    r = {"ok": False, "error": f"worker died: {type(exc).__name__}: {exc}", "spec": j.spec}
                done(j, r)
    return results
