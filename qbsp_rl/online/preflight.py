"""Pre-flight checks: everything that can be known to be wrong before the first transition is collected.

:func:`qbsp_rl.distill`, the SB3 :class:`~qbsp_rl.callbacks.QBSPDistillCallback` and the TorchRL
:class:`~qbsp_rl.wrappers.QBSPRecorder` call these before they collect anything, so a long run never starts
on a combination that cannot work, and the message says what was expected, what was found and the way out:

* **Q-value teachers only** (:func:`check_q_value_teacher`): a policy-gradient agent (PPO, A2C, SAC, ...) or
  its policy has no Q-value per action to distil;
* **environment kind** (:func:`check_env_kind`): :func:`~qbsp_rl.distill` steps gymnasium envs and SB3
  VecEnvs; a TorchRL ``EnvBase`` is rejected with the TorchRL way (the recorder);
* **spaces against the teacher** (:func:`check_spaces`): a ``Discrete`` action space (starting at 0) with as
  many actions as the teacher, a ``Box`` or ``Discrete`` observation space of the shape the teacher expects;
* **width** (:func:`check_width`): image-like observations and more than :data:`MAX_FEATURES` features are
  a hard error. A forest cuts on pairs of raw features and enumerates all ``d (d - 1) / 2`` of them for every
  new leaf: 84×84×4 pixels are ~4·10⁸ pairs, which no machine holds.

:func:`preflight` runs all of them for a ``(teacher, env)`` pair and returns the :class:`~qbsp_rl.EnvInfo`
the forest should carry (env id, names, the observation space's shape and bounds).

Examples
--------
>>> import gymnasium as gym
>>> from qbsp_rl.online.teachers import CallableTeacher
>>> teacher = CallableTeacher(lambda s: s[:, :2], n_actions=2, observation_space=gym.make("CartPole-v1").observation_space)
>>> preflight(teacher, "CartPole-v1").feature_names[:2]
('Cart Position', 'Cart Velocity')
>>> preflight(CallableTeacher(lambda s: s[:, :3], n_actions=3), "CartPole-v1")
Traceback (most recent call last):
...
qbsp_rl.online.preflight.PreflightError: distill: the teacher has 3 actions but the environment CartPole-v1 has 2 (Discrete(2)). Distill on the environment the teacher was trained on.
"""
from __future__ import annotations

import sys

import numpy as np

from .._validation import ParameterTypeError, ParameterValueError
from ..env_info import EnvInfo

__all__ = ["MAX_FEATURES", "PreflightError", "PreflightTypeError", "preflight", "check_q_value_teacher",
           "check_env_kind", "check_spaces", "check_width", "env_spaces", "env_id_of", "env_info_for",
           "fill_env_info", "highway_names"]

#: Widest flat observation accepted. Past 11 cut features the forest uses thinned rates (docs/algorithm.md §8), whose
#: cost does not follow the number of feature pairs: about 2 s per batch of 1,000 at 128 features and a window of
#: 10,000 (measured up to 128; ``docs/own-dqn.md``). Raise it deliberately for wider states.
MAX_FEATURES = 256

#: Policy-gradient algorithms of SB3 and sb3-contrib, named in the message for them.
_POLICY_GRADIENT = ("PPO", "A2C", "SAC", "TD3", "DDPG", "TRPO", "ARS", "RecurrentPPO", "MaskablePPO", "CrossQ", "TQC")


class PreflightError(ParameterValueError):
    """An environment, teacher or forest that cannot work together (right kinds, wrong sizes or shapes)."""


class PreflightTypeError(ParameterTypeError):
    """A teacher or environment of a kind qbsp-rl cannot distil from."""


# ------------------------------------------------------------------------------------------ teacher
def _is_sb3_object(obj) -> bool:
    mod = type(obj).__module__ or ""
    return mod.startswith(("stable_baselines3", "sb3_contrib"))


def check_q_value_teacher(obj, owner: str = "distill") -> None:
    """Reject SB3 / sb3-contrib models and policies that have no Q-values (policy-gradient agents).

    Examples
    --------
    >>> check_q_value_teacher(lambda s: s)   # anything that is not an SB3 object is left to as_teacher
    """
    policy = getattr(obj, "policy", obj)
    if not (_is_sb3_object(obj) or _is_sb3_object(policy)):
        return
    if hasattr(policy, "q_net") or hasattr(policy, "quantile_net"):
        return
    name = type(obj).__name__
    kind = ("a policy-gradient agent" if name in _POLICY_GRADIENT or hasattr(policy, "action_net")
            or hasattr(policy, "actor") else "a model without a Q-network")
    raise PreflightTypeError(
        f"{owner} needs a Q-value teacher (DQN, QR-DQN). Got {name}, {kind}: it gives actions (or action "
        "probabilities and a state value), not one Q-value per action, so there is nothing to regress. Train a "
        "stable_baselines3.DQN or an sb3_contrib.QRDQN on the same environment, or wrap your own Q-function in "
        "qbsp_rl.online.teachers.CallableTeacher(fn, n_actions=...)."
    )


def check_torchrl_q_module(module, action_value_key="action_value", owner: str = "TorchRLTeacher") -> None:
    """Reject a tensordict module that declares its outputs and writes no ``action_value`` (e.g. a
    ``ProbabilisticActor``)."""
    out_keys = getattr(module, "out_keys", None)
    if not out_keys:
        return
    keys = [k if isinstance(k, str) else tuple(k) for k in out_keys]
    want = action_value_key if isinstance(action_value_key, str) else tuple(action_value_key)
    if want not in keys:
        raise PreflightTypeError(
            f"{owner} needs a Q-value module that writes {want!r} (a QValueActor, or a module followed by "
            f"QValueModule). Got {type(module).__name__} writing {keys}: pass action_value_key= if the Q-values are "
            "under another key (a policy-gradient actor has no Q-values to distil)."
        )


# ---------------------------------------------------------------------------------------------- env
def _is_torchrl_env(env) -> bool:
    if "torchrl" not in sys.modules:
        return False
    try:
        from torchrl.envs import EnvBase
    except ImportError:  # pragma: no cover
        return False
    return isinstance(env, EnvBase)


def check_env_kind(env, owner: str = "distill") -> None:
    """:func:`~qbsp_rl.distill` steps gymnasium envs (or ids) and SB3 VecEnvs; a TorchRL env is rejected."""
    if _is_torchrl_env(env):
        raise PreflightTypeError(
            f"{owner} steps gymnasium environments and SB3 VecEnvs. Got the TorchRL environment "
            f"{type(env).__name__}. With TorchRL, distil through the recorder: "
            "TransformedEnv(env, QBSPRecorder(teacher=...)) with env.rollout or a Collector, or "
            "Collector(..., postproc=QBSPRecorder(...)) (docs/torchrl.md); or pass the gymnasium id to distill."
        )
    if isinstance(env, str):
        return
    if not (hasattr(env, "reset") and hasattr(env, "step") and hasattr(env, "observation_space")
            and hasattr(env, "action_space")):
        raise PreflightTypeError(
            f"{owner} expects a gymnasium env id, a gymnasium.Env or an SB3 VecEnv (with observation_space and "
            f"action_space). Got {type(env).__name__} instead."
        )


def _make(env_id: str, owner: str):
    import gymnasium as gym

    from ..env_info import ensure_registered

    try:
        return gym.make(ensure_registered(env_id))
    except gym.error.Error as exc:
        raise PreflightError(
            f"{owner}: {env_id!r} is not a registered gymnasium environment ({exc}). If it is your own, import the "
            "module that registers it first (qbsp-rl: --env-module MODULE), or pass the env object."
        ) from None


def env_spaces(env, owner: str = "distill") -> tuple:
    """``(observation_space, action_space)`` of a gymnasium id, env or SB3 VecEnv (an id is made and closed)."""
    check_env_kind(env, owner)
    if isinstance(env, str):
        made = _make(env, owner)
        try:
            return made.observation_space, made.action_space
        finally:
            made.close()
    return env.observation_space, env.action_space


def env_id_of(env) -> str | None:
    """The gymnasium id behind an id, an env or a VecEnv of identical envs (``None`` when unknown)."""
    if isinstance(env, str):
        return env
    spec = getattr(getattr(env, "unwrapped", None), "spec", None) or getattr(env, "spec", None)
    if getattr(spec, "id", None):
        return spec.id
    inner = getattr(env, "venv", None)  # VecEnvWrapper (VecNormalize, ...)
    if inner is not None:
        return env_id_of(inner)
    envs = getattr(env, "envs", None)  # DummyVecEnv
    if envs:
        return env_id_of(envs[0])
    return None


def _space_name(space) -> str:
    return type(space).__name__


def _n_features(space) -> int:
    if _space_name(space) == "Discrete":
        return 1
    shape = tuple(getattr(space, "shape", None) or ())
    return int(np.prod(shape)) if shape else 1


def check_width(observation_space, owner: str = "distill", *, max_features: int | None = None) -> None:
    """Hard error for image-like observations and for more than ``max_features`` (default
    :data:`MAX_FEATURES`) features, naming the ways out.

    Examples
    --------
    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> check_width(spaces.Box(0, 255, (84, 84, 4), np.uint8))
    Traceback (most recent call last):
    ...
    qbsp_rl.online.preflight.PreflightError: distill: the observations are image-like (shape (84, 84, 4), 28224 features, 398,282,976 feature pairs). A Q-BSP forest cuts on pairs of raw features, and every new leaf enumerates all pairs: that does not fit in memory. Distil from a small state instead: a feature extractor (a gymnasium.ObservationWrapper emitting the few quantities the rules should read, with the DQN trained on it), or a chosen subset of features (the same wrapper selecting them). See docs/own-dqn.md, "Wide observations".
    """
    limit = MAX_FEATURES if max_features is None else int(max_features)
    shape = tuple(getattr(observation_space, "shape", None) or ())
    d = _n_features(observation_space)
    pairs = d * (d - 1) // 2
    dtype = getattr(observation_space, "dtype", None)
    image_like = len(shape) >= 3 or (len(shape) == 2 and min(shape) > 1 and d > limit) or (
        dtype is not None and np.dtype(dtype) == np.uint8 and len(shape) >= 2)
    way_out = ("Distil from a small state instead: a feature extractor (a gymnasium.ObservationWrapper emitting the "
               "few quantities the rules should read, with the DQN trained on it), or a chosen subset of features "
               "(the same wrapper selecting them). See docs/own-dqn.md, \"Wide observations\".")
    if image_like:
        raise PreflightError(
            f"{owner}: the observations are image-like (shape {shape}, {d} features, {pairs:,} feature pairs). "
            "A Q-BSP forest cuts on pairs of raw features, and every new leaf enumerates all pairs: that does not "
            f"fit in memory. {way_out}")
    if d > limit:
        raise PreflightError(
            f"{owner}: the observations have {d} features ({pairs:,} feature pairs); at most {limit} are accepted "
            f"(qbsp_rl.online.preflight.MAX_FEATURES). The learner's cost and memory were measured up to 128 features "
            f"(thinned rates, docs/algorithm.md §8.6), and rules over this many features are hard to read. {way_out} "
            "Raise qbsp_rl.online.preflight.MAX_FEATURES only if you accept that.")


def check_spaces(teacher, observation_space, action_space, owner: str = "distill", *, env_name: str = "") -> None:
    """The environment's spaces against the teacher: Discrete actions (from 0) and as many as the teacher has,
    a Box / Discrete observation of the shape the teacher expects, and not too wide (:func:`check_width`)."""
    where = f"the environment {env_name}" if env_name else "the environment"
    a_kind = _space_name(action_space)
    if a_kind == "Box":
        raise PreflightTypeError(
            f"{owner}: {where} has a continuous action space {action_space}. A Q-BSP forest picks one of a few "
            "discrete actions (the argmax over its trees), and a Q-value teacher (DQN, QR-DQN) needs a Discrete "
            "action space: discretise the actions (a gymnasium.ActionWrapper mapping Discrete(n) to your "
            "continuous actions) and train the DQN on that environment.")
    if a_kind != "Discrete":
        raise PreflightTypeError(
            f"{owner}: {where} has the action space {action_space}; a forest needs a single Discrete action space.")
    if int(getattr(action_space, "start", 0)) != 0:
        raise PreflightError(
            f"{owner}: {where} has the action space {action_space}, which starts at {int(action_space.start)}; "
            "forests and SB3 act with 0..n-1. Use Discrete(n) (start=0) and shift the action in the env.")
    n_env = int(action_space.n)
    if int(teacher.n_actions) != n_env:
        raise PreflightError(
            f"{owner}: the teacher has {teacher.n_actions} actions but {where} has {n_env} ({action_space}). "
            "Distill on the environment the teacher was trained on.")
    o_kind = _space_name(observation_space)
    if o_kind not in ("Box", "Discrete"):
        raise PreflightTypeError(
            f"{owner}: {where} has the observation space {o_kind}; a forest reads one flat vector (Box or "
            "Discrete). Flatten it (gymnasium.wrappers.FlattenObservation) and train the teacher on the flat "
            "observation.")
    check_width(observation_space, owner)
    t_space = getattr(teacher, "observation_space", None)
    env_shape = tuple(getattr(observation_space, "shape", None) or ())
    if t_space is not None and getattr(t_space, "shape", None) is not None:
        t_shape = tuple(t_space.shape)
        if t_shape != env_shape or _space_name(t_space) != o_kind:
            raise PreflightError(
                f"{owner}: the teacher expects observations {t_space} (shape {t_shape}) but {where} gives "
                f"{observation_space} (shape {env_shape}). Distill on the environment the teacher was trained on.")
    t_width = getattr(teacher, "n_features", None)
    if t_width is not None and int(t_width) != _n_features(observation_space):
        raise PreflightError(
            f"{owner}: the teacher expects {t_width} features but {where} gives {_n_features(observation_space)} "
            f"({observation_space}).")


def check_teacher_width(teacher, owner: str = "distill") -> None:
    """The width check on the teacher's own observation space, when the environment's is not known yet."""
    space = getattr(teacher, "observation_space", None)
    if space is not None and getattr(space, "shape", None) is not None:
        check_width(space, owner)


# ------------------------------------------------------------------------------------- highway-env
_HIGHWAY_WAY_OUT = (
    "A forest reads one flat vector of named features and picks one of a few discrete actions: configure the "
    "environment with the Kinematics observation and discrete meta-actions, e.g. gym.make(id, config={"
    "\"observation\": {\"type\": \"Kinematics\"}, \"action\": {\"type\": \"DiscreteMetaAction\"}}), and train "
    "the DQN on that environment (docs/highway.md).")


def _highway_unwrapped(env):
    """The highway-env ``AbstractEnv`` behind a gymnasium env or an SB3 VecEnv of them, else ``None``."""
    inner = getattr(env, "venv", None)  # VecEnvWrapper (VecNormalize, ...)
    if inner is not None:
        return _highway_unwrapped(inner)
    envs = getattr(env, "envs", None)  # DummyVecEnv
    if envs:
        return _highway_unwrapped(envs[0])
    base = getattr(env, "unwrapped", None)
    if base is None or not (type(base).__module__ or "").startswith("highway_env"):
        return None
    return base


def highway_names(env, owner: str = "distill"):
    """``(feature_names, action_names)`` of a highway-env environment, or ``None`` for any other env.

    The names come from the environment's own configuration: a ``Kinematics`` observation of ``V`` vehicles
    and features ``F`` is named ``vehicle i f`` (vehicle 0 is the ego vehicle), row by row, which is both the
    order of the raw ``(V, F)`` observation read row-major and the order of ``FlattenObservation``; the actions
    are the ``DiscreteMetaAction`` labels in index order (``LANE_LEFT``, ``IDLE``, ...). Any other observation
    type (``OccupancyGrid``, ``GrayscaleObservation``, ``TimeToCollision``, ``Lidar``, ...) and any other
    action type (``ContinuousAction``, ...) is refused here, before anything is collected.

    Examples
    --------
    >>> highway_names("CartPole-v1") is None
    True
    """
    from ..env_info import kinematics_feature_names

    base = _highway_unwrapped(env)
    if base is None:
        return None
    obs_type, act_type = getattr(base, "observation_type", None), getattr(base, "action_type", None)
    cfg = getattr(base, "config", {}) or {}
    obs_name = cfg.get("observation", {}).get("type", type(obs_type).__name__)
    act_name = cfg.get("action", {}).get("type", type(act_type).__name__)
    if not hasattr(obs_type, "features") or not hasattr(obs_type, "vehicles_count") or obs_name != "Kinematics":
        raise PreflightTypeError(
            f"{owner}: the highway-env environment {getattr(base.spec, 'id', type(base).__name__)} observes "
            f"{obs_name!r} ({base.observation_space}); qbsp-rl distils the Kinematics observation (one row of "
            f"named features per vehicle). {_HIGHWAY_WAY_OUT}")
    actions = getattr(act_type, "actions", None)
    if act_name != "DiscreteMetaAction" or not isinstance(actions, dict):
        raise PreflightTypeError(
            f"{owner}: the highway-env environment {getattr(base.spec, 'id', type(base).__name__)} acts with "
            f"{act_name!r} ({base.action_space}); a Q-value teacher and a forest need discrete meta-actions "
            f"(DiscreteMetaAction: LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER). {_HIGHWAY_WAY_OUT}")
    features = tuple(str(f) for f in obs_type.features)
    return kinematics_feature_names(int(obs_type.vehicles_count), features), tuple(actions[i] for i in sorted(actions))


# ----------------------------------------------------------------------------------------- env info
def env_info_for(env_id, observation_space, action_space=None, *, feature_names=None,
                 action_names=None) -> EnvInfo:
    """The :class:`~qbsp_rl.EnvInfo` for an env: its id, the known names of the zoo envs (or the
    ``feature_names`` / ``action_names`` read from the env itself), the Box bounds."""
    from ..env_info import KNOWN_ACTION_NAMES, KNOWN_FEATURE_NAMES

    d = _n_features(observation_space) if observation_space is not None else None
    fnames = feature_names or (KNOWN_FEATURE_NAMES.get(env_id) if env_id else None)
    anames = action_names or (KNOWN_ACTION_NAMES.get(env_id) if env_id else None)
    if fnames is not None and d is not None and len(fnames) != d:
        fnames = None
    n = getattr(action_space, "n", None)
    if anames is not None and n is not None and len(anames) != int(n):
        anames = None
    space = observation_space if _space_name(observation_space) == "Box" else None
    if space is None:
        return EnvInfo(env_id=env_id, feature_names=fnames, action_names=anames,
                       observation_shape=None if d is None else (d,) if d > 1 else ())
    return EnvInfo.from_space(space, action_space, env_id=env_id, feature_names=fnames, action_names=anames)


def fill_env_info(forest, info: EnvInfo | None) -> None:
    """Give ``forest`` the environment information ``info`` where it has none; what the user set is kept."""
    if info is None or forest is None or not hasattr(type(forest), "env_info"):
        return
    current = forest.env_info
    merged = {k: (v if v is not None else getattr(info, k)) for k, v in current.to_dict().items()}
    try:
        forest.env_info = EnvInfo.from_dict(merged)
    except ValueError:
        # a forest the user labelled for another env: their information wins, ours is not forced on it
        pass


# ------------------------------------------------------------------------------------------ TorchRL
def _check_row_shape(row_shape: tuple, owner: str, key) -> None:
    d = int(np.prod(row_shape)) if row_shape else 1
    if len(row_shape) > 1:
        from gymnasium import spaces

        check_width(spaces.Box(-np.inf, np.inf, row_shape), owner)  # image-like or too wide: the same message
        raise PreflightError(
            f"{owner}: {key!r} has per-row shape {row_shape}; a forest reads one flat vector per state. Flatten it "
            "on the env (torchrl.envs.FlattenObservation) and give the teacher the flat observation.")
    if d > MAX_FEATURES:
        from gymnasium import spaces

        check_width(spaces.Box(-np.inf, np.inf, (d,)), owner)


def check_recorder_spec(recorder, observation_spec, owner: str = "QBSPRecorder") -> None:
    """What a :class:`~qbsp_rl.wrappers.QBSPRecorder` attached to an env can check before the first step: the
    observation's per-row shape and width, and the env's discrete action spec against the recorder's actions."""
    key = recorder.observation_key
    if key not in observation_spec.keys(True, True):
        raise PreflightError(f"{owner}: the environment has no {key!r} observation. Found "
                             f"{list(observation_spec.keys(True, True))}; pass observation_key=.")
    leaf = observation_spec[key]
    _check_row_shape(tuple(leaf.shape[len(observation_spec.shape):]), owner, key)
    try:
        container = recorder.container  # the TransformedEnv (or ReplayBuffer) the recorder is attached to
    except Exception:  # noqa: BLE001 - TorchRL raises various errors for a detached transform
        container = None
    action_spec = getattr(container, "full_action_spec", None) if container is not None else None
    if action_spec is None or recorder.n_actions is None:
        return
    from torchrl.data import Categorical, OneHot

    keys = list(action_spec.keys(True, True))
    leaf = action_spec[keys[0]] if len(keys) == 1 else None
    # exact types: MultiOneHot subclasses OneHot, MultiCategorical and Binary subclass Categorical
    n = int(leaf.space.n) if type(leaf) in (OneHot, Categorical) else None
    if n is None:
        raise PreflightTypeError(
            f"{owner}: the environment's action spec is {type(action_spec[keys[0]]).__name__ if keys else action_spec}"
            "; a forest picks one of a few discrete actions (a OneHot or Categorical action spec). Discretise the "
            "actions and train the Q-value teacher on that environment.")
    if n != recorder.n_actions:
        raise PreflightError(f"{owner}: the recorder has {recorder.n_actions} actions (teacher or forest) but the "
                             f"environment's action spec has {n}.")


def check_recorder_rows(recorder, td, obs, owner: str = "QBSPRecorder") -> None:
    """The per-row shape and width of a batch the recorder is about to record (nothing recorded before it)."""
    _check_row_shape(tuple(obs.shape[td.batch_dims:]), owner, recorder.observation_key)


# ---------------------------------------------------------------------------------------------- all
def preflight(teacher, env, owner: str = "distill", *, eval_env=None) -> EnvInfo:
    """Run every check for ``teacher`` (a :class:`~qbsp_rl.online.teachers.Teacher`) on ``env`` (and ``eval_env``)
    and return the env's :class:`~qbsp_rl.EnvInfo`.

    ``env`` is a gymnasium id, a gymnasium env or an SB3 VecEnv. Raises :class:`PreflightTypeError` or
    :class:`PreflightError` with the expected and the found, and the way out.
    """
    if eval_env is not None and eval_env is not env:
        preflight(teacher, eval_env, f"{owner} (eval_env)")
    check_env_kind(env, owner)
    made = _make(env, owner) if isinstance(env, str) else env
    try:
        names = highway_names(made, owner)  # refuses non-Kinematics / continuous highway configurations
        obs_space, act_space = made.observation_space, made.action_space
    finally:
        if made is not env:
            made.close()
    env_id = env_id_of(env)
    _check_flattened(teacher, obs_space, owner, env_id or type(env).__name__)
    check_spaces(teacher, obs_space, act_space, owner, env_name=env_id or type(env).__name__)
    fnames, anames = names if names is not None else (None, None)
    return env_info_for(env_id, obs_space, act_space, feature_names=fnames, action_names=anames)


def _check_flattened(teacher, observation_space, owner, env_name) -> None:
    """A teacher trained behind FlattenObservation, given the unflattened env (or the reverse): the same numbers
    in another shape, so the message names the wrapper rather than "another environment"."""
    t_space = getattr(teacher, "observation_space", None)
    t_shape = tuple(getattr(t_space, "shape", None) or ())
    e_shape = tuple(getattr(observation_space, "shape", None) or ())
    if not t_shape or not e_shape or t_shape == e_shape or int(np.prod(t_shape)) != int(np.prod(e_shape)):
        return
    if len(t_shape) == 1:
        raise PreflightError(
            f"{owner}: the teacher was trained on flat observations {t_shape} but the environment {env_name} gives "
            f"them as {e_shape}, the same {int(np.prod(e_shape))} numbers unflattened. Pass the env as the teacher "
            f"saw it: gymnasium.wrappers.FlattenObservation(gymnasium.make({env_name!r})).")
    raise PreflightError(
        f"{owner}: the teacher was trained on observations of shape {t_shape} but the environment {env_name} gives "
        f"them flattened to {e_shape}. Pass the env without gymnasium.wrappers.FlattenObservation.")
