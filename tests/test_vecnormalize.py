"""VecNormalize statistics travel with a teacher: saved with it, reloaded by path, the same Q-values."""
import json

import numpy as np
import pytest
import torch
from stable_baselines3 import DQN
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.vec_env import VecNormalize

from qbsp_rl import zoo
from qbsp_rl.online.teachers import ObsNormalization, SB3Teacher, as_teacher

STATES = np.array([[0.0, 0.0, 0.0, 0.0], [0.5, -1.0, 0.1, 2.0], [-2.0, 3.0, -0.2, -3.0]])


@pytest.fixture(scope="module")
def trained():
    """A tiny DQN trained 400 steps behind VecNormalize (statistics far from the identity), then frozen."""
    torch.manual_seed(0)
    venv = VecNormalize(make_vec_env("CartPole-v1", n_envs=1, seed=0), norm_reward=False)
    model = DQN("MlpPolicy", venv, learning_starts=100, train_freq=4, policy_kwargs={"net_arch": [16]},
                seed=0, device="cpu")
    model.learn(400)
    venv.training = False
    assert not np.allclose(venv.obs_rms.var, 1.0)  # the statistics matter for this test to mean anything
    return model, venv, SB3Teacher(model).q_values(STATES)


def test_statistics_change_the_labels(trained):
    model, _, q = trained
    raw = SB3Teacher(model, vec_normalize=None).q_values(STATES)
    assert not np.allclose(raw, q, atol=1e-3)  # labelling raw observations would be wrong, not just noisy


def test_checkpoint_round_trip_stores_arrays_and_labels_the_same(trained, tmp_path):
    model, venv, q = trained
    meta_path = zoo.save_teacher(model, tmp_path / "t", env_id="CartPole-v1")
    meta = json.loads(meta_path.read_text())
    assert meta["format_version"] == 2
    stats = meta["vec_normalize"]  # JSON numbers, no pickle anywhere in the checkpoint
    np.testing.assert_array_equal(stats["mean"], venv.obs_rms.mean)
    np.testing.assert_array_equal(stats["var"], venv.obs_rms.var)
    assert stats["clip_obs"] == venv.clip_obs and stats["epsilon"] == venv.epsilon
    loaded = zoo.resolve_teacher(str(tmp_path / "t"), "CartPole-v1")  # reloaded by path
    vn = loaded.get_vec_normalize_env()
    assert isinstance(vn, VecNormalize) and vn.training is False and vn.norm_reward is False
    np.testing.assert_array_equal(as_teacher(loaded).q_values(STATES), q)


def test_checkpoint_without_statistics_has_none(tmp_path):
    model = DQN("MlpPolicy", "CartPole-v1", policy_kwargs={"net_arch": [8]}, seed=0, device="cpu")
    meta = json.loads(zoo.save_teacher(model, tmp_path / "plain", env_id="CartPole-v1").read_text())
    assert meta["vec_normalize"] is None
    assert zoo.load_checkpoint(tmp_path / "plain").get_vec_normalize_env() is None


def test_sb3_zip_with_pickled_statistics_by_path(trained, tmp_path):
    model, venv, q = trained
    model.save(tmp_path / "dqn.zip")
    venv.save(str(tmp_path / "stats.pkl"))  # SB3's own format (a pickle)
    reloaded = DQN.load(tmp_path / "dqn.zip", device="cpu")
    assert reloaded.get_vec_normalize_env() is None  # the trap: DQN.load alone forgets the statistics
    teacher = zoo.resolve_teacher(str(tmp_path / "dqn.zip"), "CartPole-v1", vec_normalize=str(tmp_path / "stats.pkl"))
    assert isinstance(teacher, SB3Teacher)
    np.testing.assert_allclose(teacher.q_values(STATES), q, rtol=0, atol=1e-6)
    assert as_teacher(teacher) is teacher  # the adapter is kept (a re-wrap would drop the statistics)
    # the statistics as qbsp-rl JSON give the same labels
    ObsNormalization.load(tmp_path / "stats.pkl").save(tmp_path / "stats.json")
    again = SB3Teacher(reloaded, vec_normalize=tmp_path / "stats.json")
    np.testing.assert_allclose(again.q_values(STATES), q, rtol=0, atol=1e-6)


def test_statistics_next_to_a_zip_must_be_named(trained, tmp_path):
    model, venv, _ = trained
    model.save(tmp_path / "dqn.zip")
    venv.save(str(tmp_path / "vecnormalize.pkl"))  # rl-baselines3-zoo's name
    with pytest.raises(ValueError, match=r"VecNormalize statistics next to it .*vecnormalize.pkl.*--vec-normalize"):
        zoo.resolve_teacher(str(tmp_path / "dqn.zip"), "CartPole-v1")
    assert zoo.resolve_teacher(str(tmp_path / "dqn.zip"), "CartPole-v1", vec_normalize=False).get_vec_normalize_env() is None


def test_bad_statistics_are_refused(trained, tmp_path):
    model, _, _ = trained
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="is not an SB3 VecNormalize file"):
        SB3Teacher(model, vec_normalize=tmp_path / "junk.pkl")
    wrong = ObsNormalization(np.zeros(3), np.ones(3))
    with pytest.raises(ValueError, match=r"statistics are for observations of shape \(3,\); the model's are \(4,\)"):
        SB3Teacher(model, vec_normalize=wrong)
    with pytest.raises(ValueError, match="vec_normalize applies to an SB3 .zip teacher"):
        zoo.resolve_teacher("zoo", "CartPole-v1", vec_normalize=wrong)
