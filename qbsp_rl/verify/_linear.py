"""The public entry points: :func:`verify_linear` (falsify, propagate, then Z3 on what is left),
:func:`verify_horizons` (the same, incrementally over growing horizons) and the CartPole model."""
from __future__ import annotations

import math
import time
from fractions import Fraction

import numpy as np

from ..model._reading import _as_flat
from ._common import VerificationResult, _ExactForest, _System
from ._reach import ProofTree, Problem, Reach, falsify
from ._smt import smt_decide

_STRATEGIES = ("auto", "smt", "reach", "falsify")
# Above this many open sub-boxes, Z3 gets the whole initial box instead.
_MAX_SMT_BOXES = 32


def _check_timeout(timeout):
    if timeout is not None:
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not timeout > 0:
            raise ValueError(f"'timeout' must be None or a number of seconds > 0. Got {timeout!r} instead.")


def _check_strategy(strategy):
    if strategy not in _STRATEGIES:
        raise ValueError(f"'strategy' must be one of {', '.join(map(repr, _STRATEGIES))}. Got {strategy!r} instead.")


def _sub_system(sy: _System, lo, hi, horizon) -> _System:
    """The same problem on a sub-box (clipped to the exact initial box)."""
    sub = object.__new__(_System)
    sub.__dict__.update(sy.__dict__)
    sub.lo = np.array([max(Fraction(float(a)), b) for a, b in zip(lo, sy.lo)], dtype=object)
    sub.hi = np.array([min(Fraction(float(a)), b) for a, b in zip(hi, sy.hi)], dtype=object)
    sub.lof = sub.lo.astype(np.float64)
    sub.hif = sub.hi.astype(np.float64)
    sub.horizon = int(horizon)
    return sub


class _Session:
    """One problem, with the falsifier, the reach prover and Z3 sharing their work across horizons."""

    def __init__(self, flat, sy: _System, *, seed=0, n_samples=20000, max_nodes=200_000):
        self.flat, self.sy = flat, sy
        self.ef = _ExactForest(flat)
        self.pb = Problem(flat, sy)
        self.seed, self.n_samples = seed, n_samples
        self.reach = Reach(self.pb, max_nodes=max_nodes)
        self.smt_boxes = []  # sub-boxes whose proof is Z3's, re-checked at every longer horizon
        self.stats = {}

    def falsify(self, horizon, deadline=None):
        self.pb.T = horizon
        t0 = time.perf_counter()
        hit, st = falsify(self.pb, self.ef, n_samples=self.n_samples, seed=self.seed, deadline=deadline)
        self.stats.update(st)
        self.stats["falsify_seconds"] = self.stats.get("falsify_seconds", 0.0) + time.perf_counter() - t0
        return hit

    def prove(self, horizon, deadline=None, use_smt=True):
        """(status, hit, method, solver_seconds, reason)."""
        t0 = time.perf_counter()
        status, hit = self.reach.advance(horizon, self.ef, deadline)
        self.stats["reach_seconds"] = self.stats.get("reach_seconds", 0.0) + time.perf_counter() - t0
        self.stats["nodes"] = self.reach.n_nodes
        self.stats["open_cells"] = len(self.reach.open)
        if status == "counterexample" or (status == "verified" and not self.smt_boxes):
            return status, hit, "reach", 0.0, ""
        if status == "timeout":
            return "unknown", None, "reach", 0.0, "timeout"
        if not use_smt:
            return "unknown", None, "reach", 0.0, f"set propagation stopped ({status}; {len(self.reach.open)} open cells)"
        # Z3 on the bounding box of each open node (a sub-box of the initial box: proving it proves the
        # node, and a counterexample in it is a real one), or on the whole box if there are too many.
        # Boxes Z3 closed at a shorter horizon are checked again: set propagation does not extend them.
        new = [(nd.V.min(axis=0), nd.V.max(axis=0)) for nd in self.reach.open] if status == "open" else []
        whole = status == "budget" or len(new) + len(self.smt_boxes) > _MAX_SMT_BOXES
        if whole:
            boxes = [(self.pb.lo_out, self.pb.hi_out)]
        else:
            boxes = self.smt_boxes + new
        self.stats["smt_boxes"] = len(boxes)
        solver_s = 0.0
        for lo, hi in boxes:
            left = None if deadline is None else deadline - time.perf_counter()
            if left is not None and left <= 0:
                return "unknown", None, "reach+smt", solver_s, "timeout"
            r = smt_decide(self.ef, _sub_system(self.sy, lo, hi, horizon), timeout=left)
            solver_s += r["solver_seconds"]
            if r["status"] == "counterexample":
                return "counterexample", (r["states"], r["actions"], r["step"], r["margin"], r["reason"]), \
                    "reach+smt", solver_s, r["reason"]
            if r["status"] == "unknown":
                return "unknown", None, "reach+smt", solver_s, r["reason"]
        if whole:  # the proof is Z3's on the whole box: the split tree is no evidence for it
            self.reach.whole_smt = True
        else:
            for nd, box in zip(self.reach.open if status == "open" else [], new):
                self.reach.segments[nd.seg].smt_box = box
        self.reach.open = []
        self.smt_boxes = boxes
        return "verified", None, ("reach+smt" if boxes else "reach"), solver_s, ""


def verify_linear(forest, A, B, *, init_low, init_high, safe_C, safe_d, horizon: int, timeout=None,
                  strategy: str = "auto", n_samples: int = 20000, seed=0) -> VerificationResult:
    """Prove or refute that the closed loop stays safe for ``horizon`` steps from every initial state.

    The closed loop is ``s_{t+1} = A s_t + B[:, a_t]`` with ``a_t = forest.act(s_t)`` (argmax of the
    summed leaf rows plus bias, ties to the lowest action). The property is
    ``safe_C @ s_t <= safe_d`` for every ``t = 0..horizon`` and every ``s_0`` with
    ``init_low <= s_0 <= init_high``.

    ``strategy="auto"`` (the default) runs three procedures in turn, each stopping the call when it
    decides: (1) **falsification**, ``n_samples`` simulated starts plus the box corners and a local
    search on the violation margin; (2) **set propagation** over a split initial box (exact on the
    forest's cells, over-approximate where a set straddles a decision boundary); (3) **Z3** on the
    sub-boxes propagation left open. ``"smt"`` is Z3 alone on the whole box (with the exact
    interval pruning), ``"reach"`` stops after (2) and ``"falsify"`` after (1). Every counterexample
    is replayed in float64 through ``forest.act`` (the returned trajectory) and in exact rationals.
    A proof holds for the exact rational system and its float64 simulation alike (see
    ``docs/verification.md``, Sec. 3.4).

    Every constant is used as the exact rational it denotes: floats exactly, and
    :class:`fractions.Fraction` entries as given (pass Fractions for dynamics known in closed
    form, as :func:`cartpole_linearization` ``(exact=True)`` does: short rationals keep the
    solver fast).

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    A : (d, d) array of floats, ints or Fractions
    B : (d, m) array
        Column ``a`` is the (affine) effect of discrete action ``a``.
    init_low, init_high : (d,) arrays or scalars
    safe_C : (r, d) array
    safe_d : (r,) array
    horizon : int
    timeout : float, optional
        With ``strategy="smt"``, seconds per solver call (as before); otherwise the wall-clock
        budget of the whole call. On expiry the status is ``"unknown"``.
    strategy : {"auto", "smt", "reach", "falsify"}
    n_samples : int, default 20000
        Random starts the falsifier simulates (besides the box corners and its local search);
        0 skips falsification.
    seed : int, default 0
        Seed of the falsifier's samples and local search.

    Returns
    -------
    VerificationResult
        ``method`` says which procedure decided; ``stats`` counts the work.

    Examples
    --------
    A one-dimensional plant ``s' = s + 0.1 u`` and a bang-bang forest that pushes towards 0:

    >>> from qbsp_rl.model.flat import FlatForest
    >>> bang = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [0, 1.0], [1.0, 0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
    ...     lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1])
    >>> res = verify_linear(bang, [[1.0]], [[-0.1, 0.1]], init_low=[-0.5], init_high=[0.5],
    ...                     safe_C=[[1.0], [-1.0]], safe_d=[0.6, 0.6], horizon=10)
    >>> res.verified, res.status, res.method
    (True, 'verified', 'reach')
    >>> res = verify_linear(bang, [[1.0]], [[-0.1, 0.1]], init_low=[-0.5], init_high=[0.5],
    ...                     safe_C=[[1.0]], safe_d=[0.45], horizon=10)
    >>> res.status, res.method, res.violation_step
    ('counterexample', 'falsify', 0)
    """
    t_start = time.perf_counter()
    flat = _as_flat(forest)
    sy = _System(flat, A, B, init_low, init_high, safe_C, safe_d, horizon)
    _check_timeout(timeout)
    _check_strategy(strategy)
    _check_samples(n_samples)
    if strategy == "smt":
        r = smt_decide(_ExactForest(flat), sy, timeout)
        return VerificationResult(r["status"] == "verified", r["status"], r["states"], r["actions"], r["step"],
                                  time.perf_counter() - t_start, r["solver_seconds"], sy.horizon, r["margin"],
                                  r["reason"], r["method"], {})
    deadline = None if timeout is None else t_start + timeout
    ses = _Session(flat, sy, seed=seed, n_samples=n_samples)
    return _decide(ses, sy.horizon, t_start, deadline, strategy)


def _check_samples(n_samples):
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 0:
        raise ValueError(f"'n_samples' must be an int >= 0. Got {n_samples!r} instead.")


def _decide(ses: _Session, horizon, t_start, deadline, strategy, skip_falsify=False) -> VerificationResult:
    def result(status, hit=None, method="reach", solver_s=0.0, reason="", margin=0.0):
        states, actions, step = (hit[0], hit[1], hit[2]) if hit is not None else (None, None, None)
        evidence = None
        if status == "verified" and method in ("reach", "reach+smt") and not ses.reach.whole_smt:
            evidence = ProofTree(ses.reach.segments, horizon)
        return VerificationResult(status == "verified", status, states, actions, step, time.perf_counter() - t_start,
                                  solver_s, horizon, margin, reason, method, dict(ses.stats), evidence)

    if not skip_falsify and ses.n_samples > 0:
        hit = ses.falsify(horizon, deadline)
        if hit is not None:
            return result("counterexample", hit, "falsify")
        if strategy == "falsify":
            return result("unknown", method="falsify", reason="no counterexample found by simulation")
    status, hit, method, solver_s, reason = ses.prove(horizon, deadline, use_smt=(strategy == "auto"))
    margin = 0.0
    if hit is not None and len(hit) == 5:
        margin = hit[3]
    return result(status, hit, method, solver_s, reason, margin)


def verify_horizons(forest, A, B, *, init_low, init_high, safe_C, safe_d, horizons, timeout=None,
                    n_samples: int = 20000, seed=0) -> list:
    """:func:`verify_linear` for growing horizons, reusing the work of the shorter ones.

    The falsifier runs once at the longest horizon (a violation at step ``t`` refutes every
    horizon ``>= t``); then each horizon in increasing order extends the sub-boxes the previous one
    proved. It stops at the first horizon that is not proved (refuted or out of time) and reports
    the later ones as refuted (when a counterexample is known for them) or not attempted.

    Parameters
    ----------
    forest, A, B, init_low, init_high, safe_C, safe_d
        As for :func:`verify_linear`.
    horizons : iterable of int
    timeout : float, optional
        Wall-clock budget for all horizons together.

    Returns
    -------
    list of VerificationResult
        One per horizon, in increasing order; ``seconds`` is the time since the call started, so
        ``results[i].seconds`` is what it cost to decide ``horizons[:i + 1]``. A horizon not
        attempted has status ``"unknown"`` and reason ``"not attempted"``.

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> bang = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [0, 1.0], [1.0, 0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
    ...     lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1])
    >>> [r.status for r in verify_horizons(bang, [[1.0]], [[-0.1, 0.1]], init_low=[-0.5],
    ...     init_high=[0.5], safe_C=[[1.0], [-1.0]], safe_d=[0.6, 0.6], horizons=[1, 5, 20])]
    ['verified', 'verified', 'verified']
    """
    t_start = time.perf_counter()
    flat = _as_flat(forest)
    hs = sorted({int(h) for h in horizons})
    if not hs:
        raise ValueError("'horizons' must hold at least one horizon. Got none.")
    sy = _System(flat, A, B, init_low, init_high, safe_C, safe_d, hs[-1])
    for h in hs:
        _check_horizon_value(h)
    _check_timeout(timeout)
    _check_samples(n_samples)
    deadline = None if timeout is None else t_start + timeout
    ses = _Session(flat, sy, seed=seed, n_samples=n_samples)
    hit = ses.falsify(hs[-1], deadline) if n_samples > 0 else None
    hit_method = "falsify"
    t_refuted = hit[2] if hit is not None else math.inf
    out = []
    stopped = False
    for h in hs:
        if h >= t_refuted:
            states, actions, step = hit
            out.append(VerificationResult(False, "counterexample", states[:h + 1], actions[:h], step,
                                          time.perf_counter() - t_start, 0.0, h, 0.0, "", hit_method, dict(ses.stats)))
            continue
        if stopped:
            out.append(VerificationResult(False, "unknown", None, None, None, time.perf_counter() - t_start, 0.0, h,
                                          0.0, "not attempted", "reach", dict(ses.stats)))
            continue
        ses.sy.horizon = h
        res = _decide(ses, h, t_start, deadline, "auto", skip_falsify=True)
        out.append(res)
        if res.status != "verified":
            stopped = True
            if res.status == "counterexample":
                t_refuted = min(t_refuted, res.violation_step)
                hit, hit_method = (res.counterexample, res.actions, res.violation_step), res.method
    return out


def _check_horizon_value(h):
    if h < 0:
        raise ValueError(f"'horizons' must be ints >= 0. Got {h} instead.")


def cartpole_linearization(
    *, gravity=9.8, masscart=1.0, masspole=0.1, length=0.5, force_mag=10.0, tau=0.02, exact: bool = False
):
    """Discrete-time linearisation of gymnasium's CartPole about the upright rest state.

    State ``s = (x, x_dot, theta, theta_dot)``; action 0 pushes left (force ``-force_mag``),
    1 pushes right. With ``sin θ ≈ θ``, ``cos θ ≈ 1`` and ``θ_dot² ≈ 0`` in gymnasium's equations
    of motion, ``M = masscart + masspole`` and ``l = length`` (half the pole), for a force ``F``::

        theta_acc = (g θ - F / M) / (l (4/3 - masspole / M))
        x_acc     = F / M - masspole l theta_acc / M

    Gymnasium's explicit Euler step (``tau``) then gives ``s' = A s + B[:, a]`` with
    ``A = I + tau * J`` and ``B[:, a] = tau * (0, x_acc(F_a), 0, theta_acc(F_a))`` at ``θ = 0``.
    The derivation and the numbers are in ``docs/verification.md``.

    Parameters
    ----------
    gravity, masscart, masspole, length, force_mag, tau : float
        gymnasium's constants (the defaults are CartPole-v1's).
    exact : bool, default False
        Return object arrays of :class:`fractions.Fraction`, computed exactly from the decimal
        values of the constants (tau = 1/50, g = 49/5, ...). The float arrays are these rationals
        rounded to float64, so both describe the same system.

    Returns
    -------
    A : ndarray (4, 4)
    B : ndarray (4, 2)

    Examples
    --------
    >>> A, B = cartpole_linearization()
    >>> float(round(A[3, 2], 5)), float(round(B[3, 1], 5))
    (0.31551, -0.29268)
    >>> cartpole_linearization(exact=True)[0][3, 2]
    Fraction(1617, 5125)
    """
    consts = {"gravity": gravity, "masscart": masscart, "masspole": masspole, "length": length,
              "force_mag": force_mag, "tau": tau}
    F = {}
    for name, v in consts.items():
        if isinstance(v, bool) or not isinstance(v, (int, float, Fraction)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"The '{name}' parameter of cartpole_linearization must be a number > 0. Got {v!r} instead.")
        F[name] = v if isinstance(v, Fraction) else Fraction(repr(float(v)))
    M = F["masscart"] + F["masspole"]
    l, mp, tau_ = F["length"], F["masspole"], F["tau"]
    denom = l * (Fraction(4, 3) - mp / M)
    th_th = F["gravity"] / denom  # d theta_acc / d theta
    th_f = -1 / (M * denom)  # d theta_acc / d F
    x_th = -mp * l * th_th / M  # d x_acc / d theta
    x_f = 1 / M - mp * l * th_f / M  # d x_acc / d F
    zero, one = Fraction(0), Fraction(1)
    A = np.array([[zero] * 4 for _ in range(4)], dtype=object)
    for i in range(4):
        A[i, i] = one
    A[0, 1] = tau_
    A[1, 2] = tau_ * x_th
    A[2, 3] = tau_
    A[3, 2] = tau_ * th_th
    B = np.array([[zero] * 2 for _ in range(4)], dtype=object)
    for a, force in ((0, -F["force_mag"]), (1, F["force_mag"])):
        B[1, a] = tau_ * x_f * force
        B[3, a] = tau_ * th_f * force
    if exact:
        return A, B
    return A.astype(np.float64), B.astype(np.float64)


def verify_cartpole(
    forest, horizon: int = 8, max_angle_deg: float = 10.0, init_low=None, init_high=None, *, timeout=None,
    strategy: str = "auto",
) -> VerificationResult:
    """Check that the pole stays within ``±max_angle_deg`` for ``horizon`` steps (paper Sec. V-D).

    Uses :func:`cartpole_linearization` (exact rationals) and, by default, gymnasium's CartPole
    starting box: every state variable in ``[-0.05, 0.05]`` (exactly ±1/20). The bound on the
    angle is ``radians(max_angle_deg)`` as a float64 (taken exactly).

    Parameters
    ----------
    forest : QBSPForest or FlatForest
        A CartPole policy: 4 features, 2 actions.
    horizon : int, default 8
    max_angle_deg : float, default 10
    init_low, init_high : (4,) arrays or scalars, optional
        Default ``-0.05`` and ``0.05``.
    timeout : float, optional
        Wall-clock budget (seconds per solver call with ``strategy="smt"``).
    strategy : {"auto", "smt", "reach", "falsify"}
        See :func:`verify_linear`.

    Returns
    -------
    VerificationResult
        A counterexample trajectory replays with ``cartpole_linearization()`` (float64) and
        ``forest.act``.

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> left = FlatForest(n_features=4, n_actions=2, tree_offset=[0, 1], left=[-1], f1=[0], f2=[0],
    ...     w1=[0.0], w2=[0.0], b=[0.0], value=[[1.0, 0.0]], bias=[0.0, 0.0], n_samples=[1], sse=[0],
    ...     lo=[-1.0] * 4, scale=[2.0] * 4, tree_kind=("shared",), tree_action=[-1])
    >>> res = verify_cartpole(left)
    >>> res.status, bool(abs(res.counterexample[res.violation_step, 2]) > 0.1745)
    ('counterexample', True)
    """
    flat = _as_flat(forest)
    if flat.n_features != 4 or flat.n_actions != 2:
        raise ValueError(
            f"verify_cartpole needs a CartPole forest with 4 features and 2 actions. "
            f"Got {flat.n_features} features and {flat.n_actions} actions instead."
        )
    if isinstance(max_angle_deg, bool) or not isinstance(max_angle_deg, (int, float)) or not 0 < max_angle_deg < 90:
        raise ValueError(f"'max_angle_deg' must be a number in (0, 90). Got {max_angle_deg!r} instead.")
    A, B = cartpole_linearization(exact=True)
    rad = math.radians(float(max_angle_deg))
    lo = Fraction(-1, 20) if init_low is None else init_low
    hi = Fraction(1, 20) if init_high is None else init_high
    return verify_linear(
        flat, A, B, init_low=lo, init_high=hi,
        safe_C=[[0, 0, 1, 0], [0, 0, -1, 0]], safe_d=[rad, rad],
        horizon=horizon, timeout=timeout, strategy=strategy,
    )
