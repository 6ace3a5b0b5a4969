"""Smoke test: the deployment latency benchmark runs on a small saved forest, checks every export against
forest.act before timing it, and prints every row and file size."""
import shutil

import numpy as np
import pytest

from benchmarks import deploy_latency
from qbsp_rl import QBSPForest


def test_deploy_latency_runs_on_a_small_forest(tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    rng = np.random.default_rng(0)
    S = rng.uniform(-1, 1, size=(600, 4))
    Q = np.stack([S[:, 0] + S[:, 1] * S[:, 2], -S[:, 0] + 0.5 * S[:, 3]], axis=1)
    forest = QBSPForest(2, max_leaves=8, n_particles=2, n_stages=2, window=600, seed=0).partial_fit(S, Q)
    path = tmp_path / "f.qbsp"
    forest.save(path)
    np.savez(tmp_path / "s.npz", S=S, Q=Q)
    deploy_latency.main(["--forest", str(path), "--states", str(tmp_path / "s.npz"), "--n-single", "200",
                         "--n-batch", "2000", "--repeat", "1", "--no-dqn"])
    text = capsys.readouterr().out
    rows = ["numba forest.act(x), one state", "onnxruntime, batch", "onnxruntime, one state per run",
            "pure-Python module act(x), one state"]
    if shutil.which("cc"):
        rows += ["C qbsp_act via ctypes, one state", "C qbsp_act looped over a batch in C", "C object"]
    for row in rows:
        assert row in text
    ratio = [line for line in text.splitlines() if line.startswith("| numba forest.act(x), one state")][0]
    assert ratio.rstrip(" |").endswith("1.000")  # the reference row divides by itself
    assert "SB3 DQN" not in text and "load average" in text
