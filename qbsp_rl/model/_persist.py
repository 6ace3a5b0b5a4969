"""The forest file format: a zip of NumPy arrays plus JSON metadata (no pickle), versioned, written
atomically. :meth:`QBSPForest.save` / :meth:`QBSPForest.load` are the public entry points.

Versions: 4 adds the derived features (``n_directions``, the ``directions`` array); 3 adds ``env_info``; 2 the
posterior proposal's parameters and fixed-size hull slots; 1 kept every hull in one vertex pool. Every version
up to :data:`FORMAT_VERSION` is read (older ones converted on load); a newer one is refused with a message that
says so.
"""
from __future__ import annotations

import io
import json
import os
import zipfile

import numpy as np

from . import _smc
from .._io import atomic_write
from .buffer import TransitionBuffer
from ..env_info import EnvInfo

FORMAT_NAME = "qbsp-rl-forest"
FORMAT_VERSION = 5  # 5: split_rate; 4: derived features; 3: env_info; 2: proposal / n_candidates, fixed-size hull slots


def write_forest(forest, path) -> None:
    """Write a fitted forest (parameters, window, calibration, trees) to ``path`` atomically."""
    meta = {
        "format": FORMAT_NAME,
        "version": FORMAT_VERSION,
        "params": forest.get_params(),
        "entropy": str(forest._entropy),
        "n_batches": forest._n_batches,
        "n_features": int(forest.n_features_in_),
        "budget": float(forest.budget_),
        "n_inserted": int(forest.n_inserted_),
        "slots": [{"kind": s.kind, "action": int(s.action), "weight": float(s.weight)} for s in forest._slots],
        "env_info": forest.env_info.to_dict(),
    }
    arrays = {
        "lo": forest._lo, "scale": forest._scale, "pairs": forest._pairs, "directions": forest._directions,
        "window_states": forest._window.states, "window_q": forest._window.q_values,
        "window_seen": np.array([forest._window.n_seen], np.int64),
    }
    if getattr(forest, "_calibration", None) is not None:
        arrays["calibration"] = forest._calibration  # optional: a file without it recalibrates in full
    for i, s in enumerate(forest._slots):
        arrays[f"slot{i}/amap"] = s.amap
        arrays[f"slot{i}/sigma2"] = s.sigma2
        arrays.update(s.tree.to_arrays(f"slot{i}/"))
    atomic_write(os.fspath(path),
                 lambda fh: np.savez_compressed(fh, __meta__=np.array(json.dumps(meta)), **arrays))


def _read_arrays(path: str) -> tuple[dict, dict]:
    """(metadata, arrays) of a forest file, or a ValueError that says what is wrong with it."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
        with np.load(io.BytesIO(raw), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError) as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(f"{path} is not a readable qbsp-rl forest file ({type(exc).__name__}: {exc}).") from exc
    try:
        meta = json.loads(str(arrays.pop("__meta__")))
    except (KeyError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not a qbsp-rl forest file: its metadata is missing or unreadable.") from exc
    if meta.get("format") != FORMAT_NAME:
        raise ValueError(f"{path} is not a qbsp-rl forest file (format {meta.get('format')!r}).")
    version = meta.get("version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise ValueError(
            f"{path} was written by a newer qbsp-rl (format version {version}); this version reads "
            f"format versions <= {FORMAT_VERSION}. Upgrade qbsp-rl to load it."
        )
    return meta, arrays


def read_forest(cls, slot_cls, path):
    """The forest of class ``cls`` (its trees in ``slot_cls`` slots) stored at ``path``."""
    path = os.fspath(path)
    meta, arrays = _read_arrays(path)
    version = meta["version"]
    try:
        params = dict(meta["params"])
        if version < 2:
            # format 1 predates the posterior proposal: the forest keeps learning as it was trained
            params.setdefault("proposal", "prior")
        if version < 4:
            # formats 1-3 predate derived features: the trees cut the raw features only
            params.setdefault("n_directions", 0)
        if version < 5:
            # formats 1-4 predate thinned rates: every leaf's rate was exact
            params.setdefault("split_rate", "exact")
        fb = params.get("feature_bounds")
        if fb is not None:
            params["feature_bounds"] = (np.asarray(fb[0]), np.asarray(fb[1]))
        n_actions = params.pop("n_actions")
        forest = cls(n_actions, **params)
        forest._entropy = int(meta["entropy"])
        forest._n_batches = int(meta["n_batches"])
        forest._lo = np.asarray(arrays["lo"], np.float64)
        forest._scale = np.asarray(arrays["scale"], np.float64)
        forest._pairs = np.asarray(arrays["pairs"], np.int64)
        d = int(meta["n_features"])
        forest._directions = np.ascontiguousarray(arrays.get("directions", np.zeros((0, d))), dtype=np.float64)
        win = TransitionBuffer(int(params["window"]), d, int(n_actions))
        win.add(arrays["window_states"], arrays["window_q"])
        win.n_seen = int(arrays["window_seen"][0])
        forest._window = win
        forest._slots = [
            slot_cls(sm["kind"], int(sm["action"]), np.asarray(arrays[f"slot{i}/amap"], np.float64),
                     float(sm["weight"]), _smc.StoredTree.from_arrays(arrays, f"slot{i}/", version),
                     np.asarray(arrays[f"slot{i}/sigma2"], np.float64))
            for i, sm in enumerate(meta["slots"])]
        forest.budget_ = float(meta["budget"])
        forest.n_inserted_ = int(meta.get("n_inserted", 0))
        calib = arrays.get("calibration")
        forest._calibration = None if calib is None else np.asarray(calib, np.float64)
        forest.n_features_in_ = d
        forest.env_info = EnvInfo.from_dict(meta.get("env_info"))  # format <= 2: nothing known
        forest._commit_structure()
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise ValueError(f"{path} is not a valid qbsp-rl forest file: {type(exc).__name__}: {exc}.") from exc
    return forest
