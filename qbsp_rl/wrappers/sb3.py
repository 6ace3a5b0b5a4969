"""The forest as a Stable-Baselines3 policy, and a gymnasium wrapper that labels visited states.

* :class:`QBSPPolicy` answers SB3's ``PolicyPredictor`` contract,
  ``predict(observation, state=None, episode_start=None, deterministic=True) -> (actions, state)``, so a
  forest can be passed wherever SB3 expects a model for acting, e.g.
  ``stable_baselines3.common.evaluation.evaluate_policy``. It needs neither torch nor a features
  extractor: the forest reads the raw observation vector.
* :class:`RecordTeacher` is a ``gymnasium.Wrapper`` that records every state the wrapped env hands to
  the agent, labels them with a teacher's Q-vectors and feeds a :class:`~qbsp_rl.model.buffer.TransitionBuffer`
  or a forest (through the shared :class:`~qbsp_rl.online.OnlineStep`, with the same metrics and tags as
  :func:`qbsp_rl.distill`), so a hand-written training loop distills without SB3 or TorchRL. It records its
  constructor arguments (``gymnasium.utils.RecordConstructorArgs``, by reference), so ``gym.make(env.spec)``
  recreates it feeding the same sink.
"""
from __future__ import annotations

import numpy as np

try:
    import gymnasium as gym
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError('qbsp_rl.wrappers.sb3 needs gymnasium: pip install "qbsp-rl[sb3]"') from exc

from .. import _defaults
from .._validation import ParameterValueError, check_int, check_probability
from ..model.buffer import TransitionBuffer
from ..online import OnlineStep
from ..online.teachers import as_teacher

__all__ = ["QBSPPolicy", "RecordTeacher"]


def _check_forest(forest, owner):
    if not (callable(getattr(forest, "act", None)) and callable(getattr(forest, "predict", None))):
        raise TypeError(f"{owner} expects a QBSPForest or FlatForest (with act and predict). Got {type(forest).__name__}.")


class QBSPPolicy:
    """A forest as a drop-in SB3 predictor.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
        The policy is ``argmax_a Q(s, a)`` of this forest (read live: a forest still learning is followed).
    observation_space, action_space : gymnasium.spaces.Space, optional
        When given, used to tell a single observation from a batch exactly as SB3 does (by shape);
        otherwise a 1-D array is one observation and anything with more dimensions is a batch.
    epsilon : float, default=0.0
        With ``deterministic=False`` each action is replaced by a uniformly random one with this
        probability (SB3's DQN behaves the same way). With ``epsilon=0`` both settings are greedy.
    seed : int, optional
        Seeds the ε-greedy draws.

    Notes
    -----
    Observations must be in the units the forest learned: qbsp-rl's distillers train on raw (un-normalised)
    observations, so evaluate on the raw env even if the teacher was trained behind ``VecNormalize``.
    The policy is stateless: ``state`` is returned unchanged and ``episode_start`` is not needed.

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl import FlatForest
    >>> stump = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0],
    ...     f2=[1, 1, 1], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.5, 0, 0],
    ...     value=[[0, 0], [1.0, 0.0], [0.0, 1.0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
    ...     lo=[0, 0], scale=[1, 1])
    >>> policy = QBSPPolicy(stump)
    >>> policy.predict(np.array([0.9, 0.0]))
    (array(1), None)
    >>> policy.predict(np.array([[0.1, 0.0], [0.9, 0.0]]))[0]
    array([0, 1])
    """

    def __init__(self, forest, observation_space=None, action_space=None, *, epsilon: float = 0.0, seed=None):
        _check_forest(forest, "QBSPPolicy")
        epsilon = check_probability(epsilon, "epsilon", "QBSPPolicy")
        n_actions = getattr(forest, "n_actions", None)
        if action_space is not None:
            if type(action_space).__name__ != "Discrete":
                raise TypeError(f"QBSPPolicy needs a Discrete action space. Got {action_space} instead.")
            if n_actions is not None and int(action_space.n) != int(n_actions):
                raise ValueError(
                    f"The forest has {n_actions} actions but the action space has {action_space.n}."
                )
        self.forest = forest
        self.observation_space = observation_space
        self.action_space = action_space
        self.epsilon = float(epsilon)
        self._rng = np.random.default_rng(seed)

    @property
    def n_actions(self) -> int:
        return int(self.forest.n_actions)

    def _batch(self, observation):
        if isinstance(observation, tuple):
            raise ValueError(
                "QBSPPolicy.predict got a tuple: pass the observation, not the (obs, info) pair that "
                "gymnasium's env.reset() returns."
            )
        if isinstance(observation, dict):
            raise TypeError("QBSPPolicy reads flat observation vectors; Dict observations are not supported.")
        obs = np.asarray(observation)
        space = self.observation_space
        if space is not None:
            shape = tuple(space.shape) if space.shape is not None else ()
            if obs.shape == shape:
                vectorized = False
            elif obs.shape[1:] == shape:
                vectorized = True
            else:
                raise ValueError(
                    f"Observation shape {obs.shape} matches neither {shape} nor (n_envs, *{shape})."
                )
        else:
            vectorized = obs.ndim >= 2
        X = obs.reshape(len(obs), -1) if vectorized else obs.reshape(1, -1)
        d = getattr(self.forest, "n_features_in_", None)  # None until a QBSPForest has learned
        if d is not None and X.shape[1] != d:
            raise ValueError(f"The forest reads {d} features per observation. Got {X.shape[1]} instead.")
        return np.asarray(X, dtype=np.float64), vectorized

    def q_values(self, observation) -> np.ndarray:
        """The forest's Q-estimates for one observation (m,) or a batch (n, m)."""
        X, vectorized = self._batch(observation)
        q = np.asarray(self.forest.predict(X))
        return q if vectorized else q[0]

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """Greedy actions in SB3's format: ``(array(a), state)`` for one observation, ``((n,), state)`` for a batch."""
        X, vectorized = self._batch(observation)
        actions = np.asarray(self.forest.act(X), dtype=np.int64).reshape(len(X))
        if not deterministic and self.epsilon > 0.0:
            explore = self._rng.random(len(X)) < self.epsilon
            actions = np.where(explore, self._rng.integers(0, self.n_actions, len(X)), actions)
        return (actions if vectorized else np.asarray(actions[0])), state

    def __repr__(self):
        return f"QBSPPolicy({type(self.forest).__name__}, n_actions={self.forest.n_actions})"


class RecordTeacher(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Label every state the env hands to the agent with a teacher's Q-vector, and feed a buffer or forest.

    Recorded states are the observations returned by ``reset`` and by every ``step`` that does not end the
    episode, i.e. exactly the states an agent acts from (terminal observations are never decisions).
    They are labelled in batches: every ``batch_size`` states the *current* teacher is asked once, and the
    ``(states, Q)`` pairs go to ``sink``. Call :meth:`flush` (or ``close``) to push a partial batch.

    Parameters
    ----------
    env : gymnasium.Env
    teacher : Teacher, SB3 model, ...
        Anything :func:`~qbsp_rl.online.teachers.as_teacher` accepts.
    sink : TransitionBuffer, QBSPForest, or callable ``(states, q_values) -> None``
        A buffer receives ``add(states, q)``; a forest (anything with ``partial_fit``) learns the batch through
        :class:`~qbsp_rl.online.OnlineStep` (prequential fidelity, ``partial_fit``, leaf counts, logging).
    batch_size : int, default=1000
    n_actions : int, optional
        Needed only when ``teacher`` is a plain callable or torch module.
    logger : str, SummaryWriter, TorchRL logger or SB3 Logger, optional
        With a forest sink: receives the metrics of :mod:`qbsp_rl.online` (``distill/mae``, ...) after each fit,
        at step = states recorded so far.

    Attributes
    ----------
    n_recorded : int
        States recorded so far; ``n_pending`` of them still wait for the next batch.
    history : list of dict
        With a forest sink: ``{"step": n_recorded, **metrics}`` for every fit (empty otherwise).

    Examples
    --------
    >>> import gymnasium as gym
    >>> from qbsp_rl.model.buffer import TransitionBuffer
    >>> from qbsp_rl.online.teachers import CallableTeacher
    >>> teacher = CallableTeacher(lambda s: np.stack([-s[:, 2], s[:, 2]], axis=1), n_actions=2)
    >>> buf = TransitionBuffer(capacity=1000)
    >>> env = RecordTeacher(gym.make("CartPole-v1"), teacher, buf, batch_size=4)
    >>> obs, _ = env.reset(seed=0)
    >>> for _ in range(5):
    ...     obs, *_ = env.step(0)
    >>> len(buf), env.n_pending
    (4, 2)
    """

    def __init__(self, env, teacher, sink, *, batch_size: int = _defaults.BATCH_SIZE, n_actions: int | None = None,
                 logger=None):
        # the teacher, sink and logger are recorded as references, not deep copies: a copy would duplicate a
        # whole DQN per wrapper, fail on a SummaryWriter, and recreate the wrapper feeding a forest nobody holds
        gym.utils.RecordConstructorArgs.__init__(self, teacher=teacher, sink=sink, batch_size=batch_size,
                                                 n_actions=n_actions, logger=logger, _disable_deepcopy=True)
        gym.Wrapper.__init__(self, env)
        batch_size = check_int(batch_size, "batch_size", "RecordTeacher", low=1)
        if not (isinstance(sink, TransitionBuffer) or callable(getattr(sink, "partial_fit", None)) or callable(sink)):
            raise TypeError(
                "The 'sink' of RecordTeacher must be a TransitionBuffer, a forest with partial_fit, or a callable "
                f"(states, q_values). Got {type(sink).__name__} instead."
            )
        self.teacher = as_teacher(teacher, n_actions)
        self.sink = sink
        self.batch_size = batch_size
        self.n_recorded = 0
        self._pending: list[np.ndarray] = []
        learns = not isinstance(sink, TransitionBuffer) and callable(getattr(sink, "partial_fit", None))
        if logger is not None and not learns:
            raise ParameterValueError("The 'logger' parameter of RecordTeacher needs a forest sink (the metrics are those of "
                             f"its fits). Got a {type(sink).__name__} sink.")
        self._online = OnlineStep(sink, logger=logger, owner="RecordTeacher") if learns else None

    @property
    def n_pending(self) -> int:
        return len(self._pending)

    @property
    def history(self) -> list:
        return [] if self._online is None else self._online.history

    def _record(self, obs):
        self._pending.append(np.array(obs, dtype=np.float64).reshape(-1))
        self.n_recorded += 1
        if len(self._pending) >= self.batch_size:
            self.flush()

    def flush(self) -> int:
        """Label the pending states and push them to the sink; returns how many were pushed."""
        if not self._pending:
            return 0
        X = np.stack(self._pending)
        Q = self.teacher.q_values(X)
        if isinstance(self.sink, TransitionBuffer):
            self.sink.add(X, Q)
        elif self._online is not None:
            self._online(X, Q, step=self.n_recorded)
        else:
            self.sink(X, Q)
        # Cleared only once the sink accepted them: a failing sink loses no states.
        self._pending.clear()
        return X.shape[0]

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._record(obs)
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if not (terminated or truncated):
            self._record(obs)
        return obs, reward, terminated, truncated, info

    def close(self):
        self.flush()
        if self._online is not None:
            self._online.close()
        return super().close()
