"""The Z3 path of bounded safety verification (``strategy="smt"``, and what ``"auto"`` leaves open).

A Q-BSP cut is a linear inequality in two features, raw ones or derived ones (``z_j = directions[j] . s``,
themselves linear in the raw state), so the forest's greedy policy is piecewise constant over polyhedra,
and a closed loop with linear dynamics ``s' = A s + B[:, a]`` is a formula of linear real arithmetic:
exactly what an SMT solver decides (paper Sec. V-D). A cut on a derived feature enters Z3 as its exact
dense form over the raw state.

:func:`smt_decide` asks Z3 for an initial state in a box whose closed-loop trajectory leaves the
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
from fractions import Fraction

import numpy as np

from ._common import (
    _ExactForest,
    _System,
    _argmax,
    _exact_rollout,
    _exact_violation,
    _first_violation,
    _matmul,
    _matvec,
    simulate_linear,
)

_MARGINS = (1e-9, 1e-6, 1e-3)
# Above this many leaf combinations per step, every action is assumed possible (no enumeration).
_MAX_COMBOS = 4096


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
    d, T = sy.d, sy.horizon
    mag = [max(Fraction(1), abs(sy.lo[j]), abs(sy.hi[j])) for j in range(d)]
    if margin > 0:
        for st in steps:
            mag = [max(mg, abs(a), abs(b)) for mg, a, b in zip(mag, st.lo, st.hi)]
    qmag = sum((abs(v) for v in ef.bias), Fraction(0)) + sum(
        (max(abs(v) for k in range(fl.tree_nodes(t).start, fl.tree_nodes(t).stop) for v in ef.value[k])
         for t in ef.policy_trees), Fraction(0))
    M = Fraction(margin)
    # Cuts on derived features z_j = D[j] . s are linear forms in the raw state (ef.coef, exact). The float64
    # kernel rounds twice on the way: z_j = fl(sum_i D[j, i] s[i]) (d products, d sums), then
    # w1 x[f1] + w2 x[f2]. With |s[i]| <= mag[i], |z_j| <= magx[d + j] = sum_i |D[j, i]| mag[i], and by the
    # standard bound on a float dot product (Higham, gamma_n = n u / (1 - n u), u = 2^-53) z_j is off by at
    # most gamma_d magx[d + j], which the cut multiplies by |w|; its last two products and one sum add
    # gamma_2 (|w1| magx[f1] + |w2| magx[f2]). So the kernel's value is within gamma_(d+2) of that magnitude of
    # the exact one (magx[f] = mag[f] for a raw feature), and a relative margin of max(M, gamma_(d+2)) on it
    # keeps the float64 replay on the model's side of every such cut (M >= 1e-9 exceeds gamma_(d+2) for any
    # d below 4e6). The magnitude is taken before cancellation in W on purpose: the kernel does not cancel
    # exactly. Cuts on raw features only keep their formula (the same margins as before).
    derived = set(np.flatnonzero(fl.derived_cuts()).tolist())
    gamma = Fraction(d + 2, 2**53 - (d + 2))
    magx = mag + [sum((abs(c) * mag[i] for i, c in row.items()), Fraction(0)) for row in ef.dirs]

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
                    if k in derived:
                        e = z3.Sum([q(c) * s[i] for i, c in ef.coef[k].items() if c != 0] + [q(0)])
                    else:
                        e = q(ef.w1[k]) * s[fl.f1[k]] + q(ef.w2[k]) * s[fl.f2[k]]
                    if margin > 0:
                        if k in derived:
                            eps = max(M, gamma) * (abs(ef.w1[k]) * magx[fl.f1[k]] + abs(ef.w2[k]) * magx[fl.f2[k]]
                                                   + abs(ef.b[k]))
                        else:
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




# ---------------------------------------------------------------------------------------- API
def smt_decide(ef: _ExactForest, sy: _System, timeout=None):
    """Decide the prepared problem with the exact interval pass and Z3.

    Returns a dict with ``status``, ``states``, ``actions``, ``step``, ``margin``, ``reason``,
    ``method`` (``"interval"`` or ``"smt"``) and ``solver_seconds``; the caller wraps it in a
    :class:`VerificationResult`. ``timeout`` is seconds per solver call.
    """
    import z3

    flat = ef.flat
    steps = _analyse(ef, sy)

    def result(status, states=None, actions=None, step=None, margin=0.0, reason="", method="smt", solver_s=0.0):
        return dict(status=status, states=states, actions=actions, step=step, margin=margin, reason=reason,
                    method=method, solver_seconds=solver_s)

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

