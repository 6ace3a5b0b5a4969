"""The highway-fast-v0 recipe and teacher: highway-env's own hyper-parameters, checkpoints during training, a run
stopped on a longer schedule, and crash rates in the evaluation (qbsp_rl/zoo/README.md)."""
import json

import numpy as np
import pytest

from qbsp_rl import zoo

HIGHWAY = "highway-fast-v0"


def test_highway_recipe_is_highway_envs_own_example():
    r = zoo.recipe(HIGHWAY)
    assert r["source"]["repository"].endswith("Farama-Foundation/HighwayEnv")
    assert r["source"]["file"] == "scripts/sb3_highway_dqn.py" and len(r["source"]["commit"]) == 40
    h = r["hyperparams"]
    assert (h["learning_rate"], h["buffer_size"], h["learning_starts"], h["batch_size"], h["gamma"],
            h["train_freq"], h["gradient_steps"], h["target_update_interval"]) == (5e-4, 15000, 200, 32, 0.8, 1, 1, 50)
    assert h["policy_kwargs"] == {"net_arch": [256, 256]}
    assert r["zoo_n_timesteps"] == 20_000 and r["steps"] > 20_000  # longer than the published 2e4
    # the rl-zoo recipes keep their own source
    assert zoo.recipe("CartPole-v1")["source"]["repository"].endswith("rl-baselines3-zoo")


def test_bundled_highway_teacher_records_return_and_crash_rate():
    meta = zoo.info(HIGHWAY)
    r = zoo.recipe(HIGHWAY)
    assert meta["training"]["matches_recipe"] is True and meta["steps"] == r["steps"] > r["zoo_n_timesteps"]
    for key in ("hyperparams", "steps", "seed", "source", "policy"):
        assert meta["recipe"][key] == r[key], key
    ev = meta["evaluation"]
    assert ev["n_episodes"] == 100 == len(ev["episode_rewards"]) == len(ev["crashed"])
    assert ev["crash_rate"] == sum(ev["crashed"]) / 100
    assert ev["mean_reward"] == pytest.approx(float(np.mean(ev["episode_rewards"])))
    assert meta["observation_shape"] == [5, 5] and meta["n_actions"] == 5
    assert (zoo._ZOO_DIR / f"{HIGHWAY}.npz").stat().st_size < 1_000_000


def test_bad_training_options_name_what_was_expected(tmp_path):
    pytest.importorskip("highway_env")
    with pytest.raises(ValueError, match=r"checkpoint_every needs out="):
        zoo.train_teacher(HIGHWAY, steps=10, checkpoint_every=5, eval_episodes=0, progress=False)
    with pytest.raises(ValueError, match=r"stop_after must be <= steps \(10\)\. Got 20"):
        zoo.train_teacher(HIGHWAY, steps=10, stop_after=20, eval_episodes=0, progress=False)


@pytest.mark.slow
def test_stopped_run_equals_the_full_runs_checkpoint_and_records_crashes(tmp_path):
    """A run stopped after 40 of 60 steps has exactly the weights a checkpoint of the 60-step run saved at step
    40; its evaluation records one crash flag per episode."""
    pytest.importorskip("highway_env")
    over = {"learning_starts": 10, "buffer_size": 100}
    full_stem = tmp_path / "full"
    zoo.train_teacher(HIGHWAY, steps=60, out=full_stem, checkpoint_every=40, eval_episodes=0, progress=False,
                      overrides=over)
    partial = json.loads((tmp_path / "full-partial.json").read_text())
    assert partial["steps"] == 40 and partial["training"]["completed"] is False
    stopped, meta = zoo._train(HIGHWAY, steps=60, stop_after=40, out=tmp_path / "stopped", eval_episodes=2,
                               progress=False, overrides=over)
    assert stopped.num_timesteps == 40 and meta["training"]["stop_after"] == 40
    a = np.load(tmp_path / "full-partial.npz", allow_pickle=False)
    b = np.load(tmp_path / "stopped.npz", allow_pickle=False)
    assert sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files)
    ev = meta["evaluation"]
    assert len(ev["crashed"]) == 2 and ev["crash_rate"] == np.mean(ev["crashed"])
    assert all(isinstance(c, bool) for c in ev["crashed"])
    assert meta["training"]["matches_recipe"] is False


@pytest.mark.slow
def test_cli_distills_highway_with_highway_names(tmp_path):
    """``qbsp-rl distill highway-fast-v0`` with a teacher checkpoint, no ``--env-module``: the id resolves and the
    saved forest carries highway-env's names."""
    pytest.importorskip("highway_env")
    import subprocess
    import sys

    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env

    import qbsp_rl

    model = DQN("MlpPolicy", make_vec_env(HIGHWAY, n_envs=1), policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    zoo.save_teacher(model, tmp_path / "t", env_id=HIGHWAY)
    out = tmp_path / "hw.qbsp"
    cmd = [sys.executable, "-m", "qbsp_rl.cli", "distill", HIGHWAY, "--teacher", str(tmp_path / "t"), "--out", str(out),
           "--n-transitions", "60", "--batch-size", "30", "--eval-every", "0", "--eval-holdout", "0", "--episodes", "1",
           "--holdout", "30", "--max-leaves", "4", "--n-particles", "2", "--n-stages", "2", "--no-progress"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    forest = qbsp_rl.load(out)
    assert forest.env_info.env_id == HIGHWAY
    assert forest.env_info.feature_names[6] == "vehicle 1 x" and forest.env_info.action_names[3] == "FASTER"
