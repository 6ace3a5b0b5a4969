"""Bounded safety verification of a forest policy under linear dynamics, with Z3.

A Q-BSP cut is a linear inequality in two raw features, so the forest's greedy policy is piecewise
constant over polyhedra, and a closed loop with linear dynamics ``s' = A s + B[:, a]`` is a
formula of linear real arithmetic: exactly what an SMT solver decides (paper Sec. V-D).

:func:`verify_linear` asks Z3 for an initial state in a box whose closed-loop trajectory leaves the
safe set ``safe_C @ s <= safe_d`` at some step ``t = 0..horizon``. ``unsat`` proves the property;
``sat`` yields a counterexample, which is replayed twice before it is returned: once in exact
rational arithmetic (it must reproduce the solver's trajectory, a self-check of the encoding) and
once in float64 through ``forest.act`` and ``A @ s + B[:, a]`` (what a user would run).

Before Z3 runs, an exact interval over-approximation of the reachable states (one box per step)
fixes every cut the box decides, drops actions that cannot occur and safety rows that cannot fail;
when no row can fail the property is proved without the solver. This pruning is what makes real
forests tractable: on CartPole most cuts are decided in the first steps.

Arithmetic. Every float64 constant (cut coefficients, leaf values, ``A``, ``B``, the box and the
property) enters Z3 as the exact rational it denotes (``Fraction`` inputs are taken as given), and
the policy is evaluated in exact real arithmetic. float64 evaluation can differ from it only at
states within rounding distance of a cut, of an argmax tie, or of the safety boundary. So a verdict
of ``verified`` is a proof for the exact linear model, and a returned counterexample violates the
property in float64 too: if the first model sits on such a boundary (its float replay does not
violate), the query is repeated with margins that keep every cut, the argmax and the violation at
least ``margin`` away from their boundaries (relative margins 1e-9, 1e-6, 1e-3 in turn). See
``docs/verification.md`` for the encoding, this rule and the CartPole linearisation.

z3 is imported only inside the functions (``pip install "qbsp-rl[verify]"``).
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from .export import _as_flat
from .flat import FlatForest

__all__ = [
    "VerificationResult",
    "verify_linear",
    "verify_cartpole",
    "cartpole_linearization",
    "simulate_linear",
]

_MARGINS = (1e-9, 1e-6, 1e-3)
# Above this many leaf combinations per step, every action is assumed possible (no enumeration).
_MAX_COMBOS = 4096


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
        ``"interval"`` when the exact interval over-approximation alone proved the property,
        ``"smt"`` when Z3 decided it.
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
    >>> from qbsp_rl.flat import FlatForest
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


class _ExactForest:
    """The forest with exact rational constants: the semantics Z3 decides, replayable in Python."""

    def __init__(self, flat: FlatForest):
        F = Fraction
        self.flat = flat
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
        q = list(self.bias)
        for t in range(fl.n_trees):
            k = int(fl.tree_offset[t])
            while fl.left[k] >= 0:
                e = self.w1[k] * x[fl.f1[k]] + self.w2[k] * x[fl.f2[k]]
                k = int(fl.left[k]) + (0 if e < self.b[k] else 1)
            q = [qa + va for qa, va in zip(q, self.value[k])]
        return _argmax(q)

    def cut_range(self, k: int, lo, hi):
        """Exact min and max of node k's cut expression over the box [lo, hi]."""
        fl = self.flat
        coef = {}
        for w, f in ((self.w1[k], int(fl.f1[k])), (self.w2[k], int(fl.f2[k]))):
            coef[f] = coef.get(f, Fraction(0)) + w
        mn = mx = Fraction(0)
        for f, w in coef.items():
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


class _Step:
    """What interval reasoning proves about step t: a box holding every reachable state, each policy
    tree's reachable nodes (with the cuts the box decides) and the actions the policy can take."""

    __slots__ = ("lo", "hi", "decided", "reachable", "leaves", "actions", "unsafe_rows")


def _analyse(ef: _ExactForest, sy: _System) -> list:
    """Exact interval over-approximation of the reachable states, steps 0..horizon.

    s_t = A^t s_0 + sum_k A^(t-1-k) B[:, a_k], so the box of s_t is A^t's image of the initial box
    plus, per earlier step k, the hull of A^(t-1-k) B[:, a] over the actions a possible at k. Summing
    per-step hulls instead of re-boxing the state each step avoids the wrapping effect.
    """
    d = sy.d
    fl = ef.flat
    c0 = [(a + b) / 2 for a, b in zip(sy.lo, sy.hi)]
    r0 = [(b - a) / 2 for a, b in zip(sy.lo, sy.hi)]
    A = [list(row) for row in sy.A]
    powers = [[[Fraction(int(i == j)) for j in range(d)] for i in range(d)]]  # A^0, A^1, ...
    steps = []
    for t in range(sy.horizon + 1):
        P = powers[t]
        c = _matvec(P, c0)
        r = [sum((abs(P[i][j]) * r0[j] for j in range(d)), Fraction(0)) for i in range(d)]
        for k in range(t):
            M = powers[t - 1 - k]
            vs = [_matvec(M, [sy.B[i][a] for i in range(d)]) for a in steps[k].actions]
            for i in range(d):
                lo_i = min(v[i] for v in vs)
                hi_i = max(v[i] for v in vs)
                c[i] += (lo_i + hi_i) / 2
                r[i] += (hi_i - lo_i) / 2
        st = _Step()
        st.lo = [ci - ri for ci, ri in zip(c, r)]
        st.hi = [ci + ri for ci, ri in zip(c, r)]
        st.decided, st.reachable, st.leaves = {}, {}, {}
        for tree in ef.policy_trees:
            nodes, leaves, stack = [], [], [int(fl.tree_offset[tree])]
            while stack:
                k = stack.pop()
                nodes.append(k)
                if fl.left[k] < 0:
                    leaves.append(k)
                    continue
                mn, mx = ef.cut_range(k, st.lo, st.hi)
                lft = int(fl.left[k])
                if mx < ef.b[k]:
                    st.decided[k] = True
                    stack.append(lft)
                elif mn >= ef.b[k]:
                    st.decided[k] = False
                    stack.append(lft + 1)
                else:
                    stack += [lft, lft + 1]
            st.reachable[tree] = nodes
            st.leaves[tree] = leaves
        n_combos = 1
        for tree in ef.policy_trees:
            n_combos *= len(st.leaves[tree])
        if n_combos <= _MAX_COMBOS:
            acts = set()
            for combo in itertools.product(*(st.leaves[tree] for tree in ef.policy_trees)):
                q = list(ef.bias)
                for k in combo:
                    q = [qa + va for qa, va in zip(q, ef.value[k])]
                acts.add(_argmax(q))
            st.actions = sorted(acts)
        else:
            st.actions = list(range(sy.m))
        st.unsafe_rows = []
        for row in range(sy.C.shape[0]):
            top = sum((max(sy.C[row][j] * st.lo[j], sy.C[row][j] * st.hi[j]) for j in range(d)), Fraction(0))
            if top > sy.dd[row]:
                st.unsafe_rows.append(row)
        steps.append(st)
        powers.append(_matmul(A, P))
    return steps


# ---------------------------------------------------------------------------------------- encoding
def _encode(ef: _ExactForest, sy: _System, steps: list, margin: float):
    """Z3 formula: s_0 in the box, the closed loop for ``horizon`` steps, a violation at some step.

    Per step: one Bool per reachable tree node (``reach``; an undecided cut contributes its linear
    atom, a cut the interval box decides contributes a constant); per pair of possible actions
    a < b one Bool ``Q_a >= Q_b``, defined from the reached leaves (directly for one tree, by an
    order encoding over sorted leaf values for two trees, by a Real sum of If-chains otherwise);
    the greedy action with ties to the lowest index; then ``s_{t+1} = A s_t + B[:, a_t]``.
    With ``margin > 0`` cuts, argmax and violation must clear their boundaries by a relative
    margin, so that float64 replays take the same branches.
    """
    import z3

    cache = {}

    def q(v):
        v = Fraction(v)
        r = cache.get(v)
        if r is None:
            r = cache[v] = z3.RealVal(f"{v.numerator}/{v.denominator}")
        return r

    fl = ef.flat
    d, m, T = sy.d, sy.m, sy.horizon
    mag = [max(Fraction(1), abs(sy.lo[j]), abs(sy.hi[j])) for j in range(d)]
    if margin > 0:
        for st in steps:
            mag = [max(mg, abs(a), abs(b)) for mg, a, b in zip(mag, st.lo, st.hi)]
    qmag = sum((abs(v) for v in ef.bias), Fraction(0)) + sum(
        (max(abs(v) for k in range(fl.tree_nodes(t).start, fl.tree_nodes(t).stop) for v in ef.value[k])
         for t in ef.policy_trees), Fraction(0))
    M = Fraction(margin)

    S = [[z3.Real(f"s_{t}_{j}") for j in range(d)] for t in range(T + 1)]
    cons = []
    for j in range(d):
        cons += [S[0][j] >= q(sy.lo[j]), S[0][j] <= q(sy.hi[j])]

    for t in range(T):
        st, s = steps[t], S[t]
        acts = st.actions
        act = {}
        if len(acts) == 1:
            act[acts[0]] = z3.BoolVal(True)
        else:
            reach, cond = {}, {}
            for tree in ef.policy_trees:
                nodes = st.reachable[tree]
                reach[nodes[0]] = z3.BoolVal(True)
                for k in nodes:  # parents come before children in this order
                    if fl.left[k] < 0:
                        continue
                    lft = int(fl.left[k])
                    e = q(ef.w1[k]) * s[fl.f1[k]] + q(ef.w2[k]) * s[fl.f2[k]]
                    if margin > 0:
                        eps = M * (abs(ef.w1[k]) * mag[fl.f1[k]] + abs(ef.w2[k]) * mag[fl.f2[k]] + abs(ef.b[k]))
                        cons.append(z3.Or(e <= q(ef.b[k] - eps), e >= q(ef.b[k] + eps)))
                    if k in st.decided:
                        child = lft if st.decided[k] else lft + 1
                        reach[child] = reach[k]
                        continue
                    cond[k] = e < q(ef.b[k])
                    for child, c in ((lft, cond[k]), (lft + 1, z3.Not(cond[k]))):
                        path = z3.simplify(z3.And(reach[k], c))  # flat conjunction of the path's atoms
                        if fl.left[child] >= 0:  # only leaves get a Bool: fewer variables, same propagation
                            reach[child] = path
                            continue
                        rb = z3.Bool(f"r_{t}_{child}")
                        cons.append(rb == path)
                        reach[child] = rb
            ge = {}
            for ia, a in enumerate(acts):
                for b in acts[ia + 1:]:
                    ge[a, b] = _pair_ge(ef, st, a, b, reach, cond, cons, q, t, margin, M * max(qmag, Fraction(1)))
            for a in acts:
                terms = [ge[a, b] for b in acts if b > a] + [z3.Not(ge[b, a]) for b in acts if b < a]
                act[a] = z3.And(terms) if terms else z3.BoolVal(True)
        for i in range(d):
            drive = q(sy.B[i][acts[0]])
            for a in acts[1:]:
                drive = z3.If(act[a], q(sy.B[i][a]), drive)
            lin = [q(sy.A[i][j]) * s[j] for j in range(d) if sy.A[i][j] != 0]
            cons.append(S[t + 1][i] == z3.Sum(lin + [drive]))

    bad = []
    for t in range(T + 1):
        for row in steps[t].unsafe_rows:
            lhs = z3.Sum([q(sy.C[row][j]) * S[t][j] for j in range(d) if sy.C[row][j] != 0] + [q(0)])
            if margin > 0:
                eps = M * (sum((abs(sy.C[row][j]) * mag[j] for j in range(d)), Fraction(0)) + abs(sy.dd[row]))
                bad.append(lhs >= q(sy.dd[row] + eps))
            else:
                bad.append(lhs > q(sy.dd[row]))
    cons.append(z3.Or(bad))
    return cons, S


def _pair_ge(ef, st, a, b, reach, cond, cons, q, t, margin, eps_q):
    """A Bool equal to ``Q_a >= Q_b`` at this step, from the reached leaves."""
    import z3

    fl = ef.flat
    const = ef.bias[a] - ef.bias[b]
    varying = []
    for tree in ef.policy_trees:
        delta = {k: ef.value[k][a] - ef.value[k][b] for k in st.leaves[tree]}
        vals = set(delta.values())
        if len(vals) == 1:
            const += vals.pop()  # this tree adds the same to Q_a - Q_b wherever the state is
        else:
            varying.append((tree, delta))
    if not varying:
        return z3.BoolVal(const >= 0)
    if margin > 0 or len(varying) > 2:
        # Real sum of If-chains over the reachable part of each varying tree.
        total = q(const)
        for tree, delta in varying:
            memo = {}
            for k in reversed(st.reachable[tree]):  # children before parents
                if fl.left[k] < 0:
                    memo[k] = q(delta[k])
                elif k in st.decided:
                    memo[k] = memo[int(fl.left[k]) + (0 if st.decided[k] else 1)]
                else:
                    memo[k] = z3.If(cond[k], memo[int(fl.left[k])], memo[int(fl.left[k]) + 1])
            total = total + memo[st.reachable[tree][0]]
        D = z3.Real(f"d_{t}_{a}_{b}")
        cons.append(D == total)
        if margin > 0:
            cons.append(z3.Or(D >= q(eps_q), D <= q(-eps_q)))
        return D >= 0
    g = z3.Bool(f"ge_{t}_{a}_{b}")
    if len(varying) == 1:
        (tree, delta), = varying
        cons.append(g == z3.Or([reach[k] for k in st.leaves[tree] if const + delta[k] >= 0] + [z3.BoolVal(False)]))
        return g
    (tp, dp), (tr, dr) = varying
    order = sorted(st.leaves[tr], key=lambda k: -dr[k])
    # prefix[j] <=> the reached leaf of tree tr is among its j largest deltas
    prefix = [z3.BoolVal(False)]
    for j, k in enumerate(order):
        h = z3.Bool(f"h_{t}_{a}_{b}_{j}")
        cons.append(h == z3.Or(prefix[-1], reach[k]))
        prefix.append(h)
    for k in st.leaves[tp]:
        need = -(const + dp[k])
        j = sum(1 for kk in order if dr[kk] >= need)
        cons.append(z3.Implies(reach[k], g == prefix[j]))
    return g


def _rational(v) -> Fraction:
    return Fraction(v.numerator_as_long(), v.denominator_as_long())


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


# ---------------------------------------------------------------------------------------- API
def verify_linear(forest, A, B, *, init_low, init_high, safe_C, safe_d, horizon: int, timeout=None) -> VerificationResult:
    """Prove or refute that the closed loop stays safe for ``horizon`` steps from every initial state.

    The closed loop is ``s_{t+1} = A s_t + B[:, a_t]`` with ``a_t = forest.act(s_t)`` (argmax of the
    summed leaf rows plus bias, ties to the lowest action). The property is
    ``safe_C @ s_t <= safe_d`` for every ``t = 0..horizon`` and every ``s_0`` with
    ``init_low <= s_0 <= init_high``.

    Every constant is used as the exact rational it denotes: floats exactly, and
    :class:`fractions.Fraction` entries as given (pass Fractions for dynamics known in closed
    form, as :func:`cartpole_linearization` ``(exact=True)`` does: short rationals keep the
    solver fast). An exact interval over-approximation of the reachable states runs first; it
    alone proves the property when every reachable box is safe (``method == "interval"``), and
    otherwise fixes the cuts it decides and the actions that cannot occur, before Z3 decides the
    rest (``method == "smt"``).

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
        Seconds per solver call; on expiry the status is ``"unknown"``.

    Returns
    -------
    VerificationResult

    Examples
    --------
    A one-dimensional plant ``s' = s + 0.1 u`` and a bang-bang forest that pushes towards 0:

    >>> from qbsp_rl.flat import FlatForest
    >>> bang = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [0, 1.0], [1.0, 0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
    ...     lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1])
    >>> res = verify_linear(bang, [[1.0]], [[-0.1, 0.1]], init_low=[-0.5], init_high=[0.5],
    ...                     safe_C=[[1.0], [-1.0]], safe_d=[0.6, 0.6], horizon=10)
    >>> res.verified, res.status
    (True, 'verified')
    >>> verify_linear(bang, [[1.0]], [[-0.1, 0.1]], init_low=[-0.5], init_high=[0.5],
    ...               safe_C=[[1.0]], safe_d=[0.45], horizon=10).violation_step
    0
    """
    import z3

    t_start = time.perf_counter()
    flat = _as_flat(forest)
    sy = _System(flat, A, B, init_low, init_high, safe_C, safe_d, horizon)
    if timeout is not None:
        if isinstance(timeout, bool) or not isinstance(timeout, (int, float)) or not timeout > 0:
            raise ValueError(f"'timeout' must be None or a number of seconds > 0. Got {timeout!r} instead.")
    ef = _ExactForest(flat)
    steps = _analyse(ef, sy)

    def result(status, states=None, actions=None, step=None, margin=0.0, reason="", method="smt", solver_s=0.0):
        return VerificationResult(
            status == "verified", status, states, actions, step, time.perf_counter() - t_start, solver_s,
            sy.horizon, margin, reason, method,
        )

    if not any(st.unsafe_rows for st in steps):
        return result("verified", method="interval")
    solver_seconds = 0.0
    exact_cex = None
    for margin in (0.0,) + _MARGINS:
        cons, S = _encode(ef, sy, steps, margin)
        # solve-eqs substitutes the dynamics away, leaving atoms over s_0 and the action Booleans.
        solver = z3.Then("simplify", "solve-eqs", "smt").solver()
        if timeout is not None:
            solver.set("timeout", max(1, int(math.ceil(1000 * timeout))))
        solver.add(cons)
        t0 = time.perf_counter()
        verdict = solver.check()
        solver_seconds += time.perf_counter() - t0
        if verdict == z3.unknown:
            if exact_cex is not None:
                break
            return result("unknown", margin=margin, reason=solver.reason_unknown(), solver_s=solver_seconds)
        if verdict == z3.unsat:
            if margin == 0.0:
                return result("verified", solver_s=solver_seconds)
            break  # only boundary counterexamples exist; the exact one is reported below
        model = solver.model()
        s0 = [_rational(model.eval(S[0][j], model_completion=True)) for j in range(sy.d)]
        ex_states, ex_actions = _exact_rollout(ef, sy, s0)
        for t in range(sy.horizon + 1):
            for j in range(sy.d):
                if _rational(model.eval(S[t][j], model_completion=True)) != ex_states[t][j]:
                    raise RuntimeError(
                        "Internal error: the Z3 model disagrees with the exact replay of the forest at step "
                        f"{t}, feature {j}; please report this."
                    )
        if exact_cex is None:
            exact_cex = (ex_states, ex_actions)
        states, actions = simulate_linear(flat, sy.Af, sy.Bf, np.array([float(v) for v in s0]), sy.horizon)
        step = _first_violation(states, sy.Cf, sy.ddf)
        if step is not None:
            return result("counterexample", states, actions, step, margin, solver_s=solver_seconds)
    # Every counterexample found lies within rounding distance of a cut, a tie or the safety boundary:
    # the exact system is unsafe there, but float64 does not reproduce it.
    ex_states, ex_actions = exact_cex
    return result(
        "counterexample", np.array([[float(v) for v in s] for s in ex_states]), np.array(ex_actions, dtype=np.int64),
        _exact_violation(sy, ex_states), math.inf,
        "the counterexample holds in exact arithmetic only (it lies on a decision or safety boundary)",
        solver_s=solver_seconds,
    )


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
    forest, horizon: int = 8, max_angle_deg: float = 10.0, init_low=None, init_high=None, *, timeout=None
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
        Seconds per solver call.

    Returns
    -------
    VerificationResult
        A counterexample trajectory replays with ``cartpole_linearization()`` (float64) and
        ``forest.act``.

    Examples
    --------
    >>> from qbsp_rl.flat import FlatForest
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
        horizon=horizon, timeout=timeout,
    )
