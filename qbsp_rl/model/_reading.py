"""What every reader of a forest shares (:mod:`qbsp_rl.explain.export` and its partition plots): the FlatForest
behind a forest, the environment information it carries, and the feature / action names to print."""
from __future__ import annotations

from typing import TYPE_CHECKING

from .flat import FlatForest

if TYPE_CHECKING:
    from ..env_info import EnvInfo


def _as_flat(forest) -> FlatForest:
    """The FlatForest behind ``forest`` (a FlatForest, or anything with a ``.flat()`` method)."""
    if isinstance(forest, FlatForest):
        return forest
    flat = getattr(forest, "flat", None)
    if callable(flat):
        out = flat()
        if not isinstance(out, FlatForest):
            raise TypeError(f"forest.flat() must return a FlatForest. Got {type(out).__name__} instead.")
        return out
    raise TypeError(f"Expected a QBSPForest or a FlatForest. Got {type(forest).__name__} instead.")


def env_info_of(forest) -> "EnvInfo":
    """The :class:`~qbsp_rl.EnvInfo` a forest carries (an empty one when it carries none).

    A ``QBSPForest`` keeps it in its file; a FlatForest read by :func:`from_json` has the one the JSON records.

    Examples
    --------
    >>> env_info_of(object()).is_empty
    True
    """
    from ..env_info import EnvInfo

    info = getattr(forest, "env_info", None)
    return info if isinstance(info, EnvInfo) else EnvInfo()


def _default_names(forest, feature_names, action_names):
    """The names passed, else the ones the forest's env_info records (each kept only if it fits)."""
    info = env_info_of(forest)
    flat = _as_flat(forest)
    if feature_names is None and info.feature_names is not None and len(info.feature_names) == flat.n_features:
        feature_names = info.feature_names
    if action_names is None and info.action_names is not None and len(info.action_names) == flat.n_actions:
        action_names = info.action_names
    return feature_names, action_names


def _names(names, n: int, what: str, default) -> list[str]:
    if names is None:
        return [default(i) for i in range(n)]
    names = [str(s) for s in names]
    if len(names) != n:
        raise ValueError(f"Expected {n} {what}. Got {len(names)} instead: {names!r}.")
    return names


def named(forest, feature_names=None, action_names=None, prefix: str = "x"):
    """(FlatForest, feature names, action names): the names passed, else the forest's own, else ``x[i]`` and
    the action index."""
    flat = _as_flat(forest)
    feature_names, action_names = _default_names(forest, feature_names, action_names)
    return (flat, _names(feature_names, flat.n_features, "feature names", lambda i: f"{prefix}[{i}]"),
            _names(action_names, flat.n_actions, "action names", str))
