"""The online loop: one online step shared by every entry point, and :func:`distill` built on it.

The online step
---------------
:class:`OnlineStep` is the one place where a labelled batch meets the forest. Every entry point calls it:
:func:`distill`, the SB3 :class:`~qbsp_rl.callbacks.QBSPDistillCallback`, the TorchRL
:class:`~qbsp_rl.wrappers.QBSPRecorder` and the gymnasium :class:`~qbsp_rl.wrappers.RecordTeacher`. For a
batch ``(states, q_values)`` it

1. scores the forest on the batch *before* learning it (prequential fidelity; skipped while the forest has
   never been fitted),
2. calls ``forest.partial_fit(states, q_values)`` and times it,
3. reads the forest's size,
4. merges the entry point's extra metrics and, after the fit, those of its ``after(forest)`` hook
   (evaluations),
5. appends ``{"step": step, **metrics}`` to :attr:`OnlineStep.history` and sends every metric to the logger
   as ``<prefix>/<name>`` at x-value ``step``.

The metrics, with one name and one meaning at every entry point (``prefix`` is ``distill`` by default):

==================  ===========================================================================================
``rows``            states in the batch just learned
``mae``             prequential mean absolute error over all states and actions (paper eq. 3)
``rmse``            prequential root mean squared error (paper eq. 4)
``agreement``       prequential fraction of states where forest and teacher pick the same greedy action
``n_leaves``        leaves per action, mean over actions (what size targets are stated in)
``n_leaves_max``    leaves of the largest action's tree(s)
``n_leaves_total``  leaves of every tree, value trees included
``fit_seconds``     wall time of this ``partial_fit``
==================  ===========================================================================================

:func:`distill` adds ``beta`` (probability that the forest acted during the batch), ``episode_reward`` (mean
return of the collection episodes that ended in the batch) and, at evaluations, ``reward``, ``reward_std``,
``holdout_mae``, ``holdout_rmse``, ``holdout_agreement``; the SB3 callback adds ``reward`` and
``reward_std`` at its evaluations. The x-value ``step`` is the count of states seen so far: transitions for
``distill``, ``num_timesteps`` for the callback, frames for the recorder, recorded states for
``RecordTeacher``.

Loggers
-------
``logger`` may be a directory (a ``torch.utils.tensorboard.SummaryWriter`` is created there and closed at the
end), a ``SummaryWriter``, a TorchRL ``TensorboardLogger`` (anything with ``log_scalar``), or an SB3 ``Logger``
(each fit ends with ``logger.dump(step)``, so no point is lost). Values are sent as Python floats: SB3 turns
arrays and tensors into histograms.
"""
from __future__ import annotations

import math
import os
import time
import warnings

import numpy as np

from .. import _defaults
from .._validation import (ParameterTypeError, ParameterValueError, check_bool, check_callable, check_int, check_option,
                          check_probability, param_message)
from .metrics import fidelity, leaf_counts
from .rollout import Runner, collect_states, epsilon_greedy, greedy
from ._evaluation import _Evaluation
from .preflight import fill_env_info, preflight
from .teachers import as_teacher

__all__ = ["OnlineStep", "MetricLogger", "TeacherFaultWarning", "distill", "hparams_text"]

_MODES = ("dagger", "teacher")


# ---------------------------------------------------------------------------------------------- logging
class MetricLogger:
    """One interface over a log directory, a ``SummaryWriter``, a TorchRL logger and an SB3 ``Logger``.

    Parameters
    ----------
    logger : str, os.PathLike, SummaryWriter, TorchRL Logger, SB3 Logger or None
        ``None`` logs nothing.
    owner : str
        Named in the error message for an unsupported logger.

    Examples
    --------
    >>> class Recording:
    ...     def __init__(self):
    ...         self.points = []
    ...     def log_scalar(self, name, value, step=None):
    ...         self.points.append((name, value, step))
    >>> sink = Recording()
    >>> MetricLogger(sink).scalars({"distill/mae": 0.25, "distill/rmse": float("nan")}, step=100)
    >>> sink.points
    [('distill/mae', 0.25, 100)]
    """

    def __init__(self, logger, owner: str = "distill"):
        self.kind, self.obj, self.owned = None, None, False
        if logger is None:
            return
        if isinstance(logger, (str, os.PathLike)):
            from torch.utils.tensorboard import SummaryWriter

            self.kind, self.obj, self.owned = "writer", SummaryWriter(log_dir=os.fspath(logger)), True
        elif callable(getattr(logger, "add_scalar", None)):
            self.kind, self.obj = "writer", logger
        elif callable(getattr(logger, "log_scalar", None)):
            self.kind, self.obj = "torchrl", logger
        elif callable(getattr(logger, "record", None)) and callable(getattr(logger, "dump", None)):
            self.kind, self.obj = "sb3", logger
        else:
            raise TypeError(param_message(
                "logger", owner, "a log directory, a torch SummaryWriter, a TorchRL logger or an SB3 Logger",
                type(logger).__name__))

    def scalars(self, values: dict, step: int) -> None:
        """Log every finite value at x-value ``step`` (non-finite and ``None`` values are left out)."""
        if self.kind is None:
            return
        values = {k: float(v) for k, v in values.items() if v is not None and math.isfinite(float(v))}
        if self.kind == "writer":
            for k, v in values.items():
                self.obj.add_scalar(k, v, global_step=int(step))
        elif self.kind == "torchrl":
            for k, v in values.items():
                self.obj.log_scalar(k, v, step=int(step))
        else:
            for k, v in values.items():
                self.obj.record(k, v)
            self.obj.dump(int(step))

    def text(self, tag: str, text: str, step: int = 0) -> None:
        """Write ``text`` under ``tag`` if the logger has a TensorBoard writer (TensorBoard's Text tab)."""
        writer = None
        if self.kind == "writer":
            writer = self.obj
        elif self.kind == "torchrl":
            writer = getattr(self.obj, "experiment", None)
        elif self.kind == "sb3":
            writer = _sb3_tb_writer(self.obj)
        if writer is not None and callable(getattr(writer, "add_text", None)):
            writer.add_text(tag, text, global_step=int(step))

    def flush(self) -> None:
        if self.kind in ("writer", "torchrl") and callable(getattr(self.obj, "flush", None)):
            self.obj.flush()

    def close(self) -> None:
        """Flush; close the writer only if this object created it."""
        self.flush()
        if self.owned:
            self.obj.close()


def _sb3_tb_writer(logger):
    """The SummaryWriter inside an SB3 Logger, or None when it has no TensorBoard output."""
    try:
        from stable_baselines3.common.logger import TensorBoardOutputFormat
    except ImportError:  # pragma: no cover
        return None
    for fmt in getattr(logger, "output_formats", ()):
        if isinstance(fmt, TensorBoardOutputFormat):
            return fmt.writer
    return None


def hparams_text(params: dict) -> str:
    """A Markdown table of parameters (what TensorBoard's Text tab renders).

    Examples
    --------
    >>> print(hparams_text({"mode": "dagger", "batch_size": 1000}))
    | parameter | value |
    |---|---|
    | mode | dagger |
    | batch_size | 1000 |
    """
    rows = ["| parameter | value |", "|---|---|"]
    rows += [f"| {k} | {v!r} |" if isinstance(v, str) and not v else f"| {k} | {v} |" for k, v in params.items()]
    return "\n".join(rows)


def forest_hparams(forest) -> dict:
    """The forest's constructor parameters as ``forest.<name>`` entries (empty for a forest without get_params)."""
    get_params = getattr(forest, "get_params", None)
    return {f"forest.{k}": v for k, v in get_params().items()} if callable(get_params) else {}


def default_forest(n_actions: int, seed: int, params: dict | None = None):
    """``QBSPForest(n_actions, seed=seed, **params)``: the library's own defaults plus the user's overrides only."""
    from ..model.forest import QBSPForest

    return QBSPForest(n_actions, seed=seed, **(params or {}))


# ---------------------------------------------------------------------------------------- the one step
class TeacherFaultWarning(RuntimeWarning):
    """A batch was rejected because the teacher raised or returned unusable Q-values; the run goes on."""


def teacher_fault(q_values, n_rows: int, n_actions: int | None) -> str | None:
    """Why ``q_values`` cannot be learnt from (not ``(n_rows, n_actions)``, not finite), or ``None`` if it can."""
    Q = np.asarray(q_values)
    if Q.ndim != 2 or Q.shape[0] != n_rows or (n_actions is not None and Q.shape[1] != n_actions):
        want = f"({n_rows}, {n_actions if n_actions is not None else 'n_actions'})"
        return f"Q-values of shape {Q.shape}, expected {want}"
    if not np.issubdtype(Q.dtype, np.number):
        return f"Q-values of dtype {Q.dtype}, expected numbers"
    bad = ~np.isfinite(Q.astype(np.float64, copy=False))
    if bad.any():
        return f"non-finite Q-values (NaN or inf) in {int(bad.any(axis=1).sum())} of {n_rows} rows"
    return None


class OnlineStep:
    """Score a labelled batch, learn it, and log the same metrics under the same names everywhere.

    Parameters
    ----------
    forest : QBSPForest or None
        The forest that learns. May be set later (``step.forest = ...``), before the first call.
    logger : see :class:`MetricLogger`, optional
    prefix : str, default="distill"
        Tags are ``<prefix>/<metric>``.
    owner : str, default="OnlineStep"
        Named in error messages.

    max_rejects : int, default=3
        :meth:`label_and_learn` rejects a batch whose teacher fails, and raises once this many batches in a
        row were rejected (a teacher that always fails is a bug, not a fault).

    Attributes
    ----------
    history : list of dict
        ``{"step": int, **metrics}`` for every batch learned, exactly the values that were logged.
    n_fits, n_learned : int
        Batches and rows learned so far.
    rejected : list of dict
        ``{"step", "rows", "reason"}`` for every batch :meth:`label_and_learn` rejected.

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl import QBSPForest
    >>> step = OnlineStep(QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0))
    >>> X = np.random.default_rng(0).random((40, 3)); Q = np.stack([X[:, 0], 1 - X[:, 0]], 1)
    >>> first = step(X[:20], Q[:20], step=20)
    >>> second = step(X[20:], Q[20:], step=40)
    >>> "mae" in first, sorted(k for k in second if k in ("mae", "rmse", "agreement"))
    (False, ['agreement', 'mae', 'rmse'])
    >>> [h["step"] for h in step.history], step.n_learned
    ([20, 40], 40)
    """

    def __init__(self, forest=None, *, logger=None, prefix: str = "distill", owner: str = "OnlineStep",
                 max_rejects: int = 3):
        if not isinstance(prefix, str) or not prefix:
            raise TypeError(param_message("prefix", owner, "a non-empty str", prefix))
        self.max_rejects = check_int(max_rejects, "max_rejects", owner, low=1)
        self.owner = owner
        self.rejected: list[dict] = []
        self._rejects_in_a_row = 0
        self.forest = forest
        self.logger = logger if isinstance(logger, MetricLogger) else MetricLogger(logger, owner)
        self.prefix = prefix
        self.history: list[dict] = []
        self.n_fits = 0
        self.n_learned = 0

    @property
    def last_metrics(self) -> dict:
        """The metrics of the last batch (empty before the first)."""
        if not self.history:
            return {}
        return {k: v for k, v in self.history[-1].items() if k != "step"}

    def tag(self, name: str) -> str:
        return f"{self.prefix}/{name}"

    def __call__(self, states, q_values, *, step: int, extra: dict | None = None, after=None) -> dict:
        """Learn one batch; returns its metrics (short names, see the module docstring).

        ``extra`` metrics are known before the fit; ``after(forest) -> dict`` runs after it (evaluations).
        If ``partial_fit`` raises (or is interrupted), nothing is recorded and the forest is as it was.
        """
        forest = self.forest
        X = np.asarray(states, dtype=np.float64)
        Q = np.asarray(q_values, dtype=np.float64)
        metrics = {"rows": int(X.shape[0])}
        if getattr(forest, "n_features_in_", None) is not None:  # prequential: score before learning
            metrics.update(fidelity(Q, forest.predict(X)))
        t0 = time.perf_counter()
        forest.partial_fit(X, Q)
        metrics["fit_seconds"] = time.perf_counter() - t0
        self.n_fits += 1
        self.n_learned += int(X.shape[0])
        metrics.update(leaf_counts(forest))
        if extra:
            metrics.update(extra)
        if after is not None:
            metrics.update(after(forest) or {})
        self.history.append({"step": int(step), **metrics})
        self.logger.scalars({self.tag(k): v for k, v in metrics.items()}, step)
        return metrics

    def label_and_learn(self, label, states, *, step: int, extra: dict | None = None, after=None) -> dict | None:
        """Label ``states`` with ``label(states)`` (the teacher's Q-values), then learn them as :meth:`__call__`.

        A teacher fault does not stop the run: if ``label`` raises an ``Exception`` or returns Q-values that
        are not finite or not of shape ``(n, n_actions)``, the batch is rejected with a
        :class:`TeacherFaultWarning` that says why, nothing is learnt from it (the forest is exactly as it
        was), it is recorded in :attr:`rejected` and ``<prefix>/rejected_batches`` is logged. After
        ``max_rejects`` rejections in a row the fault is raised as a ``RuntimeError``. ``KeyboardInterrupt``
        is never caught. Returns the batch's metrics, or ``None`` if it was rejected.

        Examples
        --------
        >>> import warnings
        >>> import numpy as np
        >>> from qbsp_rl import QBSPForest
        >>> step = OnlineStep(QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0))
        >>> X = np.random.default_rng(0).random((20, 3))
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     out = step.label_and_learn(lambda s: np.full((len(s), 2), np.nan), X, step=20)
        >>> out is None, step.n_fits, caught[0].category.__name__
        (True, 0, 'TeacherFaultWarning')
        """
        X = np.asarray(states, dtype=np.float64)
        n_actions = getattr(self.forest, "n_actions", None)
        try:
            Q = label(X)
            reason = teacher_fault(Q, X.shape[0], n_actions)
            error = None
        except Exception as exc:  # the teacher's own failure; KeyboardInterrupt is not an Exception
            reason, error = f"the teacher raised {type(exc).__name__}: {exc}", exc
        if reason is None:
            self._rejects_in_a_row = 0
            return self(X, Q, step=step, extra=extra, after=after)
        self.reject(X.shape[0], reason, step=step, error=error, stacklevel=4)
        return None

    def reject(self, rows: int, reason: str, *, step: int, error: BaseException | None = None,
               stacklevel: int = 3) -> None:
        """Record a batch rejected for a teacher fault: warn, log, or raise after ``max_rejects`` in a row."""
        self._rejects_in_a_row += 1
        self.rejected.append({"step": int(step), "rows": int(rows), "reason": reason})
        self.logger.scalars({self.tag("rejected_batches"): len(self.rejected)}, step)
        if self._rejects_in_a_row >= self.max_rejects:
            raise RuntimeError(
                f"{self.owner}: {self._rejects_in_a_row} batches in a row were rejected, last because of {reason}. "
                "The teacher looks permanently broken; the forest holds what was learnt before.") from error
        warnings.warn(f"{self.owner}: batch of {rows} states at step {step} rejected ({reason}); nothing was "
                      "learnt from it, the forest is unchanged and the run goes on.", TeacherFaultWarning,
                      stacklevel=stacklevel)

    def accept(self) -> None:
        """A batch was labelled fine: the count of rejections in a row starts again."""
        self._rejects_in_a_row = 0

    def close(self) -> None:
        self.logger.close()


# ---------------------------------------------------------------------------------------------- distill
def _beta_schedule(beta, mode):
    if mode == "teacher":
        if beta is not None:
            raise ParameterValueError("The 'beta' parameter of distill only applies to mode='dagger'. Got mode='teacher'.")
        return lambda i: 0.0
    if beta is None:
        beta = 1.0
    if callable(beta):
        def schedule(i):
            b = beta(i)
            if isinstance(b, bool) or not isinstance(b, (int, float, np.floating)) or not 0.0 <= b <= 1.0:
                raise ValueError(f"The beta schedule must return a float in [0, 1]. Got {b!r} at batch {i}.")
            return float(b)
        return schedule
    b = check_probability(beta, "beta", "distill")
    return lambda i: b


def _seed_int(ss: np.random.SeedSequence) -> int:
    return int(ss.generate_state(1)[0] % (2**31 - 1))


def distill(teacher, env, forest=None, *, n_transitions: int | None = None,
            batch_size: int = _defaults.DISTILL["batch_size"], mode: str = _defaults.DISTILL["mode"], beta=None,
            epsilon: float = _defaults.DISTILL["epsilon"], eval_every: int | None = _defaults.DISTILL["eval_every"],
            eval_episodes: int = _defaults.DISTILL["eval_episodes"], eval_env=None,
            holdout: int = _defaults.DISTILL["holdout"], select_best: bool | None = None, logger=None,
            progress: bool = True, seed: int = _defaults.SEED, callback=None, n_actions: int | None = None,
            forest_params: dict | None = None, save_path=None):
    """Distill a teacher's Q-function into a forest, online (the paper's Fig. 1 loop, with a DAgger option).

    The env is played, every visited state is labelled with the teacher's full Q-vector, and every
    ``batch_size`` states go through the :class:`OnlineStep` (score, ``partial_fit``, log). The defaults are
    what measured best (``docs/distillation.md``) and are the ones ``qbsp-rl distill`` uses: DAgger, 30,000
    transitions (20,000 on highway-env's slow simulator), an evaluation every 2,000, and the best evaluated
    forest returned.

    Parameters
    ----------
    teacher : Teacher, SB3 DQN/QR-DQN, TorchRL Q-value module, torch module or callable
        Wrapped with :func:`~qbsp_rl.online.teachers.as_teacher` (torch modules and callables need ``n_actions``).
    env : str, gymnasium.Env or SB3 VecEnv
        Where the transitions come from. A VecEnv contributes ``num_envs`` transitions per step; behind an
        outermost ``VecNormalize`` its raw observations are used and its statistics are frozen for the run.
    forest : QBSPForest, optional
        Trained further if given. Otherwise ``QBSPForest(n_actions, seed=<derived from seed>,
        **forest_params)``: the forest's own defaults and only the overrides you pass.
    n_transitions : int, optional
        Labelled states to collect. Default: 30,000 (the paper trains on 30,000 consecutive transitions);
        20,000 for ``highway-fast-v0`` and ``highway-v0``, whose simulator steps about 35 times a second
        (``qbsp_rl._defaults.ENV_N_TRANSITIONS``; docs/highway.md).
    batch_size : int, default=1_000
        States per ``partial_fit``.
    mode : {"dagger", "teacher"}, default="dagger"
        ``"teacher"``: the teacher plays greedily (the paper). ``"dagger"``: the first batch is played by the
        teacher; from batch ``i >= 1`` on, at every step the current forest acts with probability ``beta_i``
        and the teacher otherwise. The teacher labels every visited state either way.
    beta : float or callable, optional
        DAgger mixing: a constant (default 1.0) or ``beta(i) -> float`` of the batch index, e.g.
        ``lambda i: 1 - 0.5 ** i``. Only valid with ``mode="dagger"``.
    epsilon : float, default=0.0
        Probability of replacing the acting policy's action with a uniformly random one.
    eval_every : int or None, default=2_000
        Evaluate every this many transitions (and at the end); ``None`` disables evaluation.
    eval_episodes : int, default=10
        Greedy episodes per evaluation, on the same seeds every time so the curve compares like with like.
    eval_env : str, gymnasium.Env or SB3 VecEnv, optional
        Defaults to ``env`` (a fresh copy when ``env`` is an id).
    holdout : int, default=2_000
        Teacher-played states, collected once on ``eval_env`` before training, scored at each evaluation.
        ``0`` disables it.
    select_best : bool, optional
        Return a best evaluated forest instead of the last (VIPER's best-iterate rule): the three iterates
        with the highest evaluation rewards are replayed on 3 x ``eval_episodes`` fresh episodes at the end
        and the best there is returned (ties keep the earlier iterate; ``docs/distillation.md``). Default:
        on whenever ``eval_every`` is set. The returned forest is a **deep copy** of that iterate, taken when
        it was evaluated; ``forest``, if you passed one, keeps learning to the end and is the *last* iterate.
    logger : str, SummaryWriter, TorchRL logger or SB3 Logger, optional
        See the module docstring for the tags; the parameters are written once as text under ``hparams``.
    progress : bool, default=True
        Show a tqdm progress bar.
    seed : int, default=0
        Seeds the episodes, the β and ε draws, the evaluation and held-out episodes and a new forest. The
        same seed gives the same forest, from here and from ``qbsp-rl distill --seed``.
    callback : callable, optional
        ``callback(info: dict)`` after every batch (``info`` has ``"transitions"``, ``"batch"``,
        ``"forest"``, ``"metrics"``); returning ``False`` stops the run.
    n_actions : int, optional
        For teachers that carry no action space.
    forest_params : dict, optional
        Constructor overrides for the new forest (e.g. ``{"max_leaves": 16}``). Not allowed with ``forest``.
    save_path : str or os.PathLike, optional
        Save the returned forest here when the run ends, also when it ends by Ctrl-C. The write is atomic:
        an interrupted save leaves the file that was there before.

    Returns
    -------
    QBSPForest
        The selected forest (a deep copy) with ``select_best``, else the last one.

    Notes
    -----
    Ctrl-C stops the loop and returns what the run would have returned so far: the best evaluated forest
    with ``select_best`` (if one was evaluated), else the last forest whose ``partial_fit`` completed
    (``partial_fit`` is transactional, so an interrupted fit leaves the forest as it was). A warning says
    which one you got, and ``save_path`` receives it.

    A teacher that raises or returns non-finite Q-values for a batch does not end the run: that batch is
    rejected with a :class:`TeacherFaultWarning` and the forest is unchanged
    (:meth:`OnlineStep.label_and_learn`); three rejections in a row raise ``RuntimeError``.

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl.online.teachers import CallableTeacher
    >>> push = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), n_actions=2)
    >>> forest = distill(push, "CartPole-v1", n_transitions=400, batch_size=200, eval_every=None,
    ...                  forest_params={"max_leaves": 4, "n_particles": 2, "n_stages": 2}, progress=False)
    >>> forest.n_batches_
    2
    """
    owner = "distill"
    teacher = as_teacher(teacher, n_actions)
    env_info = preflight(teacher, env, owner, eval_env=eval_env)  # before anything is collected
    if n_transitions is None:
        n_transitions = _defaults.n_transitions_for(env_info.env_id)
    n_transitions = check_int(n_transitions, "n_transitions", owner, low=1)
    batch_size = check_int(batch_size, "batch_size", owner, low=1)
    mode = check_option(mode, "mode", owner, _MODES)
    beta_of = _beta_schedule(beta, mode)
    epsilon = check_probability(epsilon, "epsilon", owner)
    eval_every = check_int(eval_every, "eval_every", owner, low=1, allow_none=True)
    eval_episodes = check_int(eval_episodes, "eval_episodes", owner, low=1)
    holdout = check_int(holdout, "holdout", owner, low=0)
    seed = check_int(seed, "seed", owner, low=0)
    if select_best is None:
        select_best = _defaults.DISTILL["select_best"] and eval_every is not None
    select_best = check_bool(select_best, "select_best", owner)
    if select_best and eval_every is None:
        raise ParameterValueError("select_best=True needs eval_every (the forests are compared on evaluation reward).")
    check_callable(callback, "callback", owner, allow_none=True)
    if forest_params is not None and not isinstance(forest_params, dict):
        raise ParameterTypeError(param_message("forest_params", owner, "a dict or None", forest_params))
    if forest is not None and forest_params:
        raise ParameterValueError("distill got both a forest and forest_params; set the parameters on the forest instead.")
    if save_path is not None and not isinstance(save_path, (str, os.PathLike)):
        raise ParameterTypeError(param_message("save_path", owner, "a path (str or os.PathLike) or None", save_path))

    env_ss, act_ss, forest_ss, eval_ss, hold_ss = np.random.SeedSequence(seed).spawn(5)
    rng = np.random.default_rng(act_ss)
    if forest is None:
        forest = default_forest(teacher.n_actions, _seed_int(forest_ss), forest_params)
    elif int(getattr(forest, "n_actions", teacher.n_actions)) != teacher.n_actions:
        raise ValueError(f"The forest has {forest.n_actions} actions but the teacher has {teacher.n_actions}.")
    fill_env_info(forest, env_info)
    eval_env = env if eval_env is None else eval_env
    shares_env = eval_env is env and not isinstance(env, str)
    evaluation = _Evaluation(eval_env, every=eval_every, episodes=eval_episodes, seed=_seed_int(eval_ss),
                             holdout=holdout, select_best=select_best)

    step = OnlineStep(forest, logger=logger, owner=owner)
    step.logger.text("hparams", hparams_text({
        "teacher": repr(teacher), "env": env if isinstance(env, str) else type(env).__name__, "mode": mode,
        "beta": (1.0 if beta is None else getattr(beta, "__name__", beta)) if mode == "dagger" else None,
        "epsilon": epsilon, "n_transitions": n_transitions, "batch_size": batch_size, "eval_every": eval_every,
        "eval_episodes": eval_episodes, "holdout": holdout, "select_best": select_best, "seed": seed,
        **forest_hparams(forest)}))

    from tqdm.auto import tqdm

    bar = tqdm(total=n_transitions, desc=f"distill ({mode})", unit="step", disable=not progress, leave=False)
    collected = 0
    interrupted = False
    try:
        if evaluation.every is not None and holdout > 0:
            evaluation.hold = collect_states(teacher, eval_env, holdout, seed=_seed_int(hold_ss))
        with Runner(env, np.random.default_rng(env_ss)) as runner:
            while collected < n_transitions:
                i = step.n_fits
                b = beta_of(i) if mode == "dagger" and i > 0 else 0.0
                X = runner.collect(batch_size, _acting_policy(teacher, forest, b, epsilon, rng),
                                   limit=min(batch_size + runner.n_envs - 1, n_transitions - collected))
                collected += len(X)
                bar.update(len(X))
                extra = {"beta": b}
                if runner.finished:
                    extra["episode_reward"] = float(np.mean(runner.finished))
                    runner.finished.clear()
                due = evaluation.due(collected, n_transitions)
                metrics = step.label_and_learn(teacher.q_values, X, step=collected, extra=extra,
                                               after=(lambda f: evaluation(f, collected)) if due else None)
                if metrics is None:  # the teacher failed on this batch: rejected, nothing learnt
                    continue
                bar.set_postfix({k: round(v, 3) for k, v in metrics.items() if k in ("agreement", "n_leaves", "reward")})
                if callback is not None and callback({"transitions": collected, "batch": step.n_fits,
                                                      "forest": forest, "metrics": metrics}) is False:
                    break
                if due and shares_env:
                    runner.reset()  # the evaluation borrowed the env: start a fresh episode
    except KeyboardInterrupt:
        interrupted = True
        if step.n_fits == 0:
            raise KeyboardInterrupt("distill was interrupted before the first batch was learned") from None
        what = (f"the best evaluated forest (a deep copy, reward {evaluation.best_reward:.1f})"
                if evaluation.best is not None else "the last forest whose fit completed")
        warnings.warn(f"distill interrupted after {collected} transitions; returning {what}.", RuntimeWarning,
                      stacklevel=2)
    finally:
        bar.close()
        step.close()
    if not interrupted:
        evaluation.select()
    result = evaluation.best if evaluation.best is not None else forest
    if save_path is not None and step.n_fits:
        result.save(save_path)
    return result


def _acting_policy(teacher, forest, beta: float, epsilon: float, rng: np.random.Generator):
    """``act(states) -> actions`` for one batch: the forest with probability ``beta`` per state, else the teacher."""
    n_actions = teacher.n_actions
    if beta <= 0.0:
        return lambda x: epsilon_greedy(greedy(teacher, x), epsilon, n_actions, rng)
    view = forest.flat()  # frozen for the whole batch: the forest only changes between batches

    def act(x):
        use_forest = rng.random(len(x)) < beta
        actions = np.empty(len(x), dtype=np.int64)
        if use_forest.any():
            actions[use_forest] = view.act(x[use_forest])
        if not use_forest.all():
            actions[~use_forest] = greedy(teacher, x[~use_forest])
        return epsilon_greedy(actions, epsilon, n_actions, rng)

    return act
