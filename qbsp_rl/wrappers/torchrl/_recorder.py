"""Distil a teacher online from TorchRL data: :class:`QBSPRecorder`, a ``Transform`` that feeds a forest."""
from __future__ import annotations

import os

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import Transform

from ... import _defaults
from ..._validation import ParameterValueError, check_callable, check_int, check_key
from ...model.buffer import TransitionBuffer
from ...online import OnlineStep, default_forest, teacher_fault
from ...online.preflight import check_recorder_rows, check_recorder_spec
from ...online.teachers import TorchRLTeacher, as_teacher
from ._common import _rows

__all__ = ["QBSPRecorder"]


class QBSPRecorder(Transform):
    """Distil a teacher online from TorchRL data: a ``Transform`` that feeds a Q-BSP forest.

    Every row it sees contributes ``(observation, teacher Q-vector)`` to a buffer; each time the buffer holds
    ``batch_size`` rows they go through the shared :class:`~qbsp_rl.online.OnlineStep` (prequential MAE, RMSE
    and agreement, ``partial_fit``, leaf counts), the paper's Fig. 1 loop, and the buffer is cleared. The
    metrics are kept in :attr:`history` and sent to ``logger`` under the same names and meanings as
    :func:`qbsp_rl.distill` (see :mod:`qbsp_rl.online`).

    Where it runs (see ``docs/torchrl.md``):

    * on an env: ``TransformedEnv(env, QBSPRecorder(...))`` records, at each ``env.step``, the step-t data
      the policy wrote (``_step``), for ``env.rollout`` and for any collector over that env;
    * ``Collector(..., postproc=recorder)``: each collected batch (``forward``), in the main process even
      with multi-process and distributed collectors;
    * a replay buffer: ``rb.append_transform(recorder, invert=True)`` records on ``extend``, a plain
      ``rb.append_transform(recorder)`` on ``sample``.

    Rows without teacher output are skipped, not learnt: a tensordict without ``action_value`` (a random
    policy, a reset) and all-zero ``action_value`` rows, which is what collector batches hold during
    ``init_random_frames``. A teacher fault does not stop the run: when the data's ``action_value`` holds
    NaN or inf, or ``teacher=`` raises or returns non-finite Q-values, the rows of that call are rejected
    with a :class:`~qbsp_rl.online.TeacherFaultWarning` (counted in :attr:`n_rejected`; three faulty calls
    in a row raise ``RuntimeError``) and the forest is unchanged. With ``teacher=`` the recorder labels observations itself instead, so it can
    distil from rollouts of any policy (DAgger-style, e.g. with a :class:`QBSPActor` acting).

    Parameters
    ----------
    forest : QBSPForest, optional
        The forest to train, available as :attr:`forest`. Default: ``QBSPForest(n_actions, seed=seed)`` with the
        forest's own defaults, created when the number of actions is known (from ``n_actions``, ``teacher`` or
        the first labelled rows).
    batch_size : int
        Rows per ``partial_fit``.
    teacher : TensorDictModuleBase, Teacher or SB3 model, optional
        Label observations with this teacher, ignoring any ``action_value`` in the data. A tensordict module
        is wrapped in :class:`TorchRLTeacher`, anything else goes through :func:`qbsp_rl.online.teachers.as_teacher`.
    n_actions : int, optional
        Width of the Q-vectors, when neither ``forest`` nor ``teacher`` gives it.
    observation_key, action_value_key : str or tuple of str
        Keys read.
    prediction_key : str or tuple of str, optional
        If set, the recorder also writes the forest's current Q-estimate of each observation under this key
        (float32, NaN before the first fit) and declares it in the observation spec.
    logger : TorchRL Logger, SummaryWriter, SB3 Logger or log directory, optional
        Receives every metric of :mod:`qbsp_rl.online` (``<log_prefix>/mae``, ``/rmse``, ``/agreement``,
        ``/n_leaves`` per action, ``/n_leaves_max``, ``/n_leaves_total``, ``/rows``, ``/fit_seconds``) after each
        fit, at step = rows seen so far (:attr:`frames_seen`).
    log_prefix : str, default="distill"
    on_fit : callable, optional
        Called as ``on_fit(recorder)`` after each fit (e.g. to refresh an actor).
    seed : int, default=0
        Seed of the default forest (ignored when ``forest`` is given).

    Attributes
    ----------
    forest : QBSPForest or None
    history : list of dict
        One entry per fit: ``step`` (frames seen), ``rows``, ``mae``, ``rmse``, ``agreement`` (absent for the
        first fit), ``n_leaves`` (mean per action), ``n_leaves_max``, ``n_leaves_total``, ``fit_seconds``.
    frames_seen, n_recorded, n_skipped, n_rejected, n_fits : int

    Examples
    --------
    >>> import numpy as np, torch
    >>> from tensordict import TensorDict
    >>> from qbsp_rl import QBSPForest
    >>> rec = QBSPRecorder(QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0), batch_size=20)
    >>> obs = torch.rand(30, 3, generator=torch.Generator().manual_seed(0))
    >>> av = torch.stack([obs[:, 0], 1 - obs[:, 0]], -1)
    >>> av[:5] = 0  # rows without teacher output, as in a collector's random warm-up frames
    >>> _ = rec(TensorDict(observation=obs, action_value=av, batch_size=[30]))
    >>> rec.n_fits, rec.n_skipped, rec.n_pending, rec.forest.n_features_in_
    (1, 5, 5, 3)
    """

    def __init__(self, forest=None, *, batch_size: int = _defaults.BATCH_SIZE, teacher=None,
                 n_actions: int | None = None, observation_key="observation", action_value_key="action_value",
                 prediction_key=None, logger=None, log_prefix: str = "distill", on_fit=None,
                 seed: int = _defaults.SEED):
        super().__init__(in_keys=[], out_keys=[])  # keeps the base class's key loops empty
        owner = "QBSPRecorder"
        batch_size = check_int(batch_size, "batch_size", owner, low=1)
        self.seed = check_int(seed, "seed", owner, low=0)
        self.observation_key = check_key(observation_key, "observation_key", owner)
        self.action_value_key = check_key(action_value_key, "action_value_key", owner)
        self.prediction_key = None if prediction_key is None else check_key(prediction_key, "prediction_key", owner)
        if isinstance(teacher, TensorDictModuleBase):
            teacher = TorchRLTeacher(teacher, n_actions=n_actions, observation_key=self.observation_key)
        elif teacher is not None:
            teacher = as_teacher(teacher, n_actions)
        check_callable(on_fit, "on_fit", owner, allow_none=True)
        known = {}
        for src, value in (("n_actions", n_actions), ("forest", getattr(forest, "n_actions", None)),
                           ("teacher", getattr(teacher, "n_actions", None))):
            if value is not None:
                known[src] = check_int(value, "n_actions" if src == "n_actions" else f"{src}.n_actions", owner, low=1)
        if len(set(known.values())) > 1:
            raise ParameterValueError(f"Conflicting numbers of actions: {known}.")
        self.n_actions = next(iter(known.values()), None)
        if self.prediction_key is not None and self.n_actions is None:
            raise ParameterValueError("prediction_key needs the number of actions: pass n_actions=, a forest or a teacher.")
        self.batch_size = batch_size
        self.teacher = teacher
        self.logger = logger
        self.log_prefix = log_prefix
        self.on_fit = on_fit
        self._online = OnlineStep(forest, logger=logger, prefix=log_prefix, owner=owner)
        self._pending = TransitionBuffer(self.batch_size)
        self.frames_seen = self.n_recorded = self.n_skipped = self.n_rejected = 0
        self._owner_pid = os.getpid()
        if self.forest is None and self.n_actions is not None:
            self._make_forest(self.n_actions)

    # ------------------------------------------------------------------ buffer and fitting
    @property
    def forest(self):
        """The forest being trained (``None`` until the number of actions is known)."""
        return self._online.forest

    @forest.setter
    def forest(self, forest) -> None:
        self._online.forest = forest

    @property
    def history(self) -> list:
        """``{"step": frames seen, **metrics}`` for every fit, exactly what was logged."""
        return self._online.history

    @property
    def n_fits(self) -> int:
        return self._online.n_fits

    def _make_forest(self, n_actions: int) -> None:
        self.forest = default_forest(n_actions, self.seed)
        self.n_actions = n_actions

    def _check_process(self) -> None:
        if os.getpid() != self._owner_pid:
            raise RuntimeError(
                f"QBSPRecorder runs in process {os.getpid()} but was created in process {self._owner_pid}: a "
                "collector worker (e.g. a replay_buffer given to a multi-process collector) or a batched-env worker "
                "holds a copy, and what it learns there never reaches recorder.forest. Record in the main process: "
                "Collector(..., postproc=recorder), or a replay buffer extended by the main process."
            )

    def _record(self, td) -> None:
        self._check_process()
        obs = td.get(self.observation_key, None)
        if obs is None:
            return
        check_recorder_rows(self, td, obs)  # pre-flight: a flat, narrow observation, before anything is kept
        x = _rows(obs)
        n = x.shape[0]
        self.frames_seen += n
        if self.teacher is not None:
            try:
                q = self.teacher.q_values(x)
                fault = teacher_fault(q, n, self.n_actions)
            except Exception as exc:  # the teacher's own failure (KeyboardInterrupt is not an Exception)
                q, fault = None, f"the teacher raised {type(exc).__name__}: {exc}"
            if fault is not None:
                self.n_rejected += n
                self._online.reject(n, fault, step=self.frames_seen)
                return
            self._online.accept()
            q = np.asarray(q, dtype=np.float64).reshape(n, -1)
        else:
            av = td.get(self.action_value_key, None)
            if av is None:
                self.n_skipped += n
                return
            q = _rows(av)
            if q.shape[0] != n:
                raise ValueError(
                    f"{self.action_value_key!r} has {q.shape[0]} rows but {self.observation_key!r} has {n}."
                )
            # collectors pre-fill action_value with zeros on init_random_frames: that is no teacher output
            keep = np.any(q != 0.0, axis=1)
            if not keep.all():
                self.n_skipped += int(n - keep.sum())
                x, q = x[keep], q[keep]
        if x.shape[0] == 0:
            return
        if not np.all(np.isfinite(x)):
            raise ValueError("QBSPRecorder got non-finite observations (NaN or inf); nothing from this batch was kept.")
        if self.teacher is None:
            fault = teacher_fault(q, x.shape[0], None)  # a wrong width is a set-up error, raised below
            if fault is not None:  # the teacher that wrote action_value failed (e.g. in a collector worker)
                self.n_rejected += x.shape[0]
                self._online.reject(x.shape[0], fault, step=self.frames_seen)
                return
            self._online.accept()
        if self.forest is None:
            self._make_forest(q.shape[1])
        if q.shape[1] != self.n_actions:
            raise ValueError(f"Expected Q-vectors of {self.n_actions} actions. Got {q.shape[1]} instead.")
        i = 0
        while i < x.shape[0]:
            take = min(x.shape[0] - i, self.batch_size - len(self._pending))
            self._pending.add(x[i:i + take], q[i:i + take])
            self.n_recorded += take
            i += take
            if len(self._pending) >= self.batch_size:
                self._fit()

    def _fit(self) -> None:
        X, Q = self._pending.states, self._pending.q_values
        self._online(X, Q, step=self.frames_seen)  # if the fit raises, the rows stay pending: nothing is lost
        self._pending.clear()
        if self.on_fit is not None:
            self.on_fit(self)

    def flush(self) -> "QBSPRecorder":
        """Fit the forest on the rows still pending (fewer than ``batch_size``); returns ``self``."""
        if len(self._pending):
            self._fit()
        return self

    @property
    def n_pending(self) -> int:
        """Rows waiting for the next fit."""
        return len(self._pending)

    @property
    def last_metrics(self) -> dict:
        """The metrics of the last fit (empty before the first)."""
        return self._online.last_metrics

    def _predict_into(self, td) -> None:
        obs = td.get(self.observation_key, None)
        if obs is None:
            return
        shape = (*obs.shape[:-1], self.n_actions)
        if getattr(self.forest, "n_features_in_", None) is not None:
            q = np.asarray(self.forest.predict(_rows(obs)))
            pred = torch.as_tensor(q, dtype=torch.float32).reshape(shape)
        else:
            pred = torch.full(shape, float("nan"), dtype=torch.float32)
        td.set(self.prediction_key, pred.to(obs.device))

    # ------------------------------------------------------------------ Transform hooks
    def _step(self, tensordict, next_tensordict):
        # tensordict holds step t with the policy's outputs; next_tensordict (t+1) has no action_value
        self._record(tensordict)
        if self.prediction_key is not None:
            self._predict_into(next_tensordict)
        return next_tensordict

    def _reset(self, tensordict, tensordict_reset):
        if self.prediction_key is not None:
            self._predict_into(tensordict_reset)
        return tensordict_reset

    def forward(self, tensordict):
        if self.prediction_key is not None:
            self._predict_into(tensordict)  # before recording: the prediction is prequential
        self._record(tensordict)
        return tensordict

    def _call(self, next_tensordict):
        # reached through ReplayBuffer.extend when appended with invert=True
        return self.forward(next_tensordict)

    def _inv_call(self, tensordict):
        return tensordict

    def transform_observation_spec(self, observation_spec):
        check_recorder_spec(self, observation_spec)  # pre-flight, when attached to an env: before the first step
        if self.prediction_key is not None:
            obs = observation_spec[self.observation_key]
            observation_spec[self.prediction_key] = Unbounded(
                shape=(*obs.shape[:-1], self.n_actions), dtype=torch.float32, device=obs.device
            )
        return observation_spec

    def _check_batched_worker_compat(self) -> None:
        raise RuntimeError(
            "QBSPRecorder cannot live inside a SerialEnv/ParallelEnv worker: ParallelEnv workers do not see the "
            "policy's action_value, and each worker's recorder would train its own forest. Put it on the outer env: "
            "TransformedEnv(ParallelEnv(n, make_env), QBSPRecorder(...))."
        )

    def extra_repr(self) -> str:
        return (f"batch_size={self.batch_size}, n_actions={self.n_actions}, fits={self.n_fits}, "
                f"recorded={self.n_recorded}, skipped={self.n_skipped}, rejected={self.n_rejected}")
