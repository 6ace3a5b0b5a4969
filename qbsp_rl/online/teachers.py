"""Teachers: anything that maps a batch of states to a full Q-vector per state.

The distillation loop only ever asks a teacher one question, ``q_values(states) -> (n, m)``.
:class:`Teacher` is that protocol; the adapters below answer it for the usual sources of Q-values:

* :class:`SB3Teacher` -- a Stable-Baselines3 ``DQN`` (and anything exposing SB3's ``q_net``, or the
  ``quantile_net`` of sb3-contrib's ``QRDQN``, whose Q-value is the mean over quantiles);
* :class:`TorchTeacher` -- a plain ``torch.nn.Module`` that returns ``(n, m)`` Q-values;
* :class:`CallableTeacher` -- any Python function of a ``(n, d)`` NumPy array;
* :class:`TorchRLTeacher` -- a TorchRL / tensordict module that writes ``action_value`` (a ``QValueActor``);
  torch, tensordict and TorchRL are imported when one is built, so this module needs none of them.

:func:`as_teacher` wraps whatever it is given in the right adapter; every public entry point of qbsp-rl
(``distill``, ``evaluate``, ``RecordTeacher``) calls it, so users can pass an SB3 model directly.

Convention on observations. States given to a teacher, stored in buffers and learned by the forest are
the *raw* observations the environment emits, flattened to ``(n, d)``. If an SB3 model was trained
behind ``VecNormalize``, :class:`SB3Teacher` normalises the raw states itself with the (current)
running statistics before calling the network. The forest therefore learns thresholds in the
environment's own units, and is evaluated on an un-normalised environment.
"""
from __future__ import annotations

from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np

from ._obs_norm import ObsNormalization, as_obs_normalization  # noqa: F401  (ObsNormalization exported)
from .._validation import check_callable, check_int, check_key

__all__ = ["Teacher", "SB3Teacher", "TorchTeacher", "TorchRLTeacher", "CallableTeacher", "ObsNormalization",
           "as_teacher", "is_sb3_q_model"]


@runtime_checkable
class Teacher(Protocol):
    """What a teacher must provide.

    Attributes
    ----------
    n_actions : int
        Number of discrete actions ``m``.
    observation_space : gymnasium.spaces.Space or None
        The space of the raw observations the teacher expects, when known.

    Methods
    -------
    q_values(states) -> numpy.ndarray
        Q-vectors of shape ``(n, m)`` (float64) for states of shape ``(n, d)``.
    """

    n_actions: int
    observation_space: Any

    def q_values(self, states) -> np.ndarray:  # pragma: no cover - protocol
        ...


class _TeacherBase:
    """Shared checks and the greedy action for the adapters."""

    n_actions: int
    observation_space: Any = None
    n_features: int | None = None

    def _states(self, states) -> np.ndarray:
        X = np.asarray(states)
        if X.dtype == object:
            raise TypeError(f"{type(self).__name__}.q_values expects a numeric array of states. Got dtype object.")
        if X.ndim == 1:
            X = X[None, :]
        if X.ndim != 2:
            raise ValueError(
                f"{type(self).__name__}.q_values expects states of shape (n, d). Got shape {np.shape(states)} instead."
            )
        if self.n_features is not None and X.shape[1] != self.n_features:
            raise ValueError(
                f"{type(self).__name__} expects states with {self.n_features} features. Got {X.shape[1]} instead."
            )
        return X

    def _check_q(self, q, n: int) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (n, self.n_actions):
            raise ValueError(
                f"{type(self).__name__}: the teacher must return Q-values of shape ({n}, {self.n_actions}). "
                f"Got {q.shape} instead."
            )
        return q

    def act(self, states) -> np.ndarray:
        """Greedy actions ``argmax_a Q(s, a)`` (ties to the lowest index), shape (n,)."""
        return np.argmax(self.q_values(states), axis=1)


def _check_n_actions(n_actions, owner: str) -> int:
    # a missing n_actions is a wrong type (None), like any other required parameter left out
    return check_int(n_actions, "n_actions", owner, low=1)


def _space_n_features(space) -> int | None:
    """Width of the flattened raw observation for Box / Discrete spaces, None if unknown."""
    if space is None:
        return None
    shape = getattr(space, "shape", None)
    if type(space).__name__ == "Discrete":
        return 1
    if shape is None:
        return None
    return int(np.prod(shape)) if len(shape) else 1


class SB3Teacher(_TeacherBase):
    """A Stable-Baselines3 Q-learning model as a teacher.

    The network is called as SB3 calls it: the observations become a tensor on the network's device
    (through ``policy.obs_to_tensor`` for image spaces, which transposes channel-last images), then
    ``q_net(obs)`` (SB3's own ``preprocess_obs`` and features extractor), in eval mode. Each call
    reads the model's *current* weights, so a teacher built on a model that is still training follows it.

    Parameters
    ----------
    model : stable_baselines3.DQN, sb3_contrib.QRDQN, or their policy
        Anything with ``policy.q_net`` (DQN) or ``policy.quantile_net`` (QR-DQN; the Q-value is the
        mean over quantiles), or such a policy itself.
    vec_normalize : "auto", VecNormalize, ObsNormalization, path or None, default="auto"
        Observation normalisation applied to raw states before the network. ``"auto"`` uses
        ``model.get_vec_normalize_env()`` at every call (so it follows the running statistics of a model
        being trained; ``normalize_obs`` never updates them). A model reloaded with ``DQN.load(path)`` has
        no VecNormalize: pass its statistics here, as the ``VecNormalize`` itself, an :class:`ObsNormalization`
        or the path of the file ``VecNormalize.save`` wrote (a pickle: only open files you trust). ``None``
        feeds states unchanged: use it when the states you pass are already what the network was trained on.

    Attributes
    ----------
    n_actions : int
    observation_space : gymnasium.spaces.Space
    n_features : int
        Width of a flattened raw observation.

    Examples
    --------
    >>> from stable_baselines3 import DQN                          # doctest: +SKIP
    >>> teacher = SB3Teacher(DQN("MlpPolicy", "CartPole-v1"))      # doctest: +SKIP
    >>> teacher.q_values([[0.0, 0.0, 0.0, 0.0]]).shape             # doctest: +SKIP
    (1, 2)
    """

    def __init__(self, model, *, vec_normalize="auto"):
        from .preflight import check_q_value_teacher

        check_q_value_teacher(model, "SB3Teacher")
        policy = getattr(model, "policy", model)
        if hasattr(policy, "q_net"):
            self._net_name, self._quantiles = "q_net", False
        elif hasattr(policy, "quantile_net"):
            self._net_name, self._quantiles = "quantile_net", True
        else:
            raise TypeError(
                "SB3Teacher expects an SB3 Q-learning model (DQN, QR-DQN) or its policy, with a 'q_net' or "
                f"'quantile_net'. Got {type(model).__name__} instead."
            )
        if not hasattr(policy, "obs_to_tensor"):
            raise TypeError(f"SB3Teacher expects an SB3 policy with obs_to_tensor. Got {type(policy).__name__}.")
        action_space = policy.action_space
        if type(action_space).__name__ != "Discrete":
            raise TypeError(f"SB3Teacher needs a Discrete action space. Got {action_space} instead.")
        if not (isinstance(vec_normalize, str) and vec_normalize == "auto"):
            vec_normalize = as_obs_normalization(vec_normalize)
        obs_space = policy.observation_space
        if type(obs_space).__name__ not in ("Box", "Discrete"):
            raise TypeError(
                f"SB3Teacher supports Box and Discrete observation spaces (a forest reads flat vectors). Got {obs_space}."
            )
        from stable_baselines3.common.preprocessing import is_image_space

        self.model = model
        self.policy = policy
        self._image = bool(is_image_space(obs_space))
        self.vec_normalize = vec_normalize
        self.n_actions = int(action_space.n)
        self.observation_space = obs_space
        self.n_features = _space_n_features(obs_space)
        if isinstance(vec_normalize, ObsNormalization) and vec_normalize.mean.shape != tuple(obs_space.shape):
            raise ValueError(f"SB3Teacher: the VecNormalize statistics are for observations of shape "
                             f"{vec_normalize.mean.shape}; the model's are {tuple(obs_space.shape)}.")

    def _vec_normalize(self):
        if isinstance(self.vec_normalize, str):
            getter = getattr(self.model, "get_vec_normalize_env", None)
            return getter() if getter is not None else None
        return self.vec_normalize

    def q_values(self, states) -> np.ndarray:
        """Teacher Q-vectors for raw states of shape (n, d) (or one state (d,)); returns (n, m) float64."""
        import torch

        X = self._states(states)
        n = X.shape[0]
        obs = X.reshape((n,) + tuple(self.observation_space.shape)).astype(self.observation_space.dtype, copy=False)
        vn = self._vec_normalize()
        if vn is not None and type(self.observation_space).__name__ == "Box":
            obs = vn.normalize_obs(obs)
        net = getattr(self.policy, self._net_name)
        # dropout / batch-norm teachers must label in eval mode. ``train()`` walks every submodule and
        # costs more than a small network's forward pass, so it is only called when some module is in
        # training mode (during SB3 training, or a net the user left in train mode).
        training = [mod for mod in net.modules() if mod.training]
        if training:
            net.train(False)
        try:
            with torch.no_grad():
                if self._image:
                    obs_t, _ = self.policy.obs_to_tensor(obs)  # channel-last images are transposed there
                else:
                    # what obs_to_tensor does for flat spaces, without its per-call device lookup (it
                    # iterates the parameters); the net's features extractor preprocesses the tensor
                    param = next(net.parameters(), None)
                    obs_t = torch.as_tensor(obs, device=param.device if param is not None else None)
                out = net(obs_t)
                if self._quantiles:
                    out = out.mean(dim=1)  # (n, n_quantiles, m) -> (n, m)
                q = out.detach().cpu().numpy()
        finally:
            for mod in training:
                mod.training = True
        return self._check_q(q, n)

    def __repr__(self):
        return f"SB3Teacher({type(self.model).__name__}, n_actions={self.n_actions})"


class TorchTeacher(_TeacherBase):
    """A ``torch.nn.Module`` mapping a float tensor ``(n, d)`` to Q-values ``(n, m)``.

    Parameters
    ----------
    module : torch.nn.Module or callable on tensors
    n_actions : int
    observation_space : gymnasium.spaces.Space, optional
    device : str or torch.device, optional
        Where inputs are placed; defaults to the device of the module's first parameter (CPU if none).
    dtype : torch.dtype, optional
        Input dtype; defaults to ``torch.float32``.

    Examples
    --------
    >>> import torch
    >>> net = torch.nn.Linear(3, 2)
    >>> _ = torch.nn.init.zeros_(net.weight); _ = torch.nn.init.constant_(net.bias, 1.5)
    >>> TorchTeacher(net, n_actions=2).q_values([[0.1, 0.2, 0.3]])
    array([[1.5, 1.5]])
    """

    def __init__(self, module, n_actions: int, *, observation_space=None, device=None, dtype=None):
        self.module = check_callable(module, "module", "TorchTeacher")
        self.n_actions = _check_n_actions(n_actions, "TorchTeacher")
        self.observation_space = observation_space
        self.n_features = _space_n_features(observation_space)
        self.device = device
        self.dtype = dtype

    def _device(self):
        import torch

        if self.device is not None:
            return torch.device(self.device)
        params = getattr(self.module, "parameters", None)
        if params is not None:
            for p in params():
                return p.device
        return torch.device("cpu")

    def q_values(self, states) -> np.ndarray:
        """Q-vectors for states (n, d) (or one state (d,)); returns (n, m) float64."""
        import torch

        X = self._states(states)
        x = torch.as_tensor(np.asarray(X, dtype=np.float64), dtype=self.dtype or torch.float32, device=self._device())
        train = getattr(self.module, "train", None)
        was_training = getattr(self.module, "training", None)
        if train is not None and was_training:
            self.module.train(False)
        try:
            with torch.no_grad():
                out = self.module(x)
        finally:
            if train is not None and was_training:
                self.module.train(True)
        if not isinstance(out, torch.Tensor):
            raise TypeError(f"TorchTeacher: the module must return a tensor. Got {type(out).__name__} instead.")
        return self._check_q(out.detach().cpu().numpy(), X.shape[0])

    def __repr__(self):
        return f"TorchTeacher({type(self.module).__name__}, n_actions={self.n_actions})"


class CallableTeacher(_TeacherBase):
    """Any function ``fn(states: ndarray (n, d)) -> array-like (n, m)`` as a teacher.

    Parameters
    ----------
    fn : callable
    n_actions : int
    observation_space : gymnasium.spaces.Space, optional

    Examples
    --------
    >>> import numpy as np
    >>> t = CallableTeacher(lambda s: np.stack([s[:, 0], -s[:, 0]], axis=1), n_actions=2)
    >>> t.q_values([[1.0, 5.0], [-2.0, 0.0]])
    array([[ 1., -1.],
           [-2.,  2.]])
    >>> t.act([[1.0, 5.0], [-2.0, 0.0]])
    array([0, 1])
    """

    def __init__(self, fn: Callable, n_actions: int, *, observation_space=None):
        self.fn = check_callable(fn, "fn", "CallableTeacher")
        self.n_actions = _check_n_actions(n_actions, "CallableTeacher")
        self.observation_space = observation_space
        self.n_features = _space_n_features(observation_space)

    def q_values(self, states) -> np.ndarray:
        """Q-vectors for states (n, d) (or one state (d,)); returns (n, m) float64."""
        X = self._states(states)
        return self._check_q(self.fn(np.asarray(X, dtype=np.float64)), X.shape[0])

    def __repr__(self):
        return f"CallableTeacher({getattr(self.fn, '__name__', type(self.fn).__name__)}, n_actions={self.n_actions})"


def _spec_n_actions(spec, action_key="action"):
    """Actions of a discrete (one-hot or categorical) TorchRL action spec, ``None`` if it is not one."""
    if spec is None:
        return None
    try:
        from torchrl.data import Categorical, Composite, OneHot
    except ImportError:  # pragma: no cover - a spec exists only if TorchRL does
        return None
    if isinstance(spec, Composite):
        if action_key not in spec.keys(True, True):
            return None
        spec = spec[action_key]
    # exact types: MultiOneHot subclasses OneHot, MultiCategorical and Binary subclass Categorical
    if type(spec) in (OneHot, Categorical):
        return int(spec.space.n)
    return None


class TorchRLTeacher(_TeacherBase):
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
        try:
            import torch
            import tensordict  # noqa: F401
        except ImportError as exc:  # pragma: no cover - exercised only without the extra
            raise ImportError('TorchRLTeacher needs TorchRL and tensordict: pip install "qbsp-rl[torchrl]"') from exc
        owner = "TorchRLTeacher"
        self.module = check_callable(module, "module", owner)
        self.observation_key = check_key(observation_key, "observation_key", owner)
        self.action_value_key = check_key(action_value_key, "action_value_key", owner)
        from .preflight import check_torchrl_q_module

        check_torchrl_q_module(module, self.action_value_key, owner)
        self.observation_space = observation_space
        self.n_features = None
        inferred = _spec_n_actions(getattr(module, "spec", None))
        if n_actions is None and inferred is None:
            raise TypeError(
                "TorchRLTeacher could not infer the number of actions from module.spec (it has no discrete "
                "action spec): pass n_actions=."
            )
        self.n_actions = check_int(inferred if n_actions is None else n_actions, "n_actions", owner, low=1)
        if inferred is not None and inferred != self.n_actions:
            raise ValueError(f"n_actions={self.n_actions} but the module's action spec has {inferred} actions.")
        params = next(iter(module.parameters()), None) if hasattr(module, "parameters") else None
        self._dtype = params.dtype if params is not None and params.is_floating_point() else torch.float32
        self._device = params.device if params is not None else torch.device("cpu")

    def q_values(self, states) -> np.ndarray:
        """Teacher Q-vectors, shape (n, n_actions) float64; a single state (d,) gives (n_actions,)."""
        import torch
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        single = np.ndim(states) == 1
        x = self._states(states).astype(np.float64, copy=False)
        obs = torch.as_tensor(x, dtype=self._dtype, device=self._device)
        td = TensorDict({self.observation_key: obs}, batch_size=[x.shape[0]], device=self._device)
        # labels are the greedy network's values whatever exploration the module wraps
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            out = self.module(td)
        out = td if out is None else out
        q = out.get(self.action_value_key, None)
        if q is None:
            raise KeyError(f"The teacher module wrote no {self.action_value_key!r} entry.")
        q = self._check_q(q.detach().cpu().numpy(), x.shape[0])
        return q[0] if single else q

    def __repr__(self):
        return f"TorchRLTeacher({type(self.module).__name__}, n_actions={self.n_actions})"


def is_sb3_q_model(obj) -> bool:
    """Whether ``obj`` is an SB3 Q-learning model or policy (``q_net`` or ``quantile_net`` plus ``obs_to_tensor``);
    an adapter (an :class:`SB3Teacher`) is not one, so it keeps its own normalisation."""
    if isinstance(obj, _TeacherBase):
        return False
    policy = getattr(obj, "policy", obj)
    return hasattr(policy, "obs_to_tensor") and (hasattr(policy, "q_net") or hasattr(policy, "quantile_net"))


_is_sb3_q_model = is_sb3_q_model  # the name importance and older code use


def _is_torchrl_module(obj) -> bool:
    mod = type(obj).__module__ or ""
    return mod.startswith(("torchrl.", "tensordict.")) or hasattr(obj, "in_keys") and hasattr(obj, "out_keys")


def as_teacher(obj, n_actions: int | None = None, *, observation_space=None) -> Teacher:
    """Wrap ``obj`` in the matching teacher adapter (a :class:`Teacher` is returned unchanged).

    Parameters
    ----------
    obj : Teacher, SB3 model or policy, TorchRL module, torch.nn.Module, or callable
    n_actions : int, optional
        Required for plain torch modules and callables (they carry no action space).
    observation_space : gymnasium.spaces.Space, optional
        Passed to :class:`TorchTeacher` / :class:`CallableTeacher`.

    Returns
    -------
    Teacher

    Examples
    --------
    >>> t = as_teacher(lambda s: s[:, :2], n_actions=2)
    >>> type(t).__name__, as_teacher(t) is t
    ('CallableTeacher', True)
    """
    from .preflight import check_q_value_teacher

    if isinstance(obj, _TeacherBase) or isinstance(obj, Teacher) and not is_sb3_q_model(obj):
        return obj
    check_q_value_teacher(obj, "qbsp-rl")
    if is_sb3_q_model(obj):
        return SB3Teacher(obj)
    if _is_torchrl_module(obj):
        return TorchRLTeacher(obj, n_actions=n_actions, observation_space=observation_space)
    try:
        import torch

        is_module = isinstance(obj, torch.nn.Module)
    except ImportError:  # torch is optional
        is_module = False
    if is_module or callable(obj):
        if n_actions is None:
            raise TypeError(
                f"as_teacher needs n_actions for a {type(obj).__name__} (it has no action space). "
                "Pass n_actions=..."
            )
        cls = TorchTeacher if is_module else CallableTeacher
        return cls(obj, n_actions, observation_space=observation_space)
    raise TypeError(
        "Expected a teacher: an object with q_values(states), an SB3 DQN/QR-DQN, a TorchRL Q-value module, "
        f"a torch module or a callable. Got {type(obj).__name__} instead."
    )

