"""Smoke test of benchmarks/play.py (its figures are measured by running it, not here)."""
import json

from benchmarks import play

SMALL = ["--env", "CartPole-v1", "--seeds", "3", "--episodes", "2", "--floor", "100",
         "--forest", json.dumps({"max_leaves": 8, "n_stages": 3}),
         "--distill", json.dumps({"n_transitions": 600, "batch_size": 300, "eval_every": None})]


def test_play_reports_both_seed_sets_and_is_reproducible(tmp_path):
    a = play.main(SMALL + ["--json", str(tmp_path / "p.json")])
    (row,) = a["rows"]
    assert row["seed"] == 3 and row["distill_kwargs"]["n_transitions"] == 600
    assert max(row["leaves_per_action"]) <= 8
    assert a["summary"]["n_at_floor"] in (0, 1)
    assert json.loads((tmp_path / "p.json").read_text())["rows"][0]["first_set"] == row["first_set"]
    b = play.main(SMALL)  # rewards depend on the seeds only
    assert b["rows"][0]["first_set"] == row["first_set"] and b["rows"][0]["final_seeds"] == row["final_seeds"]


def test_play_refuses_a_non_object_json():
    import pytest

    with pytest.raises(SystemExit):
        play.parse_args(["--forest", "[1, 2]"])
