"""Everything that runs an environment: env construction, evaluation, and the collection runner.

This is the one module of qbsp-rl that steps environments. The pure fidelity metrics live in
:mod:`qbsp_rl.online.metrics`; the online loop (:mod:`qbsp_rl.online`) asks :class:`Runner` for batches of visited
states and learns them.

* :func:`evaluate` plays whole episodes with fixed seeds (episode ``k`` is reset with ``seed + k``), so two
  policies evaluated with the same seed meet the same initial states.
* :func:`collect_states` lets a teacher play (ε-)greedily and returns the visited states with their Q-vectors.
* :class:`Runner` steps a gymnasium env or an SB3 ``VecEnv`` and hands back batches of raw decision states;
  who acts at each step (teacher, student, or a DAgger mixture of both) is decided by :meth:`Runner.collect`.

Observations are always the *raw* ones the environment emits, flattened to ``(n, d)``: behind an outermost
``VecNormalize`` they are read with ``get_original_obs()``.
"""
from __future__ import annotations

import numpy as np

from .._validation import check_int, check_probability
from .teachers import SB3Teacher, Teacher, as_teacher, is_sb3_q_model

__all__ = ["evaluate", "collect_states", "make_env", "raw_vec_view", "is_vec_env", "as_actor", "Runner"]


# ------------------------------------------------------------------------------------------- envs
def is_vec_env(env) -> bool:
    """Whether ``env`` is a Stable-Baselines3 ``VecEnv`` (False when SB3 is not installed)."""
    try:
        from stable_baselines3.common.vec_env import VecEnv
    except ImportError:
        return False
    return isinstance(env, VecEnv)


def raw_vec_view(venv):
    """(get_obs, get_reward) returning raw observations and rewards of an SB3 VecEnv.

    qbsp-rl feeds policies raw observations. A ``VecNormalize`` must therefore be the outermost wrapper
    (its ``get_original_obs`` / ``get_original_reward`` give the raw values); a ``VecNormalize`` buried under
    other wrappers cannot be undone and is rejected.
    """
    from stable_baselines3.common.vec_env import VecNormalize, unwrap_vec_normalize

    if isinstance(venv, VecNormalize):
        return (lambda obs: venv.get_original_obs()), (lambda rew: venv.get_original_reward())
    if unwrap_vec_normalize(venv) is not None:
        raise ValueError(
            "qbsp-rl works on raw observations: VecNormalize must be the outermost VecEnv wrapper (or pass the "
            f"un-normalised env). Got {type(venv).__name__} wrapping a VecNormalize."
        )
    return (lambda obs: obs), (lambda rew: rew)


def make_env(env):
    """A gymnasium env from an id, or ``env`` itself; returns ``(env, owned)``.

    Examples
    --------
    >>> env, owned = make_env("CartPole-v1")
    >>> owned, env.spec.id
    (True, 'CartPole-v1')
    >>> env.close()
    """
    if isinstance(env, str):
        import gymnasium as gym

        from ..env_info import ensure_registered

        return gym.make(ensure_registered(env)), True
    if not (hasattr(env, "reset") and hasattr(env, "step")):
        raise TypeError(
            f"Expected a gymnasium env id, a gymnasium.Env or an SB3 VecEnv. Got {type(env).__name__} instead."
        )
    return env, False


# ------------------------------------------------------------------------------------------ acting
def as_actor(policy):
    """A function ``f(obs) -> actions`` for a forest, wrapper, teacher, SB3 model or callable.

    ``obs`` is a batch of *raw* observations with shape ``(k, *obs_shape)``; the result has shape ``(k,)``.
    Forests (``QBSPForest`` and ``FlatForest`` alike) and teachers receive the batch flattened to ``(k, d)``.
    SB3 Q-learning models are wrapped in :class:`~qbsp_rl.online.teachers.SB3Teacher` (which applies their
    ``VecNormalize`` statistics, if any, to the raw observations); other SB3 models are asked
    ``predict(obs, deterministic=True)``.

    Examples
    --------
    >>> import numpy as np
    >>> actor = as_actor(lambda obs: (obs[:, 0] > 0).astype(int))
    >>> actor(np.array([[1.0, 0.0], [-1.0, 0.0]])).tolist()
    [1, 0]
    """
    if is_sb3_q_model(policy):
        teacher = SB3Teacher(policy)
        return lambda obs: teacher.act(np.asarray(obs).reshape(len(obs), -1))
    if isinstance(policy, Teacher):
        return lambda obs: np.argmax(policy.q_values(np.asarray(obs).reshape(len(obs), -1)), axis=1)
    act = getattr(policy, "act", None)
    if callable(act):
        return lambda obs: np.asarray(act(np.asarray(obs, dtype=np.float64).reshape(len(obs), -1)))
    predict = getattr(policy, "predict", None)
    if callable(predict):
        def _predict(obs):
            actions, _ = predict(np.asarray(obs), deterministic=True)
            return np.asarray(actions).reshape(len(obs))
        return _predict
    if callable(policy):
        return lambda obs: np.asarray(policy(np.asarray(obs))).reshape(len(obs))
    raise TypeError(
        "evaluate() expects a forest, a QBSPPolicy, a teacher, an SB3 model or a callable obs -> action. "
        f"Got {type(policy).__name__} instead."
    )


def greedy(teacher, X) -> np.ndarray:
    """The teacher's greedy actions (ties to the lowest index); only ``q_values`` is assumed."""
    return np.argmax(teacher.q_values(X), axis=1)


def epsilon_greedy(actions, epsilon: float, n_actions: int, rng: np.random.Generator) -> np.ndarray:
    """Replace each action by a uniformly random one with probability ``epsilon``."""
    actions = np.asarray(actions, dtype=np.int64)
    if epsilon > 0.0:
        explore = rng.random(len(actions)) < epsilon
        actions = np.where(explore, rng.integers(0, n_actions, len(actions)), actions)
    return actions


# -------------------------------------------------------------------------------------- evaluation
def evaluate(policy, env, n_episodes: int = 100, seed: int = 0, *, max_steps: int | None = None,
             return_episode_rewards: bool = False, n_envs: int = 8):
    """Play ``n_episodes`` greedy episodes with fixed seeds; mean and std of the episode reward.

    Parameters
    ----------
    policy : QBSPForest, FlatForest, QBSPPolicy, Teacher, SB3 model, or callable
        Anything :func:`as_actor` accepts. Observations are passed raw (un-normalised).
    env : str, gymnasium.Env or stable_baselines3 VecEnv
        With an id, up to ``n_envs`` copies run in lockstep so that the policy is called on batches;
        episode ``k`` is reset with ``seed + k`` whichever copy plays it, so the result does not depend on
        ``n_envs``. A ``gymnasium.Env`` plays its episodes one after another with the same seeds. A VecEnv
        is seeded once with ``venv.seed(seed)`` and each sub-env plays its share of episodes (as SB3's
        ``evaluate_policy`` does); rewards are raw if a ``VecNormalize`` is outermost.
    n_episodes : int, default=100
        The paper reports reward over 100 games.
    seed : int, default=0
    max_steps : int, optional
        Truncate episodes after this many steps (for envs without a time limit).
    return_episode_rewards : bool, default=False
        Return ``(rewards, lengths)`` lists, one entry per episode, instead of ``(mean, std)``.
    n_envs : int, default=8
        Lockstep copies when ``env`` is an id.

    Returns
    -------
    (float, float) or (list of float, list of int)

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl.online.teachers import CallableTeacher
    >>> push_with_pole = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), 2)
    >>> mean, std = evaluate(push_with_pole, "CartPole-v1", n_episodes=5, seed=0)
    >>> mean > 100
    True
    """
    n_episodes = check_int(n_episodes, "n_episodes", "evaluate", low=1)
    n_envs = check_int(n_envs, "n_envs", "evaluate", low=1)
    seed = check_int(seed, "seed", "evaluate")
    max_steps = check_int(max_steps, "max_steps", "evaluate", low=1, allow_none=True)
    actor = as_actor(policy)
    if is_vec_env(env):
        if max_steps is not None:
            raise ValueError("max_steps cannot truncate the sub-envs of a VecEnv; wrap them in a TimeLimit instead.")
        rewards, lengths = _evaluate_vec(actor, env, n_episodes, seed)
    else:
        if isinstance(env, str):
            import gymnasium as gym

            from ..env_info import ensure_registered

            envs = [gym.make(ensure_registered(env)) for _ in range(min(n_envs, n_episodes))]
            owned = True
        else:
            envs, owned = [make_env(env)[0]], False
        try:
            rewards, lengths = _evaluate_gym(actor, envs, n_episodes, seed, max_steps)
        finally:
            if owned:
                for e in envs:
                    e.close()
    if return_episode_rewards:
        return rewards, lengths
    return float(np.mean(rewards)), float(np.std(rewards))


def _evaluate_gym(actor, envs, n_episodes, seed, max_steps):
    rewards = [0.0] * n_episodes
    lengths = [0] * n_episodes
    next_ep = 0
    slot_ep = [-1] * len(envs)
    slot_obs = [None] * len(envs)

    def start(i):
        nonlocal next_ep
        if next_ep >= n_episodes:
            slot_ep[i] = -1
            return
        slot_ep[i] = next_ep
        slot_obs[i], _ = envs[i].reset(seed=int(seed) + next_ep)
        next_ep += 1

    for i in range(len(envs)):
        start(i)
    while True:
        active = [i for i in range(len(envs)) if slot_ep[i] >= 0]
        if not active:
            break
        actions = actor(np.stack([np.asarray(slot_obs[i]) for i in active]))
        for i, a in zip(active, np.asarray(actions).reshape(len(active))):
            obs, r, terminated, truncated, _ = envs[i].step(_to_env_action(a))
            k = slot_ep[i]
            rewards[k] += float(r)
            lengths[k] += 1
            slot_obs[i] = obs
            if terminated or truncated or (max_steps is not None and lengths[k] >= max_steps):
                start(i)
    return rewards, lengths


def _to_env_action(a):
    a = np.asarray(a)
    return int(a) if a.ndim == 0 and np.issubdtype(a.dtype, np.integer) else a


def _evaluate_vec(actor, venv, n_episodes, seed):
    get_obs, get_rew = raw_vec_view(venv)
    n = venv.num_envs
    # Each sub-env plays a fixed share, so short episodes do not crowd out long ones.
    targets = np.array([(n_episodes + i) // n for i in range(n)], dtype=int)
    counts = np.zeros(n, dtype=int)
    cur_r = np.zeros(n)
    cur_l = np.zeros(n, dtype=int)
    rewards, lengths = [], []
    venv.seed(int(seed))
    obs = get_obs(venv.reset())
    while (counts < targets).any():
        actions = np.asarray(actor(np.asarray(obs))).reshape(n)
        new_obs, rew, dones, _ = venv.step(actions)
        rew = np.asarray(get_rew(rew), dtype=np.float64).reshape(n)
        obs = get_obs(new_obs)
        cur_r += rew
        cur_l += 1
        for i in range(n):
            if dones[i]:
                if counts[i] < targets[i]:
                    rewards.append(float(cur_r[i]))
                    lengths.append(int(cur_l[i]))
                    counts[i] += 1
                cur_r[i] = 0.0
                cur_l[i] = 0
    return rewards, lengths


# ------------------------------------------------------------------------------------- the runner
class Runner:
    """Steps a gymnasium env or an SB3 VecEnv and hands back batches of raw decision states.

    Use it as a context manager: an outermost ``VecNormalize`` has its statistics frozen
    (``training=False``) for the run and restored afterwards, and an env made from an id is closed.

    Parameters
    ----------
    env : str, gymnasium.Env or SB3 VecEnv
    rng : numpy.random.Generator
        Draws the seeds of the episodes (fresh, reproducible ones after every episode end).

    Attributes
    ----------
    n_envs : int
        States contributed per step (``num_envs`` of a VecEnv, else 1).
    finished : list of float
        Returns of the episodes that ended since the list was last cleared.

    Examples
    --------
    >>> import numpy as np
    >>> with Runner("CartPole-v1", np.random.default_rng(0)) as runner:
    ...     X = runner.collect(5, lambda x: np.zeros(len(x), dtype=int))
    >>> X.shape
    (5, 4)
    """

    def __init__(self, env, rng: np.random.Generator):
        self.rng = rng
        self.vec = is_vec_env(env)
        self.vec_normalize = None
        if self.vec:
            from stable_baselines3.common.vec_env import VecNormalize

            self.env, self.owned = env, False
            self._get_obs, self._get_rew = raw_vec_view(env)
            self.n_envs = env.num_envs
            if isinstance(env, VecNormalize):
                self.vec_normalize = env
        else:
            self.env, self.owned = make_env(env)
            self.n_envs = 1
        self._ret = np.zeros(self.n_envs)
        self.finished: list[float] = []
        self._freeze = None
        self._obs = None
        self._recorded = False  # whether the current decision states are in a batch already

    def _seed(self) -> int:
        return int(self.rng.integers(0, 2**31 - 1))

    def __enter__(self):
        if self.vec_normalize is not None:
            self._freeze = self.vec_normalize.training
            self.vec_normalize.training = False  # the run must not move the statistics a teacher relies on
        return self

    def __exit__(self, *exc):
        if self._freeze is not None:
            self.vec_normalize.training = self._freeze
        if self.owned:
            self.env.close()
        return False

    def reset(self) -> np.ndarray:
        """Start fresh episodes in every sub-env; returns the first decision states ``(n_envs, ...)``."""
        self._ret[:] = 0.0
        if self.vec:
            self.env.seed(self._seed())
            self._obs = np.asarray(self._get_obs(self.env.reset()))
        else:
            obs, _ = self.env.reset(seed=self._seed())
            self._obs = np.asarray(obs)[None]
        self._recorded = False
        return self._obs

    def step(self, actions) -> np.ndarray:
        """Advance every sub-env; returns the next decision states (reset observations after an episode ends)."""
        if self.vec:
            new_obs, rew, dones, _ = self.env.step(np.asarray(actions))
            self._ret += np.asarray(self._get_rew(rew), dtype=np.float64).reshape(self.n_envs)
            for i in np.flatnonzero(dones):
                self.finished.append(float(self._ret[i]))
                self._ret[i] = 0.0
            self._obs = np.asarray(self._get_obs(new_obs))
            self._recorded = False
            return self._obs
        a = np.asarray(actions).reshape(-1)[0]
        obs, r, terminated, truncated, _ = self.env.step(int(a) if np.issubdtype(a.dtype, np.integer) else a)
        self._ret[0] += float(r)
        if terminated or truncated:
            self.finished.append(float(self._ret[0]))
            self._ret[0] = 0.0
            # Fresh seeds from the run's generator: diverse yet reproducible episodes.
            obs, _ = self.env.reset(seed=self._seed())
        self._obs = np.asarray(obs)[None]
        self._recorded = False
        return self._obs

    def collect(self, n_states: int, act, *, limit: int | None = None) -> np.ndarray:
        """Record decision states until at least ``n_states`` are held, acting with ``act(states) -> actions``.

        The current states are recorded (once), then acted upon; the states that complete the batch are
        *not* acted upon here, so the next call acts on them with whatever ``act`` it is given (the freshly
        fitted forest, in the online loop). A VecEnv step contributes ``n_envs`` states, so a batch can hold
        up to ``n_states + n_envs - 1``; ``limit`` caps it (states beyond are visited but not returned).
        The first call resets the env.
        """
        if self._obs is None:
            self.reset()
        limit = n_states + self.n_envs - 1 if limit is None else limit
        xs, n = [], 0
        while True:
            x = np.asarray(self._obs, dtype=np.float64).reshape(self._obs.shape[0], -1)
            if not self._recorded:
                take = min(len(x), limit - n)
                xs.append(x[:take])
                n += take
                self._recorded = True
                if n >= min(n_states, limit):
                    return np.concatenate(xs)
            self.step(act(x))


def collect_states(teacher, env, n_states: int, *, seed=0, epsilon: float = 0.0, n_actions=None):
    """States visited by the teacher playing (ε-)greedily, with their Q-vectors.

    Parameters
    ----------
    teacher : Teacher or SB3 model
    env : str, gymnasium.Env or SB3 VecEnv
    n_states : int
    seed : int, default=0
        Seeds the episodes and the ε draws.
    epsilon : float, default=0.0
    n_actions : int, optional
        For teachers that carry no action space.

    Returns
    -------
    states : ndarray (n_states, d)
        Raw observations.
    q_values : ndarray (n_states, m)

    Examples
    --------
    >>> from qbsp_rl.online.teachers import CallableTeacher
    >>> t = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), 2)
    >>> X, Q = collect_states(t, "CartPole-v1", 50, seed=0)
    >>> X.shape, Q.shape
    ((50, 4), (50, 2))
    """
    teacher = as_teacher(teacher, n_actions)
    n_states = check_int(n_states, "n_states", "collect_states", low=1)
    epsilon = check_probability(epsilon, "epsilon", "collect_states")
    rng = np.random.default_rng(seed)
    with Runner(env, rng) as runner:
        X = runner.collect(n_states, lambda x: epsilon_greedy(greedy(teacher, x), epsilon, teacher.n_actions, rng),
                           limit=n_states)
    return X, teacher.q_values(X)
