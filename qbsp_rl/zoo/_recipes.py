"""The recipes in ``recipes.json``: rl-baselines3-zoo hyper-parameters, seed and steps per environment.

Part of :mod:`qbsp_rl.zoo`; import the public names from there.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

__all__ = ["recipes", "recipe"]

_ZOO_DIR = Path(__file__).resolve().parent
_RECIPES_FILE = _ZOO_DIR / "recipes.json"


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
    ['Acrobot-v1', 'CartPole-v1', 'LunarLander-v3', 'MountainCar-v0', 'highway-fast-v0']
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
    # A recipe that is not rl-baselines3-zoo's (highway-env's own example) names its source itself.
    out["source"] = copy.deepcopy(out.get("source", doc["source"]))
    out["evaluation"] = copy.deepcopy(doc["evaluation"])
    return out
