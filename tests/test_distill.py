"""The distillation loop: who acts, what is labelled, logging, selection, interruption, env kinds."""
import warnings

import gymnasium as gym
import numpy as np
import pytest

from qbsp_rl import collect_states, distill
from qbsp_rl.model.forest import QBSPForest
from qbsp_rl import evaluate
from qbsp_rl.online.teachers import CallableTeacher

TINY = dict(max_leaves=8, n_particles=4, n_stages=3, window=1000)


def _pd(s):
    # a decent CartPole controller (~490 reward): push towards where the pole falls
    g = s[:, 2] + s[:, 3]
    return np.stack([-g, g], axis=1)


class CountingTeacher(CallableTeacher):
    """Counts single-state queries (the acting calls; labelling asks for a whole batch at once)."""

    def __init__(self):
        super().__init__(_pd, n_actions=2)
        self.acting_calls = 0

    def q_values(self, states):
        if np.asarray(states).ndim == 2 and len(states) == 1:
            self.acting_calls += 1
        return super().q_values(states)


class SpyForest(QBSPForest):
    """The real forest, remembering every batch it was given."""

    def partial_fit(self, states, q_values):
        self.__dict__.setdefault("batches", []).append((np.array(states), np.array(q_values)))
        return super().partial_fit(states, q_values)


def test_teacher_mode_the_teacher_plays_and_every_state_is_labelled():
    t = CountingTeacher()
    f = distill(t, "CartPole-v1", SpyForest(2, seed=0, **TINY), n_transitions=1300, batch_size=500,
                mode="teacher", seed=0, progress=False, eval_every=None)
    assert [len(x) for x, _ in f.batches] == [500, 500, 300]  # the last, partial batch is learned too
    assert t.acting_calls == 1299  # every step but the last is a teacher decision
    for x, q in f.batches:
        np.testing.assert_array_equal(q, _pd(x))
    assert f.n_batches_ == 3


class _ActionLog(gym.Wrapper):
    """Remembers every (observation, action) the env was stepped with."""

    def __init__(self, env):
        super().__init__(env)
        self.log = []

    def reset(self, **kw):
        obs, info = self.env.reset(**kw)
        self._obs = obs
        return obs, info

    def step(self, action):
        self.log.append((np.array(self._obs), int(action)))
        obs, r, term, trunc, info = self.env.step(action)
        self._obs = obs
        return obs, r, term, trunc, info


def _off_greedy(env):
    obs = np.stack([o for o, _ in env.log])
    acts = np.array([a for _, a in env.log])
    return float(np.mean(acts != _pd(obs).argmax(1)))


def test_teacher_mode_is_the_greedy_teacher_and_epsilon_explores():
    """By default the teacher plays greedily (the paper); ``epsilon=0.2`` replaces a fifth of the actions by
    uniform ones (a tenth differ from the teacher's with two actions), in both modes' teacher steps."""
    kw = dict(n_transitions=2000, batch_size=1000, seed=0, progress=False, eval_every=None)
    env = _ActionLog(gym.make("CartPole-v1"))
    distill(CountingTeacher(), env, QBSPForest(2, seed=0, **TINY), mode="teacher", **kw)
    assert _off_greedy(env) == 0.0
    env = _ActionLog(gym.make("CartPole-v1"))
    distill(CountingTeacher(), env, QBSPForest(2, seed=0, **TINY), mode="teacher", epsilon=0.2, **kw)
    assert 0.07 < _off_greedy(env) < 0.13  # 0.1 expected; binomial s.d. over 2,000 steps 0.007
    env = _ActionLog(gym.make("CartPole-v1"))
    distill(CountingTeacher(), env, QBSPForest(2, seed=0, **TINY), mode="dagger", beta=0.0, epsilon=0.2, **kw)
    assert 0.07 < _off_greedy(env) < 0.13


def test_dagger_beta_one_hands_over_after_the_first_batch():
    t = CountingTeacher()
    f = distill(t, "CartPole-v1", SpyForest(2, seed=0, **TINY), n_transitions=1500, batch_size=500,
                mode="dagger", seed=0, progress=False, eval_every=None)
    assert t.acting_calls == 499  # only the first batch is teacher-played
    for x, q in f.batches:  # the forest's own states are still labelled by the teacher
        np.testing.assert_array_equal(q, _pd(x))


def test_dagger_beta_mixes_per_step():
    t = CountingTeacher()
    distill(t, "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=1500, batch_size=500, mode="dagger",
            beta=0.5, seed=0, progress=False, eval_every=None)
    assert 499 + 400 < t.acting_calls < 499 + 600  # about half of the 1000 later steps
    t = CountingTeacher()
    distill(t, "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=1500, batch_size=500, mode="dagger",
            beta=lambda i: 0.0 if i < 2 else 1.0, seed=0, progress=False, eval_every=None)
    assert t.acting_calls == 999  # teacher through batch 1, forest from batch 2


def test_same_seed_same_forest():
    kw = dict(n_transitions=1000, batch_size=500, mode="dagger", progress=False)
    a = distill(CallableTeacher(_pd, 2), "CartPole-v1", QBSPForest(2, seed=1, **TINY), seed=3, **kw)
    b = distill(CallableTeacher(_pd, 2), "CartPole-v1", QBSPForest(2, seed=1, **TINY), seed=3, **kw)
    X = np.random.default_rng(0).normal(size=(200, 4)) * [1, 1, 0.1, 0.5]
    np.testing.assert_array_equal(a.predict(X), b.predict(X))


@pytest.mark.slow
def test_dagger_distillation_plays_cartpole():
    # A seeded end-to-end floor: random play scores ~22; a label/action mix-up stays far below 100.
    rewards = []
    for seed in range(3):
        forest = QBSPForest(2, seed=seed, max_leaves=16, n_particles=6, n_stages=4, window=2000, ranking_weight=0.9)
        forest = distill(CallableTeacher(_pd, 2), "CartPole-v1", forest, n_transitions=2000, batch_size=500,
                         mode="dagger", seed=seed, progress=False, eval_every=None)
        rewards.append(evaluate(forest, "CartPole-v1", n_episodes=20, seed=0)[0])
    assert np.mean(rewards) >= 150  # measured 195, 214, 310 (the teacher: 492)


def test_tensorboard_logs_read_back(tmp_path):
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    seen = []
    distill(CallableTeacher(_pd, 2), "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=1500,
            batch_size=500, eval_every=1000, eval_episodes=2, holdout=300, logger=str(tmp_path), seed=0,
            progress=False, callback=lambda info: seen.append((info["transitions"], dict(info["metrics"]))))
    acc = ea.EventAccumulator(str(tmp_path), size_guidance={ea.TENSORS: 0, ea.SCALARS: 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"distill/mae", "distill/rmse", "distill/agreement", "distill/n_leaves", "distill/reward",
            "distill/holdout_mae", "distill/n_leaves_max"} <= tags
    assert [e.step for e in acc.Scalars("distill/n_leaves")] == [500, 1000, 1500]
    assert [e.step for e in acc.Scalars("distill/mae")] == [1000, 1500]  # prequential: from the 2nd batch
    assert [e.step for e in acc.Scalars("distill/reward")] == [1000, 1500]  # every 1000 and at the end
    for step, metrics in seen:
        for name, value in metrics.items():
            logged = {e.step: e.value for e in acc.Scalars(f"distill/{name}")}
            assert logged[step] == pytest.approx(value, rel=1e-6), name
    text = acc.Tensors("hparams/text_summary")[0].tensor_proto.string_val[0].decode()
    assert "| mode | dagger |" in text and "| forest.max_leaves | 8 |" in text


def test_select_best_returns_a_top_evaluated_iterate():
    log = []
    f = distill(CallableTeacher(_pd, 2), "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=2000,
                batch_size=250, eval_every=250, eval_episodes=3, holdout=0, select_best=True, seed=1,
                progress=False, callback=lambda i: log.append((i["metrics"]["reward"], i["batch"])))
    rewards = np.array([r for r, _ in log])
    assert len(set(rewards)) > 1  # otherwise the test could not tell selection from "last"
    # the finalists: the three best evaluations (ties: earlier first) and the last iterate; the one returned
    # is one of them
    order = sorted(range(len(log)), key=lambda i: (-rewards[i], i))[:3]
    assert f.n_batches_ in {log[i][1] for i in order} | {log[-1][1]}


@pytest.mark.parametrize("last_fresh, chosen", [(40.0, 2), (60.0, 4)])
def test_finalists_are_replayed_on_fresh_episodes(monkeypatch, last_fresh, chosen):
    """The iterate with the best fresh-episode reward among the top evaluations and the last iterate is
    returned, not the one whose evaluation was luckiest; ties keep the earlier iterate."""
    import qbsp_rl.online._evaluation as evaluation_mod

    class Stub:
        def __init__(self, i):
            self.i = i

        def flat(self):
            return self

    periodic = {0: 10.0, 1: 50.0, 2: 40.0, 3: 45.0, 4: 20.0}  # iterates 1, 3, 2 are the finalists, 4 the last
    fresh = {1: 30.0, 3: 44.0, 2: 44.0, 4: last_fresh}  # 3 and 2 tie: 2 is the earlier one
    calls = []

    def fake_evaluate(policy, env, n_episodes, seed):
        calls.append((policy.i, n_episodes, seed))
        return (periodic if n_episodes == 10 else fresh)[policy.i], 0.0

    monkeypatch.setattr(evaluation_mod, "evaluate", fake_evaluate)
    monkeypatch.setattr(evaluation_mod.copy, "deepcopy", lambda x: x)
    ev = evaluation_mod._Evaluation("env", every=100, episodes=10, seed=7, holdout=0, select_best=True)
    for i in range(5):
        ev(Stub(i), 100 * (i + 1))
    assert ev.best.i == 1 and ev.best_reward == 50.0  # before the replay: the top evaluation
    info = ev.select()
    assert ev.best.i == chosen and ev.best_reward == max(44.0, last_fresh)
    assert info["selection_transitions"] == [200, 400, 300, 500]
    assert info["selection_rewards"] == [30.0, 44.0, 44.0, last_fresh]
    replays = calls[5:]
    assert sorted(i for i, _, _ in replays) == [1, 2, 3, 4]
    assert all(n == 30 and seed == 17 for _, n, seed in replays)  # fresh seeds: after the evaluation's own
    assert ev.select() is None  # once


def test_the_last_iterate_is_not_replayed_twice(monkeypatch):
    """When the last evaluated iterate is already a finalist it is played once."""
    import qbsp_rl.online._evaluation as evaluation_mod

    class Stub:
        def __init__(self, i):
            self.i = i

        def flat(self):
            return self

    calls = []

    def fake_evaluate(policy, env, n_episodes, seed):
        calls.append(policy.i)
        return float(policy.i), 0.0  # later iterates evaluate better: the last is the top finalist

    monkeypatch.setattr(evaluation_mod, "evaluate", fake_evaluate)
    monkeypatch.setattr(evaluation_mod.copy, "deepcopy", lambda x: x)
    ev = evaluation_mod._Evaluation("env", every=100, episodes=10, seed=7, holdout=0, select_best=True)
    for i in range(5):
        ev(Stub(i), 100 * (i + 1))
    info = ev.select()
    assert sorted(calls[5:]) == [2, 3, 4] and info["selection_transitions"] == [500, 400, 300]
    assert ev.best.i == 4


def test_callback_false_stops_and_keyboard_interrupt_returns_the_last_fitted_forest():
    f = distill(CallableTeacher(_pd, 2), "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=5000,
                batch_size=250, seed=0, progress=False, eval_every=None, callback=lambda info: False)
    assert f.n_batches_ == 1

    def interrupt(info):
        if info["batch"] == 2:
            raise KeyboardInterrupt

    with pytest.warns(RuntimeWarning, match="interrupted after 500 transitions"):
        f = distill(CallableTeacher(_pd, 2), "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=5000,
                    batch_size=250, seed=0, progress=False, eval_every=None, callback=interrupt)
    assert f.n_batches_ == 2


class InterruptedForest(QBSPForest):
    """A real forest whose fit number ``interrupt_at`` (0-based) is interrupted halfway (inside the SMC)."""

    interrupt_at = 2

    def _fit_batch(self, *args, **kwargs):
        if getattr(self, "_n_batches", 0) == self.interrupt_at:
            raise KeyboardInterrupt
        return super()._fit_batch(*args, **kwargs)


def test_ctrl_c_inside_a_fit_keeps_the_previous_forest():
    seen = {}

    def remember(info):
        seen["pred"] = info["forest"].predict(np.zeros((3, 4)))

    with pytest.warns(RuntimeWarning, match="interrupted"):
        f = distill(CallableTeacher(_pd, 2), "CartPole-v1", InterruptedForest(2, seed=0, **TINY),
                    n_transitions=5000, batch_size=250, seed=0, progress=False, eval_every=None, callback=remember)
    assert f.n_batches_ == 2
    np.testing.assert_array_equal(f.predict(np.zeros((3, 4))), seen["pred"])
    first = InterruptedForest(2, seed=0, **TINY)
    first.interrupt_at = 0
    with pytest.raises(KeyboardInterrupt, match="before the first batch was learned"):  # nothing to return
        distill(CallableTeacher(_pd, 2), "CartPole-v1", first, n_transitions=100, batch_size=50, seed=0,
                progress=False, eval_every=None)


def test_gym_env_objects_and_vec_envs():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    f = distill(CallableTeacher(_pd, 2), gym.make("CartPole-v1"), SpyForest(2, seed=0, **TINY), n_transitions=600,
                batch_size=300, eval_every=300, eval_episodes=2, holdout=100, select_best=False, seed=0,
                progress=False)
    assert sum(len(x) for x, _ in f.batches) == 600
    venv = make_vec_env("CartPole-v1", n_envs=3, seed=0)
    f = distill(CallableTeacher(_pd, 2), venv, SpyForest(2, seed=0, **TINY), n_transitions=700, batch_size=300,
                seed=0, progress=False, eval_every=None)
    assert [len(x) for x, _ in f.batches] == [300, 300, 100]  # 3 states per step, cut to exactly 700


def test_vecnormalize_env_raw_states_and_frozen_statistics():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    kw = dict(n_transitions=600, batch_size=300, mode="teacher", seed=0, progress=False)
    raw = distill(CallableTeacher(_pd, 2), make_vec_env("CartPole-v1", n_envs=2, seed=0),
                  SpyForest(2, seed=0, **TINY), **kw)
    vn = VecNormalize(make_vec_env("CartPole-v1", n_envs=2, seed=0), norm_reward=False)
    vn.reset()
    for _ in range(30):
        vn.step(np.array([0, 1]))
    mean, count = vn.obs_rms.mean.copy(), vn.obs_rms.count
    normed = distill(CallableTeacher(_pd, 2), vn, SpyForest(2, seed=0, **TINY), **kw)
    for (xa, _), (xb, _) in zip(raw.batches, normed.batches):
        np.testing.assert_allclose(xa, xb, atol=1e-6)  # the forest saw raw observations, not normalised ones
    assert vn.training is True  # restored
    np.testing.assert_array_equal(vn.obs_rms.mean, mean)
    assert vn.obs_rms.count == count  # frozen during the run


def test_sb3_models_are_wrapped_automatically():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3 import DQN

    model = DQN("MlpPolicy", "CartPole-v1", seed=0, device="cpu")
    f = distill(model, "CartPole-v1", SpyForest(2, seed=0, **TINY), n_transitions=400, batch_size=200,
                mode="teacher", seed=0, progress=False, eval_every=None)
    from qbsp_rl.online.teachers import SB3Teacher

    x, q = f.batches[0]
    np.testing.assert_allclose(q, SB3Teacher(model).q_values(x), atol=1e-6)


def test_collect_states_is_teacher_played_and_seeded():
    X, Q = collect_states(CallableTeacher(_pd, 2), "CartPole-v1", 300, seed=4)
    X2, _ = collect_states(CallableTeacher(_pd, 2), "CartPole-v1", 300, seed=4)
    np.testing.assert_array_equal(X, X2)
    np.testing.assert_array_equal(Q, _pd(X))
    assert X.shape == (300, 4)


def test_parameter_errors():
    t = CallableTeacher(_pd, 2)
    with pytest.raises(ValueError, match="'mode' parameter of distill must be one of"):
        distill(t, "CartPole-v1", mode="viper")
    with pytest.raises(ValueError, match="'beta' parameter of distill only applies to mode='dagger'"):
        distill(t, "CartPole-v1", mode="teacher", beta=0.5)
    with pytest.raises(ValueError, match="'beta' parameter of distill must be a float in \\[0, 1\\]. Got 2"):
        distill(t, "CartPole-v1", beta=2)
    with pytest.raises(ValueError, match="select_best=True needs eval_every"):
        distill(t, "CartPole-v1", select_best=True, eval_every=None)
    with pytest.raises(ValueError, match="'batch_size' parameter of distill must be an int >= 1. Got 0"):
        distill(t, "CartPole-v1", batch_size=0)
    with pytest.raises(ValueError, match="forest has 3 actions but the teacher has 2"):
        distill(t, "CartPole-v1", QBSPForest(3))
    with pytest.raises(ValueError, match="beta schedule must return a float in \\[0, 1\\]. Got 3 at batch 1"):
        distill(t, "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=200, batch_size=100,
                beta=lambda i: 3, progress=False, eval_every=None)
    with pytest.raises(TypeError, match="'logger' parameter of distill must be"):
        distill(t, "CartPole-v1", logger=42)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a valid call emits nothing
        distill(t, "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=100, batch_size=100, progress=False, eval_every=None)


@pytest.mark.parametrize("kind", ["summary_writer", "sb3_logger", "torchrl_logger"])
def test_every_logger_kind_writes_the_same_tags(kind, tmp_path):
    ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
    if kind == "summary_writer":
        from torch.utils.tensorboard import SummaryWriter

        logger, logdir = SummaryWriter(log_dir=str(tmp_path)), tmp_path
    elif kind == "sb3_logger":
        pytest.importorskip("stable_baselines3")
        from stable_baselines3.common.logger import configure

        logger, logdir = configure(str(tmp_path), ["tensorboard"]), tmp_path
    else:
        pytest.importorskip("torchrl")
        from torchrl.record.loggers import TensorboardLogger

        logger = TensorboardLogger(exp_name="run", log_dir=str(tmp_path))
        logdir = tmp_path / "run"
    distill(CallableTeacher(_pd, 2), "CartPole-v1", QBSPForest(2, seed=0, **TINY), n_transitions=600,
            batch_size=300, seed=0, progress=False, eval_every=None, logger=logger)
    if hasattr(logger, "flush"):
        logger.flush()
    acc = ea.EventAccumulator(str(logdir))
    acc.Reload()
    assert [e.step for e in acc.Scalars("distill/n_leaves")] == [300, 600]
    assert [e.step for e in acc.Scalars("distill/mae")] == [600]
    assert "hparams/text_summary" in acc.Tags()["tensors"]


def test_the_default_budget_follows_the_environment(monkeypatch):
    """``n_transitions=None`` (the default) is the env id's budget: 30,000, or the slow simulators' own
    (``_defaults.ENV_N_TRANSITIONS``, highway-env's 20,000); an explicit budget wins."""
    from qbsp_rl import _defaults

    assert _defaults.n_transitions_for("highway-fast-v0") == 20_000
    assert _defaults.n_transitions_for("CartPole-v1") == _defaults.DISTILL["n_transitions"] == 30_000
    monkeypatch.setitem(_defaults.ENV_N_TRANSITIONS, "CartPole-v1", 600)
    kw = dict(batch_size=300, eval_every=None, progress=False)
    f = distill(CallableTeacher(_pd, n_actions=2), "CartPole-v1", SpyForest(2, seed=0, **TINY), **kw)
    assert sum(len(b[0]) for b in f.batches) == 600
    f = distill(CallableTeacher(_pd, n_actions=2), "CartPole-v1", SpyForest(2, seed=0, **TINY), n_transitions=300,
                **kw)
    assert sum(len(b[0]) for b in f.batches) == 300
