"""Smoke test of the paper benchmark (``python -m benchmarks.paper --quick``) and its building blocks.

The quick run is real (bundled CartPole teacher, every system, tiny sizes); the assertions check that
every table, figure and measurement it promises is there and self-consistent, not any quality level.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

pytest.importorskip("river")
pytest.importorskip("sklearn")
pytest.importorskip("matplotlib")
pytest.importorskip("stable_baselines3")

SYSTEMS = ("qbsp-tree", "qbsp-tree-q", "qbsp-forest", "qbsp-prior", "qbsp-dagger", "qbsp-dagger-best", "hoeffding", "amf", "cart", "qgap-cart", "viper")


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    cache = out / "cache"
    proc = subprocess.run(
        [sys.executable, "-m", "benchmarks.paper", "--quick", "--out", str(out), "--cache", str(cache),
         "--workers", "0"],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
        env={**os.environ, "NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"},
    )
    with open(out / "results.json") as fh:
        doc = json.load(fh)
    return proc, out, doc


def test_quick_run_completes_every_job(quick_run):
    proc, out, doc = quick_run
    failed = {k: r["error"] for k, r in doc["runs"].items() if not r["ok"]}
    assert not failed, failed
    imp = doc["summary"]["importance"]["CartPole-v1"]
    assert imp["source"] == "qbsp_rl.explain.importance.feature_influence"  # Tables IV-V come from the library
    for k in ("gi", "mda", "mda_q", "ig"):
        assert len(imp[k]) == 4 and min(imp[k]) >= 0 and abs(sum(imp[k]) - 1) < 1e-9, k
    assert proc.returncode in (0, 1), proc.stderr[-2000:]


def test_quick_run_tables_cover_every_system(quick_run):
    _, out, doc = quick_run
    S = doc["summary"]["systems"]["CartPole-v1"]
    assert set(S) == set(SYSTEMS)
    for name, s in S.items():
        assert s["n_seeds"] == 1
        assert 0.0 <= s["agreement"][0] <= 1.0
        assert all(0.0 < r <= 500.0 for r in s["episode_rewards_seed0"]), name
        if name in ("qgap-cart", "viper"):
            assert s["mae"] == [None] and s["rmse"] == [None]  # classifiers have no Q-values
        else:
            assert 0.0 <= s["mae"][0] <= s["rmse"][0]  # MAE <= RMSE always
    # CART and the classifiers get the Q-BSP tree's mean leaves per action, and CART reaches it at most
    L = int(round(S["qbsp-tree"]["leaves_per_action"][0]))
    for name in ("cart", "qgap-cart", "viper"):
        assert S[name]["max_leaf_nodes"] == max(2, L)
        assert S[name]["leaves_per_action"][0] <= max(2, L)
    assert doc["summary"]["teacher"]["CartPole-v1"]["reward_mean"] > 400  # the bundled teacher balances
    text = (out / "results.md").read_text()
    for heading in ("Tables I–II", "Table III", "Fig. 5", "Tables IV–V", "Verification", "Cost of each distiller",
                    "Memory against stream length", "Speed", "Closing note"):
        assert heading in text, heading
    assert "not comparable" in text and "LMUT" in text and "14.23" in text  # the published rows, labelled
    assert "python -m benchmarks.paper --quick" in text
    # every template field was filled (a string piece without its f prefix printed "{meta[...]}" verbatim)
    assert not re.search(r"\{[A-Za-z_][^{}]*\}", text), re.search(r"\{[A-Za-z_][^{}]*\}", text)


def test_quick_run_figures_and_measurements(quick_run):
    _, out, doc = quick_run
    for name in ("fig5_rmse_curve.png", "fig6_reward_per_game.png", "memory_vs_stream.png",
                 "partition_cartpole_qbsp-tree.png"):
        data = (out / "figures" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
    summ = doc["summary"]
    cfg = doc["config"]
    for system, c in summ["curve"].items():
        a = np.asarray(c["split_rmse"])
        assert a.shape == (cfg["curve"]["runs"], cfg["curve"]["iterations"]), system
        assert np.all(np.isfinite(a)) and np.all(a >= 0)
    for system, rows in summ["memory"].items():
        assert [r["n"] for r in rows] == cfg["memory"]["checkpoints"], system
        assert all(r["state_bytes"] > 0 and r["traced_peak_bytes"] >= r["traced_bytes"] for r in rows), system
    # offline learners hold their data: twice the stream, more state
    for system in ("cart", "qgap-cart"):
        rows = summ["memory"][system]
        assert rows[1]["state_bytes"] > 1.5 * rows[0]["state_bytes"]
    for system, s in summ["systems"]["CartPole-v1"].items():
        assert s["wall_s"][0] > 0 and s["rss_peak_bytes"][0] >= s["rss_peak_bytes"][0] - s["rss_growth_bytes"][0]
    assert summ["verify"]["qbsp-tree"]["status"] in ("verified", "counterexample", "unknown")
    assert summ["speed"] and summ["speed"][0]["qbsp_act_us"] > 0


def test_state_bytes_counts_buffers_once_and_follows_objects():
    from benchmarks.memory import state_bytes

    a = np.zeros(100_000)
    assert 800_000 <= state_bytes(a) < 801_000
    assert state_bytes([a, a, a[10:]]) < state_bytes(a) + 1_000  # views and repeats share one buffer

    class Holder:
        def __init__(self):
            self.arrays = {"x": np.ones(50_000), "y": [np.ones(25_000)]}

    assert state_bytes(Holder()) > 600_000


def test_scheduler_skips_dependents_of_a_failed_job(tmp_path):
    from benchmarks.paper import Job, run_jobs

    jobs = [Job("bad", {"kind": "no-such-kind", "result": str(tmp_path / "bad.json")}),
            Job("child", {"kind": "data", "result": str(tmp_path / "child.json")}, deps=["bad"])]
    res = run_jobs(jobs, workers=0, resume=False, log=lambda msg: None)
    assert not res["bad"]["ok"] and "KeyError" in res["bad"]["error"]
    assert not res["child"]["ok"] and "dependency bad failed" in res["child"]["error"]
    assert not (tmp_path / "child.json").exists()  # never ran


def test_viper_keeps_the_best_iterate():
    from benchmarks.peers import q_gap, viper
    from qbsp_rl.online.teachers import CallableTeacher

    # a hand-written balancing teacher: push towards the pole's lean
    teacher = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), 2)
    rng = np.random.default_rng(0)
    X0 = rng.uniform(-0.05, 0.05, size=(200, 4))
    best, info = viper(teacher, "CartPole-v1", X0, teacher.q_values(X0), max_leaf_nodes=4, n_iterations=3,
                       states_per_iteration=200, eval_episodes=2, seed=0)
    assert len(info["rewards"]) == 3 and info["n_labelled"] == 600
    assert info["rewards"][info["best_iteration"]] == max(info["rewards"])
    assert info["best_iteration"] == int(np.argmax(info["rewards"]))  # ties keep the earlier iterate
    assert best.leaves()["total"] <= 4
    np.testing.assert_allclose(q_gap([[1.0, 3.0, 2.0]]), [2.0])


