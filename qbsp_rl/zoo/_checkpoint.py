"""The teacher checkpoint format: ``<name>.npz`` (Q-network parameters) + ``<name>.json`` (versioned metadata).

Part of :mod:`qbsp_rl.zoo`; import the public names from there.
"""
from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import sys
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only
    from stable_baselines3 import DQN

from .._io import atomic_write

__all__ = ["FORMAT_VERSION", "read_metadata", "save_teacher", "load_checkpoint"]

#: Version of the checkpoint format written by :func:`save_teacher`; newer files are refused on load.
#: 2: optional ``vec_normalize`` statistics (JSON numbers); version 1 files are read as before.
FORMAT_VERSION = 2
_FORMAT = "qbsp-rl-teacher"
_INSTALL_HINT = 'install the SB3 extra: pip install "qbsp-rl[sb3]" (and "qbsp-rl[box2d]" for LunarLander)'

# Keys of ``policy_kwargs`` that survive a JSON round trip. Anything else (custom feature extractors,
# optimizer classes, ...) cannot be rebuilt from text, so saving it is refused instead of silently dropped.
_POLICY_KWARGS_KEYS = ("net_arch", "activation_fn", "normalize_images")



# --------------------------------------------------------------------------------------------------
# Checkpoint files
# --------------------------------------------------------------------------------------------------


def _stem(path: str | os.PathLike) -> Path:
    """``x``, ``x.json`` and ``x.npz`` all name the checkpoint pair ``x.json`` + ``x.npz``."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a str or os.PathLike. Got {type(path).__name__} instead.")
    p = Path(path)
    return p.with_suffix("") if p.suffix in (".json", ".npz") else p


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_metadata(path: str | os.PathLike) -> dict:
    """Read and validate the JSON metadata of a checkpoint.

    Parameters
    ----------
    path : str or os.PathLike
        The checkpoint's stem, its ``.json`` or its ``.npz``.

    Returns
    -------
    dict
        Keys: ``format``, ``format_version``, ``env_id``, ``recipe``, ``seed``, ``steps``, ``training``,
        ``evaluation`` (``None`` if not evaluated), ``versions`` and ``weights`` (file name, SHA-256,
        parameter names, shapes and dtypes).

    Raises
    ------
    FileNotFoundError
        If the ``.json`` file does not exist.
    ValueError
        If the file is not valid JSON, is not a qbsp-rl teacher, or comes from a newer format version.
    """
    meta_path = _stem(path).with_suffix(".json")
    if not meta_path.is_file():
        raise FileNotFoundError(f"Teacher metadata file {meta_path} does not exist.")
    try:
        with open(meta_path, encoding="utf-8") as fh:
            meta = json.load(fh)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"Teacher metadata file {meta_path} is corrupted (not valid JSON: {exc}).") from exc
    if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise ValueError(f"{meta_path} is not a qbsp-rl teacher file: expected format {_FORMAT!r}, got {found!r}.")
    version = meta.get("format_version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise ValueError(f"{meta_path} has an invalid format_version {version!r}; expected an int >= 1.")
    if version > FORMAT_VERSION:
        raise ValueError(
            f"{meta_path} has format_version {version}, newer than the {FORMAT_VERSION} this qbsp-rl reads; "
            "upgrade qbsp-rl to load it."
        )
    missing = [k for k in ("env_id", "recipe", "weights") if k not in meta]
    if missing:
        raise ValueError(f"{meta_path} is corrupted: missing keys {missing}.")
    return meta


def _read_weights(stem: Path, meta: dict) -> dict[str, np.ndarray]:
    w = meta["weights"]
    npz_path = stem.parent / w["file"]
    if not npz_path.is_file():
        raise FileNotFoundError(f"Teacher weights file {npz_path} does not exist.")
    digest = _sha256(npz_path)
    if digest != w["sha256"]:
        raise ValueError(
            f"Teacher weights file {npz_path} is corrupted or does not belong to {stem.with_suffix('.json')}: "
            f"SHA-256 {digest} != recorded {w['sha256']}."
        )
    try:
        with np.load(npz_path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise ValueError(f"Teacher weights file {npz_path} is corrupted ({exc}).") from exc
    expected = {name: (list(shape), dtype) for name, shape, dtype in zip(w["names"], w["shapes"], w["dtypes"])}
    found = {k: (list(a.shape), str(a.dtype)) for k, a in arrays.items()}
    if found != expected:
        raise ValueError(f"Teacher weights file {npz_path} holds {found}; its metadata expects {expected}.")
    return arrays


def _policy_kwargs_to_json(policy_kwargs: dict) -> dict:
    import torch.nn as nn

    out = {}
    for key, value in policy_kwargs.items():
        if key not in _POLICY_KWARGS_KEYS:
            raise ValueError(
                f"policy_kwargs key {key!r} cannot be saved as JSON; supported keys are {list(_POLICY_KWARGS_KEYS)}."
            )
        if key == "activation_fn":
            if not (isinstance(value, type) and getattr(nn, value.__name__, None) is value):
                raise ValueError(f"activation_fn must be a class from torch.nn. Got {value!r} instead.")
            value = value.__name__
        elif key == "net_arch":
            if not (isinstance(value, (list, tuple)) and all(isinstance(v, int) for v in value)):
                raise ValueError(f"net_arch must be a list of ints to be saved. Got {value!r} instead.")
            value = list(value)
        out[key] = value
    return out


def _policy_kwargs_from_json(policy_kwargs: dict) -> dict:
    import torch.nn as nn

    out = dict(policy_kwargs)
    if "activation_fn" in out:
        fn = getattr(nn, out["activation_fn"], None)
        if not (isinstance(fn, type) and issubclass(fn, nn.Module)):
            raise ValueError(f"Unknown activation_fn {out['activation_fn']!r} in teacher metadata.")
        out["activation_fn"] = fn
    return out


def _versions() -> dict:
    import gymnasium
    import stable_baselines3
    import torch

    from .._version import __version__

    return {
        "qbsp_rl": __version__,
        "stable_baselines3": stable_baselines3.__version__,
        "torch": torch.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
    }


def save_teacher(
    model,
    path: str | os.PathLike,
    *,
    env_id: str,
    recipe: dict | None = None,
    seed: int | None = None,
    training: dict | None = None,
    evaluation: dict | None = None,
    vec_normalize="auto",
) -> Path:
    """Save a DQN's Q-network as a pickle-free checkpoint (``<path>.npz`` + ``<path>.json``).

    Parameters
    ----------
    model : stable_baselines3.DQN
        A DQN with an ``MlpPolicy``.
    path : str or os.PathLike
        Stem of the two files; a trailing ``.json`` or ``.npz`` is dropped.
    env_id : str
        Gymnasium id of the environment the teacher plays, used to rebuild it on load.
    recipe : dict, optional
        Recipe to record (see :func:`recipe`). By default one is derived from the model: its policy, its
        ``policy_kwargs`` and ``gamma``.
    seed : int, optional
        Training seed to record.
    training, evaluation : dict, optional
        Free-form JSON-serialisable records (wall time, reward over evaluation episodes, ...).
    vec_normalize : "auto", VecNormalize, ObsNormalization, path or None, default="auto"
        Observation statistics to store with the weights (as JSON numbers, no pickle), restored by
        :func:`load_checkpoint`. ``"auto"``: those of ``model.get_vec_normalize_env()``, if any.

    Returns
    -------
    pathlib.Path
        The path of the ``.json`` file.

    Notes
    -----
    Each file is written to a temporary name and moved into place with :func:`os.replace`. The weights go
    first and the metadata, which records their SHA-256, last, so a crash between the two leaves a pair that
    :func:`load_checkpoint` refuses rather than one that loads wrong weights.
    """
    from stable_baselines3 import DQN

    if not isinstance(model, DQN):
        raise TypeError(f"model must be a stable_baselines3.DQN. Got {type(model).__name__} instead.")
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a str. Got {type(env_id).__name__} instead.")
    if recipe is None:
        recipe = {
            "algo": "DQN",
            "policy": "MlpPolicy",
            "hyperparams": {"gamma": float(model.gamma), "policy_kwargs": dict(model.policy_kwargs)},
        }
    recipe = copy.deepcopy(recipe)
    recipe.setdefault("hyperparams", {})
    recipe["hyperparams"]["policy_kwargs"] = _policy_kwargs_to_json(
        recipe["hyperparams"].get("policy_kwargs", {})
    )
    if recipe.get("policy", "MlpPolicy") != "MlpPolicy":
        raise ValueError(f"Only MlpPolicy teachers can be saved. Got policy {recipe.get('policy')!r} instead.")

    stem = _stem(path)
    npz_path, meta_path = stem.with_suffix(".npz"), stem.with_suffix(".json")
    state = {k: v.detach().cpu().numpy() for k, v in model.q_net.state_dict().items()}

    def write_npz(fh):
        buf = io.BytesIO()
        np.savez(buf, **state)
        fh.write(buf.getvalue())

    from ..online._obs_norm import ObsNormalization, as_obs_normalization

    if isinstance(vec_normalize, str) and vec_normalize == "auto":
        vn = model.get_vec_normalize_env()
        norm = None if vn is None else ObsNormalization.from_vec_normalize(vn)
    else:
        norm = as_obs_normalization(vec_normalize, "save_teacher")
    if norm is not None and norm.mean.shape != tuple(model.observation_space.shape):
        raise ValueError(f"The VecNormalize statistics are for observations of shape {norm.mean.shape}; the model's "
                         f"are {tuple(model.observation_space.shape)}.")
    atomic_write(npz_path, write_npz)
    meta = {
        "format": _FORMAT,
        "format_version": FORMAT_VERSION,
        "env_id": env_id,
        "algo": "DQN",
        "recipe": recipe,
        "seed": seed,
        "steps": int(model.num_timesteps),
        "observation_shape": list(model.observation_space.shape),
        "n_actions": int(model.action_space.n),
        "training": training,
        "evaluation": evaluation,
        "vec_normalize": None if norm is None else norm.to_dict(),
        "versions": _versions(),
        "weights": {
            "file": npz_path.name,
            "sha256": _sha256(npz_path),
            "names": list(state),
            "shapes": [list(a.shape) for a in state.values()],
            "dtypes": [str(a.dtype) for a in state.values()],
        },
    }
    text = json.dumps(meta, indent=2) + "\n"
    atomic_write(meta_path, lambda fh: fh.write(text.encode("utf-8")))
    return meta_path


def load_checkpoint(path: str | os.PathLike, *, env=None) -> "DQN":
    """Rebuild a DQN from a checkpoint written by :func:`save_teacher`.

    A fresh ``stable_baselines3.DQN`` is built with the recorded recipe's hyper-parameters (so
    ``model.learn`` would continue with them) on a new environment, and the saved parameters are loaded into
    both ``q_net`` and ``q_net_target``. If the checkpoint stores VecNormalize statistics, the environment is
    wrapped in a ``VecNormalize`` holding them (``training=False``, ``norm_reward=False``), so
    ``model.get_vec_normalize_env()`` and :class:`~qbsp_rl.online.teachers.SB3Teacher` normalise exactly as before
    saving. There is no optimizer state and the replay buffer is empty. The
    policy is put in evaluation mode; use ``model.predict(obs, deterministic=True)`` to act greedily.

    Parameters
    ----------
    path : str or os.PathLike
        The checkpoint's stem, its ``.json`` or its ``.npz``.
    env : gymnasium.Env or stable_baselines3 VecEnv, optional
        Environment to attach; by default ``gymnasium.make(meta["env_id"])``. Its observation and action
        spaces must match the checkpoint's.

    Returns
    -------
    stable_baselines3.DQN

    Raises
    ------
    FileNotFoundError
        If either file is missing.
    ValueError
        If a file is corrupted, the pair does not match (SHA-256), the format version is newer than this
        library reads, or ``env`` has different spaces.
    """
    try:
        import torch
        from stable_baselines3 import DQN
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(f"Loading a teacher needs stable-baselines3 and torch; {_INSTALL_HINT}.") from exc

    stem = _stem(path)
    meta = read_metadata(stem)
    arrays = _read_weights(stem, meta)
    rec = meta["recipe"]
    if rec.get("algo", "DQN") != "DQN" or rec.get("policy", "MlpPolicy") != "MlpPolicy":
        raise ValueError(f"{stem}.json describes a {rec.get('algo')}/{rec.get('policy')} teacher; only DQN/MlpPolicy.")
    hyper = dict(rec.get("hyperparams", {}))
    hyper["policy_kwargs"] = _policy_kwargs_from_json(hyper.get("policy_kwargs", {}))
    if env is None:
        from ..env_info import ensure_registered

        env = make_vec_env(ensure_registered(meta["env_id"]), n_envs=1)
    model = DQN(rec.get("policy", "MlpPolicy"), env, device="cpu", verbose=0, **hyper)
    obs_shape = list(model.observation_space.shape)
    if "observation_shape" in meta and obs_shape != meta["observation_shape"]:
        raise ValueError(
            f"env has observation shape {obs_shape}; the teacher in {stem}.json expects {meta['observation_shape']}."
        )
    if "n_actions" in meta and int(model.action_space.n) != meta["n_actions"]:
        raise ValueError(f"env has {model.action_space.n} actions; the teacher expects {meta['n_actions']}.")
    norm = _read_vec_normalize(meta, stem)
    if norm is not None:
        model.set_env(_with_vec_normalize(model.get_env(), norm))
    state = {k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}
    try:
        model.q_net.load_state_dict(state, strict=True)
        model.q_net_target.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"Weights in {stem}.npz do not fit the network described by its metadata: {exc}") from exc
    model.policy.set_training_mode(False)
    return model


def _read_vec_normalize(meta: dict, stem: Path):
    data = meta.get("vec_normalize")
    if data is None:
        return None
    from ..online._obs_norm import ObsNormalization

    try:
        return ObsNormalization.from_dict(data)
    except ValueError as exc:
        raise ValueError(f"{stem}.json: {exc}") from None


def _with_vec_normalize(venv, norm):
    """``venv`` behind a frozen ``VecNormalize`` holding ``norm`` (an existing outer VecNormalize is refilled)."""
    from stable_baselines3.common.running_mean_std import RunningMeanStd
    from stable_baselines3.common.vec_env import VecNormalize

    if not isinstance(venv, VecNormalize):
        venv = VecNormalize(venv, training=False, norm_obs=True, norm_reward=False, clip_obs=norm.clip_obs,
                            epsilon=norm.epsilon)
    rms = RunningMeanStd(shape=norm.mean.shape)
    rms.mean, rms.var = norm.mean.copy(), norm.var.copy()
    rms.count = norm.count if norm.count is not None else rms.count
    venv.obs_rms, venv.clip_obs, venv.epsilon, venv.training = rms, norm.clip_obs, norm.epsilon, False
    return venv
