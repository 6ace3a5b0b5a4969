"""Distill while (or after) a Stable-Baselines3 DQN trains: :class:`QBSPDistillCallback`."""
from __future__ import annotations

import time

import numpy as np

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError('QBSPDistillCallback needs Stable-Baselines3: pip install "qbsp-rl[sb3]"') from exc

from ..buffer import TransitionBuffer
from ..distill import _actor_view, _leaf_metrics, _sb3_tb_writer, hparams_text
from ..metrics import evaluate, fidelity
from ..teachers import SB3Teacher

__all__ = ["QBSPDistillCallback"]


class QBSPDistillCallback(BaseCallback):
    """Feed a forest with the states an SB3 DQN acts from, labelled by its *current* Q-network.

    At every environment step the callback stores the state each sub-env's action was chosen from
    (``model._last_obs``, or the raw ``model._last_original_obs`` behind ``VecNormalize``: the forest learns
    raw observations). Every ``batch_size`` stored states it labels them all at once with the Q-network
    as it is *now* (normalising with the current ``VecNormalize`` statistics), scores the forest on them
    before learning (prequential fidelity), calls ``forest.partial_fit`` and clears the buffer.

    Parameters
    ----------
    forest : QBSPForest, optional
        The forest to train; a ``QBSPForest(n_actions, seed=model.seed)`` with library defaults if omitted.
        Available as :attr:`forest` once training starts.
    batch_size : int, default=1000
        States per ``partial_fit`` (counted in transitions, i.e. ``n_envs`` per step).
    eval_env : str, gymnasium.Env or VecEnv, optional
        An *un-normalised* env on which the forest is evaluated with :func:`qbsp_rl.metrics.evaluate`.
    eval_every : int, optional
        Evaluate after the first fit past every multiple of this many timesteps (needs ``eval_env``).
    eval_episodes : int, default=10
    eval_seed : int, default=0
        The evaluation episodes' seeds (the same at each evaluation, so the curve compares like with like).
    freeze_teacher : bool, default=False
        Distill from an already-trained model without changing it: for the duration of ``learn`` the model
        takes no gradient steps, acts ε-greedily with a constant ``epsilon`` from the first step (no random
        warm-up) and its ``VecNormalize`` statistics stay fixed. Everything is restored afterwards.
    epsilon : float, optional
        Exploration while ``freeze_teacher``; defaults to the model's ``exploration_final_eps``.
    verbose : int, default=0

    Attributes
    ----------
    forest : QBSPForest
    teacher : SB3Teacher
        Built on ``self.model`` in ``_init_callback``; it always reads the current weights.
    n_fits, n_distilled : int
        ``partial_fit`` calls and states learned so far.
    history : list of (int, dict)
        ``(num_timesteps, metrics)`` after every fit, the same values that were logged.

    Notes
    -----
    Logged through ``self.logger`` (so they land in the model's TensorBoard run) at every fit, with
    ``logger.dump(num_timesteps)`` so no point is lost: ``distill/mae``, ``distill/rmse``,
    ``distill/agreement`` (from the second fit on), ``distill/n_leaves`` (mean per action),
    ``distill/n_leaves_max``, ``distill/n_leaves_total``,
    ``distill/fit_seconds``, and at evaluations ``distill/reward``, ``distill/reward_std``. The
    hyper-parameters are written once as text (``hparams``) when the logger has a TensorBoard output.

    It is an ordinary ``BaseCallback``: pass it in a list or a ``CallbackList`` next to an
    ``EvalCallback`` (which evaluates the DQN; this callback evaluates the forest).

    Examples
    --------
    During training:

    >>> from stable_baselines3 import DQN                                            # doctest: +SKIP
    >>> cb = QBSPDistillCallback(batch_size=1000)                                    # doctest: +SKIP
    >>> DQN("MlpPolicy", "CartPole-v1", tensorboard_log="runs").learn(50_000, callback=cb)  # doctest: +SKIP
    >>> cb.forest.n_leaves                                                           # doctest: +SKIP

    From an already-trained model (the one-liner):

    >>> model = DQN.load("dqn_cartpole.zip", env="CartPole-v1")                      # doctest: +SKIP
    >>> model.learn(30_000, callback=(cb := QBSPDistillCallback(freeze_teacher=True)))  # doctest: +SKIP
    """

    def __init__(self, forest=None, *, batch_size: int = 1000, eval_env=None, eval_every: int | None = None,
                 eval_episodes: int = 10, eval_seed: int = 0, freeze_teacher: bool = False,
                 epsilon: float | None = None, verbose: int = 0):
        super().__init__(verbose)
        for name, val, lo in (("batch_size", batch_size, 1), ("eval_episodes", eval_episodes, 1)):
            if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
                raise ValueError(
                    f"The '{name}' parameter of QBSPDistillCallback must be an int >= {lo}. Got {val!r} instead.")
        if eval_every is not None and (isinstance(eval_every, bool) or not isinstance(eval_every, (int, np.integer))
                                       or eval_every < 1):
            raise ValueError(
                f"The 'eval_every' parameter of QBSPDistillCallback must be None or an int >= 1. Got {eval_every!r}.")
        if (eval_every is None) != (eval_env is None):
            raise ValueError("QBSPDistillCallback needs both eval_env and eval_every to evaluate the forest, or neither.")
        if epsilon is not None:
            if not freeze_teacher:
                raise ValueError("The 'epsilon' parameter of QBSPDistillCallback only applies with freeze_teacher=True.")
            if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not 0.0 <= epsilon <= 1.0:
                raise ValueError(f"The 'epsilon' parameter must be a float in [0, 1]. Got {epsilon!r} instead.")
        self.forest = forest
        self.batch_size = int(batch_size)
        self.eval_env = eval_env
        self.eval_every = None if eval_every is None else int(eval_every)
        self.eval_episodes = int(eval_episodes)
        self.eval_seed = int(eval_seed)
        self.freeze_teacher = bool(freeze_teacher)
        self.epsilon = epsilon
        self.teacher = None
        self.n_fits = 0
        self.n_distilled = 0
        self.last_metrics: dict = {}
        self.history: list = []
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._last_eval = 0
        self._saved = None

    # --------------------------------------------------------------------------------- SB3 hooks
    def _init_callback(self) -> None:
        self.teacher = SB3Teacher(self.model)
        if self.forest is None:
            from ..forest import QBSPForest

            self.forest = QBSPForest(self.teacher.n_actions, seed=getattr(self.model, "seed", None))
        elif int(getattr(self.forest, "n_actions", self.teacher.n_actions)) != self.teacher.n_actions:
            raise ValueError(
                f"The forest has {self.forest.n_actions} actions but the model has {self.teacher.n_actions}.")

    def _on_training_start(self) -> None:
        if self.freeze_teacher:
            m = self.model
            eps = self.epsilon if self.epsilon is not None else float(getattr(m, "exploration_final_eps", 0.0))
            vn = m.get_vec_normalize_env()
            self._saved = {
                "gradient_steps": m.gradient_steps, "learning_starts": m.learning_starts,
                "exploration_schedule": getattr(m, "exploration_schedule", None),
                "exploration_rate": getattr(m, "exploration_rate", None),
                "vn_training": None if vn is None else vn.training,
            }
            m.gradient_steps = 0     # learn() calls train() only when gradient_steps > 0
            m.learning_starts = 0    # otherwise the first learning_starts actions are uniformly random
            m.exploration_schedule = lambda _progress: eps
            m.exploration_rate = eps
            if vn is not None:
                vn.training = False
        writer = _sb3_tb_writer(self.logger)
        if writer is not None:
            params = {"teacher": repr(self.teacher), "batch_size": self.batch_size, "eval_every": self.eval_every,
                      "eval_episodes": self.eval_episodes, "freeze_teacher": self.freeze_teacher,
                      "epsilon": self.epsilon}
            get_params = getattr(self.forest, "get_params", None)
            if callable(get_params):
                params.update({f"forest.{k}": v for k, v in get_params().items()})
            writer.add_text("hparams", hparams_text(params), global_step=self.num_timesteps)

    def _raw_obs(self) -> np.ndarray:
        vn = self.model.get_vec_normalize_env()
        # Without VecNormalize, _last_original_obs lags one step behind: _last_obs is the decision state.
        obs = self.model._last_obs if vn is None else self.model._last_original_obs
        if isinstance(obs, dict):
            raise TypeError("QBSPDistillCallback reads flat observations; Dict observation spaces are not supported.")
        obs = np.asarray(obs)
        return np.array(obs, dtype=np.float64).reshape(obs.shape[0], -1)

    def _on_step(self) -> bool:
        x = self._raw_obs()
        self._pending.append(x)
        self._n_pending += x.shape[0]
        if self._n_pending >= self.batch_size:
            self._fit()
        return True

    def _on_training_end(self) -> None:
        if self._n_pending:
            self._fit()
        if self._saved is not None:
            m, s = self.model, self._saved
            m.gradient_steps, m.learning_starts = s["gradient_steps"], s["learning_starts"]
            if s["exploration_schedule"] is not None:
                m.exploration_schedule = s["exploration_schedule"]
            if s["exploration_rate"] is not None:
                m.exploration_rate = s["exploration_rate"]
            vn = m.get_vec_normalize_env()
            if vn is not None and s["vn_training"] is not None:
                vn.training = s["vn_training"]
            self._saved = None
        self.logger.dump(self.num_timesteps)

    # --------------------------------------------------------------------------------- the work
    def _fit(self) -> None:
        X = np.concatenate(self._pending)
        Q = self.teacher.q_values(X)  # the current network and statistics: no stale (x, Q) pairs
        buf = TransitionBuffer(X.shape[0])
        buf.add(X, Q)
        metrics = {}
        if self.n_fits:
            metrics.update({f"distill/{k}": v for k, v in fidelity(Q, self.forest.predict(X)).items()})
        t0 = time.perf_counter()
        self.forest.partial_fit(buf.states, buf.q_values)
        metrics["distill/fit_seconds"] = time.perf_counter() - t0
        self._pending.clear()
        self._n_pending = 0
        self.n_fits += 1
        self.n_distilled += X.shape[0]
        metrics.update(_leaf_metrics(self.forest))
        if self.eval_every is not None and self.num_timesteps // self.eval_every > self._last_eval // self.eval_every:
            mean, std = evaluate(_actor_view(self.forest), self.eval_env, n_episodes=self.eval_episodes,
                                 seed=self.eval_seed)
            metrics["distill/reward"], metrics["distill/reward_std"] = mean, std
            self._last_eval = self.num_timesteps
        for k, v in metrics.items():
            self.logger.record(k, float(v))  # Python floats: tensors and arrays would become histograms
        self.logger.dump(self.num_timesteps)
        self.last_metrics = metrics
        self.history.append((int(self.num_timesteps), dict(metrics)))
        if self.verbose:
            shown = ", ".join(f"{k.split('/')[1]}={v:.3g}" for k, v in metrics.items())
            print(f"[QBSPDistillCallback] t={self.num_timesteps} {shown}")
