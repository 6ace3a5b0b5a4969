"""Smoke test: the prediction benchmark runs on a small saved forest and checks its kernels against the old one."""
import numpy as np

from benchmarks import predict_speed
from qbsp_rl import QBSPForest


def test_predict_speed_runs_on_a_small_forest(tmp_path, capsys):
    rng = np.random.default_rng(0)
    S = rng.uniform(-1, 1, size=(600, 4))
    Q = np.stack([S[:, 0] + S[:, 1] * S[:, 2], -S[:, 0] + 0.5 * S[:, 3]], axis=1)
    forest = QBSPForest(2, max_leaves=8, n_particles=2, n_stages=2, window=600, seed=0)
    forest.partial_fit(S, Q)
    path = tmp_path / "f.qbsp"
    forest.save(path)
    states = tmp_path / "s.npz"
    np.savez(states, S=S, Q=Q)
    predict_speed.main(["--forest", str(path), "--states", str(states), "--n", "5000", "--repeat", "1",
                        "--n-act", "2000"])
    text = capsys.readouterr().out
    assert "bit-vector kernel yes" in text  # trees of <= 64 leaves take the bit-vector kernel
    for row in ("batch predict, 1 core", "batch act, 1 core", "act kernel call alone", "QBSPForest.act(x)"):
        assert row in text
