"""One benchmark run per call: a distiller trained on cached teacher transitions, then scored.

:func:`run_job` is what :mod:`benchmarks.paper` sends to its worker processes (one fresh process per
job, so ``ru_maxrss`` is the job's own peak). A job is a plain dict (JSON-able); its result is a dict
written to ``spec["result"]``.

Kinds
-----
``data``
    Collect ``n`` consecutive teacher-played transitions (states + full Q-vectors) with
    :func:`qbsp_rl.distill.collect_states` and save them (``X``, ``Q``) to ``spec["data"]``.
``teacher``
    The teacher's reward over the test episodes.
``distill``
    Train ``spec["system"]`` on the first ``n_train`` transitions of the stream (online systems in
    batches of ``batch``), score fidelity (MAE, RMSE as the paper's eqs. (3)-(4), greedy agreement) on
    the next ``n_test``, play ``episodes`` episodes (episode ``k`` reset with ``episode_seed + k``, the
    same for every system), and record leaves, wall time (warm: numba kernels are loaded first), the
    state size at every ``checkpoint`` transitions, and peak RSS over the post-import baseline.
``curve``
    The paper's Fig. 5 protocol: ``iterations`` rounds of ``per_iteration`` fresh teacher transitions,
    each split 80:20 at random; learn the 80 %, record the RMSE on the 20 % (and on the fixed test set).
``memory``
    :func:`benchmarks.memory.stream_memory` under tracemalloc.
``speed``
    :func:`benchmarks.core_speed.bench_env` (the lead's core speed benchmark).
``verify``, ``importance``, ``partition``
    Analyses of a saved forest (qbsp_rl.verify / qbsp_rl.explain.importance / qbsp_rl.explain.export).
"""
from __future__ import annotations

import json
import os
import time
import traceback

import numpy as np

__all__ = ["run_job", "SYSTEMS", "make_system"]

#: name -> (label, online, needs teacher at training time)
SYSTEMS = {
    "qbsp-tree": ("Q-BSP tree (defaults: advantage, 1 tree/action)", True, False),
    "qbsp-tree-q": ('Q-BSP tree, paper reading (target="q", raw-feature cuts)', True, False),
    "qbsp-forest": ("Q-BSP forest (3 trees/action)", True, False),
    "qbsp-prior": ("Q-BSP tree, the paper's prior proposal (R = 20, S = 10, raw-feature cuts)", True, False),
    "qbsp-dagger": ("Q-BSP tree, qbsp-rl DAgger mode", True, True),
    "qbsp-dagger-best": ("Q-BSP tree, DAgger + best-iterate selection", True, True),
    "hoeffding": ("river HoeffdingTreeRegressor, model leaves (FIMT-DD stand-in)", True, False),
    "amf": ("river AMFRegressor (online Mondrian forest)", True, False),
    "cart": ("sklearn CART regressor per action (offline, leaves matched)", False, False),
    "qgap-cart": ("CART classifier, Q-gap weights, no DAgger (offline)", False, False),
    "viper": ("VIPER-style: Q-gap CART classifier + DAgger (ours)", False, True),
}

# the paper's readings cut the raw features only (n_directions=0; the defaults add derived features from six
# features on, docs/algorithm.md §6)
_QBSP_KWARGS = {"qbsp-tree": {}, "qbsp-tree-q": {"target": "q", "n_directions": 0},
                "qbsp-forest": {"trees_per_action": 3},
                "qbsp-prior": {"proposal": "prior", "n_particles": 20, "n_stages": 10, "n_directions": 0},
                "qbsp-dagger": {}, "qbsp-dagger-best": {}}


def _setup_worker():
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass


def _load_teacher(env_id: str, path=None):
    from qbsp_rl import zoo
    from qbsp_rl.online.teachers import as_teacher

    model = zoo.load_checkpoint(path) if path else zoo.load_teacher(env_id)
    return as_teacher(model)


def _load_stream(spec):
    with np.load(spec["data"]) as z:
        X, Q = z["X"], z["Q"]
    n_train, n_test = spec["n_train"], spec["n_test"]
    if len(X) < n_train + n_test:
        raise ValueError(f"{spec['data']} holds {len(X)} transitions; {n_train + n_test} are needed.")
    # a system too slow for the whole stream may train on a prefix ("train_limit"); all test on the same rows
    k = min(n_train, spec.get("train_limit") or n_train)
    return X[:k], Q[:k], X[n_train:n_train + n_test], Q[n_train:n_train + n_test]


def make_system(name: str, n_actions: int, n_features: int, seed: int, params: dict):
    from benchmarks import peers

    if name in _QBSP_KWARGS:
        kw = dict(_QBSP_KWARGS[name])
        kw.update(params.get("forest", {}))
        return peers.QBSPDistiller(n_actions, seed, **kw)
    if name == "hoeffding":
        return peers.RiverPerAction("hoeffding", n_actions, n_features, seed)
    if name == "amf":
        return peers.RiverPerAction("amf", n_actions, n_features, seed)
    if name == "cart":
        return peers.CARTPerAction(n_actions, params["max_leaf_nodes"], seed)
    if name == "qgap-cart":
        return peers.QGapClassifier(params["max_leaf_nodes"], seed)
    raise ValueError(f"unknown system {name!r}")


def _preimport(name: str):
    """Import (and for Q-BSP, load the numba kernels of) a system's library before timing or tracing it."""
    if name.startswith("qbsp"):
        _warm_numba()
    elif name in ("hoeffding", "amf"):
        import river.forest  # noqa: F401
        import river.tree  # noqa: F401
    else:
        import sklearn.tree  # noqa: F401


def _warm_numba():
    """Load the cached numba kernels before any timing (a fresh process pays this once)."""
    from qbsp_rl import QBSPForest

    rng = np.random.default_rng(0)
    X = rng.uniform(size=(200, 2))
    f = QBSPForest(2, n_particles=2, n_stages=2, window=200, max_leaves=4, seed=0)
    f.partial_fit(X, np.stack([X[:, 0], X[:, 1]], 1))
    f.predict(X)
    f.act(X[0])


# ---------------------------------------------------------------------------------------------- kinds
def _job_data(spec):
    from qbsp_rl import collect_states

    teacher = _load_teacher(spec["env"], spec.get("teacher_path"))
    t0 = time.perf_counter()
    X, Q = collect_states(teacher, spec["env"], spec["n"], seed=spec["seed"])
    tmp = spec["data"] + ".tmp.npz"
    np.savez(tmp, X=X, Q=Q)
    os.replace(tmp, spec["data"])
    return {"n": int(len(X)), "seconds": time.perf_counter() - t0}


def _job_teacher(spec):
    from qbsp_rl import evaluate

    teacher = _load_teacher(spec["env"], spec.get("teacher_path"))
    rewards, lengths = evaluate(teacher, spec["env"], n_episodes=spec["episodes"], seed=spec["episode_seed"],
                                return_episode_rewards=True)
    return {"episode_rewards": rewards, "reward_mean": float(np.mean(rewards)), "reward_std": float(np.std(rewards))}


def _job_distill(spec):
    from benchmarks import peers
    from benchmarks.memory import peak_rss_bytes, state_bytes
    from qbsp_rl import evaluate, fidelity

    name, env_id, seed = spec["system"], spec["env"], spec["seed"]
    params = spec.get("params", {})
    Xtr, Qtr, Xte, Qte = _load_stream(spec)
    n_actions, n_features = Qtr.shape[1], Xtr.shape[1]
    needs_teacher = SYSTEMS[name][2]
    teacher = _load_teacher(env_id, spec.get("teacher_path")) if needs_teacher else None
    _preimport(name)
    import gymnasium as gym  # imported before the baseline so that it is not charged to the learner

    gym.make(env_id).close()
    rss0 = peak_rss_bytes()
    checkpoints = []
    extra = {}
    t_cpu, t0 = time.process_time(), time.perf_counter()
    measured = 0.0  # seconds spent measuring state sizes, taken out of the wall time
    if name in ("qbsp-dagger", "qbsp-dagger-best"):
        from qbsp_rl import distill

        system = make_system(name, n_actions, n_features, seed, params)
        every = spec["checkpoint"]

        def cb(info):
            nonlocal measured
            if info["transitions"] % every == 0:
                tm = time.perf_counter()
                checkpoints.append({"n": info["transitions"], "state_bytes": state_bytes(system.state()),
                                    "rss_peak_bytes": peak_rss_bytes()})
                measured += time.perf_counter() - tm
            return True

        select = {"eval_every": None}  # the last iterate (distill selects the best by default)
        if name == "qbsp-dagger-best":
            # VIPER's selection budget: an evaluation every 3,000 transitions, 10 episodes each, best kept
            select = {"eval_every": params.get("eval_every", 3000), "eval_episodes": params.get("eval_episodes", 10),
                      "select_best": True, "holdout": 0}
        system.model = distill(teacher, env_id, system.model, n_transitions=spec["n_train"],
                               batch_size=spec["batch"], mode="dagger", seed=seed, progress=False, callback=cb,
                               **select)
    elif name == "viper":
        def on_it(i, clf, X_all, Q_all):
            nonlocal measured
            tm = time.perf_counter()
            checkpoints.append({"n": int(len(X_all)), "state_bytes": state_bytes({"data": (X_all, Q_all),
                                                                                 "clf": clf.state()}),
                                "rss_peak_bytes": peak_rss_bytes()})
            measured += time.perf_counter() - tm

        n0 = params["initial_states"]
        system, info = peers.viper(teacher, env_id, Xtr[:n0], Qtr[:n0], max_leaf_nodes=params["max_leaf_nodes"],
                                   n_iterations=params["iterations"], states_per_iteration=params["states_per_iteration"],
                                   eval_episodes=params["eval_episodes"], seed=seed, on_iteration=on_it)
        extra["viper"] = info
    else:
        system = make_system(name, n_actions, n_features, seed, params)
        if system.online:
            batch, every = spec["batch"], spec["checkpoint"]
            for i in range(0, len(Xtr), batch):
                system.partial_fit(Xtr[i:i + batch], Qtr[i:i + batch])
                n = min(i + batch, len(Xtr))
                if n % every == 0 or n == len(Xtr):
                    tm = time.perf_counter()
                    checkpoints.append({"n": n, "state_bytes": state_bytes(system.state()),
                                        "rss_peak_bytes": peak_rss_bytes()})
                    measured += time.perf_counter() - tm
        else:
            system.fit(Xtr, Qtr)
            checkpoints.append({"n": len(Xtr), "state_bytes": state_bytes(system.state()),
                                "rss_peak_bytes": peak_rss_bytes()})
    wall = time.perf_counter() - t0 - measured
    cpu = time.process_time() - t_cpu
    rss1 = peak_rss_bytes()
    final_state = state_bytes(system.state())

    # ---- scoring (not part of the distiller's cost)
    P = system.predict(Xte)
    if P is None:
        agree = float(np.mean(system.act(Xte) == np.argmax(Qte, axis=1)))
        fid = {"mae": None, "rmse": None, "agreement": agree}
    else:
        fid = fidelity(Qte, P)
    actor = system.model.flat() if name.startswith("qbsp") else system
    t_eval = time.perf_counter()
    rewards, lengths = evaluate(actor, env_id, n_episodes=spec["episodes"], seed=spec["episode_seed"],
                                return_episode_rewards=True)
    out = {
        **fid, "leaves": system.leaves(), "wall_s": wall, "cpu_s": cpu,
        "rss_baseline_bytes": rss0, "rss_peak_bytes": rss1, "rss_growth_bytes": rss1 - rss0,
        "state_bytes": final_state, "checkpoints": checkpoints,
        "episode_rewards": rewards, "reward_mean": float(np.mean(rewards)), "reward_std": float(np.std(rewards)),
        "eval_s": time.perf_counter() - t_eval, **extra,
    }
    if name.startswith("qbsp") and spec.get("save"):
        system.model.save(spec["save"])
        out["saved"] = spec["save"]
        out["budget"] = float(system.model.budget_)
    return out


def _job_curve(spec):
    from qbsp_rl.online.metrics import rmse

    with np.load(spec["data"]) as z:
        X, Q = z["X"], z["Q"]
    it, per = spec["iterations"], spec["per_iteration"]
    Xte, Qte = X[spec["test_start"]:spec["test_start"] + spec["n_test"]], Q[spec["test_start"]:spec["test_start"] + spec["n_test"]]
    if it * per > spec["test_start"]:
        raise ValueError("the curve's stream would overlap its test set")
    _preimport(spec["system"])
    system = make_system(spec["system"], Q.shape[1], X.shape[1], spec["seed"], spec.get("params", {}))
    rng = np.random.default_rng(spec["seed"] + 77)
    split_rmse, test_rmse, seconds = [], [], []
    for i in range(it):
        Xi, Qi = X[i * per:(i + 1) * per], Q[i * per:(i + 1) * per]
        perm = rng.permutation(per)
        k = int(round(0.8 * per))
        tr, te = perm[:k], perm[k:]
        t = time.perf_counter()
        system.partial_fit(Xi[tr], Qi[tr])
        seconds.append(time.perf_counter() - t)
        split_rmse.append(rmse(Qi[te], system.predict(Xi[te])))
        test_rmse.append(rmse(Qte, system.predict(Xte)))
    return {"split_rmse": split_rmse, "test_rmse": test_rmse, "fit_seconds": seconds}


def _job_memory(spec):
    from benchmarks.memory import stream_memory

    with np.load(spec["data"]) as z:
        X, Q = z["X"], z["Q"]
    _preimport(spec["system"])
    rows = stream_memory(spec["system"], X, Q, batch=spec["batch"], checkpoints=spec["checkpoints"],
                         max_leaf_nodes=spec.get("max_leaf_nodes", 32), seed=spec["seed"], trace=True)
    return {"rows": rows}


def _job_speed(spec):
    from benchmarks import core_speed

    return core_speed.bench_env(spec["env"], spec["n_stream"], spec["batch"], spec["quick"])


def _job_verify(spec):
    from qbsp_rl import QBSPForest
    from qbsp_rl.verify import verify_cartpole

    forest = QBSPForest.load(spec["forest"])
    res = verify_cartpole(forest, horizon=spec["horizon"], max_angle_deg=spec["max_angle_deg"],
                          timeout=spec.get("timeout"))
    return {"status": res.status, "verified": bool(res.verified), "seconds": res.seconds,
            "solver_seconds": res.solver_seconds, "horizon": res.horizon, "margin": res.margin, "text": str(res),
            "violation_step": res.violation_step,
            "counterexample_s0": None if res.counterexample is None else res.counterexample[0].tolist()}


def _job_importance(spec):
    """The paper's Tables IV-V through :func:`qbsp_rl.explain.importance.feature_influence`: the forest's impurity (GI)
    and permutation (MDA: drop in greedy-action agreement with the teacher) importances and the teacher's
    Integrated Gradients (captum, the library's default mean-state baseline), each relative (sums to 1)."""
    import torch

    from qbsp_rl import QBSPForest
    from qbsp_rl.explain.importance import feature_influence

    forest = QBSPForest.load(spec["forest"])
    teacher = _load_teacher(spec["env"], spec.get("teacher_path"))
    with np.load(spec["data"]) as z:
        X = z["X"][:spec["n"]]
    res = feature_influence(forest, teacher, X, seed=spec["seed"])
    return {
        "source": "qbsp_rl.explain.importance.feature_influence",
        "gi": res.gi.tolist(), "mda": res.mda.tolist(), "mda_q": res.mda_q.tolist(), "ig": res.ig.tolist(),
        "spearman_vs_ig": {k: (None if not np.isfinite(v) else float(v)) for k, v in res.spearman.items()},
        "n_states": int(res.n_states), "torch": torch.__version__,
    }


def _job_partition(spec):
    import matplotlib

    matplotlib.use("Agg")
    from qbsp_rl import QBSPForest
    from qbsp_rl.explain.export import plot_partition

    forest = QBSPForest.load(spec["forest"])
    fixed = np.zeros(forest.n_features_in_)
    fig = plot_partition(forest, dims=tuple(spec["dims"]), fixed=fixed, feature_names=spec.get("feature_names"),
                         action_names=spec.get("action_names"), title=spec.get("title"), path=spec["png"],
                         resolution=spec.get("resolution", 300))
    import matplotlib.pyplot as plt

    plt.close(fig)
    return {"png": spec["png"]}


_KINDS = {"data": _job_data, "teacher": _job_teacher, "distill": _job_distill, "curve": _job_curve,
          "memory": _job_memory, "speed": _job_speed, "verify": _job_verify, "importance": _job_importance,
          "partition": _job_partition}


def run_job(spec: dict, *, pin_threads: bool = True) -> dict:
    """Run one job in this process; returns (and writes to ``spec["result"]``) its result dict.

    Errors are caught and reported in the result (``{"error": ...}``) so that one failed run does not
    stop a benchmark of many. ``pin_threads`` (a worker process of its own) sets one thread per library
    first; a job run inside another program leaves that program's environment alone (numba reads
    ``NUMBA_NUM_THREADS`` again at every compilation and refuses a value other than the one its threads
    were launched with).
    """
    if pin_threads:
        _setup_worker()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        res = {"ok": True, **_KINDS[spec["kind"]](spec)}
    except Exception as exc:  # a benchmark of many runs reports failures instead of stopping
        res = {"ok": False, "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}
    res["job_seconds"] = time.perf_counter() - t0
    res["job_cpu_seconds"] = time.process_time() - c0
    res["loadavg_1min"] = os.getloadavg()[0]  # how contended the machine was when the job ended
    res["spec"] = spec
    if spec.get("result"):
        tmp = spec["result"] + ".tmp"
        with open(tmp, "w") as fh:
            json.dump(res, fh, default=_json_default)
        os.replace(tmp, spec["result"])
    return res


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")
