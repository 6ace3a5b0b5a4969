"""highway-env's natural properties for :mod:`qbsp_rl.verify.properties`, and how often a property's states occur
when a forest drives (split from that module to keep each under ~600 lines; import the names from there)."""
from __future__ import annotations

import numpy as np

from ..model._reading import _as_flat
from ._property_types import ActionProperty, Region

__all__ = ["highway_properties", "property_in_simulation"]


# ------------------------------------------------------------------------------------- highway-env
def highway_properties(*, n_vehicles: int = 5, ahead_m: float = 15.0, alongside_m: float = 10.0,
                       x_range_m: float = 200.0, y_range_m: float = 12.0):
    """The natural safety properties of highway-env's default Kinematics observation, and its domain.

    The observation (highway-env's defaults: ``normalize=True``, ``clip=True``, ``absolute=False``) holds per
    vehicle ``presence, x, y, vx, vy``; vehicle 0 is the ego vehicle, the others are relative to it and scaled
    to [-1, 1] by the feature ranges (x over ±200 m, i.e. ``5 * MAX_SPEED``; y over ±12 m on three lanes of
    4 m; vx, vy over ±80 m/s). Every property is a union over vehicles 1 .. n-1 of a region where that
    vehicle is present:

    * ``close ahead, closing => never FASTER``: 0 <= x <= ``ahead_m``, -2 m <= y <= 2 m (the ego lane), vx < 0;
    * ``alongside left => never LANE_LEFT``: -``alongside_m`` <= x <= ``alongside_m``, y in [-6, -2] m (the lane to
      the left);
    * ``alongside right => never LANE_RIGHT``: -``alongside_m`` <= x <= ``alongside_m``, y in [2, 6] m.

    Parameters
    ----------
    n_vehicles : int, default 5
    ahead_m, alongside_m : float
        Distances in metres.
    x_range_m, y_range_m : float
        The observation's normalisation ranges (half-widths) of x and y, highway-env's defaults for
        ``highway-fast-v0``. No speed range is needed: "closing" is vx < 0, the same in any scaling.

    Returns
    -------
    properties : list of ActionProperty
    domain : ndarray (5 * n_vehicles, 2)
        Every feature in [-1, 1] (the clipped normalised range), presences in [0, 1]; each region also
        restricts every presence to {0, 1} and the ego's to 1.

    Examples
    --------
    >>> props, domain = highway_properties()
    >>> [p.name for p in props]
    ['close ahead, closing => never FASTER', 'alongside left => never LANE_LEFT', 'alongside right => never LANE_RIGHT']
    >>> domain.shape
    (25, 2)
    """
    from ..env_info import kinematics_feature_names

    names = kinematics_feature_names(n_vehicles)
    domain = np.tile([-1.0, 1.0], (len(names), 1))
    presences = {f"vehicle {i} presence": (0.0, 1.0) for i in range(1, n_vehicles)}

    def region(i, **bounds):
        one = dict(presences)
        one["vehicle 0 presence"] = (1.0,)
        one[f"vehicle {i} presence"] = (1.0,)
        return Region(bounds={f"vehicle {i} {k}": v for k, v in bounds.items() if k != "linear"},
                      linear=[({f"vehicle {i} {f}": c for f, c in coef.items()}, op, bd)
                              for coef, op, bd in bounds.get("linear", ())],
                      one_of=one)

    x, y = 1.0 / x_range_m, 1.0 / y_range_m
    others = range(1, n_vehicles)
    props = [
        ActionProperty(
            "close ahead, closing => never FASTER",
            [region(i, x=(0.0, ahead_m * x), y=(-2.0 * y, 2.0 * y), linear=[({"vx": 1.0}, "<", 0.0)])
             for i in others],
            ["FASTER"],
            f"a vehicle in the ego lane (within 2 m laterally) at most {ahead_m:g} m ahead and slower than the ego "
            "vehicle: accelerating closes the gap faster"),
        ActionProperty(
            "alongside left => never LANE_LEFT",
            [region(i, x=(-alongside_m * x, alongside_m * x), y=(-6.0 * y, -2.0 * y)) for i in others],
            ["LANE_LEFT"],
            f"a vehicle in the lane to the left within {alongside_m:g} m longitudinally: moving left hits it"),
        ActionProperty(
            "alongside right => never LANE_RIGHT",
            [region(i, x=(-alongside_m * x, alongside_m * x), y=(2.0 * y, 6.0 * y)) for i in others],
            ["LANE_RIGHT"],
            f"a vehicle in the lane to the right within {alongside_m:g} m longitudinally: moving right hits it"),
    ]
    return props, domain


def property_in_simulation(forest, env, prop: ActionProperty, *, n_episodes: int = 20, seed: int = 0,
                           counterexample=None, feature_names=None, action_names=None, crash_window: int = 3):
    """How often a property's region is visited when the forest drives, how often the forest then plays a
    forbidden action, and how often such episodes end in a crash (highway-env's ``info["crashed"]``).

    Episode ``k`` is reset with ``seed + k`` and driven greedily by ``forest.act`` on the flattened observation.
    With a ``counterexample`` (a state, e.g. from :func:`check_property`), the visited state nearest to it is
    found (Euclidean distance over all features) and **replayed**: its episode is re-run from its seed to that step (the observation must come back
    bit for bit, since highway-env and the forest are deterministic), then the counterexample's forbidden
    action is forced there and the forest drives on; the result says whether that ends in a crash.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    env : str or callable
        A gymnasium id or a zero-argument factory of a fresh env.
    prop : ActionProperty
    n_episodes, seed : int
    counterexample : array (d,), optional
    feature_names, action_names : sequence of str, optional
        Default: the forest's ``env_info`` names.
    crash_window : int, default 3
        A crash counts as following a forbidden action when it ends the episode at most this many steps later.

    Returns
    -------
    dict
        ``states`` (visited), ``in_region``, ``forbidden`` (in the region and a forbidden action played),
        ``episodes``, ``episodes_in_region``, ``episodes_forbidden``, ``crashed_episodes``,
        ``forbidden_then_crash`` (episodes crashing within ``crash_window`` steps of a forbidden action), and
        with a counterexample ``nearest`` (the replay: episode, step, distance, state, forest action, whether
        the replay reproduced the state, and the forced action's outcome). The nearest state is taken among
        the visited states of the region when there are any (``in_region`` says which), else among all.
    """
    import gymnasium as gym

    from ..env_info import ensure_registered

    flat = _as_flat(forest)
    info = getattr(forest, "env_info", None)
    names = list(feature_names or getattr(info, "feature_names", None) or range(flat.n_features))
    anames = action_names if action_names is not None else getattr(info, "action_names", None)
    forbidden = prop.action_indices(anames, flat.n_actions)

    def make():
        return gym.make(ensure_registered(env)) if isinstance(env, str) else env()

    e = make()
    S, A, E, T, crashed = [], [], [], [], []
    try:
        for k in range(int(n_episodes)):
            obs, _ = e.reset(seed=int(seed) + k)
            done, t, inf = False, 0, {}
            while not done:
                x = np.asarray(obs, dtype=np.float64).reshape(-1)
                a = int(flat.act(x))
                S.append(x), A.append(a), E.append(k), T.append(t)
                obs, _, term, trunc, inf = e.step(a)
                done, t = term or trunc, t + 1
            crashed.append(bool(inf.get("crashed", False)))
    finally:
        e.close()
    S, A, E, T = np.array(S), np.array(A), np.array(E), np.array(T)
    lengths = np.bincount(E, minlength=int(n_episodes))
    inside = prop.contains(S, names)
    bad = inside & np.isin(A, forbidden)
    then_crash = {int(E[i]) for i in np.flatnonzero(bad)
                  if crashed[E[i]] and lengths[E[i]] - T[i] <= int(crash_window)}
    out = {
        "states": int(len(S)), "in_region": int(inside.sum()), "forbidden": int(bad.sum()),
        "episodes": int(n_episodes), "episodes_in_region": int(len(set(E[inside].tolist()))),
        "episodes_forbidden": int(len(set(E[bad].tolist()))), "crashed_episodes": int(sum(crashed)),
        "forbidden_then_crash": len(then_crash),
    }
    if counterexample is not None:
        cx = np.asarray(counterexample, dtype=np.float64).reshape(-1)
        # the nearest visited state of the region if the forest drove through it, else the nearest of all
        pool = np.flatnonzero(inside) if inside.any() else np.arange(len(S))
        i = int(pool[np.argmin(np.linalg.norm(S[pool] - cx, axis=1))])
        forced = int(flat.act(cx))
        out["nearest"] = _replay(make, flat, int(seed) + int(E[i]), int(T[i]), S[i], forced)
        out["nearest"].update(episode=int(E[i]), step=int(T[i]), distance=float(np.linalg.norm(S[i] - cx)),
                              state=S[i].tolist(), forest_action=int(A[i]), in_region=bool(inside[i]),
                              episode_crashed=bool(crashed[E[i]]))
    return out


def _replay(make, flat, episode_seed, step, state, forced):
    e = make()
    try:
        obs, _ = e.reset(seed=episode_seed)
        for _ in range(step):
            obs, *_ = e.step(int(flat.act(np.asarray(obs, dtype=np.float64).reshape(-1))))
        same = bool(np.array_equal(np.asarray(obs, dtype=np.float64).reshape(-1), state))
        a, t, inf, done = forced, 0, {}, False
        while not done:
            obs, _, term, trunc, inf = e.step(a)
            done, t = term or trunc, t + 1
            a = int(flat.act(np.asarray(obs, dtype=np.float64).reshape(-1)))
    finally:
        e.close()
    return {"replay_matches": same, "forced_action": forced, "forced_crashed": bool(inf.get("crashed", False)),
            "forced_steps_to_end": t}
