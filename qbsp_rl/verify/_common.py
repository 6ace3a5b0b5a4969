"""Shared pieces of :mod:`qbsp_rl.verify`: the result type, input checks, float64 replay and the
exact-rational view of a forest and a closed-loop problem."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from fractions import Fraction

import numpy as np

from ..model._reading import _as_flat
from ..model.flat import FlatForest

@dataclass(frozen=True)
class VerificationResult:
    """Outcome of a bounded verification.

    Attributes
    ----------
    verified : bool
        True iff the solver proved that no initial state in the box leads out of the safe set
        within the horizon.
    status : str
        ``"verified"``, ``"counterexample"`` or ``"unknown"`` (timeout or solver give-up; then
        ``verified`` is False and ``counterexample`` is None).
    counterexample : ndarray of shape (horizon + 1, d) or None
        The float64 closed-loop trajectory ``s_{t+1} = A @ s_t + B[:, forest.act(s_t)]`` from the
        solver's initial state; it violates the property at ``violation_step``.
    actions : ndarray of shape (horizon,) or None
        ``forest.act`` along the counterexample.
    violation_step : int or None
        First step ``t`` with ``safe_C @ s_t > safe_d``.
    seconds : float
        Wall time of the whole call (encoding, solving and replays).
    solver_seconds : float
        Time spent inside Z3's ``check``.
    horizon : int
    margin : float
        0 when the first solver model replayed in float64; otherwise the relative margin that
        was needed (see the module docstring).
    reason : str
        Z3's reason for ``unknown`` (or a note on a boundary counterexample), empty otherwise.
    method : str
        What decided it: ``"falsify"`` (a simulated or locally optimised rollout violated the
        property), ``"reach"`` (set propagation over a split initial box proved it, or found an
        exact violating vertex), ``"interval"`` (the exact interval over-approximation alone proved
        it), ``"smt"`` (Z3 decided the whole box) or ``"reach+smt"`` (set propagation decided most
        of the box and Z3 the sub-boxes it left open).
    stats : dict
        Counters of the run (sampled starts, sub-boxes, sub-boxes sent to Z3, per-phase seconds).
    evidence : object or None
        For a proof by set propagation (``method`` ``"reach"`` or ``"reach+smt"``), the split tree of
        the initial box that :func:`make_certificate` turns into checkable evidence; None otherwise.
    """

    verified: bool
    status: str
    counterexample: np.ndarray | None
    actions: np.ndarray | None
    violation_step: int | None
    seconds: float
    solver_seconds: float
    horizon: int
    margin: float = 0.0
    reason: str = ""
    method: str = "smt"
    stats: dict = field(default_factory=dict, compare=False)
    evidence: object = field(default=None, compare=False, repr=False)

    def __str__(self) -> str:
        if self.status == "verified":
            return f"verified: the property holds for {self.horizon} steps ({self.seconds:.2f} s)"
        if self.status == "counterexample":
            s0 = np.array2string(self.counterexample[0], precision=6, separator=", ")
            return (
                f"counterexample: from s0 = {s0} the property fails at step {self.violation_step} "
                f"of {self.horizon} ({self.seconds:.2f} s)"
            )
        return f"unknown: {self.reason} ({self.seconds:.2f} s)"


# ---------------------------------------------------------------------------------------- helpers
def _vec(name, v, n) -> np.ndarray:
    try:
        v = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"'{name}' must be an array of numbers. Got {type(v).__name__} instead.") from None
    if v.ndim == 0:
        v = np.full(n, float(v))
    if v.shape != (n,):
        raise ValueError(f"'{name}' must have shape ({n},). Got {v.shape} instead.")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"'{name}' must be finite. Got {v.tolist()} instead.")
    return v


def _mat(name, M, shape) -> np.ndarray:
    try:
        M = np.asarray(M, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"'{name}' must be an array of numbers. Got {type(M).__name__} instead.") from None
    if M.shape != shape:
        raise ValueError(f"'{name}' must have shape {shape}. Got {M.shape} instead.")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"'{name}' must be finite.")
    return M


def simulate_linear(forest, A, B, s0, horizon: int):
    """Closed-loop float64 rollout ``s_{t+1} = A @ s_t + B[:, forest.act(s_t)]``.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    A : (d, d) array
    B : (d, m) array
        Column ``a`` is the affine effect of action ``a``.
    s0 : (d,) array
    horizon : int

    Returns
    -------
    states : ndarray (horizon + 1, d)
    actions : ndarray (horizon,) int64

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl.model.flat import FlatForest
    >>> left = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 1], left=[-1], f1=[0], f2=[0],
    ...     w1=[0.0], w2=[0.0], b=[0.0], value=[[1.0, 0.0]], bias=[0.0, 0.0], n_samples=[1], sse=[0],
    ...     lo=[0.0], scale=[1.0], tree_kind=("shared",), tree_action=[-1])
    >>> states, actions = simulate_linear(left, [[1.0]], [[-1.0, 1.0]], [0.0], 3)
    >>> states[:, 0].tolist(), actions.tolist()
    ([0.0, -1.0, -2.0, -3.0], [0, 0, 0])
    """
    flat = _as_flat(forest)
    A = _mat("A", A, (flat.n_features, flat.n_features))
    B = _mat("B", B, (flat.n_features, flat.n_actions))
    s = _vec("s0", s0, flat.n_features)
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise ValueError(f"'horizon' must be an int >= 0. Got {horizon!r} instead.")
    states = np.empty((int(horizon) + 1, flat.n_features))
    actions = np.empty(int(horizon), dtype=np.int64)
    states[0] = s
    for t in range(int(horizon)):
        a = flat.act(states[t])
        actions[t] = a
        states[t + 1] = A @ states[t] + B[:, a]
    return states, actions


def _first_violation(states, C, d):
    bad = np.flatnonzero(np.any(states @ C.T > d, axis=1))
    return int(bad[0]) if bad.size else None


# ---------------------------------------------------------------------------------------- exact inputs
def _frac(v, name: str) -> Fraction:
    if isinstance(v, Fraction):
        return v
    if isinstance(v, (bool, np.bool_)):
        raise TypeError(f"'{name}' entries must be numbers. Got a bool instead.")
    if isinstance(v, (int, np.integer)):
        return Fraction(int(v))
    if isinstance(v, (float, np.floating)):
        if not math.isfinite(float(v)):
            raise ValueError(f"'{name}' must be finite. Got {float(v)!r}.")
        return Fraction(float(v))  # the exact rational a float64 denotes
    raise TypeError(f"'{name}' entries must be floats, ints or Fractions. Got {type(v).__name__} instead.")


def _exact(name: str, v, shape: tuple, *, broadcast: bool = False):
    """(object array of Fractions, float64 array) of the given shape."""
    try:
        arr = np.asarray(v, dtype=object)
    except (TypeError, ValueError):
        raise TypeError(f"'{name}' must be an array of numbers. Got {type(v).__name__} instead.") from None
    if broadcast and arr.ndim == 0:
        arr = np.full(shape, arr.item(), dtype=object)
    if arr.shape != shape:
        raise ValueError(f"'{name}' must have shape {shape}. Got {arr.shape} instead.")
    ex = np.empty(shape, dtype=object)
    for idx in np.ndindex(*shape):
        ex[idx] = _frac(arr[idx], name)
    fl = np.array([float(x) for x in ex.flat], dtype=np.float64).reshape(shape)
    return ex, fl


def _check_horizon(horizon) -> int:
    if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or horizon < 0:
        raise ValueError(f"'horizon' must be an int >= 0. Got {horizon!r} instead.")
    return int(horizon)


class _System:
    """The closed-loop problem with every constant as an exact rational (and its float64 twin)."""

    def __init__(self, flat: FlatForest, A, B, init_low, init_high, safe_C, safe_d, horizon):
        d, m = flat.n_features, flat.n_actions
        self.d, self.m = d, m
        self.A, self.Af = _exact("A", A, (d, d))
        self.B, self.Bf = _exact("B", B, (d, m))
        self.lo, self.lof = _exact("init_low", init_low, (d,), broadcast=True)
        self.hi, self.hif = _exact("init_high", init_high, (d,), broadcast=True)
        if any(a > b for a, b in zip(self.lo, self.hi)):
            raise ValueError(
                f"'init_low' must be <= 'init_high' elementwise. Got {self.lof.tolist()} and {self.hif.tolist()} instead."
            )
        C = np.asarray(safe_C, dtype=object)
        if C.ndim == 1:
            C = C[None, :]
        if C.ndim != 2 or C.shape[0] < 1:
            raise ValueError(f"'safe_C' must have shape (r, {d}) with r >= 1. Got {C.shape} instead.")
        self.C, self.Cf = _exact("safe_C", C, (C.shape[0], d))
        self.dd, self.ddf = _exact("safe_d", safe_d, (C.shape[0],), broadcast=True)
        self.horizon = _check_horizon(horizon)


def _exact_directions(flat: FlatForest) -> list:
    """The derived features' coefficients as exact rationals, one sparse ``{raw feature: coefficient}`` per
    derived feature (``flat.directions``; empty without derived features)."""
    return [{i: Fraction(float(v)) for i, v in enumerate(row) if v != 0.0} for row in flat.directions]


def _exact_cut(flat: FlatForest, k: int, dirs: list) -> dict:
    """Node k's cut expression ``w1 x[f1] + w2 x[f2]`` as exact ``{raw feature: coefficient}``.

    A derived feature ``x[d + j] = directions[j] . s`` is expanded exactly (``dirs`` from
    :func:`_exact_directions`), so the dict is the cut's dense raw form with no rounding. With raw features only
    it is ``{f1: w1, f2: w2}`` (summed when f1 == f2), in that order.
    """
    d = flat.n_features
    coef = {}
    for w, f in ((flat.w1[k], int(flat.f1[k])), (flat.w2[k], int(flat.f2[k]))):
        w = Fraction(float(w))
        if f < d:
            coef[f] = coef.get(f, Fraction(0)) + w
        else:
            for i, c in dirs[f - d].items():
                coef[i] = coef.get(i, Fraction(0)) + w * c
    return coef


class _ExactForest:
    """The forest with exact rational constants: the semantics Z3 decides, replayable in Python.

    Derived features are exact too: ``z_j = directions[j] . s`` in rational arithmetic, so a cut is the exact
    linear form :func:`_exact_cut` of the raw state (``coef[k]``).
    """

    def __init__(self, flat: FlatForest):
        F = Fraction
        self.flat = flat
        self.dirs = _exact_directions(flat)
        self.coef = {k: _exact_cut(flat, k, self.dirs) for k in np.flatnonzero(flat.left >= 0).tolist()}
        self.w1 = [F(float(v)) for v in flat.w1]
        self.w2 = [F(float(v)) for v in flat.w2]
        self.b = [F(float(v)) for v in flat.b]
        self.value = [[F(float(v)) for v in row] for row in flat.value]
        self.bias = [F(float(v)) for v in flat.bias]
        # Trees adding the same amount to every action (value trees) never change the argmax.
        self.policy_trees = []
        for t in range(flat.n_trees):
            sl = flat.tree_nodes(t)
            rows = flat.value[sl][flat.left[sl] < 0]
            if not np.all(rows == rows[:, :1]):
                self.policy_trees.append(t)

    def act(self, x) -> int:
        fl = self.flat
        if self.dirs:  # the derived features, exactly
            x = list(x) + [sum((c * x[i] for i, c in row.items()), Fraction(0)) for row in self.dirs]
        q = list(self.bias)
        for t in range(fl.n_trees):
            k = int(fl.tree_offset[t])
            while fl.left[k] >= 0:
                e = self.w1[k] * x[fl.f1[k]] + self.w2[k] * x[fl.f2[k]]
                k = int(fl.left[k]) + (0 if e < self.b[k] else 1)
            q = [qa + va for qa, va in zip(q, self.value[k])]
        return _argmax(q)

    def cut_range(self, k: int, lo, hi):
        """Exact min and max of node k's cut expression over the box [lo, hi] (of the raw state)."""
        mn = mx = Fraction(0)
        for f, w in self.coef[k].items():
            a, b = w * lo[f], w * hi[f]
            mn += min(a, b)
            mx += max(a, b)
        return mn, mx


def _argmax(q) -> int:
    best = 0
    for a in range(1, len(q)):
        if q[a] > q[best]:
            best = a
    return best


def _matvec(M, v):
    return [sum((M[i][j] * v[j] for j in range(len(v))), Fraction(0)) for i in range(len(M))]


def _matmul(M, N):
    n = len(N)
    return [[sum((M[i][k] * N[k][j] for k in range(n)), Fraction(0)) for j in range(len(N[0]))] for i in range(len(M))]



def _exact_rollout(ef: _ExactForest, sy: _System, s0):
    states, actions = [list(s0)], []
    for _ in range(sy.horizon):
        s = states[-1]
        a = ef.act(s)
        actions.append(a)
        states.append([sum((sy.A[i][j] * s[j] for j in range(sy.d)), Fraction(0)) + sy.B[i][a] for i in range(sy.d)])
    return states, actions


def _exact_violation(sy: _System, states):
    for t, s in enumerate(states):
        for row in range(sy.C.shape[0]):
            if sum((sy.C[row][j] * s[j] for j in range(sy.d)), Fraction(0)) > sy.dd[row]:
                return t
    return None

