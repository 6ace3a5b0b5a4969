"""Smoke test of benchmarks/stream_fidelity.py (its figures are measured by running it, not here)."""
import json

import pytest

from benchmarks import stream_fidelity

SMALL = ["--env", "CartPole-v1", "--seeds", "2", "--train", "600", "--test", "300", "--batch", "300",
         "--forest", json.dumps({"max_leaves": 8, "n_stages": 3})]


def test_stream_fidelity_matches_cart_leaves_and_is_reproducible(tmp_path):
    a = stream_fidelity.main(SMALL + ["--json", str(tmp_path / "f.json")])
    (row,) = a["rows"]
    assert row["seed"] == 2 and 1 <= row["leaves_per_action"] <= 8
    assert row["rmse"] > 0 and row["cart_rmse"] > 0 and 0 <= row["agreement"] <= 1
    assert a["summary"]["ratio_of_means"] == pytest.approx(row["rmse"] / row["cart_rmse"])
    assert json.loads((tmp_path / "f.json").read_text())["rows"][0]["rmse"] == row["rmse"]
    b = stream_fidelity.main(SMALL)  # the stream and the forest depend on the seed only
    assert b["rows"][0]["rmse"] == row["rmse"] and b["rows"][0]["cart_rmse"] == row["cart_rmse"]


def test_stream_fidelity_refuses_bad_arguments():
    with pytest.raises(SystemExit):
        stream_fidelity.parse_args(["--forest", "[1]"])
    with pytest.raises(SystemExit):
        stream_fidelity.parse_args(["--batch", "0"])
