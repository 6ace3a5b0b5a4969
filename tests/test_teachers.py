"""Teacher adapters: the Q-values they return are exactly what the underlying network computes."""
import importlib.util

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
from gymnasium import spaces  # noqa: E402
from stable_baselines3 import DQN  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.vec_env import VecNormalize  # noqa: E402

import qbsp_rl.online.teachers as teachers_mod  # noqa: E402
from qbsp_rl.online.teachers import CallableTeacher, SB3Teacher, Teacher, TorchTeacher, as_teacher  # noqa: E402

torch.set_num_threads(1)
RNG = np.random.default_rng(0)
STATES = RNG.normal(size=(7, 4)) * np.array([1.0, 1.0, 0.1, 1.0])


def _net_q(model, obs):
    with torch.no_grad():
        return model.q_net(model.policy.obs_to_tensor(obs)[0]).numpy().astype(np.float64)


def test_callable_teacher_shapes_and_greedy_ties():
    t = CallableTeacher(lambda s: np.stack([s[:, 0], s[:, 0] * 0 + 1.0], axis=1), n_actions=2)
    q = t.q_values(STATES)
    assert q.shape == (7, 2) and q.dtype == np.float64
    assert t.q_values(STATES[0]).shape == (1, 2)  # one state is a batch of one
    # Q = [1, 1] is a tie: the lowest action wins, as in QBSPForest.act
    assert t.act([[1.0, 0, 0, 0]]).tolist() == [0]
    assert t.act([[2.0, 0, 0, 0], [0.5, 0, 0, 0]]).tolist() == [0, 1]
    assert isinstance(t, Teacher)


def test_callable_teacher_rejects_bad_output_and_parameters():
    bad = CallableTeacher(lambda s: np.zeros((len(s), 3)), n_actions=2)
    with pytest.raises(ValueError, match=r"shape \(7, 2\)\. Got \(7, 3\)"):
        bad.q_values(STATES)
    with pytest.raises(ValueError, match="'n_actions' parameter of CallableTeacher must be an int >= 1"):
        CallableTeacher(lambda s: s, n_actions=0)
    with pytest.raises(TypeError, match="'fn' parameter of CallableTeacher must be a callable. Got 3"):
        CallableTeacher(3, n_actions=2)
    t = CallableTeacher(lambda s: s[:, :2], 2, observation_space=spaces.Box(-1, 1, (4,)))
    with pytest.raises(ValueError, match="expects states with 4 features. Got 3"):
        t.q_values(np.zeros((2, 3)))


def test_torch_teacher_is_exact_and_keeps_training_mode():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Dropout(p=0.9), torch.nn.Linear(8, 2))
    net.train()
    t = TorchTeacher(net, n_actions=2)
    q = t.q_values(STATES)
    net.eval()
    with torch.no_grad():
        expected = net(torch.as_tensor(STATES, dtype=torch.float32)).numpy()
    # Dropout with p=0.9 would change almost every output in training mode: labelling ran in eval mode.
    np.testing.assert_array_equal(q, expected.astype(np.float64))
    net.train()
    t.q_values(STATES)
    assert net.training  # restored


def test_torch_teacher_wrong_width_is_reported():
    t = TorchTeacher(torch.nn.Linear(4, 3), n_actions=2)
    with pytest.raises(ValueError, match=r"shape \(7, 2\)\. Got \(7, 3\)"):
        t.q_values(STATES)


def test_sb3_teacher_matches_q_net_and_predict():
    model = DQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    t = SB3Teacher(model)
    obs = STATES.astype(np.float32)
    np.testing.assert_allclose(t.q_values(STATES), _net_q(model, obs), rtol=0, atol=1e-6)
    actions, _ = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(t.act(STATES), actions)
    assert t.n_actions == 2 and t.n_features == 4
    with pytest.raises(ValueError, match="expects states with 4 features. Got 5"):
        t.q_values(np.zeros((1, 5)))


def test_sb3_teacher_follows_the_current_weights():
    model = DQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    t = SB3Teacher(model)
    before = t.q_values(STATES)
    with torch.no_grad():
        model.q_net.q_net[-1].bias += torch.tensor([3.0, -1.0])
    np.testing.assert_allclose(t.q_values(STATES) - before, np.tile([3.0, -1.0], (7, 1)), atol=1e-5)


def test_sb3_teacher_labels_in_eval_mode_and_restores_each_module_mode():
    model = DQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    seq = model.q_net.q_net
    model.q_net.q_net = torch.nn.Sequential(seq[0], torch.nn.Dropout(p=0.9), *list(seq)[1:])
    eval_q = SB3Teacher(model).q_values(STATES)        # the net is in eval mode after DQN()
    model.q_net.train()
    model.q_net.q_net[0].train(False)                   # a mixed state, to be restored as it was
    modes = [mod.training for mod in model.q_net.modules()]
    q = SB3Teacher(model).q_values(STATES)
    # Dropout with p=0.9 changes almost every output in training mode: labelling ran in eval mode.
    np.testing.assert_array_equal(q, eval_q)
    assert [mod.training for mod in model.q_net.modules()] == modes


def test_sb3_teacher_normalises_raw_states_with_vecnormalize():
    venv = VecNormalize(make_vec_env("CartPole-v1", n_envs=2, seed=0), norm_reward=False)
    venv.reset()
    for _ in range(60):  # move the running statistics away from (0, 1)
        venv.step(np.array([venv.action_space.sample() for _ in range(2)]))
    model = DQN("MlpPolicy", venv, seed=0, device="cpu")
    t = SB3Teacher(model)
    raw = STATES.astype(np.float32)
    mean_before = venv.obs_rms.mean.copy()
    q = t.q_values(STATES)
    np.testing.assert_allclose(q, _net_q(model, venv.normalize_obs(raw)), atol=1e-6)
    assert not np.allclose(q, _net_q(model, raw), atol=1e-3)  # a teacher fed raw states would differ
    np.testing.assert_array_equal(venv.obs_rms.mean, mean_before)  # labelling never updates the statistics
    # vec_normalize=None: states are taken as already normalised
    np.testing.assert_allclose(SB3Teacher(model, vec_normalize=None).q_values(STATES), _net_q(model, raw), atol=1e-6)


def test_sb3_teacher_discrete_observations_are_one_hot_inside_the_network():
    model = DQN("MlpPolicy", "FrozenLake-v1", seed=0, device="cpu")
    t = SB3Teacher(model)
    cells = np.array([[0], [5], [15]])
    q = t.q_values(cells)
    np.testing.assert_allclose(q, _net_q(model, np.array([0, 5, 15])), atol=1e-6)
    assert t.n_features == 1 and q.shape == (3, 4)


class _QuantilePolicy:
    """The attributes SB3Teacher reads from an sb3-contrib QRDQN policy (quantile_net: (n, K, m))."""

    def __init__(self):
        self.observation_space = spaces.Box(-np.inf, np.inf, (4,), np.float32)
        self.action_space = spaces.Discrete(2)
        torch.manual_seed(1)
        lin = torch.nn.Linear(4, 5 * 2)
        self.quantile_net = torch.nn.Sequential(lin, torch.nn.Unflatten(1, (5, 2)))

    def obs_to_tensor(self, obs):
        return torch.as_tensor(obs), True


def test_sb3_teacher_averages_quantiles():
    pol = _QuantilePolicy()
    t = SB3Teacher(pol)
    with torch.no_grad():
        expected = pol.quantile_net(torch.as_tensor(STATES, dtype=torch.float32)).mean(dim=1).numpy()
    np.testing.assert_allclose(t.q_values(STATES), expected, atol=1e-6)


@pytest.mark.skipif(importlib.util.find_spec("sb3_contrib") is None, reason="sb3-contrib not installed")
def test_sb3_teacher_real_qrdqn():  # pragma: no cover - runs only where sb3-contrib is installed
    from sb3_contrib import QRDQN

    model = QRDQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    t = as_teacher(model)
    with torch.no_grad():
        quant = model.quantile_net(model.policy.obs_to_tensor(STATES.astype(np.float32))[0])
    np.testing.assert_allclose(t.q_values(STATES), quant.mean(dim=1).numpy(), atol=1e-6)


def test_sb3_teacher_rejects_non_q_models():
    from stable_baselines3 import PPO

    with pytest.raises(TypeError, match=r"SB3Teacher needs a Q-value teacher \(DQN, QR-DQN\). Got PPO"):
        SB3Teacher(PPO("MlpPolicy", "CartPole-v1", device="cpu"))
    with pytest.raises(TypeError, match="'vec_normalize' parameter of SB3Teacher"):
        SB3Teacher(DQN("MlpPolicy", "CartPole-v1", device="cpu"), vec_normalize=3)
    with pytest.raises(FileNotFoundError, match="Expected a VecNormalize statistics file .* Got 'yes'"):
        SB3Teacher(DQN("MlpPolicy", "CartPole-v1", device="cpu"), vec_normalize="yes")


def test_as_teacher_dispatch():
    model = DQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    assert isinstance(as_teacher(model), SB3Teacher)
    assert isinstance(as_teacher(model.policy), SB3Teacher)
    assert isinstance(as_teacher(torch.nn.Linear(4, 2), n_actions=2), TorchTeacher)
    assert isinstance(as_teacher(lambda s: s, n_actions=4), CallableTeacher)
    t = CallableTeacher(lambda s: s, 4)
    assert as_teacher(t) is t
    with pytest.raises(TypeError, match="needs n_actions"):
        as_teacher(lambda s: s)
    with pytest.raises(TypeError, match="Expected a teacher"):
        as_teacher(42)


def test_torchrl_teacher_is_exported_lazily():
    pytest.importorskip("torchrl")
    from qbsp_rl.wrappers.torchrl import TorchRLTeacher

    assert teachers_mod.TorchRLTeacher is TorchRLTeacher
    with pytest.raises(AttributeError, match="no attribute 'NoSuchTeacher'"):
        teachers_mod.NoSuchTeacher  # noqa: B018


def test_as_teacher_wraps_tensordict_modules():
    pytest.importorskip("torchrl")
    from tensordict.nn import TensorDictModule

    from qbsp_rl.wrappers.torchrl import TorchRLTeacher

    net = TensorDictModule(torch.nn.Linear(4, 2), in_keys=["observation"], out_keys=["action_value"])
    t = as_teacher(net, n_actions=2)
    assert isinstance(t, TorchRLTeacher)
    with torch.no_grad():
        expected = net.module(torch.as_tensor(STATES, dtype=torch.float32)).numpy()
    np.testing.assert_allclose(t.q_values(STATES), expected, atol=1e-6)


def test_a_missing_n_actions_is_the_same_type_error_in_every_adapter():
    # one rule (qbsp_rl._validation): a required parameter left out is a wrong type, whichever adapter
    with pytest.raises(TypeError, match="'n_actions' parameter of CallableTeacher must be an int >= 1. Got None"):
        CallableTeacher(lambda s: s, n_actions=None)
    with pytest.raises(TypeError, match="'n_actions' parameter of TorchTeacher must be an int >= 1. Got None"):
        TorchTeacher(torch.nn.Linear(2, 2), n_actions=None)
    with pytest.raises(TypeError, match="as_teacher needs n_actions"):
        as_teacher(lambda s: s)
    pytest.importorskip("torchrl")
    from tensordict.nn import TensorDictModule

    from qbsp_rl.online.teachers import TorchRLTeacher

    module = TensorDictModule(torch.nn.Linear(2, 2), in_keys=["observation"], out_keys=["action_value"])
    with pytest.raises(TypeError, match="pass n_actions="):
        TorchRLTeacher(module)
    with pytest.raises(ValueError, match="'n_actions' parameter of TorchRLTeacher must be an int >= 1. Got 0"):
        TorchRLTeacher(module, n_actions=0)
