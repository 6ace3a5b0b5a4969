"""Bundled DQN teachers and the exact recipes that made them.

Each bundled teacher is a Stable-Baselines3 DQN trained by :func:`train_teacher` (or the equivalent
``qbsp-rl train-teacher ENV`` command) from a recipe in ``recipes.json``: the rl-baselines3-zoo
hyper-parameters, a seed and a number of environment steps. A checkpoint is two files side by side:

``<name>.npz``
    The Q-network's parameters (``model.q_net.state_dict()``) as plain float arrays, read back with
    ``allow_pickle=False``. No optimizer state, no replay buffer, no target network (it is rebuilt as a
    copy of the Q-network), so a checkpoint of a 256x256 MLP stays below 300 KB.
``<name>.json``
    Versioned metadata: the environment id, the full recipe (``policy_kwargs`` included), the seed and step
    count actually used, the training wall time, the reward over 100 evaluation episodes with its seeding,
    the library versions, and the SHA-256 of the ``.npz`` so a mismatched or damaged pair is refused.

SB3's own ``.zip`` format is not used because it stores pickled objects, which are unsafe to open.

Only :mod:`json`, :mod:`numpy` and the standard library are imported here; torch, gymnasium and SB3 are
imported by the functions that need them (``pip install "qbsp-rl[sb3]"``, and ``"qbsp-rl[box2d]"`` for
LunarLander).

Examples
--------
>>> from qbsp_rl import zoo
>>> "CartPole-v1" in zoo.recipes()
True
>>> zoo.recipe("CartPole-v1")["hyperparams"]["policy_kwargs"]
{'net_arch': [256, 256]}
>>> teacher = zoo.load_teacher("CartPole-v1")  # doctest: +SKIP
>>> action, _ = teacher.predict(teacher.env.reset(), deterministic=True)  # doctest: +SKIP
"""
from __future__ import annotations

import copy
import hashlib
import io
import json
import os
import sys
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from .._io import atomic_write

__all__ = [
    "FORMAT_VERSION",
    "available",
    "evaluate_teacher",
    "info",
    "load_checkpoint",
    "load_teacher",
    "read_metadata",
    "recipe",
    "recipes",
    "save_teacher",
    "train_teacher",
]

#: Version of the checkpoint format written by :func:`save_teacher`; newer files are refused on load.
FORMAT_VERSION = 1
_FORMAT = "qbsp-rl-teacher"
_ZOO_DIR = Path(__file__).resolve().parent
_RECIPES_FILE = _ZOO_DIR / "recipes.json"
_INSTALL_HINT = 'install the SB3 extra: pip install "qbsp-rl[sb3]" (and "qbsp-rl[box2d]" for LunarLander)'

# Keys of ``policy_kwargs`` that survive a JSON round trip. Anything else (custom feature extractors,
# optimizer classes, ...) cannot be rebuilt from text, so saving it is refused instead of silently dropped.
_POLICY_KWARGS_KEYS = ("net_arch", "activation_fn", "normalize_images")


# --------------------------------------------------------------------------------------------------
# Recipes
# --------------------------------------------------------------------------------------------------

_recipes_cache: dict | None = None


def _recipes_doc() -> dict:
    global _recipes_cache
    if _recipes_cache is None:
        with open(_RECIPES_FILE, encoding="utf-8") as fh:
            doc = json.load(fh)
        if doc.get("format") != "qbsp-rl-zoo-recipes" or doc.get("format_version") != 1:
            raise ValueError(f"{_RECIPES_FILE} is not a version-1 qbsp-rl recipe file.")
        _recipes_cache = doc
    return _recipes_cache


def recipes() -> list[str]:
    """Environment ids that have a training recipe.

    Returns
    -------
    list of str
        Sorted environment ids accepted by :func:`train_teacher` and :func:`recipe`.

    Examples
    --------
    >>> from qbsp_rl import zoo
    >>> zoo.recipes()
    ['CartPole-v1', 'LunarLander-v3', 'MountainCar-v0']
    """
    return sorted(_recipes_doc()["recipes"])


def _check_env_id(env_id: Any, known: list[str], what: str) -> str:
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a str, one of {known}. Got {type(env_id).__name__} instead.")
    if env_id not in known:
        raise ValueError(f"No {what} for env_id {env_id!r}. Available: {known}.")
    return env_id


def recipe(env_id: str) -> dict:
    """The training recipe of ``env_id``.

    Parameters
    ----------
    env_id : str
        One of :func:`recipes`.

    Returns
    -------
    dict
        A fresh copy with keys ``algo``, ``policy``, ``steps``, ``seed``, ``zoo_n_timesteps`` (the zoo's own
        budget), ``hyperparams`` (keyword arguments of ``stable_baselines3.DQN``), ``source`` (where the
        hyper-parameters come from) and ``evaluation`` (episodes, seed and determinism of the evaluation).

    Raises
    ------
    ValueError
        If there is no recipe for ``env_id``; the message lists the known ones.

    Examples
    --------
    >>> from qbsp_rl import zoo
    >>> r = zoo.recipe("MountainCar-v0")
    >>> r["steps"], r["hyperparams"]["gamma"]
    (120000, 0.98)
    """
    doc = _recipes_doc()
    _check_env_id(env_id, sorted(doc["recipes"]), "recipe")
    out = copy.deepcopy(doc["recipes"][env_id])
    out["source"] = copy.deepcopy(doc["source"])
    out["evaluation"] = copy.deepcopy(doc["evaluation"])
    return out


# --------------------------------------------------------------------------------------------------
# Bundled checkpoints
# --------------------------------------------------------------------------------------------------


def _bundled_stem(env_id: str) -> Path:
    return _ZOO_DIR / env_id


def available() -> list[str]:
    """Environment ids with a bundled teacher checkpoint.

    Returns
    -------
    list of str
        Sorted environment ids accepted by :func:`load_teacher` and :func:`info`.

    Examples
    --------
    >>> from qbsp_rl import zoo
    >>> zoo.available()
    ['CartPole-v1', 'LunarLander-v3', 'MountainCar-v0']
    """
    return sorted(
        env_id
        for env_id in _recipes_doc()["recipes"]
        if _bundled_stem(env_id).with_suffix(".json").is_file()
        and _bundled_stem(env_id).with_suffix(".npz").is_file()
    )


def info(env_id: str) -> dict:
    """Metadata of the bundled teacher for ``env_id`` (recipe, seed, steps, reward, versions).

    Parameters
    ----------
    env_id : str
        One of :func:`available`.

    Returns
    -------
    dict
        The checkpoint's JSON metadata, see :func:`read_metadata`.

    Raises
    ------
    ValueError
        If no teacher is bundled for ``env_id``; the message lists the available ones.

    Examples
    --------
    >>> from qbsp_rl import zoo
    >>> meta = zoo.info("CartPole-v1")
    >>> meta["evaluation"]["mean_reward"], meta["evaluation"]["n_episodes"]
    (500.0, 100)
    """
    _check_env_id(env_id, available(), "bundled teacher")
    return read_metadata(_bundled_stem(env_id))


def load_teacher(env_id: str, *, env=None):
    """Load the bundled DQN teacher for ``env_id``.

    Parameters
    ----------
    env_id : str
        One of :func:`available`.
    env : gymnasium.Env or stable_baselines3 VecEnv, optional
        Environment to attach to the model; by default a fresh ``gymnasium.make(env_id)``.

    Returns
    -------
    stable_baselines3.DQN
        See :func:`load_checkpoint`.

    Raises
    ------
    ValueError
        If no teacher is bundled for ``env_id`` (the message lists the available ones) or the bundled files
        are damaged.

    Examples
    --------
    >>> from qbsp_rl import zoo
    >>> teacher = zoo.load_teacher("CartPole-v1")  # doctest: +SKIP
    >>> teacher.predict([0.0, 0.0, 0.05, 0.0], deterministic=True)[0]  # doctest: +SKIP
    array(1)
    """
    _check_env_id(env_id, available(), "bundled teacher")
    return load_checkpoint(_bundled_stem(env_id), env=env)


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

    from .. import __version__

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


def load_checkpoint(path: str | os.PathLike, *, env=None):
    """Rebuild a DQN from a checkpoint written by :func:`save_teacher`.

    A fresh ``stable_baselines3.DQN`` is built with the recorded recipe's hyper-parameters (so
    ``model.learn`` would continue with them) on a new environment, and the saved parameters are loaded into
    both ``q_net`` and ``q_net_target``. There is no optimizer state and the replay buffer is empty. The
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
        env = make_vec_env(meta["env_id"], n_envs=1)
    model = DQN(rec.get("policy", "MlpPolicy"), env, device="cpu", verbose=0, **hyper)
    obs_shape = list(model.observation_space.shape)
    if "observation_shape" in meta and obs_shape != meta["observation_shape"]:
        raise ValueError(
            f"env has observation shape {obs_shape}; the teacher in {stem}.json expects {meta['observation_shape']}."
        )
    if "n_actions" in meta and int(model.action_space.n) != meta["n_actions"]:
        raise ValueError(f"env has {model.action_space.n} actions; the teacher expects {meta['n_actions']}.")
    state = {k: torch.from_numpy(np.array(v)) for k, v in arrays.items()}
    try:
        model.q_net.load_state_dict(state, strict=True)
        model.q_net_target.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"Weights in {stem}.npz do not fit the network described by its metadata: {exc}") from exc
    model.policy.set_training_mode(False)
    return model


# --------------------------------------------------------------------------------------------------
# Training and evaluation
# --------------------------------------------------------------------------------------------------


def evaluate_teacher(model, env_id: str, *, n_episodes: int = 100, seed: int = 100_000) -> dict:
    """Mean and standard deviation of a teacher's episode reward, with fixed seeds.

    The evaluation environment is ``make_vec_env(env_id, n_envs=1, seed=seed)`` (one ``Monitor``-wrapped
    env in a ``DummyVecEnv``): the first reset uses ``seed`` and later episodes continue that environment's
    random stream, so the ``n_episodes`` start states are fixed by ``seed``. The episodes are run by
    ``stable_baselines3.common.evaluation.evaluate_policy(model, env, n_eval_episodes=n_episodes,
    deterministic=True)``.

    Parameters
    ----------
    model : stable_baselines3.DQN
    env_id : str
    n_episodes : int, default 100
    seed : int, default 100000

    Returns
    -------
    dict
        ``mean_reward``, ``std_reward`` (population std), ``n_episodes``, ``seed``, ``deterministic``,
        ``episode_rewards`` (in episode order) and ``protocol`` (the call above, recorded in checkpoints).
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    _check_int("n_episodes", n_episodes, 1)
    _check_int("seed", seed, 0)
    env = make_vec_env(env_id, n_envs=1, seed=seed)
    try:
        rewards, _ = evaluate_policy(
            model, env, n_eval_episodes=n_episodes, deterministic=True, return_episode_rewards=True
        )
    finally:
        env.close()
    rewards = np.asarray(rewards, dtype=float)
    return {
        "mean_reward": float(rewards.mean()),
        "std_reward": float(rewards.std()),
        "n_episodes": int(n_episodes),
        "seed": int(seed),
        "deterministic": True,
        "episode_rewards": [float(r) for r in rewards],
        "protocol": (
            f"stable_baselines3.common.evaluation.evaluate_policy(model, make_vec_env({env_id!r}, n_envs=1, "
            f"seed={seed}), n_eval_episodes={n_episodes}, deterministic=True)"
        ),
    }


def _check_int(name: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise ValueError(f"The {name!r} parameter must be an int >= {low}. Got {value!r} instead.")
    return int(value)


def _progress_callback(total: int):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class _TqdmCallback(BaseCallback):
        """Progress bar over environment steps (tqdm, so no dependency on ``rich``)."""

        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, unit="step", desc="train-teacher", dynamic_ncols=True, file=sys.stderr)

        def _on_step(self) -> bool:
            # tqdm throttles redraws itself; batching updates keeps its per-call cost off the hot loop.
            if self.n_calls % 256 == 0:
                self.bar.update(self.num_timesteps - self.bar.n)
            return True

        def _on_training_end(self) -> None:
            self.bar.update(self.num_timesteps - self.bar.n)
            self.bar.close()

    return _TqdmCallback()


def _train(
    env_id: str,
    *,
    steps: int | None = None,
    seed: int | None = None,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    eval_episodes: int | None = None,
    overrides: dict | None = None,
):
    """:func:`train_teacher`, also returning the metadata it records (used by the CLI)."""
    rec = recipe(env_id)
    steps = rec["steps"] if steps is None else _check_int("steps", steps, 1)
    seed = rec["seed"] if seed is None else _check_int("seed", seed, 0)
    if seed >= 2**32:
        raise ValueError(f"The 'seed' parameter must be an int < 2**32. Got {seed} instead.")
    eval_episodes = (
        rec["evaluation"]["n_episodes"] if eval_episodes is None else _check_int("eval_episodes", eval_episodes, 0)
    )
    if overrides is not None:
        if not isinstance(overrides, dict):
            raise TypeError(f"overrides must be a dict of DQN keyword arguments. Got {type(overrides).__name__}.")
        unknown = sorted(set(overrides) - set(rec["hyperparams"]))
        if unknown:
            raise ValueError(f"overrides {unknown} are not recipe hyper-parameters {sorted(rec['hyperparams'])}.")
    try:
        import torch
        from stable_baselines3 import DQN
        from stable_baselines3.common.env_util import make_vec_env
    except ImportError as exc:  # pragma: no cover
        raise ImportError(f"Training a teacher needs stable-baselines3 and torch; {_INSTALL_HINT}.") from exc

    hyper = copy.deepcopy(rec["hyperparams"])
    hyper.update(copy.deepcopy(overrides or {}))
    rec["hyperparams"] = copy.deepcopy(hyper)
    rec["overrides"] = copy.deepcopy(overrides or {})
    hyper["policy_kwargs"] = _policy_kwargs_from_json(hyper.get("policy_kwargs", {}))

    # Multi-threaded CPU kernels may sum in a different order with a different thread count, which changes
    # the weights bit for bit; one thread makes a recipe reproduce exactly on any machine.
    prev_threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        env = make_vec_env(env_id, n_envs=1, seed=seed)
        model = DQN(rec["policy"], env, seed=seed, device="cpu", verbose=0, **hyper)
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps, callback=_progress_callback(steps) if progress else None)
        wall = time.perf_counter() - t0
        model.policy.set_training_mode(False)
        evaluation = None
        if eval_episodes > 0:
            evaluation = evaluate_teacher(
                model, env_id, n_episodes=eval_episodes, seed=rec["evaluation"]["seed"]
            )
    finally:
        torch.set_num_threads(prev_threads)
    training = {
        "steps": steps,
        "seed": seed,
        "wall_time_s": round(wall, 1),
        "torch_num_threads": 1,
        "device": "cpu",
        "env": f"make_vec_env({env_id!r}, n_envs=1, seed={seed})",
        "matches_recipe": steps == recipe(env_id)["steps"] and seed == recipe(env_id)["seed"] and not overrides,
    }
    rec["steps"], rec["seed"] = steps, seed
    meta = {"recipe": rec, "seed": seed, "training": training, "evaluation": evaluation}
    if out is not None:
        save_teacher(model, out, env_id=env_id, recipe=rec, seed=seed, training=training, evaluation=evaluation)
    return model, meta


def train_teacher(
    env_id: str,
    *,
    steps: int | None = None,
    seed: int | None = None,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    eval_episodes: int | None = None,
    overrides: dict | None = None,
):
    """Train a DQN teacher from the zoo recipe of ``env_id``.

    With the default ``steps`` and ``seed`` this reproduces the bundled teacher: same hyper-parameters,
    environment ``make_vec_env(env_id, n_envs=1, seed=seed)``, ``DQN(..., seed=seed, device="cpu")`` and
    one torch thread during training (the previous thread count is restored afterwards).

    Parameters
    ----------
    env_id : str
        One of :func:`recipes`.
    steps : int, optional
        Environment steps; default the recipe's. The exploration schedule is a fraction of this number, so
        a shorter run is not a prefix of a longer one.
    seed : int, optional
        Seed of SB3, the environment and torch; default the recipe's.
    out : str or os.PathLike, optional
        If given, the checkpoint stem to write (``<out>.npz`` + ``<out>.json``, see :func:`save_teacher`).
    progress : bool, default True
        Show a tqdm progress bar on stderr.
    eval_episodes : int, optional
        Episodes of the final evaluation recorded in the checkpoint (:func:`evaluate_teacher`, with the
        recipe's evaluation seed); default 100, 0 skips it.
    overrides : dict, optional
        Replace some recipe hyper-parameters (recorded in the checkpoint as ``recipe["overrides"]``), e.g.
        ``{"learning_starts": 50}`` for a quick experiment. Only keys of the recipe are accepted.

    Returns
    -------
    stable_baselines3.DQN
        The trained model, policy in evaluation mode.

    Raises
    ------
    ValueError
        Unknown ``env_id`` (the message lists the known ones) or an invalid ``steps``/``seed``/``overrides``.

    Examples
    --------
    >>> from qbsp_rl import zoo
    >>> model = zoo.train_teacher("CartPole-v1", steps=300, eval_episodes=0, progress=False)  # doctest: +SKIP
    >>> model.num_timesteps  # doctest: +SKIP
    300
    """
    model, _ = _train(
        env_id, steps=steps, seed=seed, out=out, progress=progress, eval_episodes=eval_episodes, overrides=overrides
    )
    return model
