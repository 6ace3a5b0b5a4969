"""Linear models of gymnasium environments whose state can be set, and how wrong they are.

:func:`verify_linear` proves properties of ``s' = A s + B[:, a]``. For a gymnasium environment whose
``unwrapped.state`` holds the observation (CartPole, MountainCar, ...), :func:`linearize_env` builds
that model by central finite differences of the environment's own ``step`` around an operating
point ``x0``: ``A = ∂f/∂s (x0)`` and ``B[:, a] = f(x0, a) - A x0``, so the model is exact at ``x0``
for every action. :func:`linearization_error` then measures, on states the policy actually visits,
the one-step error ``f(s, a) - (A s + B[:, a])`` and the open-loop drift of ``k``-step predictions:
a proof about the linear model says something about the environment only where these are small.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["linearize_env", "env_step", "linearization_error", "LinearizationError"]


def _env(env):
    if isinstance(env, str):
        import gymnasium as gym

        env = gym.make(env)
    base = getattr(env, "unwrapped", env)
    base.reset(seed=0)  # some environments create their state (and np_random) in reset
    if not hasattr(base, "state"):
        raise TypeError(
            f"linearize_env needs an environment whose 'unwrapped.state' can be set (CartPole, MountainCar, "
            f"...). Got {type(base).__name__}, which has no 'state' attribute."
        )
    return env, base


def env_step(env, s, a) -> np.ndarray:
    """The environment's next state from state ``s`` under action ``a``: the unwrapped environment's own
    ``step`` (no time limit or other wrappers)."""
    _, base = _env(env) if isinstance(env, str) else (env, getattr(env, "unwrapped", env))
    base.state = np.array(s, dtype=np.float64)
    base.step(int(a))
    return np.array(base.state, dtype=np.float64).ravel()


def linearize_env(env, x0, *, step: float = 1e-6, n_actions=None):
    """Affine model ``s' ≈ A s + B[:, a]`` of a discrete-action environment around ``x0``.

    Parameters
    ----------
    env : str or gymnasium.Env
        An id (``"MountainCar-v0"``) or an environment whose ``unwrapped.state`` is the state.
    x0 : (d,) array
        Operating point.
    step : float, default 1e-6
        Finite-difference step (relative to ``max(1, |x0_j|)``).
    n_actions : int, optional
        Default: the action space's ``n``.

    Returns
    -------
    A : ndarray (d, d)
        The Jacobian of the step at ``x0``, averaged over the actions (for control-affine
        environments such as CartPole and MountainCar it does not depend on the action).
    B : ndarray (d, m)
        ``f(x0, a) - A x0``: the model reproduces every action's step exactly at ``x0``.

    Examples
    --------
    >>> A, B = linearize_env("CartPole-v1", [0.0, 0.0, 0.0, 0.0])  # doctest: +SKIP
    >>> from qbsp_rl.verify import cartpole_linearization
    >>> bool(np.allclose(A, cartpole_linearization()[0], atol=1e-6))  # doctest: +SKIP
    True
    """
    env, base = _env(env)
    x0 = np.asarray(x0, dtype=np.float64).ravel()
    m = int(env.action_space.n if n_actions is None else n_actions)
    d = x0.shape[0]
    if not (isinstance(step, float) and step > 0):
        raise ValueError(f"'step' must be a float > 0. Got {step!r} instead.")
    Js = []
    for a in range(m):
        J = np.empty((d, d))
        for j in range(d):
            h = step * max(1.0, abs(x0[j]))
            e = np.zeros(d)
            e[j] = h
            J[:, j] = (env_step(env, x0 + e, a) - env_step(env, x0 - e, a)) / (2 * h)
        Js.append(J)
    A = np.mean(Js, axis=0)
    B = np.stack([env_step(env, x0, a) - A @ x0 for a in range(m)], axis=1)
    return A, B


@dataclass(frozen=True)
class LinearizationError:
    """Errors of a linear model on visited (state, action) pairs.

    Attributes
    ----------
    one_step_rms, one_step_max : ndarray (d,)
        Per feature, of ``f(s, a) - (A s + B[:, a])``.
    step_rms : ndarray (d,)
        RMS of the true one-step change ``f(s, a) - s``, the scale the error is to be compared with.
    relative : float
        ``|| one-step error || / || one-step change ||`` over all pairs (Frobenius).
    relative_per_feature : ndarray (d,)
        ``one_step_rms / step_rms``: how wrong the model's prediction of each feature's change is,
        relative to the change itself (1 means as wrong as the change is large).
    horizon_drift : dict
        ``k -> RMS over start states of the k-step open-loop prediction error`` (recorded actions),
        per feature, for the requested horizons.
    by_distance : list of (float, float, float)
        ``(distance quantile upper edge, relative one-step error, share of pairs)`` in bins of the
        scaled distance from the operating point.
    """

    one_step_rms: np.ndarray
    one_step_max: np.ndarray
    step_rms: np.ndarray
    relative: float
    relative_per_feature: np.ndarray
    horizon_drift: dict
    by_distance: list


def linearization_error(env, A, B, trajectories, *, x0=None, horizons=(10, 50)) -> LinearizationError:
    """Measure a linear model against the environment along recorded trajectories.

    Parameters
    ----------
    env : str or gymnasium.Env
    A, B : arrays from :func:`linearize_env`
    trajectories : list of (states (n + 1, d), actions (n,))
        E.g. a teacher's greedy episodes.
    x0 : (d,) array, optional
        Operating point, for the by-distance breakdown (distance scaled by each feature's spread).
    horizons : tuple of int
        Open-loop prediction horizons.

    Returns
    -------
    LinearizationError
    """
    env, _ = _env(env)
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    S, Y, P = [], [], []
    drift = {int(k): [] for k in horizons}
    for states, actions in trajectories:
        states, actions = np.asarray(states, dtype=np.float64), np.asarray(actions, dtype=np.int64)
        if states.shape[0] != actions.shape[0] + 1:
            raise ValueError(
                f"Each trajectory needs n + 1 states for n actions. Got {states.shape[0]} states and "
                f"{actions.shape[0]} actions."
            )
        for t, a in enumerate(actions):
            s = states[t]
            y = env_step(env, s, a)
            S.append(s)
            Y.append(y)
            P.append(A @ s + B[:, a])
        for k in drift:
            for t0 in range(0, actions.shape[0] - k, max(1, k // 2)):
                s = states[t0].copy()
                for t in range(t0, t0 + k):
                    s = A @ s + B[:, actions[t]]
                drift[k].append(s - states[t0 + k])
    S, Y, P = np.array(S), np.array(Y), np.array(P)
    err = Y - P
    change = Y - S
    rel = float(np.linalg.norm(err) / max(np.linalg.norm(change), 1e-300))
    bins = []
    if x0 is not None:
        spread = S.std(axis=0) + 1e-12
        dist = np.max(np.abs(S - np.asarray(x0)) / spread, axis=1)
        edges = np.quantile(dist, [0.25, 0.5, 0.75, 1.0])
        lo = -np.inf
        for hi in edges:
            sel = (dist > lo) & (dist <= hi)
            if sel.any():
                bins.append((float(hi), float(np.linalg.norm(err[sel]) / max(np.linalg.norm(change[sel]), 1e-300)),
                             float(sel.mean())))
            lo = hi
    rms, step_rms = np.sqrt(np.mean(err**2, axis=0)), np.sqrt(np.mean(change**2, axis=0))
    return LinearizationError(
        one_step_rms=rms, one_step_max=np.abs(err).max(axis=0), step_rms=step_rms, relative=rel,
        relative_per_feature=rms / np.maximum(step_rms, 1e-300),
        horizon_drift={k: (np.sqrt(np.mean(np.array(v) ** 2, axis=0)) if v else None) for k, v in drift.items()},
        by_distance=bins,
    )
