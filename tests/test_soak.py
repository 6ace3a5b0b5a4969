"""Smoke test of the soak benchmark (its figures come from running it: docs/scale.md)."""
import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("matplotlib")

from benchmarks import soak  # noqa: E402


def test_soak_records_checkpoints_summarises_and_plots(tmp_path):
    out = tmp_path / "soak.json"
    record = soak.main(["--transitions", "2400", "--batch", "300", "--every", "2", "--holdout", "200",
                        "--window", "600", "--max-leaves", "4", "--n-particles", "2", "--n-stages", "2",
                        "--n-envs", "4", "--json", str(out), "--quiet"])
    cps = record["checkpoints"]
    assert [c["n"] for c in cps] == [600, 1200, 1800, 2400]
    assert all(len(c["fit_wall"]) == len(c["fit_cpu"]) == 2 for c in cps)
    assert all(c["rss"] > 0 and c["traced"] > 0 and 0 <= c["holdout_agreement"] <= 1 for c in cps)
    s = record["summary"]
    assert s["n_batches"] == 8 and s["window_full_after_batches"] == 2 and np.isfinite(s["cpu_slope_per_100k"])
    assert json.loads(out.read_text())["summary"] == s  # written (atomically) at every checkpoint
    fig = tmp_path / "soak.png"
    soak.main(["--plot", str(out), "--out", str(fig)])
    assert fig.stat().st_size > 10_000


def test_soak_rejects_bad_arguments():
    with pytest.raises(SystemExit):
        soak.main(["--transitions", "0"])
