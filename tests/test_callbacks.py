"""QBSPDistillCallback inside real SB3 DQN training on CartPole (tiny budgets)."""
import copy

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
from stable_baselines3 import DQN  # noqa: E402
from stable_baselines3.common.callbacks import CallbackList, EvalCallback  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.vec_env import VecNormalize  # noqa: E402

from qbsp_rl.callbacks import QBSPDistillCallback  # noqa: E402
from qbsp_rl.model.forest import QBSPForest  # noqa: E402

torch.set_num_threads(1)
TINY = dict(max_leaves=8, n_particles=4, n_stages=3, window=1000)
DQN_KW = dict(learning_starts=50, train_freq=4, gradient_steps=1, buffer_size=5000, seed=0, device="cpu")


def _q(model, obs):
    with torch.no_grad():
        return model.q_net(model.policy.obs_to_tensor(obs)[0]).numpy().astype(np.float64)


class CheckingForest(QBSPForest):
    """The real forest; at every fit it records the batch and what the model's network says *now*."""

    def partial_fit(self, states, q_values):
        model = self.__dict__["model"]
        vn = model.get_vec_normalize_env()
        x = np.asarray(states, dtype=np.float32)
        now = _q(model, x if vn is None else vn.normalize_obs(x))
        self.__dict__.setdefault("log", []).append((np.array(states), np.array(q_values), now))
        return super().partial_fit(states, q_values)


def test_labels_the_decision_states_with_the_current_network():
    model = DQN("MlpPolicy", "CartPole-v1", **DQN_KW)
    initial = copy.deepcopy(model.q_net)
    forest = CheckingForest(2, seed=0, **TINY)
    forest.model = model
    cb = QBSPDistillCallback(forest, batch_size=200)
    model.learn(600, callback=cb)
    assert cb.n_fits == 3 and cb.n_distilled == 600 and cb.forest is forest
    states = np.concatenate([x for x, _, _ in forest.log])
    # the decision states are what the replay buffer stores as observations, step by step
    np.testing.assert_allclose(states, model.replay_buffer.observations[:600, 0].astype(np.float64), atol=0)
    for x, q, now in forest.log:
        np.testing.assert_allclose(q, now, atol=1e-6)  # labelled with the network at fit time
    with torch.no_grad():
        stale = initial(torch.as_tensor(forest.log[-1][0], dtype=torch.float32)).numpy()
    assert np.abs(stale - forest.log[-1][1]).max() > 1e-3  # (the network did change: the check has teeth)


def test_metrics_reach_tensorboard(tmp_path):
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    model = DQN("MlpPolicy", "CartPole-v1", tensorboard_log=str(tmp_path), **DQN_KW)
    cb = QBSPDistillCallback(QBSPForest(2, seed=0, **TINY), batch_size=200)
    model.learn(600, callback=cb, tb_log_name="run")
    acc = ea.EventAccumulator(str(tmp_path / "run_1"), size_guidance={ea.SCALARS: 0, ea.TENSORS: 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"distill/mae", "distill/rmse", "distill/agreement", "distill/n_leaves", "train/loss"} <= tags
    assert [e.step for e in acc.Scalars("distill/n_leaves")] == [200, 400, 600]  # one point per fit, none lost
    for entry in cb.history:
        for name, value in entry.items():
            if name != "step":
                logged = {e.step: e.value for e in acc.Scalars(f"distill/{name}")}
                assert logged[entry["step"]] == pytest.approx(value, rel=1e-6), name
    assert "hparams/text_summary" in acc.Tags()["tensors"]


def test_composes_with_eval_callback():
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        model = DQN("MlpPolicy", "CartPole-v1", tensorboard_log=d, **DQN_KW)
        distill_cb = QBSPDistillCallback(QBSPForest(2, seed=0, **TINY), batch_size=200, eval_env="CartPole-v1",
                                         eval_every=400, eval_episodes=2)
        eval_cb = EvalCallback(make_vec_env("CartPole-v1", n_envs=1, seed=1), eval_freq=300, n_eval_episodes=2)
        model.learn(600, callback=CallbackList([distill_cb, eval_cb]), tb_log_name="both")
        acc = ea.EventAccumulator(f"{d}/both_1")
        acc.Reload()
        tags = set(acc.Tags()["scalars"])
    assert {"eval/mean_reward", "distill/reward", "distill/mae"} <= tags
    assert [h["step"] for h in distill_cb.history if "reward" in h] == [400]
    assert eval_cb.n_calls == 600


def test_vecnormalize_buffers_raw_states_and_labels_normalised():
    venv = VecNormalize(make_vec_env("CartPole-v1", n_envs=2, seed=0), norm_reward=False)
    model = DQN("MlpPolicy", venv, **DQN_KW)
    forest = CheckingForest(2, seed=0, **TINY)
    forest.model = model
    cb = QBSPDistillCallback(forest, batch_size=200)
    model.learn(400, callback=cb)
    assert cb.n_fits == 2
    states = np.concatenate([x for x, _, _ in forest.log])
    # the replay buffer holds the raw observations (n_calls, n_envs, 4): the forest learned those
    raw = model.replay_buffer.observations[:200].reshape(-1, 4).astype(np.float64)
    np.testing.assert_allclose(states, raw, atol=0)
    assert np.abs(states).max() < 5  # raw CartPole states, not z-scores
    for x, q, now in forest.log:
        np.testing.assert_allclose(q, now, atol=1e-6)  # teacher saw vn.normalize_obs(raw)


def test_freeze_teacher_distills_an_already_trained_model_without_changing_it():
    model = DQN("MlpPolicy", "CartPole-v1", **DQN_KW)
    model.learn(300)
    before = {k: v.clone() for k, v in model.q_net.state_dict().items()}
    saved = (model.gradient_steps, model.learning_starts, model.exploration_rate)
    cb = QBSPDistillCallback(QBSPForest(2, seed=0, **TINY), batch_size=200, freeze_teacher=True, epsilon=0.0)
    model.learn(400, callback=cb)
    for k, v in model.q_net.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert (model.gradient_steps, model.learning_starts, model.exploration_rate) == saved
    assert cb.n_fits == 2
    # with epsilon=0 every action was the greedy one from step 1 (no random warm-up)
    rb = model.replay_buffer
    n = rb.size()
    obs, actions = rb.observations[n - 400:n, 0], rb.actions[n - 400:n, 0, 0]
    np.testing.assert_array_equal(actions, _q(model, obs).argmax(axis=1))


def test_parameter_errors():
    with pytest.raises(ValueError, match="'eval_every' parameter of QBSPDistillCallback needs eval_env"):
        QBSPDistillCallback(eval_every=100)
    assert QBSPDistillCallback(eval_env="CartPole-v1").eval_every == 2_000  # distill's default evaluation cadence
    with pytest.raises(ValueError, match="'epsilon' parameter of QBSPDistillCallback only applies"):
        QBSPDistillCallback(epsilon=0.1)
    with pytest.raises(ValueError, match="'batch_size' parameter of QBSPDistillCallback must be an int >= 1"):
        QBSPDistillCallback(batch_size=0)
    model = DQN("MlpPolicy", "CartPole-v1", **DQN_KW)
    with pytest.raises(ValueError, match="forest has 3 actions but the model has 2"):
        model.learn(10, callback=QBSPDistillCallback(QBSPForest(3)))
