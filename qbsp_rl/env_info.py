"""What a forest knows about the environment it was distilled on: the env id, feature and action names, and
the observation space's shape and bounds. Saved in the forest file (format version 3) and used by export,
importance, verification and the command line as their defaults.

>>> import numpy as np
>>> info = EnvInfo(env_id="CartPole-v1", feature_names=("x", "v", "theta", "omega"), action_names=("left", "right"))
>>> info.check(n_features=4, n_actions=2).action_names
('left', 'right')
>>> EnvInfo.from_dict(info.to_dict()) == info
True
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

__all__ = ["EnvInfo", "KNOWN_FEATURE_NAMES", "KNOWN_ACTION_NAMES", "HIGHWAY_ACTION_NAMES", "ensure_registered",
           "kinematics_feature_names"]


def _names(value, what):
    if value is None:
        return None
    if isinstance(value, str):
        raise TypeError(f"{what} must be a sequence of str (one per entry). Got the single str {value!r} instead.")
    out = tuple(str(v) for v in value)
    if len(set(out)) != len(out):
        raise ValueError(f"{what} must be distinct. Got {list(out)!r}.")
    return out


def _bounds(value, what):
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if np.any(np.isnan(arr)):
        raise ValueError(f"{what} must not contain NaN. Got {arr.tolist()!r}.")
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class EnvInfo:
    """Environment metadata carried by a :class:`~qbsp_rl.QBSPForest` (every field optional).

    Parameters
    ----------
    env_id : str, optional
        The gymnasium id (or any name the user gives the environment).
    feature_names, action_names : sequence of str, optional
        One name per observation feature (flattened order) and per discrete action.
    observation_shape : tuple of int, optional
        The observation space's shape before flattening.
    observation_low, observation_high : sequence of float, optional
        The observation space's bounds, flattened (``±inf`` where unbounded).
    """

    env_id: str | None = None
    feature_names: tuple | None = None
    action_names: tuple | None = None
    observation_shape: tuple | None = None
    observation_low: tuple | None = field(default=None, compare=True)
    observation_high: tuple | None = field(default=None, compare=True)

    def __post_init__(self):
        if self.env_id is not None and not isinstance(self.env_id, str):
            raise TypeError(f"env_id must be a str or None. Got {self.env_id!r} instead.")
        object.__setattr__(self, "feature_names", _names(self.feature_names, "feature_names"))
        object.__setattr__(self, "action_names", _names(self.action_names, "action_names"))
        if self.observation_shape is not None:
            object.__setattr__(self, "observation_shape", tuple(int(s) for s in self.observation_shape))
        object.__setattr__(self, "observation_low", _bounds(self.observation_low, "observation_low"))
        object.__setattr__(self, "observation_high", _bounds(self.observation_high, "observation_high"))
        lo, hi = self.observation_low, self.observation_high
        if lo is not None and hi is not None:
            if len(lo) != len(hi):
                raise ValueError(f"observation_low and observation_high must have the same length. "
                                 f"Got {len(lo)} and {len(hi)} instead.")
            if any(a > b for a, b in zip(lo, hi)):
                raise ValueError("observation_low must be <= observation_high everywhere.")
        n = self._n_features_declared()
        for name in ("feature_names", "observation_low", "observation_high"):
            v = getattr(self, name)
            if v is not None and n is not None and len(v) != n:
                raise ValueError(f"{name} must have one entry per feature ({n}). Got {len(v)} instead.")

    def _n_features_declared(self):
        if self.observation_shape is not None:
            return int(np.prod(self.observation_shape)) if self.observation_shape else 1
        for name in ("feature_names", "observation_low", "observation_high"):
            v = getattr(self, name)
            if v is not None:
                return len(v)
        return None

    @property
    def is_empty(self) -> bool:
        """True when no field is set."""
        return all(getattr(self, f.name) is None for f in fields(self))

    def check(self, *, n_features=None, n_actions=None) -> "EnvInfo":
        """Return ``self`` if it is consistent with a forest of ``n_features`` inputs and ``n_actions`` actions."""
        nf = self._n_features_declared()
        if n_features is not None and nf is not None and nf != n_features:
            raise ValueError(f"The environment information describes {nf} features, but the forest has "
                             f"{n_features}.")
        if n_actions is not None and self.action_names is not None and len(self.action_names) != n_actions:
            raise ValueError(f"action_names must have one name per action ({n_actions}). "
                             f"Got {len(self.action_names)} instead: {list(self.action_names)!r}.")
        return self

    def replace(self, **changes) -> "EnvInfo":
        """A copy with some fields changed."""
        return EnvInfo(**{**self.to_dict(), **changes})

    def bounds(self):
        """``(low, high)`` as float arrays, or ``None`` when the bounds are not known."""
        if self.observation_low is None or self.observation_high is None:
            return None
        return np.asarray(self.observation_low), np.asarray(self.observation_high)

    def to_dict(self) -> dict:
        """JSON-able form (infinite bounds written as the strings ``"inf"`` / ``"-inf"``)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("observation_low", "observation_high") and v is not None:
                v = [x if np.isfinite(x) else ("inf" if x > 0 else "-inf") for x in v]
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, data) -> "EnvInfo":
        """Inverse of :meth:`to_dict` (unknown keys are an error)."""
        data = dict(data or {})
        known = {f.name for f in fields(cls)}
        extra = set(data) - known
        if extra:
            raise ValueError(f"Unknown environment information fields {sorted(extra)}; expected some of {sorted(known)}.")
        for name in ("observation_low", "observation_high"):
            if data.get(name) is not None:
                data[name] = [float(x) for x in data[name]]
        return cls(**data)

    @classmethod
    def from_space(cls, observation_space=None, action_space=None, *, env_id=None, feature_names=None,
                   action_names=None) -> "EnvInfo":
        """Read shape and bounds from a gymnasium ``Box`` observation space (and check names against a
        ``Discrete`` action space when given)."""
        shape = low = high = None
        if observation_space is not None:
            shape = tuple(getattr(observation_space, "shape", ()) or ())
            if hasattr(observation_space, "low") and hasattr(observation_space, "high"):
                low = np.asarray(observation_space.low, dtype=np.float64).reshape(-1)
                high = np.asarray(observation_space.high, dtype=np.float64).reshape(-1)
        info = cls(env_id=env_id, feature_names=feature_names, action_names=action_names,
                   observation_shape=shape, observation_low=low, observation_high=high)
        n = getattr(action_space, "n", None)
        if n is not None:
            info.check(n_actions=int(n))
        return info


#: Observation names of the environments the zoo bundles (gymnasium's documentation order).
KNOWN_FEATURE_NAMES = {
    "CartPole-v1": ("Cart Position", "Cart Velocity", "Pole Angle", "Pole Velocity"),
    "MountainCar-v0": ("Position", "Velocity"),
    "LunarLander-v3": ("x", "y", "vx", "vy", "angle", "angular velocity", "left leg", "right leg"),
}
#: Action names of the same environments.
KNOWN_ACTION_NAMES = {
    "CartPole-v1": ("push left", "push right"),
    "MountainCar-v0": ("accelerate left", "no acceleration", "accelerate right"),
    "LunarLander-v3": ("noop", "fire left", "fire main", "fire right"),
}


# ------------------------------------------------------------------------------------ highway-env
#: The environment ids highway-env 1.12 registers when ``highway_env`` is imported (gymnasium only knows them
#: after that import, so a bare ``gym.make("highway-fast-v0")`` fails without it).
HIGHWAY_ENV_IDS = (
    "exit-v0", "exit-v1", "highway-fast-v0", "highway-v0", "intersection-multi-agent-v0",
    "intersection-multi-agent-v1", "intersection-multi-agent-v2", "intersection-v0", "intersection-v1",
    "intersection-v2", "lane-keeping-v0", "merge-generic-v0", "merge-generic-v1", "merge-v0", "merge-v1",
    "parking-ActionRepeat-v0", "parking-parked-v0", "parking-v0", "racetrack-large-v0", "racetrack-large-v1",
    "racetrack-oval-v0", "racetrack-oval-v1", "racetrack-v0", "racetrack-v1", "roundabout-generic-v0",
    "roundabout-generic-v1", "roundabout-v0", "roundabout-v1", "two-way-v0", "u-turn-v0", "u-turn-v1",
)
#: highway-env's ``DiscreteMetaAction`` with lateral and longitudinal actions (its ``ACTIONS_ALL``, in index order).
HIGHWAY_ACTION_NAMES = ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")


def ensure_registered(env_id):
    """Make ``env_id`` resolvable by ``gymnasium.make``: import the package that registers it, if one is known.

    highway-env registers its environments as a side effect of ``import highway_env``; every place qbsp-rl
    builds an environment from an id calls this first, so ``distill(teacher, "highway-fast-v0")`` works without
    the user importing it. Ids gymnasium already knows, and ids of no known package, are left alone (gymnasium
    then raises its own error).

    Parameters
    ----------
    env_id : str
        A gymnasium id.

    Returns
    -------
    str
        ``env_id``, unchanged.

    Raises
    ------
    ImportError
        If ``env_id`` is a highway-env id and highway-env is not installed (the message says how to install it).

    Examples
    --------
    >>> ensure_registered("CartPole-v1")
    'CartPole-v1'
    """
    if not isinstance(env_id, str) or env_id.split(":", 1)[0] != env_id:
        return env_id  # gymnasium's own "module:Id" form imports the module itself
    if env_id in HIGHWAY_ENV_IDS:
        import gymnasium as gym

        if env_id not in gym.registry:
            try:
                import highway_env  # noqa: F401  (registers the highway-env ids)
            except ImportError as exc:
                raise ImportError(f"{env_id!r} is a highway-env environment; install it with "
                                  f"pip install \"qbsp-rl[highway]\" (highway-env is not installed).") from exc
    return env_id


def kinematics_feature_names(n_vehicles, features=("presence", "x", "y", "vx", "vy")):
    """Names of a flattened highway-env ``Kinematics`` observation: ``vehicle i <feature>``, vehicle-major.

    Row ``i`` of the ``(n_vehicles, len(features))`` observation is vehicle ``i`` (``vehicle 0`` is the ego
    vehicle; the others are the nearest ones, relative to it unless the observation is absolute), so the
    flattened index of ``vehicle i f`` is ``i * len(features) + features.index(f)``.

    Parameters
    ----------
    n_vehicles : int
        The observation's ``vehicles_count``.
    features : sequence of str, default highway-env's default features
        The observation's ``features`` in order.

    Returns
    -------
    tuple of str

    Examples
    --------
    >>> kinematics_feature_names(2, ("presence", "x"))
    ('vehicle 0 presence', 'vehicle 0 x', 'vehicle 1 presence', 'vehicle 1 x')
    """
    if isinstance(features, str):
        raise TypeError(f"features must be a sequence of str. Got the single str {features!r} instead.")
    n = int(n_vehicles)
    if n < 1:
        raise ValueError(f"n_vehicles must be >= 1. Got {n_vehicles!r} instead.")
    return tuple(f"vehicle {i} {f}" for i in range(n) for f in features)


KNOWN_FEATURE_NAMES["highway-fast-v0"] = kinematics_feature_names(5)
KNOWN_FEATURE_NAMES["highway-v0"] = kinematics_feature_names(5)
KNOWN_ACTION_NAMES["highway-fast-v0"] = HIGHWAY_ACTION_NAMES
KNOWN_ACTION_NAMES["highway-v0"] = HIGHWAY_ACTION_NAMES
