"""The FlatForest JSON format: versioned, no pickle, every float written with its shortest round-trip repr.

:mod:`qbsp_rl.explain.export` re-exports :func:`to_json` and :func:`from_json`; :func:`qbsp_rl.load` opens these files.
"""
from __future__ import annotations

import json
import math
import os

import numpy as np

from .._io import atomic_write
from .._version import __version__
from ._safe_read import check_json_array, parse_json
from ._reading import _as_flat, env_info_of
from .flat import FlatForest

__all__ = ["to_json", "from_json", "JSON_FORMAT", "JSON_VERSION"]

JSON_FORMAT = "qbsp-rl.FlatForest"
#: The newest format version :func:`from_json` reads. :func:`to_json` writes 2 for a forest with derived
#: features (the ``directions`` array; a reader of version 1 would not know the cuts read them) and 1 otherwise,
#: so files without derived features stay readable by older qbsp-rl.
JSON_VERSION = 2


def _encode_array(a: np.ndarray) -> dict:
    flat = a.ravel()
    if a.dtype.kind == "f":
        data = [float(v) if math.isfinite(v) else repr(float(v)) for v in flat.tolist()]
    else:
        data = [int(v) for v in flat.tolist()]
    return {"dtype": str(a.dtype), "shape": list(a.shape), "data": data}


def _decode_array(name: str, spec) -> np.ndarray:
    check_json_array(name, spec)  # dtype, shape and entries, before numpy sees them
    if not isinstance(spec, dict) or not {"dtype", "shape", "data"} <= set(spec):
        raise ValueError(f"Corrupted FlatForest JSON: array {name!r} must be an object with dtype, shape and data.")
    dtype = np.dtype(spec["dtype"])
    if dtype.kind not in "fiu":
        raise ValueError(f"Corrupted FlatForest JSON: array {name!r} has unsupported dtype {spec['dtype']!r}.")
    data = spec["data"]
    if dtype.kind == "f":
        # Non-finite floats are stored as the strings 'nan', 'inf', '-inf' (JSON has no literal for them).
        data = [float(v) if isinstance(v, str) and v in ("nan", "inf", "-inf") else v for v in data]
    try:
        arr = np.asarray(data, dtype=dtype)
        shape = tuple(int(s) for s in spec["shape"])
        return arr.reshape(shape)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"Corrupted FlatForest JSON: array {name!r} does not match its shape: {exc}") from None


def to_json(forest, path=None, *, indent=None) -> str:
    """Serialise the flat forest to versioned JSON (no pickle); optionally write it atomically.

    Floats are written with Python's shortest round-trip repr, so :func:`from_json` rebuilds every
    array bit for bit and the loaded forest gives identical predictions and actions. The document has
    format version 1, or 2 when the forest has derived features (it then carries their ``directions``).

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    path : str or PathLike, optional
        Where to write the JSON (atomically: temporary file, then rename).
    indent : int, optional
        Passed to :func:`json.dumps`.

    Returns
    -------
    str
        The JSON document.

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[1, 0, 0], w1=[0.1, 0, 0], w2=[0.2, 0, 0], b=[0.3, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 2.0]], bias=[0.0, 0.0], n_samples=[10, 4, 6],
    ...     sse=[5, 1, 1], lo=[0, 0], scale=[1, 1], tree_kind=("shared",), tree_action=[-1])
    >>> back = from_json(to_json(flat))
    >>> bool((back.w1 == flat.w1).all()), back.act([1.0, 1.0])
    (True, 1)
    """
    flat = _as_flat(forest)
    meta, arrays = flat.to_arrays()
    doc = {
        "format": JSON_FORMAT,
        "version": 2 if flat.n_directions else 1,  # 2: the cuts may read derived features (``directions``)
        "qbsp_rl_version": __version__,
        "meta": meta,
        "arrays": {name: _encode_array(np.asarray(a)) for name, a in arrays.items()},
    }
    info = env_info_of(forest)
    if not info.is_empty:
        doc["env_info"] = info.to_dict()  # readers before 0.2 ignore it
    text = json.dumps(doc, indent=indent, allow_nan=False)
    if path is not None:

        atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))
    return text


def from_json(source) -> FlatForest:
    """Rebuild a :class:`FlatForest` from :func:`to_json` output (a JSON string or a file path).

    The environment information the JSON records (env id, names, bounds: written by :func:`to_json` from a
    forest that has it) is available as ``env_info_of(flat)``.

    Raises
    ------
    ValueError
        If the document is not a qbsp-rl FlatForest, comes from a newer format version, or is
        corrupted (missing or inconsistent arrays).
    """
    try:
        if isinstance(source, (str, os.PathLike)) and not (isinstance(source, str) and source.lstrip().startswith("{")):
            with open(source, encoding="utf-8") as fh:
                source = fh.read()
        elif isinstance(source, bytes):
            source = source.decode("utf-8")
        elif not isinstance(source, str):
            raise TypeError(f"from_json expects a JSON string or a path. Got {type(source).__name__} instead.")
    except UnicodeDecodeError as exc:
        raise ValueError(f"Corrupted FlatForest JSON: not UTF-8 text ({exc}).") from None
    doc = parse_json(source, "Corrupted FlatForest JSON")
    if not isinstance(doc, dict) or doc.get("format") != JSON_FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise ValueError(f"Expected a JSON document with format {JSON_FORMAT!r}. Got {found!r} instead.")
    version = doc.get("version")
    if isinstance(version, bool) or not isinstance(version, int) or version < 1:
        raise ValueError(f"Corrupted FlatForest JSON: 'version' must be an int >= 1. Got {version!r} instead.")
    if version > JSON_VERSION:
        raise ValueError(
            f"This FlatForest JSON has format version {version}, newer than the supported {JSON_VERSION}; "
            "upgrade qbsp-rl to read it."
        )
    meta, arrays = doc.get("meta"), doc.get("arrays")
    if not isinstance(meta, dict) or not isinstance(arrays, dict):
        raise ValueError("Corrupted FlatForest JSON: 'meta' and 'arrays' must be objects.")
    try:
        decoded = {name: _decode_array(name, spec) for name, spec in arrays.items()}
        flat = FlatForest.from_arrays(meta, decoded, where="Corrupted FlatForest JSON")
    except KeyError as exc:
        raise ValueError(f"Corrupted FlatForest JSON: missing field {exc}.") from None
    except TypeError as exc:
        raise ValueError(f"Corrupted FlatForest JSON: {exc}") from None
    if doc.get("env_info") is not None:
        from ..env_info import EnvInfo

        try:
            info = EnvInfo.from_dict(doc["env_info"]).check(n_features=flat.n_features, n_actions=flat.n_actions)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"Corrupted FlatForest JSON: its 'env_info' is not valid: {exc}") from None
        # FlatForest is a frozen dataclass without an env_info field: the information rides along as an
        # attribute, read by env_info_of (export, importance, verify and the CLI)
        object.__setattr__(flat, "env_info", info)
    return flat
