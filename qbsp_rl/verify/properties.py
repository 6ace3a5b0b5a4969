"""Policy properties without a dynamics model: "in this region of states, the action is never in A".

A region is a polytope over named features (bounds, linear constraints, and features that take only a few
values); the property says that for **every** state in it the forest's greedy action avoids a set of
forbidden actions. The forest's policy is piecewise constant over polyhedra (each cut is a linear
inequality over the raw state), so the question is whether some cell of the overlay of the policy trees
meets the region and prefers a forbidden action. :func:`check_property` answers it by branch and bound:
the trees' leaf values bound every action's margin over a cell, and only the cells where a forbidden action
can still win are split further, each split kept only if Z3 (exact rational linear arithmetic, incremental)
finds the smaller cell non-empty.

* **proved**: no cell meeting the region prefers a forbidden action, for the exact rational forest (every
  float64 constant taken as the rational it denotes). float64 prediction can differ from it only within
  rounding distance of a cut or of an argmax tie.
* **refuted**: a counterexample state, replayed through ``forest.act`` (float64) before it is returned. If
  Z3's state sits on a boundary where float64 takes another branch, a state at least a relative 1e-9 (then
  1e-6) inside every cut of the cell is asked for instead; a cell with no such state only touches the region
  on a boundary (measure zero) and is not counted as a violation.

Nothing here knows about an environment: the region and the domain (the box the other features range over,
by default the forest's training range) are the caller's. :func:`highway_properties` writes the natural ones
for highway-env's Kinematics observation, and :func:`property_in_simulation` measures how often a refuted
property's states occur when the forest drives, and how often those episodes end in a crash.

z3 is imported only inside the functions (``pip install "qbsp-rl[verify]"``).

Examples
--------
>>> from qbsp_rl.model.flat import FlatForest
>>> flat = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
...     f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
...     value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
...     lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1])
>>> check_property(flat, ActionProperty("left of 0 never 1", Region(bounds={"x": (-1, -0.1)}), [1]),
...                feature_names=["x"]).status
'proved'
>>> r = check_property(flat, ActionProperty("never 1", Region(bounds={"x": (-1, 0.5)}), [1]), feature_names=["x"])
>>> r.status, r.action, bool(r.counterexample[0] >= 0)
('refuted', 1, True)
"""
from __future__ import annotations

import time
from fractions import Fraction

import numpy as np

from ..model._reading import _as_flat
from ._common import _ExactForest
from ._property_types import _OPS, ActionProperty, PropertyResult, Region, _index  # noqa: F401  (re-exported)

__all__ = ["Region", "ActionProperty", "PropertyResult", "check_property", "highway_properties",
           "property_in_simulation"]

def _q(v, cache):
    import z3

    v = Fraction(v)
    r = cache.get(v)
    if r is None:
        r = cache[v] = z3.RealVal(f"{v.numerator}/{v.denominator}")
    return r


def _domain(flat, domain):
    d = flat.n_features
    if domain is None:
        lo = np.asarray(flat.lo[:d], dtype=np.float64)
        return lo, lo + np.asarray(flat.scale[:d], dtype=np.float64)
    b = np.asarray(domain, dtype=np.float64)
    if b.shape != (d, 2) or np.any(np.isnan(b)) or not np.all(b[:, 0] <= b[:, 1]):
        raise ValueError(f"'domain' must have shape ({d}, 2) with low <= high per feature (±inf allowed). Got "
                         f"{b.tolist()} instead.")
    return b[:, 0].copy(), b[:, 1].copy()


def _base(X, lo, hi, region, cache):
    """The domain box and the region as Z3 constraints over the state variables ``X`` (exact rationals)."""
    import z3

    cons = []
    for j in range(len(X)):
        if np.isfinite(lo[j]):
            cons.append(X[j] >= _q(lo[j], cache))
        if np.isfinite(hi[j]):
            cons.append(X[j] <= _q(hi[j], cache))
    b, lin, one = region
    for j, (l, h) in b.items():
        if l is not None:
            cons.append(X[j] >= _q(float(l), cache))
        if h is not None:
            cons.append(X[j] <= _q(float(h), cache))
    for coef, op, bd in lin:
        e = z3.Sum([_q(c, cache) * X[j] for j, c in coef.items()] + [_q(0, cache)])
        rhs = _q(bd, cache)
        cons.append({"<=": e <= rhs, ">=": e >= rhs, "<": e < rhs, ">": e > rhs, "==": e == rhs}[op])
    for j, vals in one.items():
        cons.append(z3.Or([X[j] == _q(v, cache) for v in vals]))
    return cons


class _Search:
    """Branch and bound over the policy trees' cuts, one exact Z3 solver kept incremental with push / pop.

    A search node fixes, in every policy tree, the node reached so far (roots first); its cell is the region
    cut by the sides taken. The subtree extremes of each tree's ``Q_a - Q_b`` bound the greedy action over the
    cell: when no forbidden action can win anywhere in it, the cell is proved; when one wins everywhere in it,
    any state of the cell is a counterexample; otherwise the tree with the widest spread on a forbidden
    action descends one cut, each side kept only if Z3 finds the cell non-empty. When every tree is at a
    leaf, the cell's greedy action is computed exactly (rational sums, ties to the lowest index).
    """

    def __init__(self, flat, ef, X, forbidden, deadline, cache):
        self.flat, self.ef, self.X, self.cache = flat, ef, X, cache
        self.forbidden, self.deadline = list(forbidden), deadline
        self.m = flat.n_actions
        self.trees = [int(flat.tree_offset[t]) for t in ef.policy_trees]
        n = flat.left.shape[0]
        V = np.asarray(flat.value, dtype=np.float64)
        D = V[:, :, None] - V[:, None, :]
        self.dmin, self.dmax = D.copy(), D.copy()
        for k in range(n - 1, -1, -1):  # children come after their parent: fold subtree extremes upwards
            lk = int(flat.left[k])
            if lk >= 0:
                self.dmin[k] = np.minimum(self.dmin[lk], self.dmin[lk + 1])
                self.dmax[k] = np.maximum(self.dmax[lk], self.dmax[lk + 1])
        self.bias = np.asarray(flat.bias, dtype=np.float64)
        qmag = float(np.abs(self.bias).sum()) + sum(float(np.abs(V[flat.tree_nodes(t)]).max())
                                                     for t in ef.policy_trees)
        self.qtol = 1e-9 * max(qmag, 1e-300)
        self.checks = 0
        self.cells = 0

    def _cut(self, k):
        import z3

        e = z3.Sum([_q(c, self.cache) * self.X[i] for i, c in self.ef.coef[k].items() if c != 0] + [_q(0, self.cache)])
        return e < _q(self.ef.b[k], self.cache)

    def _bounds(self, nodes):
        B = self.bias[:, None] - self.bias[None, :]
        return B + sum(self.dmin[k] for k in nodes), B + sum(self.dmax[k] for k in nodes)

    def _exact_action(self, nodes):
        q = list(self.ef.bias)
        for k in nodes:
            q = [qa + v for qa, v in zip(q, self.ef.value[k])]
        best = 0
        for a in range(1, len(q)):
            if q[a] > q[best]:
                best = a
        return best

    def run(self, solver):
        """``("proved", None)``, ``("refuted", state)`` or ``("unknown", reason)``."""
        import z3

        self.solver = solver
        self.checks += 1
        res = solver.check()
        if res == z3.unsat:
            return "proved", None  # the region is empty on the domain
        if res != z3.sat:
            return "unknown", f"z3: {solver.reason_unknown()}"
        return self._visit(list(self.trees), solver.model())

    def _witness(self, model):
        x = np.array([_model_value(model, v) for v in self.X], dtype=np.float64)
        return x if int(self.flat.act(x)) in self.forbidden else None

    def _visit(self, nodes, model):
        import z3

        if time.perf_counter() > self.deadline:
            return "unknown", "timeout"
        lo, hi = self._bounds(nodes)
        others = [[b for b in range(self.m) if b != a] for a in range(self.m)]
        possible = [a for a in self.forbidden if all(hi[a, b] >= -self.qtol for b in others[a])]
        if not possible:
            self.cells += 1
            return "proved", None
        left = self.flat.left
        internal = [i for i, k in enumerate(nodes) if left[k] >= 0]
        certain = any(all(lo[a, b] > self.qtol for b in others[a]) for a in possible)
        if not internal or certain:
            if not internal and self._exact_action(nodes) not in self.forbidden:
                self.cells += 1
                return "proved", None
            x = self._witness(model)
            if x is not None:
                return "refuted", x
            if not internal:
                # the model sits on a cut where float64 goes the other way: look for a state strictly inside
                x = self._interior(nodes)
                if x is not None:
                    return "refuted", x
                self.cells += 1
                return "proved", None  # only boundary states (measure zero) violate; see PropertyResult.reason
        # descend the tree whose current node spreads the forbidden actions' margins the most
        spread = lambda i: max(float((self.dmax[nodes[i]][a] - self.dmin[nodes[i]][a]).max()) for a in possible)
        i = max(internal, key=spread)
        k = int(nodes[i])
        cut = self._cut(k)
        for side, atom in ((int(left[k]), cut), (int(left[k]) + 1, z3.Not(cut))):
            self.solver.push()
            try:
                self.solver.add(atom)
                self.checks += 1
                res = self.solver.check()
                if res == z3.unknown:
                    return "unknown", f"z3: {self.solver.reason_unknown()}"
                if res == z3.sat:
                    child = list(nodes)
                    child[i] = side
                    status, val = self._visit(child, self.solver.model())
                    if status != "proved":
                        return status, val
            finally:
                self.solver.pop()
        return "proved", None

    def _interior(self, nodes):
        """A state of the current cell at least a relative 1e-9, then 1e-6, away from every cut on its path."""
        import z3

        for margin in (1e-9, 1e-6):
            self.solver.push()
            try:
                for c in self._path_margins(nodes, margin):
                    self.solver.add(c)
                self.checks += 1
                if self.solver.check() == z3.sat:
                    x = self._witness(self.solver.model())
                    if x is not None:
                        return x
            finally:
                self.solver.pop()
        return None

    def _path_margins(self, nodes, margin):
        import z3

        fl, ef = self.flat, self.ef
        parent = {}
        for root in self.trees:
            stack = [root]
            while stack:
                k = stack.pop()
                if fl.left[k] >= 0:
                    for c in (int(fl.left[k]), int(fl.left[k]) + 1):
                        parent[c] = k
                        stack.append(c)
        out = []
        for k in nodes:
            while k in parent:
                p = parent[k]
                e = z3.Sum([_q(c, self.cache) * self.X[i] for i, c in ef.coef[p].items() if c != 0] + [_q(0, self.cache)])
                eps = Fraction(margin) * (sum((abs(c) for c in ef.coef[p].values()), Fraction(0)) + abs(ef.b[p]) + 1)
                out.append(e <= _q(ef.b[p] - eps, self.cache) if k == int(fl.left[p]) else e >= _q(ef.b[p] + eps, self.cache))
                k = p
        return out


def check_property(forest, prop: ActionProperty, *, feature_names=None, action_names=None, domain=None,
                   timeout: float = 60.0) -> PropertyResult:
    """Decide ``prop`` exactly on the forest's regions: prove it or return a state that violates it.

    The cells of the overlay of the policy trees are explored by branch and bound (see :class:`_Search`):
    the trees' leaf values bound the greedy action over a cell, and Z3 (exact rational linear arithmetic,
    kept incremental) says whether a cell meets the region. Only the cells where a forbidden action can win
    are ever split, so a property far from the forest's decision boundaries is proved after a few checks.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    prop : ActionProperty
    feature_names, action_names : sequence of str, optional
        Default: the forest's ``env_info`` names (a QBSPForest distilled on a known env carries them).
    domain : (d, 2) array, optional
        The box every feature ranges over (the region cuts it further); default the forest's training range
        ``[lo, lo + scale]``. ``±inf`` leaves a side open.
    timeout : float, default 60
        Seconds for the whole call (all of the property's regions); then ``"unknown"``.

    Returns
    -------
    PropertyResult

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[1, 0, 0], w1=[1.0, 0, 0], w2=[-1.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 2.0]], bias=[0.0, 0.0], n_samples=[10, 4, 6],
    ...     sse=[5, 1, 1], lo=[0, 0], scale=[1, 1], tree_kind=("shared",), tree_action=[-1])
    >>> p = ActionProperty("x below v never 1", Region(linear=[({"x": 1, "v": -1}, "<", 0)]), [1])
    >>> check_property(flat, p, feature_names=["x", "v"]).status
    'proved'
    """
    try:
        import z3
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError('check_property needs z3: pip install "qbsp-rl[verify]".') from exc
    if not isinstance(prop, ActionProperty):
        raise TypeError(f"prop must be an ActionProperty. Got {type(prop).__name__} instead.")
    if isinstance(timeout, bool) or not (isinstance(timeout, (int, float)) and timeout > 0):
        raise ValueError(f"timeout must be a positive number of seconds. Got {timeout!r} instead.")
    t0 = time.perf_counter()
    flat = _as_flat(forest)
    info = getattr(forest, "env_info", None)
    names = list(feature_names) if feature_names is not None else list(
        getattr(info, "feature_names", None) or [f"x[{j}]" for j in range(flat.n_features)])
    if len(names) != flat.n_features:
        raise ValueError(f"feature_names must have one name per feature ({flat.n_features}). Got {len(names)}.")
    anames = action_names if action_names is not None else getattr(info, "action_names", None)
    forbidden = prop.action_indices(anames, flat.n_actions)
    regions = [r.resolved(names) for r in prop.region]
    lo, hi = _domain(flat, domain)
    ef = _ExactForest(flat)
    X = [z3.Real(f"x_{j}") for j in range(flat.n_features)]
    cache = {}
    search = _Search(flat, ef, X, forbidden, t0 + timeout, cache)
    for ri, region in enumerate(regions):
        solver = z3.Solver()
        solver.set("timeout", max(1, int((timeout - (time.perf_counter() - t0)) * 1000)))
        solver.add(_base(X, lo, hi, region, cache))
        status, val = search.run(solver)
        stats = f"{search.checks} solver checks, {search.cells} cells closed"
        if status == "refuted":
            return PropertyResult(prop.name, "refuted", counterexample=val, action=int(flat.act(val)),
                                  region_index=ri, seconds=time.perf_counter() - t0, reason=stats)
        if status == "unknown":
            return PropertyResult(prop.name, "unknown", seconds=time.perf_counter() - t0,
                                  reason=f"{val} after {timeout:g} s ({stats})" if val == "timeout" else val)
    return PropertyResult(prop.name, "proved", seconds=time.perf_counter() - t0,
                          reason=f"{search.checks} solver checks, {search.cells} cells closed")


def _model_value(model, v) -> float:
    import z3

    val = model.eval(v, model_completion=True)
    if z3.is_rational_value(val):
        return float(Fraction(val.numerator_as_long(), val.denominator_as_long()))
    return float(val.approx(20).as_fraction())


# highway-env's properties and the simulation check live next door; importable from here (and qbsp_rl.verify)
from ._highway import highway_properties, property_in_simulation  # noqa: E402
