"""The online distillation loop (the paper's Fig. 1), with a DAgger option.

:func:`distill` runs an environment, labels every visited state with the teacher's full Q-vector,
collects ``batch_size`` of them in a :class:`~qbsp_rl.buffer.TransitionBuffer`, feeds the batch to the
forest's ``partial_fit`` and clears the buffer; the forest keeps its own sliding window.

Who acts
--------
``mode="teacher"`` (the paper)
    The teacher plays greedily (ε-greedy with ``epsilon > 0``). The forest only ever sees the teacher's
    own state distribution. On CartPole this regresses Q well but plays badly: the two actions' Q-values
    differ by less than any regressor's error on the states that matter (see ``docs/distillation.md``).
``mode="dagger"`` (beyond the paper, online DAgger)
    The first batch is played by the teacher (there is no forest yet). From batch ``i >= 1`` on, at every
    step the current forest acts with probability ``beta_i`` and the teacher otherwise; the teacher labels
    every visited state either way, so the forest learns the states it will actually meet.
    ``beta`` is a float (constant ``beta_i = beta`` for ``i >= 1``; default 1.0, which is what worked in the
    prototype: 486 ± 20 on CartPole-v1 at ~44 leaves per action) or a callable ``beta(i) -> float``,
    e.g. ``lambda i: 1 - 0.5 ** i`` for the classic decaying mixture.

Observations
------------
Everything stored and learned is the *raw* observation (flattened to ``(d,)``). If the env is an SB3
``VecEnv`` whose outermost wrapper is ``VecNormalize``, its raw observations are read with
``get_original_obs()`` and its statistics are frozen (``training=False``) for the run; an
:class:`~qbsp_rl.teachers.SB3Teacher` normalises raw states itself. The forest's thresholds are thus in
the environment's units and it must be evaluated on the un-normalised env.

Evaluation and selection
------------------------
Every ``eval_every`` transitions (and at the end) the forest plays ``eval_episodes`` greedy episodes
with fixed seeds (the same seeds at every evaluation, so curves are comparable) and is scored on
``holdout`` teacher-played states collected once before training. With ``select_best=True`` the
forest with the highest evaluation reward is returned (VIPER's best-iterate selection; ties keep the
earlier, smaller-data iterate).

Logging
-------
``logger`` may be a directory (a ``torch.utils.tensorboard.SummaryWriter`` is created there), a
``SummaryWriter``, a TorchRL ``TensorboardLogger``, or an SB3 ``Logger``. Tags (x-axis: transitions):
``distill/mae``, ``distill/rmse``, ``distill/agreement`` (prequential: each batch scored before the forest
learns it, from the second batch on), ``distill/n_leaves`` (mean leaves per action),
``distill/n_leaves_max`` (largest per action), ``distill/n_leaves_total`` (every tree, value trees
included), ``distill/fit_seconds``, ``distill/beta``, ``distill/episode_reward`` (mean return of the
collection episodes that ended in the batch), and at evaluations ``distill/reward``,
``distill/reward_std``, ``distill/holdout_mae``, ``distill/holdout_rmse``, ``distill/holdout_agreement``.
The hyper-parameters are written once as text under ``hparams``.

Ctrl-C stops the loop and returns the last forest whose ``partial_fit`` completed (or the best one):
``QBSPForest.partial_fit`` is transactional, so an interrupted fit leaves the forest as it was.
"""
from __future__ import annotations

import copy
import math
import os
import time
import warnings

import numpy as np

from .buffer import TransitionBuffer
from .metrics import _is_vec_env, evaluate, fidelity, make_env, raw_vec_view
from .teachers import as_teacher

__all__ = ["distill", "collect_states", "hparams_text"]

_MODES = ("teacher", "dagger")


# ------------------------------------------------------------------------------------------ env runner
class _Runner:
    """Steps a gymnasium env or an SB3 VecEnv and always returns raw observations, batched."""

    def __init__(self, env, rng: np.random.Generator):
        self.rng = rng
        self.vec = _is_vec_env(env)
        self.vec_normalize = None
        if self.vec:
            from stable_baselines3.common.vec_env import VecNormalize

            self.env, self.owned = env, False
            self._get_obs, self._get_rew = raw_vec_view(env)
            self.n_envs = env.num_envs
            if isinstance(env, VecNormalize):
                self.vec_normalize = env
        else:
            self.env, self.owned = make_env(env)
            self.n_envs = 1
        self._ret = np.zeros(self.n_envs)
        self.finished: list[float] = []
        self._freeze = None

    def _seed(self) -> int:
        return int(self.rng.integers(0, 2**31 - 1))

    def __enter__(self):
        if self.vec_normalize is not None:
            self._freeze = self.vec_normalize.training
            self.vec_normalize.training = False  # the run must not move the statistics a teacher relies on
        return self

    def __exit__(self, *exc):
        if self._freeze is not None:
            self.vec_normalize.training = self._freeze
        if self.owned:
            self.env.close()
        return False

    def reset(self) -> np.ndarray:
        self._ret[:] = 0.0
        if self.vec:
            self.env.seed(self._seed())
            return np.asarray(self._get_obs(self.env.reset()))
        obs, _ = self.env.reset(seed=self._seed())
        return np.asarray(obs)[None]

    def step(self, actions) -> np.ndarray:
        """Advance every sub-env; returns the next decision states (reset observations after an episode ends)."""
        if self.vec:
            new_obs, rew, dones, _ = self.env.step(np.asarray(actions))
            self._ret += np.asarray(self._get_rew(rew), dtype=np.float64).reshape(self.n_envs)
            for i in np.flatnonzero(dones):
                self.finished.append(float(self._ret[i]))
                self._ret[i] = 0.0
            return np.asarray(self._get_obs(new_obs))
        a = np.asarray(actions).reshape(-1)[0]
        obs, r, terminated, truncated, _ = self.env.step(int(a) if np.issubdtype(a.dtype, np.integer) else a)
        self._ret[0] += float(r)
        if terminated or truncated:
            self.finished.append(float(self._ret[0]))
            self._ret[0] = 0.0
            # Fresh seeds from the run's generator: diverse yet reproducible episodes.
            obs, _ = self.env.reset(seed=self._seed())
        return np.asarray(obs)[None]


def _flat(obs: np.ndarray) -> np.ndarray:
    return np.asarray(obs, dtype=np.float64).reshape(obs.shape[0], -1)


def collect_states(teacher, env, n_states: int, *, seed=0, epsilon: float = 0.0, n_actions=None):
    """States visited by the teacher playing (ε-)greedily, with their Q-vectors.

    Parameters
    ----------
    teacher : Teacher or SB3 model
    env : str, gymnasium.Env or SB3 VecEnv
    n_states : int
    seed : int, default=0
        Seeds the episodes and the ε draws.
    epsilon : float, default=0.0

    Returns
    -------
    states : ndarray (n_states, d)
        Raw observations.
    q_values : ndarray (n_states, m)

    Examples
    --------
    >>> from qbsp_rl.teachers import CallableTeacher
    >>> t = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), 2)
    >>> X, Q = collect_states(t, "CartPole-v1", 50, seed=0)
    >>> X.shape, Q.shape
    ((50, 4), (50, 2))
    """
    teacher = as_teacher(teacher, n_actions)
    _check_int("n_states", n_states, 1, "collect_states")
    _check_prob("epsilon", epsilon, "collect_states")
    rng = np.random.default_rng(seed)
    buf = TransitionBuffer(n_states)
    xs = []
    with _Runner(env, rng) as runner:
        obs = runner.reset()
        n = 0
        while n < n_states:
            x = _flat(obs)
            take = min(len(x), n_states - n)
            xs.append(x[:take])
            n += take
            if n >= n_states:
                break
            actions = _epsilon(_greedy(teacher, x), epsilon, teacher.n_actions, rng)
            obs = runner.step(actions)
    X = np.concatenate(xs)
    buf.add(X, teacher.q_values(X))
    return buf.states, buf.q_values


def _greedy(teacher, X) -> np.ndarray:
    # Only q_values is part of the Teacher protocol; act() is a convenience of our own adapters.
    return np.argmax(teacher.q_values(X), axis=1)


def _epsilon(actions, epsilon, n_actions, rng):
    actions = np.asarray(actions, dtype=np.int64)
    if epsilon > 0.0:
        explore = rng.random(len(actions)) < epsilon
        actions = np.where(explore, rng.integers(0, n_actions, len(actions)), actions)
    return actions


# ---------------------------------------------------------------------------------------------- logging
class _Logger:
    """One interface over SummaryWriter / TorchRL TensorboardLogger / SB3 Logger / a log directory."""

    def __init__(self, logger):
        self.kind, self.obj, self.owned = None, None, False
        if logger is None:
            return
        if isinstance(logger, (str, os.PathLike)):
            from torch.utils.tensorboard import SummaryWriter

            self.kind, self.obj, self.owned = "writer", SummaryWriter(log_dir=os.fspath(logger)), True
        elif callable(getattr(logger, "add_scalar", None)):
            self.kind, self.obj = "writer", logger
        elif callable(getattr(logger, "log_scalar", None)):
            self.kind, self.obj = "torchrl", logger
        elif callable(getattr(logger, "record", None)) and callable(getattr(logger, "dump", None)):
            self.kind, self.obj = "sb3", logger
        else:
            raise TypeError(
                "The 'logger' parameter must be a log directory, a torch SummaryWriter, a TorchRL TensorboardLogger "
                f"or an SB3 Logger. Got {type(logger).__name__} instead."
            )

    @property
    def log_dir(self):
        if self.kind == "writer":
            return self.obj.log_dir
        if self.kind == "torchrl":
            return getattr(self.obj, "log_dir", None)
        if self.kind == "sb3":
            return self.obj.get_dir()
        return None

    def scalars(self, values: dict, step: int):
        if self.kind is None:
            return
        values = {k: float(v) for k, v in values.items() if v is not None and math.isfinite(float(v))}
        if self.kind == "writer":
            for k, v in values.items():
                self.obj.add_scalar(k, v, global_step=int(step))
        elif self.kind == "torchrl":
            for k, v in values.items():
                self.obj.log_scalar(k, v, step=int(step))
        else:
            for k, v in values.items():
                self.obj.record(k, v)  # Python floats: SB3 turns tensors/arrays into histograms
            self.obj.dump(int(step))

    def text(self, tag: str, text: str):
        writer = None
        if self.kind == "writer":
            writer = self.obj
        elif self.kind == "torchrl":
            writer = getattr(self.obj, "experiment", None)
        elif self.kind == "sb3":
            writer = _sb3_tb_writer(self.obj)
        if writer is not None:
            writer.add_text(tag, text, global_step=0)

    def flush(self):
        if self.kind == "writer" or self.kind == "torchrl" and hasattr(self.obj, "flush"):
            self.obj.flush()

    def close(self):
        self.flush()
        if self.owned:
            self.obj.close()


def _sb3_tb_writer(logger):
    """The SummaryWriter inside an SB3 Logger, or None when it has no TensorBoard output."""
    try:
        from stable_baselines3.common.logger import TensorBoardOutputFormat
    except ImportError:  # pragma: no cover
        return None
    for fmt in getattr(logger, "output_formats", ()):
        if isinstance(fmt, TensorBoardOutputFormat):
            return fmt.writer
    return None


def hparams_text(params: dict) -> str:
    """A Markdown table of parameters (what TensorBoard's Text tab renders).

    Examples
    --------
    >>> print(hparams_text({"mode": "dagger", "batch_size": 1000}))
    | parameter | value |
    |---|---|
    | mode | dagger |
    | batch_size | 1000 |
    """
    rows = ["| parameter | value |", "|---|---|"]
    rows += [f"| {k} | {v!r} |" if isinstance(v, str) and not v else f"| {k} | {v} |" for k, v in params.items()]
    return "\n".join(rows)


# -------------------------------------------------------------------------------------------- checks
def _check_int(name, value, lo, owner="distill"):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise ValueError(f"The '{name}' parameter of {owner} must be an int >= {lo}. Got {value!r} instead.")
    return int(value)


def _check_prob(name, value, owner="distill"):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) or not 0.0 <= value <= 1.0:
        raise ValueError(f"The '{name}' parameter of {owner} must be a float in [0, 1]. Got {value!r} instead.")
    return float(value)


def _beta_schedule(beta, mode):
    if mode == "teacher":
        if beta is not None:
            raise ValueError("The 'beta' parameter of distill only applies to mode='dagger'. Got mode='teacher'.")
        return lambda i: 0.0
    if beta is None:
        beta = 1.0
    if callable(beta):
        def schedule(i):
            b = beta(i)
            if isinstance(b, bool) or not isinstance(b, (int, float, np.floating)) or not 0.0 <= b <= 1.0:
                raise ValueError(f"The beta schedule must return a float in [0, 1]. Got {b!r} at batch {i}.")
            return float(b)
        return schedule
    b = _check_prob("beta", beta)
    return lambda i: b


def _leaf_metrics(forest) -> dict:
    """Leaves per action (mean and largest, what the size targets are stated in) and in total."""
    leaves = np.asarray(forest.n_leaves, dtype=np.float64).reshape(-1)
    total = getattr(forest, "n_leaves_total", None)
    return {"distill/n_leaves": float(leaves.mean()), "distill/n_leaves_max": float(leaves.max()),
            "distill/n_leaves_total": float(leaves.sum() if total is None else total)}


def _make_forest(n_actions, seed):
    from .forest import QBSPForest

    return QBSPForest(n_actions, seed=seed)


def _actor_view(forest):
    flat = getattr(forest, "flat", None)
    return flat() if callable(flat) else forest


# ---------------------------------------------------------------------------------------------- distill
def distill(teacher, env, forest=None, *, n_transitions: int = 30_000, batch_size: int = 1_000,
            mode: str = "dagger", beta=None, epsilon: float = 0.0, eval_every: int | None = None,
            eval_episodes: int = 10, eval_env=None, holdout: int = 2_000, select_best: bool = False,
            logger=None, progress: bool = True, seed: int | None = None, callback=None,
            n_actions: int | None = None):
    """Distill a teacher's Q-function into a forest, online.

    Parameters
    ----------
    teacher : Teacher, SB3 DQN/QR-DQN, TorchRL Q-value module, torch module or callable
        Wrapped with :func:`~qbsp_rl.teachers.as_teacher` (torch modules and callables need ``n_actions``).
    env : str, gymnasium.Env or SB3 VecEnv
        Where the transitions come from. A VecEnv contributes ``num_envs`` transitions per step.
    forest : QBSPForest, optional
        Trained further if given (its ``partial_fit`` is called); a new ``QBSPForest(n_actions, seed=...)``
        with the library defaults otherwise.
    n_transitions : int, default=30_000
        Labelled states to collect (the paper trains on 30,000 consecutive transitions).
    batch_size : int, default=1_000
        States per ``partial_fit``; the buffer is cleared after each.
    mode : {"dagger", "teacher"}, default="dagger"
        Who acts; see the module docstring.
    beta : float or callable, optional
        DAgger mixing: probability that the forest acts at a step of batch ``i >= 1``; default 1.0.
        Only valid with ``mode="dagger"``.
    epsilon : float, default=0.0
        Probability of replacing the acting policy's action with a uniformly random one.
    eval_every : int, optional
        Evaluate every this many transitions (and at the end). ``None`` disables evaluation.
    eval_episodes : int, default=10
    eval_env : str, gymnasium.Env or SB3 VecEnv, optional
        Defaults to ``env`` (a fresh copy when ``env`` is an id).
    holdout : int, default=2_000
        Teacher-played states, collected once on ``eval_env`` before training, for held-out fidelity at
        each evaluation. ``0`` disables it.
    select_best : bool, default=False
        Return the evaluated forest with the highest reward instead of the last. Needs ``eval_every``.
    logger : str, SummaryWriter, TorchRL TensorboardLogger or SB3 Logger, optional
        See the module docstring for the tags.
    progress : bool, default=True
        Show a tqdm progress bar.
    seed : int, optional
        Seeds episodes, β/ε draws, evaluation episodes and a new forest.
    callback : callable, optional
        ``callback(info: dict)`` after every batch (``info`` has ``"transitions"``, ``"batch"``,
        ``"forest"``, ``"metrics"``); returning ``False`` stops the run.
    n_actions : int, optional
        For teachers that carry no action space.

    Returns
    -------
    QBSPForest
        The trained forest (the best evaluated one with ``select_best=True``).

    Examples
    --------
    >>> from stable_baselines3 import DQN                                        # doctest: +SKIP
    >>> from qbsp_rl.distill import distill                                      # doctest: +SKIP
    >>> model = DQN.load("cartpole_dqn.zip")                                     # doctest: +SKIP
    >>> forest = distill(model, "CartPole-v1", n_transitions=10_000, mode="dagger",
    ...                  eval_every=5_000, logger="runs/distill")                # doctest: +SKIP
    """
    teacher = as_teacher(teacher, n_actions)
    n_transitions = _check_int("n_transitions", n_transitions, 1)
    batch_size = _check_int("batch_size", batch_size, 1)
    if mode not in _MODES:
        raise ValueError(f"The 'mode' parameter of distill must be one of {_MODES}. Got {mode!r} instead.")
    beta_of = _beta_schedule(beta, mode)
    epsilon = _check_prob("epsilon", epsilon)
    if eval_every is not None:
        eval_every = _check_int("eval_every", eval_every, 1)
    eval_episodes = _check_int("eval_episodes", eval_episodes, 1)
    holdout = _check_int("holdout", holdout, 0)
    if select_best and eval_every is None:
        raise ValueError("select_best=True needs eval_every (the forests are compared on evaluation reward).")
    if callback is not None and not callable(callback):
        raise TypeError(f"The 'callback' parameter of distill must be callable. Got {type(callback).__name__}.")

    ss = np.random.SeedSequence(seed)
    env_ss, act_ss, forest_ss, eval_ss, hold_ss = ss.spawn(5)
    rng = np.random.default_rng(act_ss)
    eval_seed = int(eval_ss.generate_state(1)[0] % (2**31 - 1))
    hold_seed = int(hold_ss.generate_state(1)[0] % (2**31 - 1))
    if forest is None:
        forest = _make_forest(teacher.n_actions, int(forest_ss.generate_state(1)[0] % (2**31 - 1)))
    elif int(getattr(forest, "n_actions", teacher.n_actions)) != teacher.n_actions:
        raise ValueError(f"The forest has {forest.n_actions} actions but the teacher has {teacher.n_actions}.")
    if eval_env is None:
        eval_env = env
    shares_env = eval_env is env and not isinstance(env, str)

    log = _Logger(logger)
    params = {
        "teacher": repr(teacher), "env": env if isinstance(env, str) else type(env).__name__,
        "mode": mode, "beta": (1.0 if beta is None else getattr(beta, "__name__", beta)) if mode == "dagger" else None,
        "epsilon": epsilon, "n_transitions": n_transitions, "batch_size": batch_size,
        "eval_every": eval_every, "eval_episodes": eval_episodes, "holdout": holdout,
        "select_best": select_best, "seed": seed,
    }
    get_params = getattr(forest, "get_params", None)
    if callable(get_params):
        params.update({f"forest.{k}": v for k, v in get_params().items()})
    log.text("hparams", hparams_text(params))

    hold = None
    from tqdm.auto import tqdm

    bar = tqdm(total=n_transitions, desc=f"distill ({mode})", unit="step", disable=not progress, leave=False)
    state = {"forest": forest, "fitted": False, "student": None, "batch": 0, "last_eval": 0,
             "best": (-np.inf, None), "collected": 0}

    def evaluate_now():
        view = _actor_view(state["forest"])
        mean, std = evaluate(view, eval_env, n_episodes=eval_episodes, seed=eval_seed)
        m = {"distill/reward": mean, "distill/reward_std": std}
        if hold is not None:
            f = fidelity(hold[1], view.predict(hold[0]))
            m.update({f"distill/holdout_{k}": v for k, v in f.items()})
        if select_best and mean > state["best"][0]:
            state["best"] = (mean, copy.deepcopy(state["forest"]))
        return m

    def fit(buf, runner) -> tuple[bool, bool]:
        """Learn the buffered batch; returns (stop, evaluated)."""
        f = state["forest"]
        X, Q = buf.states, buf.q_values
        metrics = {}
        if state["fitted"]:  # prequential: score the batch before learning it
            metrics.update({f"distill/{k}": v for k, v in fidelity(Q, f.predict(X)).items()})
        t0 = time.perf_counter()
        # QBSPForest.partial_fit is transactional: a Ctrl-C inside it leaves the previous forest intact.
        f.partial_fit(X, Q)
        fit_s = time.perf_counter() - t0
        buf.clear()
        state["fitted"] = True
        state["student"] = _actor_view(f)
        i = state["batch"]
        metrics.update(_leaf_metrics(f))
        metrics.update({
            "distill/fit_seconds": fit_s,
            "distill/beta": beta_of(i) if mode == "dagger" and i > 0 else 0.0,
        })
        if runner.finished:
            metrics["distill/episode_reward"] = float(np.mean(runner.finished))
            runner.finished.clear()
        state["batch"] = i + 1
        collected = state["collected"]
        due = eval_every is not None and (
            collected // eval_every > state["last_eval"] // eval_every or collected >= n_transitions)
        if due:
            metrics.update(evaluate_now())
            state["last_eval"] = collected
        log.scalars(metrics, collected)
        bar.set_postfix({k.split("/")[1]: round(v, 3) for k, v in metrics.items()
                         if k in ("distill/agreement", "distill/n_leaves", "distill/reward")})
        stop = callback is not None and callback(
            {"transitions": collected, "batch": state["batch"], "forest": f, "metrics": metrics}) is False
        return stop, due

    interrupted = False
    try:
        if eval_every is not None and holdout > 0:
            hold = collect_states(teacher, eval_env, holdout, seed=hold_seed)
        with _Runner(env, np.random.default_rng(env_ss)) as runner:
            buf = TransitionBuffer(batch_size + runner.n_envs - 1)
            pending: list[np.ndarray] = []  # states of the current batch; labelled together at fit time
            n_pending = 0
            obs = runner.reset()
            while state["collected"] < n_transitions:
                x = _flat(obs)
                take = min(len(x), n_transitions - state["collected"])
                pending.append(x[:take])
                n_pending += take
                state["collected"] += take
                bar.update(take)
                if n_pending >= batch_size or state["collected"] >= n_transitions:
                    X = np.concatenate(pending)
                    buf.add(X, teacher.q_values(X))
                    pending.clear()
                    n_pending = 0
                    stop, evaluated = fit(buf, runner)
                    if stop or state["collected"] >= n_transitions:
                        break
                    if evaluated and shares_env:
                        obs = runner.reset()  # evaluation borrowed the env: start a fresh episode
                        continue
                # ---- who acts at this step
                b = beta_of(state["batch"]) if state["fitted"] and mode == "dagger" else 0.0
                use_forest = rng.random(len(x)) < b if b > 0.0 else np.zeros(len(x), bool)
                actions = np.empty(len(x), dtype=np.int64)
                if use_forest.any():
                    actions[use_forest] = state["student"].act(x[use_forest])
                if not use_forest.all():
                    actions[~use_forest] = _greedy(teacher, x[~use_forest])
                obs = runner.step(_epsilon(actions, epsilon, teacher.n_actions, rng))
    except KeyboardInterrupt:
        interrupted = True
        if state["fitted"]:
            warnings.warn(
                f"distill interrupted after {state['collected']} transitions; returning the last forest whose "
                "fit completed.", RuntimeWarning, stacklevel=2,
            )
    finally:
        bar.close()
        log.close()
    forest, fitted, best = state["forest"], state["fitted"], state["best"]
    if not fitted:
        if interrupted:
            raise KeyboardInterrupt("distill was interrupted before the first batch was learned")
    if select_best and best[1] is not None:
        return best[1]
    return forest
