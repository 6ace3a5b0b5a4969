"""Fidelity against the paper's formulas written out as loops; evaluation with fixed seeds."""
import math

import gymnasium as gym
import numpy as np
import pytest

from qbsp_rl import FlatForest
from qbsp_rl.online.metrics import agreement, fidelity, mae, rmse
from qbsp_rl.online.rollout import evaluate
from qbsp_rl.online.teachers import CallableTeacher


def _pole_stump(flip=False):
    """One shared tree: push right iff pole angle + angular velocity >= 0 (push left when flip)."""
    right, left = ([0.0, 1.0], [1.0, 0.0]) if not flip else ([1.0, 0.0], [0.0, 1.0])
    return FlatForest(
        n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[2, 0, 0], f2=[3, 0, 0],
        w1=[1.0, 0, 0], w2=[1.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], left, right], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[0, 0, 0, 0], scale=[1, 1, 1, 1],
        tree_kind=("shared",), tree_action=[-1],
    )


def _paper_mae_rmse(q, q_star):
    """Eqs. (3)-(4) literally: 1/(m n) sum over actions a and states j."""
    n, m = q.shape
    abs_sum = sq_sum = 0.0
    for a in range(m):
        for j in range(n):
            abs_sum += abs(q[j, a] - q_star[j, a])
            sq_sum += (q[j, a] - q_star[j, a]) ** 2
    return abs_sum / (m * n), math.sqrt(sq_sum / (m * n))


def test_fidelity_is_the_papers_eqs_3_and_4():
    rng = np.random.default_rng(3)
    q_teacher = rng.normal(size=(37, 3)) * 5
    q_student = q_teacher + rng.standard_t(2, size=(37, 3))  # heavy tails: MAE and RMSE clearly differ
    want_mae, want_rmse = _paper_mae_rmse(q_teacher, q_student)
    got = fidelity(q_teacher, q_student)
    assert got["mae"] == pytest.approx(want_mae, rel=1e-12)
    assert got["rmse"] == pytest.approx(want_rmse, rel=1e-12)
    assert got["rmse"] > got["mae"]
    agree = np.mean([np.argmax(q_teacher[j]) == np.argmax(q_student[j]) for j in range(37)])
    assert got["agreement"] == pytest.approx(agree)
    assert mae(q_teacher, q_student) == got["mae"] and rmse(q_teacher, q_student) == got["rmse"]
    assert agreement(q_teacher, q_student) == got["agreement"]


def test_fidelity_is_symmetric_in_error_and_zero_on_equality():
    q = np.array([[1.0, 2.0], [3.0, -1.0]])
    assert fidelity(q, q) == {"mae": 0.0, "rmse": 0.0, "agreement": 1.0}
    assert fidelity(q, q + 2)["mae"] == fidelity(q, q - 2)["mae"] == 2.0


def test_agreement_breaks_ties_to_the_lowest_action():
    # teacher tie -> action 0; student prefers 0 strictly -> agree; student prefers 1 -> disagree
    assert agreement([[1.0, 1.0]], [[2.0, 1.0]]) == 1.0
    assert agreement([[1.0, 1.0]], [[1.0, 2.0]]) == 0.0


def test_fidelity_rejects_bad_input():
    with pytest.raises(ValueError, match=r"same shape \(n, m\). Got \(2, 2\) and \(2, 3\)"):
        fidelity(np.zeros((2, 2)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="finite"):
        fidelity([[np.nan, 0.0]], [[0.0, 0.0]])
    with pytest.raises(ValueError, match="at least one state"):
        fidelity(np.zeros((0, 2)), np.zeros((0, 2)))


def _manual_rewards(policy_fn, n, seed):
    env = gym.make("CartPole-v1")
    out = []
    for k in range(n):
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(int(policy_fn(obs)))
            total += r
            done = term or trunc
        out.append(total)
    return out


def test_evaluate_uses_seed_plus_k_and_does_not_depend_on_lockstep_copies():
    stump = _pole_stump()
    want = _manual_rewards(lambda o: stump.act(o.astype(np.float64)), 6, seed=11)
    got1, len1 = evaluate(stump, "CartPole-v1", n_episodes=6, seed=11, n_envs=1, return_episode_rewards=True)
    got4, _ = evaluate(stump, "CartPole-v1", n_episodes=6, seed=11, n_envs=4, return_episode_rewards=True)
    got_env, _ = evaluate(stump, gym.make("CartPole-v1"), n_episodes=6, seed=11, return_episode_rewards=True)
    assert got1 == got4 == got_env == want
    assert len1 == [int(r) for r in want]  # CartPole pays 1 per step
    mean, std = evaluate(stump, "CartPole-v1", n_episodes=6, seed=11)
    assert mean == pytest.approx(np.mean(want)) and std == pytest.approx(np.std(want))


def test_evaluate_tells_a_good_policy_from_a_bad_one():
    good, _ = evaluate(_pole_stump(), "CartPole-v1", n_episodes=5, seed=0)
    bad, _ = evaluate(_pole_stump(flip=True), "CartPole-v1", n_episodes=5, seed=0)
    assert good > 100 and bad < 20


def test_evaluate_accepts_teachers_wrappers_models_and_callables():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import DQN

    from qbsp_rl.online.teachers import SB3Teacher
    from qbsp_rl.wrappers import QBSPPolicy

    stump = _pole_stump()
    ref = evaluate(stump, "CartPole-v1", n_episodes=4, seed=5)
    teacher = CallableTeacher(lambda s: stump.predict(s), n_actions=2)
    assert evaluate(teacher, "CartPole-v1", n_episodes=4, seed=5) == ref
    assert evaluate(QBSPPolicy(stump), "CartPole-v1", n_episodes=4, seed=5) == ref
    assert evaluate(lambda obs: stump.act(np.asarray(obs, float)), "CartPole-v1", n_episodes=4, seed=5) == ref
    model = DQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    assert evaluate(model, "CartPole-v1", n_episodes=4, seed=5) == evaluate(SB3Teacher(model), "CartPole-v1",
                                                                            n_episodes=4, seed=5)


def test_evaluate_on_vec_envs_reads_raw_rewards():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecFrameStack, VecNormalize

    venv = VecNormalize(make_vec_env("CartPole-v1", n_envs=3, seed=0), norm_obs=True, norm_reward=True)
    rewards, lengths = evaluate(_pole_stump(), venv, n_episodes=7, seed=2, return_episode_rewards=True)
    assert len(rewards) == 7
    assert rewards == [float(n) for n in lengths]  # raw CartPole rewards (normalised ones would not be 1/step)
    # the policy saw raw observations: same episodes as the same stump on the raw vec env
    raw = make_vec_env("CartPole-v1", n_envs=3, seed=0)
    assert sorted(evaluate(_pole_stump(), raw, n_episodes=7, seed=2, return_episode_rewards=True)[0]) == sorted(rewards)
    with pytest.raises(ValueError, match="VecNormalize must be the outermost"):
        evaluate(_pole_stump(), VecFrameStack(venv, 1), n_episodes=2)
    with pytest.raises(ValueError, match="max_steps cannot truncate"):
        evaluate(_pole_stump(), raw, n_episodes=2, max_steps=5)


def test_evaluate_max_steps_and_parameter_errors():
    _, lengths = evaluate(_pole_stump(), "CartPole-v1", n_episodes=3, max_steps=7, return_episode_rewards=True)
    assert lengths == [7, 7, 7]
    with pytest.raises(ValueError, match="'n_episodes' parameter of evaluate must be an int >= 1. Got 0"):
        evaluate(_pole_stump(), "CartPole-v1", n_episodes=0)
    with pytest.raises(TypeError, match="evaluate\\(\\) expects a forest"):
        evaluate(object(), "CartPole-v1", n_episodes=1)
    with pytest.raises(TypeError, match="Expected a gymnasium env id"):
        evaluate(_pole_stump(), 3.0, n_episodes=1)
