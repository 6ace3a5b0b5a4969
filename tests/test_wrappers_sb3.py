"""QBSPPolicy as an SB3 predictor and RecordTeacher as a gymnasium wrapper."""
import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402

from qbsp_rl import FlatForest  # noqa: E402
from qbsp_rl.model.buffer import TransitionBuffer  # noqa: E402
from qbsp_rl.model.forest import QBSPForest  # noqa: E402
from qbsp_rl.online.teachers import CallableTeacher  # noqa: E402
from qbsp_rl.wrappers import QBSPPolicy, RecordTeacher  # noqa: E402


def _pole_stump(flip=False):
    right, left = ([0.0, 1.0], [1.0, 0.0]) if not flip else ([1.0, 0.0], [0.0, 1.0])
    return FlatForest(
        n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[2, 0, 0], f2=[3, 0, 0],
        w1=[1.0, 0, 0], w2=[1.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], left, right], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[0, 0, 0, 0], scale=[1, 1, 1, 1],
        tree_kind=("shared",), tree_action=[-1],
    )


PD_TEACHER = CallableTeacher(lambda s: np.stack([-(s[:, 2] + s[:, 3]), s[:, 2] + s[:, 3]], axis=1), n_actions=2)
OBS = np.array([[0.0, 0.0, 0.05, 0.0], [0.0, 0.0, -0.05, -0.1], [0.1, 0.2, 0.0, 0.3]], dtype=np.float32)


def test_predict_single_and_batched_like_sb3():
    env = gym.make("CartPole-v1")
    for policy in (QBSPPolicy(_pole_stump()), QBSPPolicy(_pole_stump(), env.observation_space, env.action_space)):
        a, state = policy.predict(OBS[0])
        assert isinstance(a, np.ndarray) and a.shape == () and int(a) == 1 and state is None
        actions, _ = policy.predict(OBS, state="kept", episode_start=np.ones(3, bool))
        assert actions.shape == (3,) and actions.tolist() == [1, 0, 1]
        assert policy.predict(OBS, state="kept")[1] == "kept"
        np.testing.assert_array_equal(policy.q_values(OBS), _pole_stump().predict(OBS))


def test_predict_rejects_what_sb3_rejects():
    env = gym.make("CartPole-v1")
    policy = QBSPPolicy(_pole_stump(), env.observation_space)
    with pytest.raises(ValueError, match=r"tuple: pass the observation, not the \(obs, info\) pair"):
        policy.predict(env.reset(seed=0))
    with pytest.raises(ValueError, match=r"matches neither \(4,\)"):
        policy.predict(np.zeros(5))
    with pytest.raises(ValueError, match="reads 4 features per observation. Got 5"):
        QBSPPolicy(_pole_stump()).predict(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="forest has 2 actions but the action space has 3"):
        QBSPPolicy(_pole_stump(), action_space=gym.spaces.Discrete(3))
    with pytest.raises(ValueError, match="'epsilon' parameter of QBSPPolicy"):
        QBSPPolicy(_pole_stump(), epsilon=1.5)
    with pytest.raises(TypeError, match="expects a QBSPForest or FlatForest"):
        QBSPPolicy(object())


def test_epsilon_only_with_deterministic_false():
    policy = QBSPPolicy(_pole_stump(), epsilon=1.0, seed=0)
    batch = np.repeat(OBS[:1], 400, axis=0)  # greedy action is always 1
    assert policy.predict(batch, deterministic=True)[0].tolist() == [1] * 400
    explored = policy.predict(batch, deterministic=False)[0]
    assert 150 < int((explored == 0).sum()) < 250  # uniform over 2 actions
    assert QBSPPolicy(_pole_stump()).predict(batch, deterministic=False)[0].tolist() == [1] * 400


def test_evaluate_policy_accepts_the_wrapper():
    venv = make_vec_env("CartPole-v1", n_envs=2, seed=0)
    good, _ = evaluate_policy(QBSPPolicy(_pole_stump()), venv, n_eval_episodes=4, warn=False)
    bad, _ = evaluate_policy(QBSPPolicy(_pole_stump(flip=True)), venv, n_eval_episodes=4, warn=False)
    assert good > 100 and bad < 20


def test_wrapper_follows_a_learning_forest():
    forest = QBSPForest(2, max_leaves=8, n_particles=4, n_stages=3, window=600, seed=0)
    policy = QBSPPolicy(forest)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(600, 4)) * [1, 1, 0.1, 0.5]
    forest.partial_fit(X, PD_TEACHER.q_values(X))
    np.testing.assert_array_equal(policy.predict(X)[0], forest.act(X))


def _decision_states(env_id, actions_fn, n_steps, seed):
    """Reference: every observation an agent acts from, i.e. reset obs and non-final step obs."""
    env = gym.make(env_id)
    obs, _ = env.reset(seed=seed)
    states = [obs]
    terminal = []
    for _ in range(n_steps):
        obs, _, term, trunc, _ = env.step(actions_fn(obs))
        if term or trunc:
            terminal.append(obs)
            obs, _ = env.reset()
        states.append(obs)
    return np.array(states, dtype=np.float64), terminal


def test_record_teacher_labels_exactly_the_decision_states():
    buf = TransitionBuffer(capacity=10_000)
    env = RecordTeacher(gym.make("CartPole-v1"), PD_TEACHER, buf, batch_size=64)
    push_right = lambda obs: 1  # noqa: E731 - falls over in ~10 steps: several episode ends
    obs, _ = env.reset(seed=3)
    n_steps = 100
    for _ in range(n_steps):
        obs, _, term, trunc, _ = env.step(push_right(obs))
        if term or trunc:
            obs, _ = env.reset()
    env.flush()
    want, terminal = _decision_states("CartPole-v1", push_right, n_steps, seed=3)
    assert len(terminal) >= 5
    assert env.n_recorded == len(buf) == len(want)
    np.testing.assert_allclose(buf.states, want, rtol=0, atol=1e-7)
    np.testing.assert_allclose(buf.q_values, PD_TEACHER.q_values(want))
    for t in terminal:  # the final observation of an episode is never a decision state
        assert not np.any(np.all(np.isclose(buf.states, t, atol=0), axis=1))


def test_record_teacher_batches_feed_a_forest_and_a_failing_sink_loses_nothing():
    forest = QBSPForest(2, max_leaves=8, n_particles=4, n_stages=3, window=400, seed=0)
    env = RecordTeacher(gym.make("CartPole-v1"), PD_TEACHER, forest, batch_size=200)
    obs, _ = env.reset(seed=0)
    for _ in range(250):
        obs, _, term, trunc, _ = env.step(int(PD_TEACHER.act(obs)[0]))
        if term or trunc:
            obs, _ = env.reset()
    assert forest.n_batches_ == 1 and env.n_pending == 51
    env.close()  # flushes the partial batch
    assert forest.n_batches_ == 2 and env.n_pending == 0

    def broken(X, Q):
        raise ValueError("disk full")

    env = RecordTeacher(gym.make("CartPole-v1"), PD_TEACHER, broken, batch_size=5)
    env.reset(seed=0)
    for _ in range(3):
        env.step(0)
    with pytest.raises(ValueError, match="disk full"):
        env.step(0)  # the 5th state triggers the flush
    assert env.n_pending == 5


def test_record_teacher_parameter_errors():
    with pytest.raises(ValueError, match="'batch_size' parameter of RecordTeacher"):
        RecordTeacher(gym.make("CartPole-v1"), PD_TEACHER, TransitionBuffer(10), batch_size=0)
    with pytest.raises(TypeError, match="'sink' of RecordTeacher"):
        RecordTeacher(gym.make("CartPole-v1"), PD_TEACHER, 3)
    with pytest.raises(TypeError, match="needs n_actions"):
        RecordTeacher(gym.make("CartPole-v1"), lambda s: s, TransitionBuffer(10))


@pytest.mark.parametrize("sink", ["buffer", "forest"])
def test_record_teacher_is_recreated_from_its_spec_and_passes_both_env_checkers(sink):
    import warnings

    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    from qbsp_rl import QBSPForest

    teacher = CallableTeacher(lambda s: np.stack([-s[:, 2], s[:, 2]], axis=1), n_actions=2)
    target = TransitionBuffer(1000) if sink == "buffer" else QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2,
                                                                          seed=0)
    env = RecordTeacher(gym.make("CartPole-v1"), teacher, target, batch_size=4)
    spec = env.spec
    assert spec.additional_wrappers[-1].name == "RecordTeacher"
    assert spec.additional_wrappers[-1].kwargs["batch_size"] == 4
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        again = gym.make(spec)
        gym_check_env(again)
    # gymnasium's own notes about CartPole's unbounded Box are expected; nothing about our wrapper is
    assert not [w for w in caught if "RecordTeacher" in str(w.message) and "unwrapped" not in str(w.message)]
    assert not [w for w in caught if "recreated" in str(w.message) or "RecordConstructorArgs" in str(w.message)]
    assert isinstance(again, RecordTeacher) and again.batch_size == 4 and again.n_recorded > 0
    assert again.sink is target  # recreated feeding the same buffer or forest, not a copy nobody holds
    sb3_check_env(again)
    again.close()


def test_record_teacher_takes_an_unpicklable_logger(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from qbsp_rl import QBSPForest

    writer = SummaryWriter(str(tmp_path))  # holds thread locks: a deep copy of the arguments would fail
    forest = QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0)
    env = RecordTeacher(gym.make("CartPole-v1"), PD_TEACHER, forest, batch_size=5, logger=writer)
    env.reset(seed=0)
    for _ in range(9):
        env.step(0)
    assert [h["step"] for h in env.history] == [5, 10] and env.spec.additional_wrappers[-1].kwargs["logger"] is writer
    env.close()
