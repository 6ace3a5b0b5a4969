"""Training and evaluating zoo teachers from their recipes (``qbsp-rl train-teacher``).

Part of :mod:`qbsp_rl.zoo`; import the public names from there.
"""
from __future__ import annotations

import copy
import os
import sys
import time
from typing import Any

import numpy as np

from .._validation import check_int
from ..env_info import ensure_registered
from ._checkpoint import _INSTALL_HINT, _policy_kwargs_from_json, save_teacher
from ._recipes import recipe

__all__ = ["evaluate_teacher", "train_teacher"]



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
        ``episode_rewards`` (in episode order) and ``protocol`` (the call above, recorded in checkpoints). For an
        environment whose final ``info`` says whether the episode ended in a collision (highway-env's
        ``info["crashed"]``), also ``crashed`` (one bool per episode) and ``crash_rate``.
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.evaluation import evaluate_policy

    _check_int("n_episodes", n_episodes, 1, "evaluate_teacher")
    _check_int("seed", seed, 0, "evaluate_teacher")
    env = make_vec_env(ensure_registered(env_id), n_envs=1, seed=seed)
    crashed: list = []

    def record_crash(local_vars, _globals):
        # evaluate_policy calls this once per step with the step's `done` and `info`; an env that reports
        # collisions (highway-env's info["crashed"]) says in its last info whether the episode ended in one.
        info = local_vars["info"]
        if local_vars["done"] and "crashed" in info:
            crashed.append(bool(info["crashed"]))

    try:
        rewards, _ = evaluate_policy(
            model, env, n_eval_episodes=n_episodes, deterministic=True, return_episode_rewards=True,
            callback=record_crash,
        )
    finally:
        env.close()
    rewards = np.asarray(rewards, dtype=float)
    extra = {}
    if len(crashed) == len(rewards):
        extra = {"crashed": crashed, "crash_rate": float(np.mean(crashed))}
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
        **extra,
    }


def _check_int(name: str, value: Any, low: int, owner: str = "train_teacher") -> int:
    return check_int(value, name, owner, low=low)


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


def _checkpoint_callback(every: int, out, env_id: str, rec: dict, seed: int, steps: int):
    from stable_baselines3.common.callbacks import BaseCallback

    stem = f"{os.fspath(out)}-partial"
    t0 = time.perf_counter()

    class _Checkpoint(BaseCallback):
        """Save the Q-network every ``every`` steps to ``<out>-partial``, so a run cut off leaves a teacher.

        Saving reads the weights only (no random draw, no optimizer step), so the run is the same as without it.
        """

        def _on_step(self) -> bool:
            if self.num_timesteps % every == 0:
                training = {"steps": steps, "steps_done": int(self.num_timesteps), "seed": seed, "completed": False,
                            "wall_time_s": round(time.perf_counter() - t0, 1), "torch_num_threads": 1,
                            "device": "cpu"}
                save_teacher(self.model, stem, env_id=env_id, recipe=rec, seed=seed, training=training)
            return True

    return _Checkpoint()


def _stop_callback(stop_after: int):
    from stable_baselines3.common.callbacks import BaseCallback

    class _Stop(BaseCallback):
        """End training after ``stop_after`` steps of a longer run's schedule. SB3 asks the callbacks right
        after each environment step, before that step's transition is stored and trained on, so the weights
        are exactly those a ``checkpoint_every`` save of the full run records at that step."""

        def _on_step(self) -> bool:
            return self.num_timesteps < stop_after

    return _Stop()


def _train(
    env_id: str,
    *,
    steps: int | None = None,
    seed: int | None = None,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    eval_episodes: int | None = None,
    overrides: dict | None = None,
    checkpoint_every: int | None = None,
    stop_after: int | None = None,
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
    # A recipe may train on the schedule of `steps` and stop earlier (highway-fast-v0: the run that fitted
    # the machine's hour); an explicit stop_after wins, and steps= without it trains to the end.
    if stop_after is None and steps == rec["steps"]:
        stop_after = rec.get("stop_after")
    if stop_after is not None:
        _check_int("stop_after", stop_after, 1)
        if stop_after > steps:
            raise ValueError(f"stop_after must be <= steps ({steps}). Got {stop_after} instead.")
    if checkpoint_every is not None:
        _check_int("checkpoint_every", checkpoint_every, 1)
        if out is None:
            raise ValueError("checkpoint_every needs out= (the partial checkpoints go to <out>-partial). Got out=None.")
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
        env = make_vec_env(ensure_registered(env_id), n_envs=1, seed=seed)
        model = DQN(rec["policy"], env, seed=seed, device="cpu", verbose=0, **hyper)
        callbacks = [_progress_callback(steps)] if progress else []
        if checkpoint_every is not None:
            callbacks.append(_checkpoint_callback(checkpoint_every, out, env_id, copy.deepcopy(rec), seed, steps))
        if stop_after is not None and stop_after < steps:
            callbacks.append(_stop_callback(stop_after))
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps, callback=callbacks or None)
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
        "matches_recipe": steps == recipe(env_id)["steps"] and seed == recipe(env_id)["seed"] and not overrides
        and stop_after == recipe(env_id).get("stop_after"),
    }
    if stop_after is not None:
        training["stop_after"] = stop_after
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
    checkpoint_every: int | None = None,
    stop_after: int | None = None,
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
    checkpoint_every : int, optional
        Also save the Q-network every this many steps to ``<out>-partial`` (needs ``out``; no evaluation), so
        a long run that is cut off still leaves a teacher. The run itself is unchanged.
    stop_after : int, optional
        Stop after this many steps of the ``steps``-long schedule (exploration decays over a fraction of
        ``steps``): the weights are those ``checkpoint_every`` records at that step of the full run. Default the
        recipe's ``stop_after`` when ``steps`` is the recipe's, else none.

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
        env_id, steps=steps, seed=seed, out=out, progress=progress, eval_episodes=eval_episodes, overrides=overrides,
        checkpoint_every=checkpoint_every, stop_after=stop_after,
    )
    return model
