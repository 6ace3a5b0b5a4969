"""The observation statistics of an SB3 ``VecNormalize`` as plain arrays (:class:`ObsNormalization`, exported
by :mod:`qbsp_rl.online.teachers`): what :class:`~qbsp_rl.online.teachers.SB3Teacher` applies to raw states and what teacher
checkpoints store, loadable from SB3's pickle, a JSON file or the live wrapper."""
from __future__ import annotations

import numpy as np

from .._validation import param_message


class ObsNormalization:
    """The observation statistics of an SB3 ``VecNormalize``, as plain arrays.

    :class:`SB3Teacher` applies them to raw states exactly as ``VecNormalize.normalize_obs`` does
    (``clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)`` as float32), and the zoo stores them
    with a teacher checkpoint (JSON numbers, no pickle).

    Parameters
    ----------
    mean, var : array-like
        ``obs_rms.mean`` and ``obs_rms.var``, shaped like one observation.
    epsilon : float, default=1e-8
    clip_obs : float, default=10.0
    count : float, optional
        ``obs_rms.count`` (recorded, not used to normalise).

    Examples
    --------
    >>> norm = ObsNormalization(mean=[1.0, 0.0], var=[4.0, 1.0], clip_obs=5.0)
    >>> norm.normalize_obs(np.array([[3.0, 100.0]])).tolist()
    [[1.0, 5.0]]
    >>> ObsNormalization.from_dict(norm.to_dict()) == norm
    True
    """

    def __init__(self, mean, var, *, epsilon: float = 1e-8, clip_obs: float = 10.0, count: float | None = None):
        self.mean = np.array(mean, dtype=np.float64)
        self.var = np.array(var, dtype=np.float64)
        if self.mean.shape != self.var.shape:
            raise ValueError(f"ObsNormalization: mean and var must have the same shape. Got {self.mean.shape} and "
                             f"{self.var.shape} instead.")
        if not (np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self.var)) and np.all(self.var >= 0)):
            raise ValueError("ObsNormalization: mean must be finite and var finite and >= 0.")
        self.epsilon = float(epsilon)
        self.clip_obs = float(clip_obs)
        self.count = None if count is None else float(count)

    def normalize_obs(self, obs) -> np.ndarray:
        """``VecNormalize.normalize_obs`` for a batch of raw observations shaped ``(n, *mean.shape)``."""
        obs = np.asarray(obs, dtype=np.float64)
        out = np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs)
        return out.astype(np.float32)

    def __eq__(self, other):
        return (isinstance(other, ObsNormalization) and self.mean.shape == other.mean.shape
                and np.array_equal(self.mean, other.mean) and np.array_equal(self.var, other.var)
                and (self.epsilon, self.clip_obs, self.count) == (other.epsilon, other.clip_obs, other.count))

    def __repr__(self):
        return f"ObsNormalization(shape={self.mean.shape}, clip_obs={self.clip_obs:g})"

    def to_dict(self) -> dict:
        """JSON-able form (floats written exactly)."""
        return {"shape": list(self.mean.shape), "mean": self.mean.ravel().tolist(), "var": self.var.ravel().tolist(),
                "epsilon": self.epsilon, "clip_obs": self.clip_obs, "count": self.count}

    @classmethod
    def from_dict(cls, data: dict) -> "ObsNormalization":
        try:
            shape = tuple(int(s) for s in data["shape"])
            mean = np.asarray(data["mean"], dtype=np.float64).reshape(shape)
            var = np.asarray(data["var"], dtype=np.float64).reshape(shape)
            return cls(mean, var, epsilon=data["epsilon"], clip_obs=data["clip_obs"], count=data.get("count"))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"Corrupted VecNormalize statistics: {exc}") from None

    @classmethod
    def from_vec_normalize(cls, vec_normalize) -> "ObsNormalization | None":
        """The statistics of a ``VecNormalize`` (``None`` if it does not normalise observations)."""
        if not getattr(vec_normalize, "norm_obs", True):
            return None
        rms = getattr(vec_normalize, "obs_rms", None)
        if isinstance(rms, dict):
            raise TypeError("ObsNormalization supports flat (Box) observations; this VecNormalize normalises a Dict "
                            "observation space.")
        if rms is None or not hasattr(rms, "mean"):
            raise TypeError(f"Expected an SB3 VecNormalize with obs_rms. Got {type(vec_normalize).__name__} instead.")
        return cls(rms.mean, rms.var, epsilon=vec_normalize.epsilon, clip_obs=vec_normalize.clip_obs,
                   count=float(rms.count))

    @classmethod
    def load(cls, path) -> "ObsNormalization | None":
        """Read statistics from a file: SB3's ``VecNormalize.save`` file (``.pkl``, a **pickle**: open only files
        you trust) or a JSON file written by :meth:`save`."""
        import json
        import os

        path = os.fspath(path)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"Expected a VecNormalize statistics file (SB3's .pkl or qbsp-rl's .json). "
                                    f"Got {path!r}, which is not a file.")
        with open(path, "rb") as fh:
            head = fh.read(1)
        if head == b"{":
            with open(path, encoding="utf-8") as fh:
                return cls.from_dict(json.load(fh))
        import pickle

        try:
            with open(path, "rb") as fh:
                obj = pickle.load(fh)  # SB3's own format (VecNormalize.save); trusted files only, as SB3's load
        except Exception as exc:
            raise ValueError(f"{path!r} is not an SB3 VecNormalize file (VecNormalize.save) nor qbsp-rl JSON "
                             f"statistics: {type(exc).__name__}: {exc}") from None
        return cls.from_vec_normalize(obj)

    def save(self, path) -> None:
        """Write the statistics as JSON (no pickle)."""
        import json

        from .._io import atomic_write

        text = json.dumps(self.to_dict(), indent=1) + "\n"
        atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))


def as_obs_normalization(value, owner: str = "SB3Teacher") -> "ObsNormalization | None":
    """``None``, an :class:`ObsNormalization`, a ``VecNormalize`` or a path -> ``ObsNormalization`` or None."""
    import os

    if value is None or isinstance(value, ObsNormalization):
        return value
    if isinstance(value, (str, os.PathLike)):
        return ObsNormalization.load(value)
    if hasattr(value, "obs_rms") and hasattr(value, "normalize_obs"):
        return ObsNormalization.from_vec_normalize(value)
    raise TypeError(param_message("vec_normalize", owner, "'auto', None, a VecNormalize, an ObsNormalization or "
                                  "the path of VecNormalize statistics", value))
