"""Every pre-flight check, with the message it prints, raised before a single transition is collected."""
import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces

import qbsp_rl
from qbsp_rl.online.preflight import MAX_FEATURES, PreflightError, PreflightTypeError, check_width, preflight
from qbsp_rl.online.teachers import CallableTeacher

TINY = {"max_leaves": 4, "n_particles": 2, "n_stages": 2}


class Probe(gym.Env):
    """An env with the given spaces that counts how often it is stepped (pre-flight must not step it)."""

    def __init__(self, observation_space, action_space):
        self.observation_space, self.action_space = observation_space, action_space
        self.steps = self.resets = 0

    def reset(self, *, seed=None, options=None):
        self.resets += 1
        return self.observation_space.sample(), {}

    def step(self, action):
        self.steps += 1
        return self.observation_space.sample(), 0.0, False, False, {}


def _teacher(n_actions, d=None):
    return CallableTeacher(lambda s: np.zeros((len(s), n_actions)), n_actions=n_actions,
                           observation_space=None if d is None else spaces.Box(-1, 1, (d,)))


def _distill(teacher, env, **kw):
    return qbsp_rl.distill(teacher, env, n_transitions=100, batch_size=50, eval_every=None, progress=False,
                           forest_params=TINY, **kw)


def _untouched(env):
    assert env.steps == 0 and env.resets == 0


# ------------------------------------------------------------------------------------- teachers
def test_policy_gradient_agent_is_refused_with_the_q_value_message():
    from stable_baselines3 import PPO

    ppo = PPO("MlpPolicy", "CartPole-v1", device="cpu")
    with pytest.raises(PreflightTypeError, match=r"needs a Q-value teacher \(DQN, QR-DQN\)\. Got PPO, a "
                                                 r"policy-gradient agent"):
        _distill(ppo, "CartPole-v1")
    # its policy is a torch module: it used to be told to pass n_actions
    with pytest.raises(PreflightTypeError, match=r"needs a Q-value teacher \(DQN, QR-DQN\)\. Got ActorCriticPolicy"):
        _distill(ppo.policy, "CartPole-v1")


def test_callback_on_a_policy_gradient_agent_is_refused():
    from stable_baselines3 import A2C

    from qbsp_rl.callbacks import QBSPDistillCallback

    model = A2C("MlpPolicy", "CartPole-v1", device="cpu")
    with pytest.raises(PreflightTypeError, match=r"QBSPDistillCallback needs a Q-value teacher .* Got A2C"):
        model.learn(10, callback=QBSPDistillCallback(batch_size=10))
    assert model.num_timesteps == 0  # refused before the first step


def test_torchrl_module_without_action_value_is_refused():
    from tensordict.nn import TensorDictModule

    from qbsp_rl.online.teachers import TorchRLTeacher

    actor = TensorDictModule(torch.nn.Linear(4, 2), in_keys=["observation"], out_keys=["logits"])
    with pytest.raises(PreflightTypeError, match=r"needs a Q-value module that writes 'action_value' .* "
                                                 r"Got TensorDictModule writing \['logits'\]"):
        TorchRLTeacher(actor, n_actions=2)


# ------------------------------------------------------------------------------------- spaces
def test_teacher_with_fewer_actions_than_the_env():
    env = Probe(spaces.Box(-1, 1, (4,)), spaces.Discrete(4))
    with pytest.raises(PreflightError, match=r"the teacher has 3 actions but the environment Probe has 4 "
                                             r"\(Discrete\(4\)\)\. Distill on the environment the teacher was"):
        _distill(_teacher(3), env)
    _untouched(env)


def test_continuous_action_env():
    env = Probe(spaces.Box(-1, 1, (3,)), spaces.Box(-2, 2, (1,)))
    with pytest.raises(PreflightTypeError, match=r"has a continuous action space Box\(-2\.0, 2\.0, \(1,\), "
                                                 r"float32\)\. A Q-BSP forest picks one of a few discrete actions"):
        _distill(_teacher(2), env)
    _untouched(env)
    with pytest.raises(PreflightTypeError, match="continuous action space"):
        _distill(_teacher(2), "Pendulum-v1")


def test_discrete_actions_must_start_at_zero():
    env = Probe(spaces.Box(-1, 1, (2,)), spaces.Discrete(2, start=1))
    with pytest.raises(PreflightError, match=r"which starts at 1; forests and SB3 act with 0\.\.n-1"):
        _distill(_teacher(2), env)


def test_observation_shape_against_the_teacher():
    from stable_baselines3 import DQN

    teacher = DQN("MlpPolicy", "MountainCar-v0", device="cpu")  # (2,) observations, 3 actions
    with pytest.raises(PreflightError, match=r"the teacher expects observations Box\(.*\(2,\).* but the environment "
                                             r"Acrobot-v1 gives Box\(.*\(6,\)"):
        _distill(teacher, "Acrobot-v1")  # also 3 actions: only the observations differ
    env = Probe(spaces.Box(-1, 1, (5,)), spaces.Discrete(2))
    with pytest.raises(PreflightError, match=r"the teacher expects observations Box\(-1\.0, 1\.0, \(4,\), float32\)"):
        _distill(_teacher(2, d=4), env)
    _untouched(env)


def test_dict_observations():
    env = Probe(spaces.Dict({"a": spaces.Box(-1, 1, (2,))}), spaces.Discrete(2))
    with pytest.raises(PreflightTypeError, match=r"has the observation space Dict; a forest reads one flat vector "
                                                 r"\(Box or Discrete\)\. Flatten it"):
        _distill(_teacher(2), env)


def test_image_observations_are_a_hard_error_naming_the_way_out():
    env = Probe(spaces.Box(0, 255, (84, 84, 4), np.uint8), spaces.Discrete(4))
    with pytest.raises(PreflightError, match=r"image-like \(shape \(84, 84, 4\), 28224 features, 398,282,976 feature "
                                             r"pairs\).*a feature extractor .* a chosen subset of features"):
        _distill(_teacher(4), env)
    _untouched(env)  # no forest started enumerating pairs


def test_wide_observations_are_a_hard_error():
    env = Probe(spaces.Box(-1, 1, (300,)), spaces.Discrete(2))
    with pytest.raises(PreflightError, match=rf"300 features \(44,850 feature pairs\); at most {MAX_FEATURES} are "
                                             r"accepted \(qbsp_rl\.online\.preflight\.MAX_FEATURES\)"):
        _distill(_teacher(2), env)
    _untouched(env)
    check_width(spaces.Box(-1, 1, (300,)), max_features=300)  # the limit is the only thing that refused it
    check_width(spaces.Box(-1, 1, (MAX_FEATURES,)))


def test_eval_env_is_checked_too():
    env = Probe(spaces.Box(-1, 1, (2,)), spaces.Discrete(2))
    bad = Probe(spaces.Box(-1, 1, (2,)), spaces.Discrete(3))
    with pytest.raises(PreflightError, match=r"distill \(eval_env\): the teacher has 2 actions but .* has 3"):
        _distill(_teacher(2), env, eval_env=bad)
    _untouched(env)


# ------------------------------------------------------------------------------------ env kinds
def test_torchrl_env_is_rejected_by_distill_with_the_torchrl_way():
    from torchrl.envs import GymEnv

    with pytest.raises(PreflightTypeError, match=r"distill steps gymnasium environments and SB3 VecEnvs\. Got the "
                                                 r"TorchRL environment GymEnv\. With TorchRL, distil through the "
                                                 r"recorder: TransformedEnv\(env, QBSPRecorder"):
        _distill(_teacher(2), GymEnv("CartPole-v1"))


def test_unregistered_env_id_names_the_env_module_option():
    with pytest.raises(PreflightError, match=r"'Cartpole-v1' is not a registered gymnasium environment \(.*\)\. If it "
                                             r"is your own, import the module that registers it first \(qbsp-rl: "
                                             r"--env-module MODULE\)"):
        _distill(_teacher(2), "Cartpole-v1")


def test_not_an_env():
    with pytest.raises(PreflightTypeError, match=r"expects a gymnasium env id, a gymnasium.Env or an SB3 VecEnv "
                                                 r"\(with observation_space and action_space\)\. Got list instead"):
        _distill(_teacher(2), [1, 2])


# ------------------------------------------------------------------------------------- recorder
def test_recorder_checks_the_env_specs_when_attached():
    from torchrl.envs import GymEnv, TransformedEnv

    from qbsp_rl.wrappers import QBSPRecorder

    env = TransformedEnv(GymEnv("CartPole-v1"), QBSPRecorder(n_actions=3, batch_size=10))
    with pytest.raises(PreflightError, match=r"QBSPRecorder: the recorder has 3 actions \(teacher or forest\) but the "
                                             r"environment's action spec has 2"):
        env.rollout(3)
    env = TransformedEnv(GymEnv("Pendulum-v1"), QBSPRecorder(n_actions=2, batch_size=10))
    with pytest.raises(PreflightTypeError, match=r"the environment's action spec is Bounded\w*; a forest picks one of a "
                                                 r"few discrete actions"):
        env.rollout(3)
    env = TransformedEnv(GymEnv("CartPole-v1"), QBSPRecorder(n_actions=2, observation_key="pixels", batch_size=10))
    with pytest.raises(PreflightError, match=r"the environment has no 'pixels' observation\. Found \['observation'"):
        env.rollout(3)


def test_recorder_refuses_image_and_2d_rows_before_recording():
    from tensordict import TensorDict

    from qbsp_rl.wrappers import QBSPRecorder

    rec = QBSPRecorder(n_actions=2, batch_size=4)
    img = TensorDict(observation=torch.zeros(2, 84, 84, 4), action_value=torch.ones(2, 2), batch_size=[2])
    with pytest.raises(PreflightError, match=r"QBSPRecorder: the observations are image-like \(shape \(84, 84, 4\)"):
        rec(img)
    grid = TensorDict(observation=torch.zeros(2, 3, 2), action_value=torch.ones(2, 2), batch_size=[2])
    with pytest.raises(PreflightError, match=r"'observation' has per-row shape \(3, 2\); a forest reads one flat "
                                             r"vector per state\. Flatten it"):
        rec(grid)
    assert rec.n_recorded == 0 and rec.frames_seen == 0


# ------------------------------------------------------------------------------ what passes it
def test_preflight_returns_the_env_info_and_distill_fills_the_forest():
    info = preflight(_teacher(2, d=4), "CartPole-v1")
    assert info.env_id == "CartPole-v1" and info.action_names == ("push left", "push right")
    assert info.observation_shape == (4,) and info.observation_high[0] == pytest.approx(4.8)
    push = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), n_actions=2)
    forest = _distill(push, "CartPole-v1")
    assert forest.env_info == info
    named = qbsp_rl.QBSPForest(2, seed=0, **TINY)
    named.env_info = {"feature_names": ["a", "b", "c", "d"]}
    forest = qbsp_rl.distill(push, "CartPole-v1", forest=named, n_transitions=100, batch_size=50, eval_every=None,
                             progress=False)
    assert forest.env_info.feature_names == ("a", "b", "c", "d")  # what the user set is kept
    assert forest.env_info.env_id == "CartPole-v1"  # and the rest is filled in
