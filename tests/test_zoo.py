"""Bundled teachers, their recipes and the pickle-free checkpoint format (qbsp_rl.zoo, qbsp-rl train-teacher)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from stable_baselines3 import DQN  # noqa: E402

from qbsp_rl import zoo  # noqa: E402
from qbsp_rl.cli import main  # noqa: E402

ENVS = ["Acrobot-v1", "CartPole-v1", "LunarLander-v3", "MountainCar-v0"]
# Reward floors of the bundled teachers over their recorded 100 evaluation episodes: CartPole's 475 and
# Acrobot's -100 are gymnasium's reward thresholds, LunarLander's 200 the requirement; MountainCar's -130 is just below
# what the recipe gives (-127.1; a few episodes time out at -200), so a worse re-trained teacher is caught.
FLOORS = {"Acrobot-v1": -100.0, "CartPole-v1": 475.0, "LunarLander-v3": 200.0, "MountainCar-v0": -130.0}
# A tiny, fast training run that still performs gradient updates (the CartPole recipe waits 1000 steps).
TINY = {"learning_starts": 50, "train_freq": 16, "gradient_steps": 4}


def _states(model, n, seed=0):
    """Observations spread over the env's typical range, plus real reset states."""
    rng = np.random.default_rng(seed)
    space = model.observation_space
    low = np.where(np.isfinite(space.low), space.low, -3.0).clip(-3, 3)
    high = np.where(np.isfinite(space.high), space.high, 3.0).clip(-3, 3)
    return rng.uniform(low, high, size=(n, *space.shape)).astype(np.float32)


def _forward_from_npz(arrays, obs):
    """The MlpPolicy Q-network recomputed from the saved arrays alone (Linear/ReLU stack)."""
    layers = sorted({int(k.split(".")[1]) for k in arrays})
    x = torch.as_tensor(obs)
    for i, idx in enumerate(layers):
        w = torch.from_numpy(arrays[f"q_net.{idx}.weight"])
        b = torch.from_numpy(arrays[f"q_net.{idx}.bias"])
        x = torch.nn.functional.linear(x, w, b)
        if i < len(layers) - 1:
            x = torch.relu(x)
    return x


def _q(model, obs):
    with torch.no_grad():
        return model.q_net(torch.as_tensor(obs))


def _copy_bundled(env_id, dest):
    for suffix in (".json", ".npz"):
        shutil.copy(zoo._ZOO_DIR / f"{env_id}{suffix}", dest / f"{env_id}{suffix}")
    return dest / env_id


# ------------------------------------------------------------------------------------------- recipes


def test_recipes_are_the_rl_zoo_ones():
    # highway-fast-v0's recipe is highway-env's own (tests/test_highway_zoo.py)
    assert zoo.recipes() == sorted(ENVS + ["highway-fast-v0"])
    for env_id in ENVS:
        r = zoo.recipe(env_id)
        assert r["algo"] == "DQN" and r["policy"] == "MlpPolicy"
        assert r["hyperparams"]["policy_kwargs"] == {"net_arch": [256, 256]}
        assert r["source"]["repository"].endswith("rl-baselines3-zoo")
        assert len(r["source"]["commit"]) == 40
        assert r["evaluation"] == {"n_episodes": 100, "seed": 100000, "deterministic": True}
    assert zoo.recipe("CartPole-v1")["hyperparams"]["learning_rate"] == 0.0023
    assert zoo.recipe("MountainCar-v0")["hyperparams"]["target_update_interval"] == 600
    assert zoo.recipe("LunarLander-v3")["hyperparams"]["gradient_steps"] == -1
    # The zoo's 1e5 LunarLander budget is not enough for >= 200 here.
    assert zoo.recipe("LunarLander-v3")["steps"] >= 250_000


def test_recipe_returns_a_copy():
    r = zoo.recipe("CartPole-v1")
    r["hyperparams"]["gamma"] = 0.0
    assert zoo.recipe("CartPole-v1")["hyperparams"]["gamma"] == 0.99


def test_import_needs_no_torch():
    code = "import sys, qbsp_rl.zoo; print('torch' not in sys.modules and 'stable_baselines3' not in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "True"


# ----------------------------------------------------------------------------------- bundled teachers


def test_all_teachers_are_bundled():
    assert zoo.available() == sorted(ENVS + ["highway-fast-v0"])  # highway: tests/test_highway_zoo.py


@pytest.mark.parametrize("env_id", ENVS)
def test_bundled_metadata(env_id):
    meta = zoo.info(env_id)
    r = zoo.recipe(env_id)
    assert meta["format_version"] == zoo.FORMAT_VERSION and meta["env_id"] == env_id
    # The checkpoint was made by the recipe as it stands, so the README's command reproduces it.
    assert meta["training"]["matches_recipe"] is True
    assert meta["recipe"]["overrides"] == {}
    for key in ("hyperparams", "steps", "seed", "source", "policy"):
        assert meta["recipe"][key] == r[key], key
    assert meta["seed"] == r["seed"] and meta["steps"] >= r["steps"]
    ev = meta["evaluation"]
    assert ev["n_episodes"] == 100 and ev["seed"] == r["evaluation"]["seed"] and ev["deterministic"] is True
    assert len(ev["episode_rewards"]) == 100
    assert ev["mean_reward"] == pytest.approx(np.mean(ev["episode_rewards"]))
    assert ev["std_reward"] == pytest.approx(np.std(ev["episode_rewards"]))
    assert ev["mean_reward"] >= FLOORS[env_id]
    assert meta["training"]["torch_num_threads"] == 1 and meta["training"]["wall_time_s"] > 0
    assert {"stable_baselines3", "torch", "gymnasium", "numpy"} <= set(meta["versions"])
    for suffix in (".npz", ".json"):
        assert (zoo._ZOO_DIR / f"{env_id}{suffix}").stat().st_size <= 1_000_000


@pytest.mark.parametrize("env_id", ENVS)
def test_load_teacher_acts_and_matches_saved_weights(env_id):
    model = zoo.load_teacher(env_id)
    assert isinstance(model, DQN)
    assert model.policy.training is False and model.q_net.training is False
    assert model.policy_kwargs["net_arch"] == [256, 256]

    with np.load(zoo._ZOO_DIR / f"{env_id}.npz", allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    for net in (model.q_net, model.q_net_target):
        sd = net.state_dict()
        assert sorted(sd) == sorted(arrays)
        for k, a in arrays.items():
            assert np.array_equal(sd[k].numpy(), a), k

    obs = np.concatenate([_states(model, 64), model.env.reset().astype(np.float32)])
    q = _q(model, obs)
    assert torch.equal(q, _forward_from_npz(arrays, obs))
    assert torch.equal(q, model.q_net_target(torch.as_tensor(obs)).detach())

    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (len(obs),)
    assert np.array_equal(actions, q.argmax(1).numpy())
    assert model.action_space.contains(int(actions[-1]))


@pytest.mark.parametrize("env_id", ENVS)
def test_bundled_evaluation_reproduces(env_id):
    """The first recorded evaluation episode comes out again with the recorded protocol."""
    meta = zoo.info(env_id)
    model = zoo.load_teacher(env_id)
    ev = zoo.evaluate_teacher(model, env_id, n_episodes=1, seed=meta["evaluation"]["seed"])
    assert ev["episode_rewards"] == pytest.approx(meta["evaluation"]["episode_rewards"][:1], abs=1e-6)


# ------------------------------------------------------------------------------------------ errors


def test_unknown_env_lists_available():
    with pytest.raises(ValueError, match=r"Available: \['Acrobot-v1', 'CartPole-v1'"):
        zoo.load_teacher("Pong-v5")
    with pytest.raises(ValueError, match="No recipe for env_id 'Pendulum-v1'"):
        zoo.train_teacher("Pendulum-v1")
    with pytest.raises(ValueError, match="bundled teacher"):
        zoo.info("CartPole-v0")
    with pytest.raises(TypeError, match="must be a str"):
        zoo.recipe(3)


def test_bad_training_arguments():
    with pytest.raises(ValueError, match="'steps' parameter of train_teacher must be an int >= 1. Got 0"):
        zoo.train_teacher("CartPole-v1", steps=0)
    with pytest.raises(ValueError, match="'seed' parameter of train_teacher must be an int >= 0. Got -1"):
        zoo.train_teacher("CartPole-v1", seed=-1)
    with pytest.raises(ValueError, match=r"overrides \['lr'\] are not recipe hyper-parameters"):
        zoo.train_teacher("CartPole-v1", overrides={"lr": 1e-3})


def test_missing_files(tmp_path):
    with pytest.raises(FileNotFoundError, match="metadata file .*nothing.json does not exist"):
        zoo.load_checkpoint(tmp_path / "nothing")
    stem = _copy_bundled("CartPole-v1", tmp_path)
    stem.with_suffix(".npz").unlink()
    with pytest.raises(FileNotFoundError, match="weights file .*CartPole-v1.npz does not exist"):
        zoo.load_checkpoint(stem)


def test_corrupted_weights(tmp_path):
    stem = _copy_bundled("CartPole-v1", tmp_path)
    npz = stem.with_suffix(".npz")
    raw = bytearray(npz.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    npz.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="corrupted or does not belong"):
        zoo.load_checkpoint(stem)


def test_truncated_weights_with_matching_digest(tmp_path):
    """A damaged archive is reported as corrupted even if someone also fixed up the recorded digest."""
    stem = _copy_bundled("CartPole-v1", tmp_path)
    npz = stem.with_suffix(".npz")
    npz.write_bytes(npz.read_bytes()[:1000])
    meta = json.loads(stem.with_suffix(".json").read_text())
    meta["weights"]["sha256"] = zoo._sha256(npz)
    stem.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="CartPole-v1.npz is corrupted"):
        zoo.load_checkpoint(stem)


def test_corrupted_metadata(tmp_path):
    stem = _copy_bundled("CartPole-v1", tmp_path)
    meta_path = stem.with_suffix(".json")
    meta_path.write_text(meta_path.read_text()[:-40])
    with pytest.raises(ValueError, match="corrupted \\(not valid JSON"):
        zoo.load_checkpoint(stem)
    meta_path.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a qbsp-rl teacher file"):
        zoo.read_metadata(meta_path)


def test_newer_format_version(tmp_path):
    stem = _copy_bundled("CartPole-v1", tmp_path)
    meta = json.loads(stem.with_suffix(".json").read_text())
    meta["format_version"] = zoo.FORMAT_VERSION + 1
    stem.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=f"format_version {zoo.FORMAT_VERSION + 1}, newer than"):
        zoo.load_checkpoint(stem.with_suffix(".npz"))


def test_env_with_other_spaces_is_refused():
    import gymnasium as gym

    with pytest.raises(ValueError, match=r"observation shape \[2\].*expects \[4\]"):
        zoo.load_teacher("CartPole-v1", env=gym.make("MountainCar-v0"))


# ------------------------------------------------------------------------------- training round trip


@pytest.mark.slow
def test_tiny_training_round_trip_and_reproducibility(tmp_path):
    kw = dict(steps=300, seed=3, progress=False, eval_episodes=0, overrides=TINY)
    model = zoo.train_teacher("CartPole-v1", out=tmp_path / "a", **kw)
    assert model.num_timesteps >= 300 and model.policy.training is False
    again = zoo.train_teacher("CartPole-v1", out=tmp_path / "b.npz", **kw)
    other = zoo.train_teacher("CartPole-v1", **{**kw, "seed": 4})

    with np.load(tmp_path / "a.npz") as a, np.load(tmp_path / "b.npz") as b:
        assert a.files == b.files
        assert all(np.array_equal(a[k], b[k]) for k in a.files), "same recipe and seed must give the same weights"
    obs = _states(model, 50, seed=1)
    assert torch.equal(_q(model, obs), _q(again, obs))
    assert not torch.equal(_q(model, obs), _q(other, obs))

    loaded = zoo.load_checkpoint(tmp_path / "a.json")
    assert torch.equal(_q(loaded, obs), _q(model, obs))
    meta = zoo.read_metadata(tmp_path / "a")
    assert meta["recipe"]["overrides"] == TINY
    assert meta["recipe"]["hyperparams"]["learning_starts"] == 50
    assert meta["training"]["matches_recipe"] is False and meta["evaluation"] is None
    assert meta["seed"] == 3 and meta["steps"] == model.num_timesteps
    # Training changed the weights away from the seed-3 initialisation.
    init = DQN("MlpPolicy", "CartPole-v1", seed=3, device="cpu", policy_kwargs={"net_arch": [256, 256]})
    assert not torch.equal(_q(init, obs), _q(model, obs))
    assert not list(tmp_path.glob(".*.tmp")), "atomic writes must not leave temporary files"
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.npz").stat().st_mode & 0o777 == 0o666 & ~umask


def test_save_refuses_unserialisable_policy_kwargs(tmp_path):
    model = DQN("MlpPolicy", "CartPole-v1", device="cpu", policy_kwargs={"net_arch": [8], "optimizer_class": torch.optim.SGD})
    with pytest.raises(ValueError, match="'optimizer_class' cannot be saved as JSON"):
        zoo.save_teacher(model, tmp_path / "x", env_id="CartPole-v1")
    assert not list(tmp_path.iterdir())


def test_save_any_dqn_round_trip(tmp_path):
    model = DQN("MlpPolicy", "MountainCar-v0", device="cpu", seed=0,
                policy_kwargs={"net_arch": [16, 8], "activation_fn": torch.nn.Tanh})
    path = zoo.save_teacher(model, tmp_path / "mine", env_id="MountainCar-v0", seed=0)
    assert path == tmp_path / "mine.json"
    loaded = zoo.load_checkpoint(path)
    assert loaded.policy_kwargs["activation_fn"] is torch.nn.Tanh
    obs = _states(model, 20)
    assert torch.equal(_q(loaded, obs), _q(model, obs))


# -------------------------------------------------------------------------------------------- CLI


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train-teacher", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "--steps" in out and "--seed" in out and "--out" in out and "LunarLander-v3" in out


def test_cli_unknown_env(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train-teacher", "Pong-v5"])
    assert exc.value.code == 2
    assert "invalid choice: 'Pong-v5'" in capsys.readouterr().err


def test_cli_tiny_run(tmp_path, capsys):
    out = tmp_path / "cli" / "cp"
    rc = main(["train-teacher", "CartPole-v1", "--steps", "300", "--seed", "1", "--out", str(out),
               "--eval-episodes", "2"])
    assert rc == 0
    captured = capsys.readouterr()
    assert "train-teacher" in captured.err  # the progress bar
    assert f"wrote {out}.npz" in captured.out and "reward over 2 episodes" in captured.out
    meta = zoo.read_metadata(out)
    assert meta["seed"] == 1 and meta["steps"] >= 300 and meta["evaluation"]["n_episodes"] == 2
    assert meta["training"]["matches_recipe"] is False
    model = zoo.load_checkpoint(out)
    ev = zoo.evaluate_teacher(model, "CartPole-v1", n_episodes=2, seed=meta["evaluation"]["seed"])
    assert ev["episode_rewards"] == meta["evaluation"]["episode_rewards"]
