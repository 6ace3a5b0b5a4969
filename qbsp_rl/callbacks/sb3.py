"""Distill while (or after) a Stable-Baselines3 DQN trains: :class:`QBSPDistillCallback`."""
from __future__ import annotations

import os
import signal
import threading
import warnings

import numpy as np

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError as exc:  # pragma: no cover - exercised only without the extra
    raise ImportError('QBSPDistillCallback needs Stable-Baselines3: pip install "qbsp-rl[sb3]"') from exc

from .. import _defaults
from .._validation import ParameterTypeError, ParameterValueError, check_bool, check_int, check_probability, param_message
from ..online import MetricLogger, OnlineStep, default_forest, forest_hparams, hparams_text
from ..online.rollout import evaluate
from ..online.preflight import check_q_value_teacher, fill_env_info, preflight
from ..online.teachers import SB3Teacher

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
        The forest to train. Default: ``QBSPForest(n_actions, seed=seed)`` with the forest's own defaults,
        created in ``_init_callback``. Available as :attr:`forest` once training starts.
    batch_size : int, default=1000
        States per ``partial_fit`` (counted in transitions, i.e. ``n_envs`` per step).
    eval_env : str, gymnasium.Env or VecEnv, optional
        An *un-normalised* env on which the forest is evaluated with :func:`qbsp_rl.evaluate`.
    eval_every : int, optional
        Evaluate after the first fit past every multiple of this many timesteps. Default: 2,000 (as
        :func:`qbsp_rl.distill`) when ``eval_env`` is given; needs ``eval_env``.
    eval_episodes : int, default=10
    eval_seed : int, default=0
        The evaluation episodes' seeds (the same at each evaluation, so the curve compares like with like).
    seed : int, optional
        Seed of the default forest; default: the model's ``seed``, or 0 if it has none.
    freeze_teacher : bool, default=False
        Distill from an already-trained model without changing it: for the duration of ``learn`` the model
        takes no gradient steps, acts ε-greedily with a constant ``epsilon`` from the first step (no random
        warm-up) and its ``VecNormalize`` statistics stay fixed. Everything is restored afterwards.
    epsilon : float, optional
        Exploration while ``freeze_teacher``; defaults to the model's ``exploration_final_eps``.
    save_path : str or os.PathLike, optional
        Save the forest here (atomically) when training ends, also when it ends by Ctrl-C.
    verbose : int, default=0

    Attributes
    ----------
    forest : QBSPForest
    teacher : SB3Teacher
        Built on ``self.model`` in ``_init_callback``; it always reads the current weights.
    n_fits, n_distilled : int
        ``partial_fit`` calls and states learned so far.
    history : list of dict
        ``{"step": num_timesteps, **metrics}`` after every fit, the same values that were logged.

    Notes
    -----
    Every fit goes through :class:`qbsp_rl.online.OnlineStep`, so the tags and their meanings are those of
    :func:`qbsp_rl.distill` (``distill/mae``, ``distill/rmse``, ``distill/agreement`` from the second fit on,
    ``distill/n_leaves`` per action, ``distill/n_leaves_max``, ``distill/n_leaves_total``, ``distill/rows``,
    ``distill/fit_seconds``, and at evaluations ``distill/reward``, ``distill/reward_std``; see
    :mod:`qbsp_rl.online`). They go through ``self.logger``, so they land in the model's TensorBoard run,
    with ``logger.dump(num_timesteps)`` after each fit so no point is lost. The hyper-parameters are
    written once as text (``hparams``) when the logger has a TensorBoard output.

    It is an ordinary ``BaseCallback``: pass it in a list or a ``CallbackList`` next to an
    ``EvalCallback`` (which evaluates the DQN; this callback evaluates the forest).

    Ctrl-C during ``learn`` (in the main thread) stops training cleanly instead of raising: the first
    SIGINT is caught, ``learn`` returns after the current step, :attr:`forest` is the last forest whose fit
    completed (the states still waiting for a fit are dropped) and it is saved to ``save_path``; a second
    Ctrl-C interrupts at once. :attr:`interrupted` tells. A batch whose labelling fails (the network raises
    or returns non-finite Q-values) is rejected with a :class:`~qbsp_rl.online.TeacherFaultWarning` and
    training goes on (:meth:`qbsp_rl.online.OnlineStep.label_and_learn`).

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

    def __init__(self, forest=None, *, batch_size: int = _defaults.BATCH_SIZE, eval_env=None,
                 eval_every: int | None = None, eval_episodes: int = _defaults.DISTILL["eval_episodes"],
                 eval_seed: int = _defaults.SEED, freeze_teacher: bool = False, epsilon: float | None = None,
                 seed: int | None = None, save_path=None, verbose: int = 0):
        super().__init__(verbose)
        owner = "QBSPDistillCallback"
        if save_path is not None and not isinstance(save_path, (str, os.PathLike)):
            raise ParameterTypeError(param_message("save_path", owner, "a path (str or os.PathLike) or None", save_path))
        self.save_path = save_path
        self.interrupted = False
        self._prev_sigint = None
        self.batch_size = check_int(batch_size, "batch_size", owner, low=1)
        self.eval_episodes = check_int(eval_episodes, "eval_episodes", owner, low=1)
        self.eval_seed = check_int(eval_seed, "eval_seed", owner, low=0)
        eval_every = check_int(eval_every, "eval_every", owner, low=1, allow_none=True)
        if eval_every is not None and eval_env is None:
            raise ParameterValueError("The 'eval_every' parameter of QBSPDistillCallback needs eval_env (the env the forest "
                             "is evaluated on). Got eval_env=None.")
        if eval_env is not None and eval_every is None:
            eval_every = _defaults.DISTILL["eval_every"]
        self.freeze_teacher = check_bool(freeze_teacher, "freeze_teacher", owner)
        if epsilon is not None and not self.freeze_teacher:
            raise ParameterValueError("The 'epsilon' parameter of QBSPDistillCallback only applies with freeze_teacher=True.")
        self.epsilon = check_probability(epsilon, "epsilon", owner, allow_none=True)
        self.seed = check_int(seed, "seed", owner, low=0, allow_none=True)
        self.forest = forest
        self.eval_env = eval_env
        self.eval_every = eval_every
        self.teacher = None
        self.n_distilled = 0
        self._step: OnlineStep | None = None
        self._pending: list[np.ndarray] = []
        self._n_pending = 0
        self._last_eval = 0
        self._saved = None

    @property
    def n_fits(self) -> int:
        return 0 if self._step is None else self._step.n_fits

    @property
    def history(self) -> list:
        return [] if self._step is None else self._step.history

    @property
    def last_metrics(self) -> dict:
        return {} if self._step is None else self._step.last_metrics

    # --------------------------------------------------------------------------------- SB3 hooks
    def _init_callback(self) -> None:
        check_q_value_teacher(self.model, "QBSPDistillCallback")  # pre-flight, before anything is collected
        self.teacher = SB3Teacher(self.model)
        env_info = preflight(self.teacher, self.training_env, "QBSPDistillCallback")
        if self.forest is None:
            seed = self.seed if self.seed is not None else getattr(self.model, "seed", None)
            self.forest = default_forest(self.teacher.n_actions, _defaults.SEED if seed is None else int(seed))
        elif int(getattr(self.forest, "n_actions", self.teacher.n_actions)) != self.teacher.n_actions:
            raise ValueError(
                f"The forest has {self.forest.n_actions} actions but the model has {self.teacher.n_actions}.")
        fill_env_info(self.forest, env_info)
        # learn() configures the model's logger before it initialises callbacks; a second learn() may bring
        # a new logger, while the history carries on
        logger = MetricLogger(self.logger, "QBSPDistillCallback")
        if self._step is None:
            self._step = OnlineStep(self.forest, logger=logger, owner="QBSPDistillCallback")
        else:
            self._step.forest, self._step.logger = self.forest, logger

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
        self.interrupted = False
        if threading.current_thread() is threading.main_thread():
            self._prev_sigint = signal.signal(signal.SIGINT, self._on_sigint)
        self._step.logger.text("hparams", hparams_text({
            "teacher": repr(self.teacher), "batch_size": self.batch_size, "eval_every": self.eval_every,
            "eval_episodes": self.eval_episodes, "freeze_teacher": self.freeze_teacher, "epsilon": self.epsilon,
            **forest_hparams(self.forest)}), step=self.num_timesteps)

    def _raw_obs(self) -> np.ndarray:
        vn = self.model.get_vec_normalize_env()
        # Without VecNormalize, _last_original_obs lags one step behind: _last_obs is the decision state.
        obs = self.model._last_obs if vn is None else self.model._last_original_obs
        if isinstance(obs, dict):
            raise TypeError("QBSPDistillCallback reads flat observations; Dict observation spaces are not supported.")
        obs = np.asarray(obs)
        return np.array(obs, dtype=np.float64).reshape(obs.shape[0], -1)

    def _on_sigint(self, signum, frame) -> None:
        # the first Ctrl-C during this model's learn() asks it to stop after this step (a second one interrupts
        # at once); outside it (learn() ended by an exception, so _on_training_end never ran) the handler
        # that was there before gets the signal
        prev = self._prev_sigint
        self._restore_sigint()
        f = frame
        while f is not None:
            if f.f_code.co_name == "learn" and f.f_locals.get("self") is self.model:
                self.interrupted = True
                return
            f = f.f_back
        if callable(prev):
            prev(signum, frame)
        elif prev != signal.SIG_IGN:
            raise KeyboardInterrupt

    def _restore_sigint(self) -> None:
        if self._prev_sigint is not None:
            signal.signal(signal.SIGINT, self._prev_sigint)
            self._prev_sigint = None

    def _on_step(self) -> bool:
        if self.interrupted:
            return False
        x = self._raw_obs()
        self._pending.append(x)
        self._n_pending += x.shape[0]
        if self._n_pending >= self.batch_size:
            try:
                self._fit()
            except KeyboardInterrupt:  # no handler (not the main thread) or a second Ctrl-C mid-fit
                self.interrupted = True  # partial_fit is transactional: the forest is the last good one
        return not self.interrupted

    def _on_training_end(self) -> None:
        self._restore_sigint()
        if self.interrupted:
            dropped, self._n_pending = self._n_pending, 0
            self._pending.clear()
            warnings.warn(f"QBSPDistillCallback interrupted at {self.num_timesteps} timesteps; the forest is the last "
                          f"one whose fit completed ({self.n_fits} fits), {dropped} unlearnt states dropped"
                          + (f", saved to {os.fspath(self.save_path)}." if self.save_path and self.n_fits else "."),
                          RuntimeWarning, stacklevel=2)
        elif self._n_pending:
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
        if self.save_path is not None and self.n_fits:
            self.forest.save(self.save_path)

    # --------------------------------------------------------------------------------- the work
    def _fit(self) -> None:
        X = np.concatenate(self._pending)
        due = self.eval_every is not None and (
            self.num_timesteps // self.eval_every > self._last_eval // self.eval_every)
        # labelled with the current network and statistics: no stale (x, Q) pairs; a failing network
        # rejects the batch (warning) and training goes on
        metrics = self._step.label_and_learn(self.teacher.q_values, X, step=self.num_timesteps,
                                             after=self._evaluate if due else None)
        self._pending.clear()
        self._n_pending = 0
        if metrics is None:
            return
        self.n_distilled += X.shape[0]
        if self.verbose:
            shown = ", ".join(f"{k}={v:.3g}" for k, v in metrics.items())
            print(f"[QBSPDistillCallback] t={self.num_timesteps} {shown}")

    def _evaluate(self, forest) -> dict:
        mean, std = evaluate(forest.flat(), self.eval_env, n_episodes=self.eval_episodes, seed=self.eval_seed)
        self._last_eval = self.num_timesteps
        return {"reward": mean, "reward_std": std}
