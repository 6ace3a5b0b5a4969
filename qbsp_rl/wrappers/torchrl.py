"""TorchRL integration: distil a teacher's rollouts online and deploy the forest as a TorchRL actor.

Three pieces, each following TorchRL's own contracts (TorchRL 0.15, tensordict 0.15):

* :class:`QBSPRecorder` - a :class:`torchrl.envs.Transform` that takes ``(observation, action_value)``
  rows from a teacher's rollouts (a ``QValueActor`` writes ``action_value``), keeps them in a
  :class:`~qbsp_rl.buffer.TransitionBuffer` and feeds the forest every ``batch_size`` rows. It works on a
  ``TransformedEnv``, as a collector ``postproc`` and as a replay-buffer transform.
* :class:`QBSPActor` - the forest as a ``TensorDictModuleBase`` writing ``action``, ``action_value`` and
  ``chosen_action_value`` the way ``QValueModule`` does, for one-hot and categorical action specs. Its
  trees live in fixed-size torch buffers, so TorchRL's weight synchronisation
  (``collector.update_policy_weights_(actor)``) ships them to collector workers, local or remote.
* :class:`TorchRLTeacher` - a teacher adapter (``q_values(states) -> (n, m)``) for any tensordict
  module that writes ``action_value``.

See ``docs/torchrl.md`` for where each piece runs with multi-process and distributed collectors.
"""
from __future__ import annotations

import os
import time
from numbers import Integral

import numpy as np

try:
    import torch
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModuleBase
    from torchrl.data import Categorical, Composite, OneHot, Unbounded
    from torchrl.envs import Transform
    from torchrl.envs.utils import ExplorationType, set_exploration_type
except ImportError as exc:  # pragma: no cover - exercised only without the extra installed
    raise ImportError(
        'qbsp_rl.wrappers.torchrl needs TorchRL and tensordict: pip install "qbsp-rl[torchrl]"'
    ) from exc

from ..buffer import TransitionBuffer
from ..flat import FlatForest
from ..metrics import fidelity

__all__ = ["QBSPActor", "QBSPRecorder", "TorchRLTeacher"]

# FlatForest fields and the dtypes the prediction kernels were compiled for.
_NODE_INT = ("left", "f1", "f2")
_NODE_FLOAT = ("w1", "w2", "b", "n_samples", "sse")
_TORCH_OF = {np.int32: torch.int32, np.float64: torch.float64}


# --------------------------------------------------------------------------- helpers
def _check_key(name: str, key, owner: str):
    if isinstance(key, str) or (isinstance(key, tuple) and key and all(isinstance(k, str) for k in key)):
        return key
    raise TypeError(f"The '{name}' parameter of {owner} must be a str or a tuple of str. Got {key!r} instead.")


def _as_flat(forest) -> FlatForest:
    """The frozen view of ``forest`` (a FlatForest, or anything with ``flat()`` such as a QBSPForest)."""
    if isinstance(forest, FlatForest):
        return forest
    flat = getattr(forest, "flat", None)
    if not callable(flat):
        raise TypeError(
            f"Expected a QBSPForest or a FlatForest (an object with a flat() method). Got {type(forest).__name__} instead."
        )
    out = flat()
    if not isinstance(out, FlatForest):
        raise TypeError(f"{type(forest).__name__}.flat() must return a FlatForest. Got {type(out).__name__} instead.")
    return out


def _is_fitted(forest) -> bool:
    return getattr(forest, "n_features_in_", None) is not None


def _discrete_action_spec(spec, action_key):
    """(one_hot, n_actions, dtype, leaf spec) for an action spec; ``spec=None`` means categorical indices."""
    if spec is None:
        return False, None, torch.int64, None
    if isinstance(spec, Composite):
        if action_key not in spec.keys(True, True):
            raise KeyError(f"The action spec has no {action_key!r} entry. Found keys {list(spec.keys(True, True))}.")
        spec = spec[action_key]
    # exact types: MultiOneHot subclasses OneHot, MultiCategorical and Binary subclass Categorical
    if type(spec) is OneHot:
        return True, int(spec.space.n), spec.dtype, spec
    if type(spec) is Categorical:
        return False, int(spec.space.n), spec.dtype, spec
    raise TypeError(
        f"Expected a OneHot or Categorical action spec (one discrete action). Got {type(spec).__name__} instead."
    )


def _spec_n_actions(spec, action_key="action"):
    try:
        return _discrete_action_spec(spec, action_key)[1]
    except (KeyError, TypeError):
        return None


def _rows(t: "torch.Tensor") -> np.ndarray:
    """A tensor of shape (..., k) as a float64 array (n, k), detached from autograd and the device."""
    if t.ndim == 0:
        raise ValueError(f"Expected a tensor of shape (..., k). Got a scalar of shape {tuple(t.shape)} instead.")
    return t.detach().reshape(-1, t.shape[-1]).cpu().numpy().astype(np.float64, copy=False)


# --------------------------------------------------------------------------- teacher adapter
class TorchRLTeacher:
    """A teacher backed by a TorchRL / tensordict module that writes ``action_value``.

    Parameters
    ----------
    module : TensorDictModuleBase
        For instance a ``QValueActor``, a ``TensorDictSequential(QValueActor, EGreedyModule)`` (labels are
        read from ``action_value``, which exploration leaves untouched), or any module mapping a
        tensordict with ``observation_key`` to one with ``action_value_key``.
    n_actions : int, optional
        Width of the Q-vector. Inferred from ``module.spec`` (a ``QValueActor`` built with ``spec=`` has it).
    observation_key, action_value_key : str or tuple of str
        Keys read and written by ``module``.
    observation_space : object, optional
        Reported as ``observation_space`` (the Teacher protocol's optional field); not used here.

    Examples
    --------
    >>> import numpy as np, torch
    >>> from tensordict.nn import TensorDictModule
    >>> net = TensorDictModule(lambda o: torch.stack([o[..., 0], -o[..., 0]], -1),
    ...                        in_keys=["observation"], out_keys=["action_value"])
    >>> teacher = TorchRLTeacher(net, n_actions=2)
    >>> teacher.q_values(np.array([[1.0, 0.0], [-2.0, 5.0]])).tolist()
    [[1.0, -1.0], [-2.0, 2.0]]
    """

    def __init__(self, module, *, n_actions: int | None = None, observation_key="observation",
                 action_value_key="action_value", observation_space=None):
        if not callable(module):
            raise TypeError(f"TorchRLTeacher expects a tensordict module. Got {type(module).__name__} instead.")
        self.module = module
        self.observation_key = _check_key("observation_key", observation_key, "TorchRLTeacher")
        self.action_value_key = _check_key("action_value_key", action_value_key, "TorchRLTeacher")
        self.observation_space = observation_space
        inferred = _spec_n_actions(getattr(module, "spec", None))
        if n_actions is None:
            n_actions = inferred
        if n_actions is None:
            raise ValueError(
                "TorchRLTeacher could not infer the number of actions from module.spec: pass n_actions=."
            )
        if isinstance(n_actions, bool) or not isinstance(n_actions, Integral) or n_actions < 1:
            raise ValueError(f"The 'n_actions' parameter of TorchRLTeacher must be an int >= 1. Got {n_actions!r} instead.")
        if inferred is not None and inferred != n_actions:
            raise ValueError(f"n_actions={n_actions} but the module's action spec has {inferred} actions.")
        self.n_actions = int(n_actions)
        params = next(iter(module.parameters()), None) if hasattr(module, "parameters") else None
        self._dtype = params.dtype if params is not None and params.is_floating_point() else torch.float32
        self._device = params.device if params is not None else torch.device("cpu")

    def q_values(self, states) -> np.ndarray:
        """Teacher Q-vectors, shape (n, n_actions) float64; a single state (d,) gives (n_actions,)."""
        x = np.asarray(states, dtype=np.float64)
        single = x.ndim == 1
        if single:
            x = x[None, :]
        if x.ndim != 2:
            raise ValueError(f"Expected states of shape (n, d) or (d,). Got {np.shape(states)} instead.")
        obs = torch.as_tensor(x, dtype=self._dtype, device=self._device)
        td = TensorDict({self.observation_key: obs}, batch_size=[x.shape[0]], device=self._device)
        # labels are the greedy network's values whatever exploration the module wraps
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.module(td)
        out = td if out is None else out
        q = out.get(self.action_value_key, None)
        if q is None:
            raise KeyError(f"The teacher module wrote no {self.action_value_key!r} entry.")
        q = q.detach().cpu().numpy().astype(np.float64)
        if q.shape != (x.shape[0], self.n_actions):
            raise ValueError(
                f"The teacher's {self.action_value_key!r} must have shape ({x.shape[0]}, {self.n_actions}). "
                f"Got {q.shape} instead."
            )
        return q[0] if single else q


# --------------------------------------------------------------------------- the forest as an actor
class QBSPActor(TensorDictModuleBase):
    """The forest as a TorchRL actor: drop-in for a ``QValueActor``.

    Reads ``observation_key`` and writes ``action`` (in the spec's encoding), ``action_value`` (the forest's
    Q-estimates, float32) and ``chosen_action_value`` (shape ``(..., 1)``), exactly the layout of
    ``QValueModule``, for any leading batch shape, including none. Unlike ``QValueModule``'s one-hot path,
    tied Q-values (common with piecewise-constant trees) give a single hot entry, the lowest index, and the
    action has the spec's dtype.

    The trees are copied into torch buffers of a fixed size (``node_capacity`` nodes), so the actor pickles
    cheaply and TorchRL's weight synchronisation updates the copies held by collector workers in place
    (``collector.update_policy_weights_(actor)``). Call :meth:`refresh` after the live forest learned.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
        A fitted forest (its current trees are copied) or a frozen :class:`~qbsp_rl.flat.FlatForest`.
    spec : OneHot, Categorical or Composite, optional
        The env's action spec (``env.action_spec``; batched or unbatched). ``None`` writes categorical
        indices (int64).
    observation_key, action_key, action_value_key, chosen_action_value_key : str or tuple of str
        As in ``QValueActor``.
    action_mask_key : str or tuple of str, optional
        A boolean mask of allowed actions; masked actions are never chosen (as ``QValueModule``).
    node_capacity : int, optional
        Nodes the buffers hold, fixed for the actor's lifetime because synchronised weights must keep
        their shapes. Default: ``max(2 * current nodes, 4 * max_leaves * n_trees)``, with 1024 nodes per
        tree when the forest has no ``max_leaves`` cap.

    Examples
    --------
    A one-cut forest on 4 features: action 0 when ``x0 < 0``, else action 1.

    >>> import numpy as np, torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import OneHot
    >>> from qbsp_rl.flat import FlatForest
    >>> z = np.zeros(3)
    >>> flat = FlatForest(n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0],
    ...                   f2=[1, 0, 0], w1=[1.0, 0, 0], w2=z, b=z, value=[[0.5, 0.5], [1, 0], [0, 1]],
    ...                   bias=[0.0, 0.0], n_samples=z, sse=z, lo=np.zeros(4), scale=np.ones(4),
    ...                   tree_kind=("shared",), tree_action=[-1])
    >>> actor = QBSPActor(flat, OneHot(2, dtype=torch.int64))
    >>> td = actor(TensorDict(observation=torch.tensor([[-1.0, 0, 0, 0], [2.0, 0, 0, 0]]), batch_size=[2]))
    >>> td["action"].tolist(), td["chosen_action_value"].tolist()
    ([[1, 0], [0, 1]], [[1.0], [1.0]])
    """

    def __init__(self, forest, spec=None, *, observation_key="observation", action_key="action",
                 action_value_key="action_value", chosen_action_value_key="chosen_action_value",
                 action_mask_key=None, node_capacity: int | None = None):
        super().__init__()
        owner = "QBSPActor"
        self.observation_key = _check_key("observation_key", observation_key, owner)
        action_key = _check_key("action_key", action_key, owner)
        action_value_key = _check_key("action_value_key", action_value_key, owner)
        chosen_action_value_key = _check_key("chosen_action_value_key", chosen_action_value_key, owner)
        self.action_mask_key = None if action_mask_key is None else _check_key("action_mask_key", action_mask_key, owner)
        flat = _as_flat(forest)
        self.one_hot, n, self._action_dtype, self.action_spec = _discrete_action_spec(spec, action_key)
        if n is not None and n != flat.n_actions:
            raise ValueError(f"The action spec has {n} actions but the forest predicts {flat.n_actions}.")
        self.in_keys = [self.observation_key] + ([self.action_mask_key] if self.action_mask_key is not None else [])
        self.out_keys = [action_key, action_value_key, chosen_action_value_key]
        self.n_features = int(flat.n_features)
        self.n_actions = int(flat.n_actions)
        self.n_trees = int(flat.n_trees)
        self.tree_kind = flat.tree_kind
        n_nodes = int(flat.left.shape[0])
        if node_capacity is None:
            max_leaves = forest.get_params().get("max_leaves") if hasattr(forest, "get_params") else None
            # a QBSPForest never grows a tree past max_leaves leaves (2 * max_leaves - 1 nodes); keep 2x room
            per_tree = 4 * int(max_leaves) if max_leaves else 1024
            node_capacity = max(2 * n_nodes, per_tree * self.n_trees)
        if isinstance(node_capacity, bool) or not isinstance(node_capacity, Integral) or node_capacity < n_nodes:
            raise ValueError(
                f"The 'node_capacity' parameter of QBSPActor must be an int >= the forest's {n_nodes} nodes. "
                f"Got {node_capacity!r} instead."
            )
        self.node_capacity = int(node_capacity)
        cap, d, m, t = self.node_capacity, self.n_features, self.n_actions, self.n_trees
        for name in _NODE_INT:
            self.register_buffer(f"flat_{name}", torch.full((cap,), -1 if name == "left" else 0, dtype=torch.int32))
        for name in _NODE_FLOAT:
            self.register_buffer(f"flat_{name}", torch.zeros(cap, dtype=torch.float64))
        self.register_buffer("flat_value", torch.zeros(cap, m, dtype=torch.float64))
        self.register_buffer("flat_tree_offset", torch.zeros(t + 1, dtype=torch.int32))
        self.register_buffer("flat_tree_action", torch.zeros(t, dtype=torch.int32))
        self.register_buffer("flat_bias", torch.zeros(m, dtype=torch.float64))
        self.register_buffer("flat_lo", torch.zeros(d, dtype=torch.float64))
        self.register_buffer("flat_scale", torch.ones(d, dtype=torch.float64))
        # bumped on every load; part of the synchronised weights, so a worker notices new trees
        self.register_buffer("flat_version", torch.zeros((), dtype=torch.int64))
        self.forest = None if isinstance(forest, FlatForest) else forest
        self._flat_cache = (None, None)
        self._load(flat)

    # ------------------------------------------------------------------ weights
    def _load(self, flat: FlatForest) -> None:
        if (flat.n_features, flat.n_actions, flat.n_trees) != (self.n_features, self.n_actions, self.n_trees):
            raise ValueError(
                f"This QBSPActor holds {self.n_trees} trees over {self.n_features} features and {self.n_actions} "
                f"actions. Got a forest with {flat.n_trees}, {flat.n_features} and {flat.n_actions} instead."
            )
        n = int(flat.left.shape[0])
        if n > self.node_capacity:
            raise ValueError(
                f"The forest has {n} nodes, more than this actor's node_capacity={self.node_capacity}. Build a new "
                "QBSPActor with a larger node_capacity (synchronised weights keep a fixed size)."
            )
        with torch.no_grad():
            for name in _NODE_INT + _NODE_FLOAT + ("value",):
                buf = getattr(self, f"flat_{name}")
                buf[:n].copy_(torch.from_numpy(getattr(flat, name)))
                buf[n:] = -1 if name == "left" else 0  # stale rows become unreachable leaves
            for name in ("tree_offset", "tree_action", "bias", "lo", "scale"):
                getattr(self, f"flat_{name}").copy_(torch.from_numpy(getattr(flat, name)))
            self.flat_version += 1
        self.tree_kind = flat.tree_kind

    def refresh(self, forest=None) -> "QBSPActor":
        """Copy the current trees of ``forest`` (default: the live forest this actor was built from).

        Returns ``self``. Copies sent to collector workers follow through
        ``collector.update_policy_weights_(actor)``.
        """
        src = self.forest if forest is None else forest
        if src is None:
            raise ValueError(
                "This QBSPActor has no live forest (it was built from a FlatForest, or it is a copy made by "
                "pickling): pass the forest to refresh(forest)."
            )
        self._load(_as_flat(src))
        return self

    def flat(self) -> FlatForest:
        """The trees this actor currently plays, as a :class:`~qbsp_rl.flat.FlatForest` (a view)."""
        key = (int(self.flat_version), self.flat_left.data_ptr())
        if self._flat_cache[0] != key:
            n = int(self.flat_tree_offset[-1])
            arr = {name: getattr(self, f"flat_{name}").detach().cpu().numpy() for name in
                   _NODE_INT + _NODE_FLOAT + ("value", "tree_offset", "tree_action", "bias", "lo", "scale")}
            for name in _NODE_INT + _NODE_FLOAT + ("value",):
                arr[name] = arr[name][:n]
            flat = FlatForest(n_features=self.n_features, n_actions=self.n_actions, tree_kind=self.tree_kind, **arr)
            self._flat_cache = (key, flat)
        return self._flat_cache[1]

    def __getstate__(self):
        # worker copies carry the buffers only: the live forest (window, hulls) stays in the main process
        state = self.__dict__.copy()
        state["forest"] = None
        state["_flat_cache"] = (None, None)
        return state

    # ------------------------------------------------------------------ acting
    def forward(self, tensordict):
        obs = tensordict.get(self.observation_key, None)
        if obs is None:
            raise KeyError(f"QBSPActor: {self.observation_key!r} not found in the tensordict.")
        if obs.ndim == 0 or obs.shape[-1] != self.n_features:
            raise ValueError(
                f"QBSPActor expects {self.observation_key!r} of shape (..., {self.n_features}). "
                f"Got {tuple(obs.shape)} instead."
            )
        q = self.flat().predict(_rows(obs))
        values = torch.as_tensor(q, dtype=torch.float32).reshape(*obs.shape[:-1], self.n_actions).to(obs.device)
        if self.action_mask_key is not None:
            mask = tensordict.get(self.action_mask_key, None)
            if mask is None:
                raise KeyError(f"QBSPActor: action mask {self.action_mask_key!r} not found in the tensordict.")
            values = torch.where(mask.to(torch.bool), values, torch.finfo(values.dtype).min)
        idx = values.argmax(-1)  # first maximum: ties go to the lowest index, as forest.act
        if self.one_hot:
            action = torch.nn.functional.one_hot(idx, self.n_actions).to(self._action_dtype)
        else:
            action = idx.to(self._action_dtype)
        chosen = values.gather(-1, idx.unsqueeze(-1))
        for key, val in zip(self.out_keys, (action, values, chosen)):
            tensordict.set(key, val)
        return tensordict


# --------------------------------------------------------------------------- the recorder
class QBSPRecorder(Transform):
    """Distil a teacher online from TorchRL data: a ``Transform`` that feeds a Q-BSP forest.

    Every row it sees contributes ``(observation, teacher Q-vector)`` to a buffer; each time the buffer holds
    ``batch_size`` rows the forest is fitted on them (``forest.partial_fit``) and the buffer is cleared, the
    paper's Fig. 1 loop. Before each fit, the forest's predictions on the new rows are scored against the
    teacher (prequential MAE, RMSE, agreement), kept in :attr:`history` and sent to ``logger``.

    Where it runs (see ``docs/torchrl.md``):

    * on an env: ``TransformedEnv(env, QBSPRecorder(...))`` records, at each ``env.step``, the step-t data
      the policy wrote (``_step``), for ``env.rollout`` and for any collector over that env;
    * ``Collector(..., postproc=recorder)``: each collected batch (``forward``), in the main process even
      with multi-process and distributed collectors;
    * a replay buffer: ``rb.append_transform(recorder, invert=True)`` records on ``extend``, a plain
      ``rb.append_transform(recorder)`` on ``sample``.

    Rows without teacher output are skipped, not learnt: a tensordict without ``action_value`` (a random
    policy, a reset) and all-zero ``action_value`` rows, which is what collector batches hold during
    ``init_random_frames``. With ``teacher=`` the recorder labels observations itself instead, so it can
    distil from rollouts of any policy (DAgger-style, e.g. with a :class:`QBSPActor` acting).

    Parameters
    ----------
    forest : QBSPForest, optional
        The forest to train, available as :attr:`forest`. Default: ``QBSPForest(n_actions)``, created when
        the number of actions is known (from ``n_actions``, ``teacher`` or the first labelled rows).
    batch_size : int
        Rows per ``partial_fit``.
    teacher : TensorDictModuleBase, Teacher or SB3 model, optional
        Label observations with this teacher, ignoring any ``action_value`` in the data. A tensordict module
        is wrapped in :class:`TorchRLTeacher`, anything else goes through :func:`qbsp_rl.teachers.as_teacher`.
    n_actions : int, optional
        Width of the Q-vectors, when neither ``forest`` nor ``teacher`` gives it.
    observation_key, action_value_key : str or tuple of str
        Keys read.
    prediction_key : str or tuple of str, optional
        If set, the recorder also writes the forest's current Q-estimate of each observation under this key
        (float32, NaN before the first fit) and declares it in the observation spec.
    logger : torchrl.record.loggers.Logger, optional
        Receives ``<log_prefix>/mae``, ``/rmse``, ``/agreement``, ``/n_leaves`` and ``/fit_seconds`` after each
        fit, at step = rows seen so far (:attr:`frames_seen`).
    log_prefix : str
    on_fit : callable, optional
        Called as ``on_fit(recorder)`` after each fit (e.g. to refresh an actor).

    Attributes
    ----------
    forest : QBSPForest or None
    history : list of dict
        One entry per fit: ``frames``, ``rows``, ``mae``, ``rmse``, ``agreement`` (absent for the first fit),
        ``n_leaves`` (total), ``n_leaves_per_action``, ``fit_seconds``.
    frames_seen, n_recorded, n_skipped, n_fits : int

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

    def __init__(self, forest=None, *, batch_size: int = 1000, teacher=None, n_actions: int | None = None,
                 observation_key="observation", action_value_key="action_value", prediction_key=None,
                 logger=None, log_prefix: str = "distill", on_fit=None):
        super().__init__(in_keys=[], out_keys=[])  # keeps the base class's key loops empty
        owner = "QBSPRecorder"
        if isinstance(batch_size, bool) or not isinstance(batch_size, Integral) or batch_size < 1:
            raise ValueError(f"The 'batch_size' parameter of QBSPRecorder must be an int >= 1. Got {batch_size!r} instead.")
        self.observation_key = _check_key("observation_key", observation_key, owner)
        self.action_value_key = _check_key("action_value_key", action_value_key, owner)
        self.prediction_key = None if prediction_key is None else _check_key("prediction_key", prediction_key, owner)
        if isinstance(teacher, TensorDictModuleBase):
            teacher = TorchRLTeacher(teacher, n_actions=n_actions, observation_key=self.observation_key)
        elif teacher is not None:
            from ..teachers import as_teacher

            teacher = as_teacher(teacher, n_actions)
        if on_fit is not None and not callable(on_fit):
            raise TypeError(f"The 'on_fit' parameter of QBSPRecorder must be callable. Got {type(on_fit).__name__} instead.")
        if logger is not None and not callable(getattr(logger, "log_scalar", None)):
            raise TypeError(
                f"The 'logger' parameter of QBSPRecorder must have log_scalar(name, value, step). Got {type(logger).__name__}."
            )
        known = {}
        for src, value in (("n_actions", n_actions), ("forest", getattr(forest, "n_actions", None)),
                           ("teacher", getattr(teacher, "n_actions", None))):
            if value is not None:
                if isinstance(value, bool) or not isinstance(value, Integral) or value < 1:
                    raise ValueError(f"The number of actions ({src}) must be an int >= 1. Got {value!r} instead.")
                known[src] = int(value)
        if len(set(known.values())) > 1:
            raise ValueError(f"Conflicting numbers of actions: {known}.")
        self.n_actions = next(iter(known.values()), None)
        if self.prediction_key is not None and self.n_actions is None:
            raise ValueError("prediction_key needs the number of actions: pass n_actions=, a forest or a teacher.")
        self.batch_size = int(batch_size)
        self.teacher = teacher
        self.logger = logger
        self.log_prefix = str(log_prefix)
        self.on_fit = on_fit
        self.forest = forest
        self._pending = TransitionBuffer(self.batch_size)
        self.history: list[dict] = []
        self.frames_seen = self.n_recorded = self.n_skipped = self.n_fits = 0
        self._owner_pid = os.getpid()
        if self.forest is None and self.n_actions is not None:
            self._make_forest(self.n_actions)

    # ------------------------------------------------------------------ buffer and fitting
    def _make_forest(self, n_actions: int) -> None:
        from ..forest import QBSPForest

        self.forest = QBSPForest(n_actions)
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
        x = _rows(obs)
        n = x.shape[0]
        self.frames_seen += n
        if self.teacher is not None:
            q = np.asarray(self.teacher.q_values(x), dtype=np.float64).reshape(n, -1)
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
        for name, arr in (("observations", x), ("Q-values", q)):
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"QBSPRecorder got non-finite {name} (NaN or inf); nothing from this batch was kept.")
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
        entry = {"frames": self.frames_seen, "rows": int(X.shape[0])}
        if _is_fitted(self.forest):
            entry.update(fidelity(Q, np.asarray(self.forest.predict(X), dtype=np.float64)))
        t0 = time.perf_counter()
        self.forest.partial_fit(X, Q)  # if this raises, the rows stay pending: nothing is lost
        entry["fit_seconds"] = time.perf_counter() - t0
        self._pending.clear()
        self.n_fits += 1
        entry["n_leaves"] = int(self.forest.n_leaves_total)
        per_action = getattr(self.forest, "n_leaves", None)
        if per_action is not None:
            entry["n_leaves_per_action"] = np.asarray(per_action).tolist()
        self.history.append(entry)
        if self.logger is not None:
            for k in ("mae", "rmse", "agreement", "n_leaves", "fit_seconds"):
                if k in entry:
                    self.logger.log_scalar(f"{self.log_prefix}/{k}", float(entry[k]), step=self.frames_seen)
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
        """The :attr:`history` entry of the last fit (empty before the first)."""
        return dict(self.history[-1]) if self.history else {}

    def _predict_into(self, td) -> None:
        obs = td.get(self.observation_key, None)
        if obs is None:
            return
        shape = (*obs.shape[:-1], self.n_actions)
        if self.forest is not None and _is_fitted(self.forest):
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
                f"recorded={self.n_recorded}, skipped={self.n_skipped}")
