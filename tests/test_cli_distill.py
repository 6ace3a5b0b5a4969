"""The distill / evaluate / demo sub-commands, run in-process through qbsp_rl.cli.main."""
import json
import re

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
from stable_baselines3 import DQN  # noqa: E402

from qbsp_rl import zoo  # noqa: E402
from qbsp_rl.cli import main  # noqa: E402
from qbsp_rl.model.forest import QBSPForest  # noqa: E402
from qbsp_rl import evaluate  # noqa: E402

TINY = ["--max-leaves", "8", "--n-particles", "4", "--n-stages", "3", "--window", "600"]


@pytest.fixture(scope="module")
def teacher_zip(tmp_path_factory):
    model = DQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu", policy_kwargs={"net_arch": [16]})
    path = tmp_path_factory.mktemp("teacher") / "dqn.zip"
    model.save(path)
    return str(path)


@pytest.mark.parametrize("command", ["distill", "evaluate", "demo"])
def test_help(command, capsys):
    with pytest.raises(SystemExit) as exc:
        main([command, "--help"])
    assert exc.value.code == 0
    assert "usage: qbsp-rl " + command in capsys.readouterr().out


def test_distill_then_evaluate(teacher_zip, tmp_path, capsys):
    out = tmp_path / "f.qbsp"
    report = tmp_path / "r.json"
    rc = main(["distill", "CartPole-v1", "--teacher", teacher_zip, "--mode", "teacher", "--out", str(out),
               "--n-transitions", "600", "--batch-size", "300", "--episodes", "3", "--holdout", "200",
               "--json", str(report), "--logdir", str(tmp_path / "tb"), "--no-progress", *TINY])
    assert rc == 0
    text = capsys.readouterr().out
    assert "teacher (DQN)" in text and "forest (Q-BSP)" in text and f"forest saved to {out}" in text
    forest = QBSPForest.load(out)
    assert forest.n_batches_ == 2 and forest.get_params()["max_leaves"] == 8
    res = json.loads(report.read_text())
    assert res["mode"] == "teacher" and 0.0 <= res["agreement"] <= 1.0 and res["mae"] >= 0
    assert res["forest_reward"][0] == pytest.approx(evaluate(forest, "CartPole-v1", n_episodes=3, seed=100_000)[0])
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))

    rc = main(["evaluate", str(out), "CartPole-v1", "--episodes", "4", "--seed", "7", "--json", str(report)])
    assert rc == 0
    want = evaluate(forest, "CartPole-v1", n_episodes=4, seed=100_007)  # the final protocol of a run seeded 7
    assert re.search(rf"forest \(Q-BSP\)\s+{want[0]:.1f} ± {want[1]:.1f}", capsys.readouterr().out)
    assert json.loads(report.read_text())["forest_reward"] == list(want)

    rc = main(["evaluate", str(out), "CartPole-v1", "--episodes", "2", "--teacher", teacher_zip, "--holdout", "100"])
    assert rc == 0 and "teacher (DQN)" in capsys.readouterr().out


def test_teacher_checkpoint_from_the_zoo_format(tmp_path, capsys):
    model = DQN("MlpPolicy", "CartPole-v1", seed=1, device="cpu", policy_kwargs={"net_arch": [16]})
    zoo.save_teacher(model, tmp_path / "ckpt", env_id="CartPole-v1")
    rc = main(["distill", "CartPole-v1", "--teacher", str(tmp_path / "ckpt"), "--out", str(tmp_path / "f.qbsp"),
               "--n-transitions", "300", "--batch-size", "300", "--episodes", "0", "--holdout", "0",
               "--no-progress", *TINY])
    assert rc == 0
    assert "forest (Q-BSP)" in capsys.readouterr().out


def test_errors_are_reported_not_raised(teacher_zip, tmp_path, capsys):
    assert main(["evaluate", str(tmp_path / "missing.qbsp"), "CartPole-v1"]) == 2
    assert "not a file" in capsys.readouterr().err
    assert main(["distill", "CartPole-v1", "--teacher", str(tmp_path / "nope.zip"), "--no-progress"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["distill", "CartPole-v1", "--teacher", teacher_zip, "--batch-size", "0", "--no-progress"]) == 2
    assert "'batch_size' parameter of distill" in capsys.readouterr().err
    assert main(["distill", "CartPole-v1", "--teacher", teacher_zip, "--eval-every", "0", "--select-best",
                 "--no-progress"]) == 2
    assert "select_best=True needs eval_every" in capsys.readouterr().err


def test_demo_small(teacher_zip, tmp_path, capsys):
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    out = tmp_path / "demo"
    rc = main(["demo", "--teacher", teacher_zip, "--out", str(out), "--n-transitions", "600", "--batch-size", "300",
               "--eval-every", "300", "--eval-episodes", "2", "--episodes", "3", "--holdout", "200",
               "--no-progress", *TINY])
    assert rc == 0
    text = capsys.readouterr().out
    assert "tree 0" not in text  # the rules go to the file; the screen gets a summary
    assert text.rstrip().splitlines()[-1].startswith("forest (Q-BSP)")  # the results table comes last
    forest = QBSPForest.load(out / "forest.qbsp")
    rules = (out / "rules.txt").read_text()
    assert sum("(n=" in line for line in rules.splitlines()) == forest.n_leaves_total  # one line per leaf
    has_cuts = forest.n_leaves_total > len(forest.flat().tree_kind)
    # named features appear exactly when some tree has a cut
    assert bool(re.search(r"Cart Position|Cart Velocity|Pole Angle|Pole Velocity", rules)) == has_cuts
    assert f"{forest.n_leaves_total} leaves" in text
    res = json.loads((out / "results.json").read_text())
    assert res["leaves_total"] == forest.n_leaves_total
    assert res["select_best"] is True  # on by default when there are evaluations
    acc = ea.EventAccumulator(str(out / "tensorboard"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("distill/reward")] == [300, 600]


def test_demo_with_the_bundled_teacher(tmp_path, capsys):
    rc = main(["demo", "--out", str(tmp_path), "--n-transitions", "600", "--batch-size", "300", "--eval-every", "0",
               "--episodes", "2", "--holdout", "100", "--no-progress", *TINY])
    assert rc == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["teacher_reward"][0] >= 475  # the bundled teacher plays CartPole
    assert np.isfinite(res["rmse"])


def test_demo_re_evaluate_line_reports_the_same_numbers(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--n-transitions", "400", "--batch-size", "200", "--eval-every", "0",
                 "--episodes", "3", "--holdout", "150", "--seed", "5", "--no-progress", *TINY]) == 0
    text = capsys.readouterr().out
    line = next(ln for ln in text.splitlines() if ln.startswith("Re-evaluate:"))
    argv = line.split("qbsp-rl ", 1)[1].split()
    demo = json.loads((out / "results.json").read_text())
    assert main(argv + ["--json", str(tmp_path / "again.json")]) == 0
    again = json.loads((tmp_path / "again.json").read_text())
    for key in ("teacher_reward", "forest_reward", "mae", "rmse", "agreement", "eval_seed", "holdout_seed"):
        assert again[key] == demo[key], key


def test_cli_and_library_give_the_same_forest(tmp_path):
    import qbsp_rl

    out = tmp_path / "cli.qbsp"
    small = ["--n-transitions", "400", "--batch-size", "200", "--eval-every", "200", "--eval-episodes", "2",
             "--eval-holdout", "50"]
    assert main(["distill", "CartPole-v1", "--seed", "3", "--out", str(out), "--episodes", "0", "--holdout", "0",
                 "--no-progress", *small, *TINY]) == 0
    lib = qbsp_rl.distill(zoo.load_teacher("CartPole-v1"), "CartPole-v1", seed=3, n_transitions=400,
                          batch_size=200, eval_every=200, eval_episodes=2, holdout=50, progress=False,
                          forest_params=dict(max_leaves=8, n_particles=4, n_stages=3, window=600))
    cli = QBSPForest.load(out)
    assert cli.get_params() == lib.get_params()
    X = np.random.default_rng(0).normal(size=(300, 4)) * [1, 1, 0.1, 0.5]
    np.testing.assert_array_equal(cli.predict(X), lib.predict(X))
    assert cli.n_batches_ == lib.n_batches_


@pytest.mark.parametrize("command", ["demo", "train-teacher", "distill", "evaluate", "importance"])
def test_help_shows_each_default_once_and_never_none(command, capsys):
    with pytest.raises(SystemExit):
        main([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())  # argparse wraps lines
    assert "(default: None)" not in text
    assert not re.search(r"\(default: [^)]*\)\s*\(default:", text)


def test_user_mistakes_exit_2_with_one_line_and_bugs_keep_their_traceback(monkeypatch, capsys):
    assert main(["train-teacher", "CartPole-v1", "--steps", "0", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'steps' parameter of train_teacher must be an int >= 1. Got 0" in err
    import qbsp_rl._cli.evaluate as ev

    def broken(path):
        raise ValueError("an internal inconsistency")  # not a user's mistake: no parameter, no file

    monkeypatch.setattr(ev, "load_forest", broken)
    with pytest.raises(ValueError, match="internal inconsistency"):
        main(["evaluate", "whatever.qbsp", "CartPole-v1"])
