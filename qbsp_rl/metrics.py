"""Fidelity (MAE, RMSE, action agreement) and per-episode reward.

:func:`fidelity` implements the paper's regression metrics exactly (Sec. V-A, eqs. (3)-(4)): with
``n`` states and ``m`` actions,

.. math::

    \\mathrm{MAE} = \\frac{1}{mn} \\sum_{a} \\sum_{j=1}^{n} |Q(s_j, a) - Q^*(s_j, a)|, \\qquad
    \\mathrm{RMSE} = \\sqrt{\\frac{1}{mn} \\sum_{a} \\sum_{j=1}^{n} (Q(s_j, a) - Q^*(s_j, a))^2},

plus the fraction of states on which both pick the same greedy action (ties to the lowest index, as
:meth:`QBSPForest.act` does). The paper notes that small regression error need not give a good policy,
which is why agreement and :func:`evaluate` (reward over 100 games, its "APER") matter.

:func:`evaluate` plays whole episodes with fixed seeds (episode ``k`` is reset with ``seed + k``), so two
policies evaluated with the same seed meet the same initial states.
"""
from __future__ import annotations

import numpy as np

__all__ = ["fidelity", "mae", "rmse", "agreement", "evaluate"]


def _pair(q_teacher, q_student):
    qt = np.asarray(q_teacher, dtype=np.float64)
    qs = np.asarray(q_student, dtype=np.float64)
    if qt.ndim == 1:
        qt = qt[None, :]
    if qs.ndim == 1:
        qs = qs[None, :]
    if qt.ndim != 2 or qt.shape != qs.shape:
        raise ValueError(
            "Expected teacher and student Q-values of the same shape (n, m). "
            f"Got {np.shape(q_teacher)} and {np.shape(q_student)} instead."
        )
    if qt.shape[0] == 0 or qt.shape[1] == 0:
        raise ValueError(f"Expected at least one state and one action. Got shape {qt.shape} instead.")
    if not (np.all(np.isfinite(qt)) and np.all(np.isfinite(qs))):
        raise ValueError("Q-values must be finite. Got NaN or inf.")
    return qt, qs


def mae(q_teacher, q_student) -> float:
    """Mean absolute error over all states and actions, the paper's eq. (3).

    Examples
    --------
    >>> mae([[1.0, 2.0]], [[1.5, 1.0]])
    0.75
    """
    qt, qs = _pair(q_teacher, q_student)
    return float(np.abs(qs - qt).mean())


def rmse(q_teacher, q_student) -> float:
    """Root mean squared error over all states and actions, the paper's eq. (4).

    Examples
    --------
    >>> rmse([[0.0, 0.0]], [[3.0, 4.0]]) == (12.5) ** 0.5
    True
    """
    qt, qs = _pair(q_teacher, q_student)
    return float(np.sqrt(((qs - qt) ** 2).mean()))


def agreement(q_teacher, q_student) -> float:
    """Fraction of states where the greedy actions agree (argmax ties go to the lowest index).

    Examples
    --------
    >>> agreement([[1.0, 0.0], [0.0, 1.0]], [[2.0, 1.0], [5.0, 1.0]])
    0.5
    """
    qt, qs = _pair(q_teacher, q_student)
    return float(np.mean(np.argmax(qt, axis=1) == np.argmax(qs, axis=1)))


def fidelity(q_teacher, q_student) -> dict:
    """MAE (eq. 3), RMSE (eq. 4) and action agreement of a student's Q-values against a teacher's.

    Parameters
    ----------
    q_teacher, q_student : array-like of shape (n, m)
        Q-values of the same ``n`` states for all ``m`` actions (a single row ``(m,)`` is accepted).

    Returns
    -------
    dict
        ``{"mae": float, "rmse": float, "agreement": float}``.

    Examples
    --------
    >>> fidelity([[1.0, 0.0], [0.0, 1.0]], [[1.0, 2.0], [0.0, 1.0]])
    {'mae': 0.5, 'rmse': 1.0, 'agreement': 0.5}
    """
    qt, qs = _pair(q_teacher, q_student)
    err = qs - qt
    return {
        "mae": float(np.abs(err).mean()),
        "rmse": float(np.sqrt((err ** 2).mean())),
        "agreement": float(np.mean(np.argmax(qt, axis=1) == np.argmax(qs, axis=1))),
    }


# ---------------------------------------------------------------------------------------- acting
def _is_sb3_q_model(obj) -> bool:
    from .teachers import _is_sb3_q_model as check

    return check(obj)


def as_actor(policy):
    """A function ``f(obs) -> actions`` for a forest, wrapper, teacher, SB3 model or callable.

    ``obs`` is a batch of *raw* observations with shape ``(k, *obs_shape)``; the result has shape ``(k,)``.
    Forests and teachers receive the batch flattened to ``(k, d)``. SB3 Q-learning models are wrapped in
    :class:`~qbsp_rl.teachers.SB3Teacher` (which applies their ``VecNormalize`` statistics, if any, to the
    raw observations); other SB3 models are asked ``predict(obs, deterministic=True)``.
    """
    from .teachers import Teacher, SB3Teacher

    if _is_sb3_q_model(policy):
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


def _is_vec_env(env) -> bool:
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
    """A gymnasium env from an id, or ``env`` itself; returns ``(env, owned)``."""
    if isinstance(env, str):
        import gymnasium as gym

        return gym.make(env), True
    if not (hasattr(env, "reset") and hasattr(env, "step")):
        raise TypeError(
            f"Expected a gymnasium env id, a gymnasium.Env or an SB3 VecEnv. Got {type(env).__name__} instead."
        )
    return env, False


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
    >>> from qbsp_rl.teachers import CallableTeacher
    >>> push_with_pole = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), 2)
    >>> mean, std = evaluate(push_with_pole, "CartPole-v1", n_episodes=5, seed=0)
    >>> mean > 100
    True
    """
    for name, val, lo in (("n_episodes", n_episodes, 1), ("n_envs", n_envs, 1)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise ValueError(f"The '{name}' parameter of evaluate must be an int >= {lo}. Got {val!r} instead.")
    if max_steps is not None and (not isinstance(max_steps, (int, np.integer)) or max_steps < 1):
        raise ValueError(f"The 'max_steps' parameter of evaluate must be None or an int >= 1. Got {max_steps!r}.")
    actor = as_actor(policy)
    if _is_vec_env(env):
        if max_steps is not None:
            raise ValueError("max_steps cannot truncate the sub-envs of a VecEnv; wrap them in a TimeLimit instead.")
        rewards, lengths = _evaluate_vec(actor, env, n_episodes, seed)
    else:
        if isinstance(env, str):
            import gymnasium as gym

            envs = [gym.make(env) for _ in range(min(n_envs, n_episodes))]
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
