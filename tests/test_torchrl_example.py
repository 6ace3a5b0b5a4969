"""examples/torchrl_dqn_distill.py end to end with tiny budgets."""
import importlib.util
import json
import pathlib

import pytest

pytest.importorskip("torchrl")

EXAMPLE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "torchrl_dqn_distill.py"


def load_example():
    spec = importlib.util.spec_from_file_location("torchrl_dqn_distill", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_example_smoke_run(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from qbsp_rl import QBSPForest

    ex = load_example()
    # categorical actions here; the one-hot default is what the other TorchRL tests mostly use
    argv = ["--smoke", "--categorical", "--log-dir", str(tmp_path), "--seed", "1"]
    args = ex.parse_args(argv)
    assert args.total_frames == ex.SMOKE["total_frames"] and args.max_leaves == ex.SMOKE["max_leaves"]
    summary = ex.run(args)
    out = capsys.readouterr().out
    assert "teacher (DQN)" in out and "forest (online)" in out and "forest (+DAgger)" in out
    assert summary["frames"] == 600 and summary["gradient_steps"] > 0
    # 100 random warm-up frames never reach the forest; 500 labelled rows -> 3 fits, + 1 DAgger fit
    assert summary["skipped_rows"] == 100 and summary["fits"] == 4
    for name in ("online", "dagger"):
        row = summary[f"forest_{name}"]
        assert 0.0 <= row["heldout_agreement"] <= 1.0 and row["heldout_mae"] >= 0.0 and row["return_mean"] >= 1.0
        forest = QBSPForest.load(tmp_path / f"forest_{name}.qbsp")
        assert forest.n_leaves_total == row["leaves_total"]
    assert summary["teacher"]["return_mean"] >= 1.0
    assert json.loads((tmp_path / "summary.json").read_text())["forest_dagger"] == summary["forest_dagger"]
    acc = EventAccumulator(str(tmp_path / "run"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"distill/mae", "distill/agreement", "distill/n_leaves", "dagger/n_leaves", "eval/teacher_return",
            "eval/forest_return", "final/online_return_mean", "final/dagger_return_mean", "dqn/loss"} <= tags
    got = acc.Scalars("final/dagger_heldout_agreement")[0].value
    assert got == pytest.approx(summary["forest_dagger"]["heldout_agreement"])
    # explicit flags win over the --smoke preset
    assert ex.parse_args(["--smoke", "--max-leaves", "12"]).max_leaves == 12
