"""Smoke tests of the cost benchmarks (their figures are measured by running them, not here)."""
import numpy as np

from benchmarks import flat_cost, scaling


def test_scaling_runs_and_fits_exponents(tmp_path):
    out = scaling.main(["--windows", "600", "1200", "--dims", "3", "4", "--json", str(tmp_path / "s.json")])
    assert [r["window"] for r in out["window_sweep"]] == [600, 1200]
    assert all(r["seconds"] > 0 for r in out["window_sweep"] + out["feature_sweep"])
    assert np.isfinite(out["exponent_window"]) and np.isfinite(out["exponent_d"])
    assert (tmp_path / "s.json").exists()


def test_flat_cost_runs_on_a_cos_sin_environment():
    out = flat_cost.main(["--env", "Acrobot-v1", "--batches", "2", "--window", "1500"])
    assert len(out["rows"]) == 2
    assert out["rows"][-1]["peak_rss_mb"] > 0
    assert out["source"].startswith("Acrobot-v1")


def test_the_wide_sweep_point_reports_cost_memory_leaves_and_fidelity():
    r = scaling.wide_point(13, window=600, repeats=1, forest_params={"max_leaves": 6, "n_jobs": 1})
    assert r["split_rate"] == "thinned" and r["d"] == 13  # 13 raw features (+ derived): past the auto threshold
    assert r["seconds"] > 0 and r["peak_rss_mb"] > 0
    assert 1 <= r["leaves_per_action"] <= 6
    assert np.isfinite(r["rmse"]) and np.isfinite(r["rmse_cart"]) and r["rmse_cart"] > 0
    X, Q = scaling._wide_data(50, 128)
    assert X.shape == (50, 128) and Q.shape == (50, 3)
