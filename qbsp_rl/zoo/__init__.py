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

The package is split by concern: ``_recipes.py`` (``recipes.json``), ``_checkpoint.py`` (the file format),
``_training.py`` (training and evaluating a teacher); every public name is imported from here.
Only :mod:`json`, :mod:`numpy` and the standard library are imported at import time; torch, gymnasium and SB3 are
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

import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: SB3 is imported when a teacher is loaded
    from stable_baselines3 import DQN

    from ..online.teachers import SB3Teacher

from ._checkpoint import (_INSTALL_HINT, FORMAT_VERSION, _read_weights, _sha256, _stem,  # noqa: F401
                          load_checkpoint, read_metadata, save_teacher)
from ._recipes import _ZOO_DIR, _check_env_id, _recipes_doc, recipe, recipes  # noqa: F401
from ._training import _train, evaluate_teacher, train_teacher  # noqa: F401

__all__ = [
    "FORMAT_VERSION",
    "available",
    "evaluate_teacher",
    "info",
    "load_checkpoint",
    "load_teacher",
    "resolve_teacher",
    "read_metadata",
    "recipe",
    "recipes",
    "save_teacher",
    "train_teacher",
]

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
    ['Acrobot-v1', 'CartPole-v1', 'LunarLander-v3', 'MountainCar-v0', 'highway-fast-v0']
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


def load_teacher(env_id: str, *, env=None) -> "DQN":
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


#: File names next to an SB3 ``.zip`` that hold its VecNormalize statistics (rl-baselines3-zoo's, then
#: ``<stem>_vecnormalize.pkl``, ``<stem>.vecnormalize.pkl``); see :func:`resolve_teacher`.
_VEC_NORMALIZE_NAMES = ("vecnormalize.pkl", "{stem}_vecnormalize.pkl", "{stem}.vecnormalize.pkl")


def _sibling_vec_normalize(zip_path: str):
    p = Path(zip_path)
    stem = p.name[:-4] if p.name.endswith(".zip") else p.name
    for pattern in _VEC_NORMALIZE_NAMES:
        cand = p.parent / pattern.format(stem=stem)
        if cand.is_file():
            return cand
    return None


def resolve_teacher(spec: str | os.PathLike | None, env_id: str | None = None, *,
                    vec_normalize=None) -> "DQN | SB3Teacher":
    """The one meaning of ``--teacher`` (CLI and benchmarks): a bundled teacher, an SB3 ``.zip`` or a checkpoint.

    Parameters
    ----------
    spec : str, os.PathLike or None
        ``None`` or ``"zoo"``: the bundled teacher of ``env_id``. A bundled environment id (see
        :func:`available`): that teacher. Otherwise a path: an SB3 ``DQN`` (or sb3-contrib ``QRDQN``) ``.zip``
        (the suffix may be left out), or a qbsp-rl checkpoint written by :func:`save_teacher` (its stem, its
        ``.json`` or its ``.npz``).
    env_id : str, optional
        Needed for ``None`` / ``"zoo"``.
    vec_normalize : path, VecNormalize, ObsNormalization or False, optional
        The observation statistics an SB3 ``.zip`` was trained with (SB3's ``VecNormalize.save`` file is a
        pickle: only open files you trust). A model reloaded with ``DQN.load`` has none, so without them the
        teacher would label raw observations: given, the result is an
        :class:`~qbsp_rl.online.teachers.SB3Teacher` that normalises with them. Left out, a statistics file next to
        the ``.zip`` (``vecnormalize.pkl``, ``<stem>_vecnormalize.pkl`` or ``<stem>.vecnormalize.pkl``) is an
        error that names it; ``False`` says the model was trained on raw observations. A qbsp-rl checkpoint
        restores its own statistics (:func:`save_teacher` stores them), so this must not be given for one.

    Returns
    -------
    stable_baselines3.DQN (or sb3_contrib.QRDQN), or SB3Teacher with ``vec_normalize``

    Raises
    ------
    FileNotFoundError
        ``spec`` names no bundled teacher and no file.
    ValueError
        No bundled teacher for ``env_id``, or a file that is neither kind (or damaged).

    Examples
    --------
    >>> from qbsp_rl import zoo
    >>> zoo.resolve_teacher("zoo", "CartPole-v1").policy.q_net is not None  # doctest: +SKIP
    True
    >>> zoo.resolve_teacher("no/such/teacher.zip")
    Traceback (most recent call last):
    ...
    FileNotFoundError: Expected a bundled env id (Acrobot-v1, CartPole-v1, LunarLander-v3, MountainCar-v0, highway-fast-v0), 'zoo', an SB3 DQN .zip or a qbsp-rl teacher checkpoint. Got 'no/such/teacher.zip', which is none of them (no such file).
    """
    model = _resolve_model(spec, env_id, vec_normalize)
    if vec_normalize is None or vec_normalize is False:
        return model
    from ..online.teachers import SB3Teacher

    return SB3Teacher(model, vec_normalize=vec_normalize)


def _resolve_model(spec, env_id, vec_normalize):
    given = not (vec_normalize is None or vec_normalize is False)
    bundled = available()

    def no_stats(what):
        if given:
            raise ValueError(f"vec_normalize applies to an SB3 .zip teacher; {what} carries its own statistics "
                             "(or was trained without).")

    if spec is None or spec == "zoo":
        if env_id is None:
            raise TypeError("resolve_teacher needs env_id for the bundled teacher ('zoo'). Got env_id=None.")
        if env_id not in bundled:
            raise ValueError(f"No bundled teacher for {env_id!r} (bundled: {', '.join(bundled) or 'none'}). "
                             "Pass an SB3 DQN .zip or a qbsp-rl teacher checkpoint instead.")
        no_stats(f"the bundled {env_id} teacher")
        return load_teacher(env_id)
    if not isinstance(spec, (str, os.PathLike)):
        raise TypeError(f"The 'spec' parameter of resolve_teacher must be a str, a path or None. Got {spec!r} instead.")
    spec = os.fspath(spec)
    if spec in bundled:
        no_stats(f"the bundled {spec} teacher")
        return load_teacher(spec)
    zip_path = spec if spec.endswith(".zip") else spec + ".zip"
    stem = _stem(spec)
    has_ckpt = Path(os.fspath(stem) + ".json").is_file()
    if os.path.isfile(zip_path) and not (has_ckpt and not spec.endswith(".zip")):
        sibling = _sibling_vec_normalize(zip_path)
        if vec_normalize is None and sibling is not None:
            raise ValueError(
                f"{zip_path!r} has VecNormalize statistics next to it ({sibling}), and DQN.load does not restore "
                f"them: pass them (vec_normalize={str(sibling)!r}; qbsp-rl: --vec-normalize {sibling}), or "
                "vec_normalize=False (--vec-normalize none) if the model was trained on raw observations.")
        return _load_sb3_zip(zip_path)
    if has_ckpt:
        no_stats(f"the qbsp-rl checkpoint {stem}")
        return load_checkpoint(stem)
    import difflib

    close = difflib.get_close_matches(spec, bundled, n=1, cutoff=0.8)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise FileNotFoundError(
        f"Expected a bundled env id ({', '.join(bundled)}), 'zoo', an SB3 DQN .zip or a qbsp-rl teacher checkpoint. "
        f"Got {spec!r}, which is none of them (no such file).{hint}"
    )


def _load_sb3_zip(path: str):
    try:
        from stable_baselines3 import DQN
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(f"Loading an SB3 .zip teacher needs Stable-Baselines3: {_INSTALL_HINT}") from exc
    try:
        return DQN.load(path, device="cpu")
    except (KeyError, ValueError, TypeError, AttributeError) as dqn_exc:
        try:
            from sb3_contrib import QRDQN
        except ImportError:
            raise ValueError(f"{path!r} is not a loadable SB3 DQN: {dqn_exc}") from None
        try:
            return QRDQN.load(path, device="cpu")
        except (KeyError, ValueError, TypeError, AttributeError) as qr_exc:
            raise ValueError(f"{path!r} is neither an SB3 DQN nor a QR-DQN: {qr_exc}") from None
