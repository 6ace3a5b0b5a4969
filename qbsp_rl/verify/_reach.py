"""Falsification and cell-exact reachable sets of the closed loop ``s' = A s + B[:, a]`` under a forest.

Two procedures run before (and mostly instead of) Z3:

* **Falsification.** The corners of the initial box and uniform samples are simulated in one batch;
  if none violates, a local search climbs the violation margin ``max_t max_r (C s_t - d)_r / (1 + |d_r|)``
  from the best starts (Gaussian steps in the box that grow while they help and shrink when they do
  not, and moves of one coordinate to a face of the box). A start that violates is replayed in
  float64 through ``forest.act`` (the trajectory returned) and in exact rationals (it must violate
  there too).
* **Cell-exact reachable sets.** A node is a polytope of initial states, kept as its vertices,
  whose trajectories took the same actions so far; its states at step ``t`` are the affine image
  ``M s0 + v`` of it, so the vertices give the exact range of every cut and safety row at once.
  When every state of a node takes one action (all reachable leaf combinations agree), the node
  moves one step. When they do not, the node is cut in two by the preimage of the undecided cut
  nearest a root (clipping the vertex polytope), and each half goes on with that cut's side
  fixed. A node that reaches the horizon is proved safe; a node whose range crosses the safety
  boundary is refuted by its most violating vertex, which is a real initial state (replayed). The
  proved nodes are kept, so a longer horizon extends them instead of starting again.

Soundness in floating point. The rounding of ``M``, ``v`` and the states is bounded by an error
vector propagated with the dynamics (a relative 1e-15 per step, several times float64's rounding of
the few operations per entry) and added to every range; a cut counts as decided only if the range
clears it by a relative 1e-9, an action as certain only if it wins every reachable combination of
leaves by a relative 1e-9, and the two halves of a split overlap by that margin. A cut on a derived
feature is the dense row ``W[k]`` over the raw state (:meth:`~qbsp_rl.model.flat.FlatForest.cut_weights`), and
its 1e-9 is relative to ``|w1| |e_f1| + |w2| |e_f2|`` (before cancellation), which bounds both the rounding of
``W[k]`` and the kernel's (the derived feature summed first, then the pair). A proof therefore
covers the exact rational system and its float64 simulation alike. Vertices are computed in
float64; a vertex misplaced by rounding moves a range by far less than the 1e-9 margins.
"""
from __future__ import annotations

import time
from fractions import Fraction

import numpy as np

from ._common import _exact_violation, _first_violation, simulate_linear

_PAD = 1e-12  # relative outward padding of a range (rounding of the range itself)
_CUT_TOL = 1e-9  # relative clearance for a decided cut or a certain action


def _outward(v: Fraction, down: bool) -> float:
    f = float(v)
    if down and Fraction(f) > v:
        f = float(np.nextafter(f, -np.inf))
    if not down and Fraction(f) < v:
        f = float(np.nextafter(f, np.inf))
    return f


def _inward(v: Fraction, up: bool) -> float:
    return _outward(v, down=not up)


class FloatPolicy:
    """The forest's policy trees as dense arrays, for set-based reasoning.

    ``W`` holds every cut over the raw state (:meth:`FlatForest.cut_weights`, derived features expanded).
    ``absWt`` is the magnitude the rounding tolerances scale with: ``|W|`` for a cut on raw features, and
    for a cut on a derived feature the un-cancelled ``|w1| |e_f1| + |w2| |e_f2|`` (``e_f`` the feature as a
    raw-state vector, ``|directions[j]|`` for derived feature j), which bounds the float64 kernel's rounding
    when it computes z_j first and then the pairwise cut, whatever cancels in W.
    """

    def __init__(self, flat):
        self.flat = flat
        W = flat.cut_weights()[0] + 0.0  # + 0.0: no negative zeros (entries no cut touches)
        self.W, self.absW = W, np.abs(W)
        self.absWt = self.absW
        idx = np.flatnonzero(flat.derived_cuts())
        if idx.size:
            basis = np.abs(flat.feature_basis())
            self.absWt = self.absW.copy()
            self.absWt[idx] = (np.abs(flat.w1[idx])[:, None] * basis[flat.f1[idx]]
                               + np.abs(flat.w2[idx])[:, None] * basis[flat.f2[idx]])
        self.b, self.absb = flat.b, np.abs(flat.b)
        self.left = flat.left
        self.value, self.bias = flat.value, flat.bias
        self.m = flat.n_actions
        self.trees = []
        for t in range(flat.n_trees):
            sl = flat.tree_nodes(t)
            rows = flat.value[sl][flat.left[sl] < 0]
            if not np.all(rows == rows[:, :1]):
                self.trees.append(int(flat.tree_offset[t]))
        qmag = float(np.abs(flat.bias).sum()) + sum(
            float(np.abs(flat.value[flat.tree_nodes(t)]).max()) for t in range(flat.n_trees))
        self.qtol = _CUT_TOL * max(qmag, 1e-300)

    def sides(self, centre, radius, mag):
        """Per node: (can go left, can go right) for a set whose cut values lie in centre +- radius."""
        tol = _CUT_TOL * (self.absWt @ mag + self.absb)
        return centre - radius < self.b + tol, centre + radius >= self.b - tol

    def leaves(self, go_left, go_right):
        """Per policy tree, the leaves a set can reach, and the undecided cuts on the way."""
        out, undecided = [], []
        left = self.left
        for root in self.trees:
            stack, leaves = [root], []
            while stack:
                k = stack.pop()
                lk = left[k]
                if lk < 0:
                    leaves.append(k)
                    continue
                gl, gr = go_left[k], go_right[k]
                if gl and gr:
                    undecided.append(k)
                if gl:
                    stack.append(lk)
                if gr:
                    stack.append(lk + 1)
            out.append(leaves)
        return out, undecided

    def actions(self, leaves) -> list:
        """Actions some combination of the reachable leaves can make greedy (a superset of the true ones)."""
        m = self.m
        lo = self.bias[:, None] - self.bias[None, :]
        hi = lo.copy()
        for lv in leaves:
            V = self.value[lv]
            D = V[:, :, None] - V[:, None, :]
            lo = lo + D.min(axis=0)
            hi = hi + D.max(axis=0)
        possible = [a for a in range(m) if all(hi[a, b] >= -self.qtol for b in range(m) if b != a)]
        for a in possible:
            if all(lo[a, b] > self.qtol for b in range(m) if b != a):
                return [a]
        return possible


class Problem:
    """Float64 data of a closed-loop problem (built from the exact :class:`_System`)."""

    def __init__(self, flat, sy):
        self.flat, self.sy = flat, sy
        self.pol = FloatPolicy(flat)
        self.A, self.B, self.C, self.dd = sy.Af, sy.Bf, sy.Cf, sy.ddf
        self.absA, self.absB, self.absC = np.abs(self.A), np.abs(self.B), np.abs(self.C)
        self.T = sy.horizon
        self.lo_out = np.array([_outward(v, True) for v in sy.lo])
        self.hi_out = np.array([_outward(v, False) for v in sy.hi])
        self.lo_in = np.array([_inward(v, True) for v in sy.lo])
        self.hi_in = np.array([_inward(v, False) for v in sy.hi])
        self.lo_in = np.minimum(self.lo_in, self.hi_in)


# ---------------------------------------------------------------------------------------- falsification
def _batch_margins(pb: Problem, X0, horizon):
    """Per start: max over t <= horizon of the violation margin, and the first violating step (-1)."""
    X = np.array(X0, dtype=np.float64)
    n = X.shape[0]
    best = np.full(n, -np.inf)
    first = np.full(n, -1)
    scale = 1.0 + np.abs(pb.dd)
    for t in range(horizon + 1):
        marg = ((X @ pb.C.T - pb.dd) / scale).max(axis=1)
        newly = (marg > 0) & (first < 0)
        first[newly] = t
        best = np.maximum(best, marg)
        if t < horizon:
            a = pb.flat.act(X)
            X = X @ pb.A.T + pb.B[:, a].T
    return best, first


def _confirm(pb: Problem, ef, s0):
    """Replay a start in float64 and in exact rationals; (states, actions, step) if both violate
    within ``pb.T`` steps."""
    states, actions = simulate_linear(pb.flat, pb.A, pb.B, s0, pb.T)
    step = _first_violation(states, pb.C, pb.dd)
    if step is None:
        return None
    sy = pb.sy
    s = [Fraction(float(v)) for v in s0]
    ex = [s]
    for _ in range(step):
        a = ef.act(s)
        s = [sum((sy.A[i][j] * s[j] for j in range(sy.d)), Fraction(0)) + sy.B[i][a] for i in range(sy.d)]
        ex.append(s)
    if _exact_violation(sy, ex) is None:
        return None
    return states, actions, step


def falsify(pb: Problem, ef, *, n_samples=20000, n_rounds=40, population=64, seed=0, deadline=None):
    """Search for a counterexample by simulation; returns ((states, actions, step) or None, stats)."""
    rng = np.random.default_rng(seed)
    lo, hi = pb.lo_in, pb.hi_in
    d = lo.shape[0]
    starts = []
    if d <= 12:
        corners = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi)], indexing="ij")).reshape(d, -1).T
        starts.append(corners)
    starts.append(rng.uniform(lo, hi, (int(n_samples), d)))
    X = np.vstack(starts)
    score, first = _batch_margins(pb, X, pb.T)
    stats = {"falsify_starts": int(X.shape[0]), "falsify_sampled_violations": int(np.sum(first >= 0))}
    # Earliest violations first: they refute the shortest horizon, and their exact replays are short.
    order = np.lexsort((-score, np.where(first >= 0, first, np.iinfo(np.int64).max)))
    tried = 0
    for i in order:
        if first[i] < 0 or tried >= 20:
            break
        tried += 1
        hit = _confirm(pb, ef, X[i])
        if hit is not None:
            stats["falsify_phase"] = "sampling"
            return hit, stats
    # Local search on the margin from the best starts.
    k = min(population, X.shape[0])
    top = np.argsort(-score)[:k]
    P, ps = X[top].copy(), score[top].copy()
    sigma = np.full(k, 0.25)
    width = hi - lo
    for r in range(int(n_rounds)):
        if deadline is not None and time.perf_counter() > deadline:
            break
        cand = np.clip(P + rng.normal(0, 1, P.shape) * sigma[:, None] * width, lo, hi)
        # Every fourth round, also try pushing one coordinate to a face of the box.
        if r % 4 == 3:
            j = rng.integers(0, d, k)
            face = np.where(rng.random(k) < 0.5, lo[j], hi[j])
            cand[np.arange(k), j] = face
        cs, cf = _batch_margins(pb, cand, pb.T)
        better = cs > ps
        P[better], ps[better] = cand[better], cs[better]
        sigma = np.where(better, np.minimum(sigma * 1.5, 0.5), np.maximum(sigma * 0.7, 1e-6))
        for i in np.flatnonzero(cf >= 0)[:5]:
            hit = _confirm(pb, ef, cand[i])
            if hit is not None:
                stats["falsify_phase"] = f"local search, round {r + 1}"
                return hit, stats
    stats["falsify_best_margin"] = float(ps.max()) if ps.size else float("-inf")
    return None, stats


# ---------------------------------------------------------------------------------------- reachable sets
def _clip(V, act, g, beta):
    """The polytope conv(V) cut by ``g . x <= beta``, in vertex form.

    ``act[i, j]`` says vertex ``i`` lies on facet ``j``. Kept: the vertices inside; added: the
    crossing of every edge with the hyperplane, an edge being two vertices on opposite sides that
    share at least ``d - 1`` facets (a superset of the true edges, and every such segment lies in the
    polytope, so the hull is exact). Returns (V, act) with the new facet as the last column, or
    None if nothing is left.
    """
    d = V.shape[1]
    val = V @ g - beta
    scale = _CUT_TOL * (np.abs(V) @ np.abs(g) + abs(beta) + 1e-300)
    inside = val <= scale
    if not inside.any():
        return None
    on = np.abs(val) <= scale
    out = ~inside
    newV, newA = [V[inside]], [np.hstack([act[inside], on[inside][:, None]])]
    if out.any():
        ii, oo = np.flatnonzero(inside & ~on), np.flatnonzero(out)
        if ii.size:
            common = act[ii].astype(np.int32) @ act[oo].T.astype(np.int32)
            pi, po = np.nonzero(common >= d - 1)
            if pi.size:
                u, w = V[ii[pi]], V[oo[po]]
                lam = val[ii[pi]] / (val[ii[pi]] - val[oo[po]])
                X = u + lam[:, None] * (w - u)
                A = act[ii[pi]] & act[oo[po]]
                newV.append(X)
                newA.append(np.hstack([A, np.ones((X.shape[0], 1), dtype=bool)]))
    V2, A2 = np.vstack(newV), np.vstack(newA)
    # Merge duplicates (a vertex reached from several edges).
    key = np.round(V2 / (np.abs(V2).max(axis=0) + 1e-300), 12)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = np.asarray(inv).ravel()
    merged = np.zeros((first.size, A2.shape[1]), dtype=bool)
    np.logical_or.at(merged, inv, A2)
    return V2[first], merged


class _Node:
    """Initial states ``conv(V)`` (a polytope inside the box) whose trajectories share one action
    prefix; their state at step ``t`` is ``M s0 + v``, up to ``err`` (a bound on float64 rounding).
    ``seg`` is the node's segment in the proof's split tree (:class:`Segment`)."""

    __slots__ = ("V", "act", "M", "v", "err", "t", "forced", "seg")

    def __init__(self, V, act, M, v, err, t, forced=None, seg=0):
        self.V, self.act, self.M, self.v, self.err, self.t = V, act, M, v, err, t
        # Cuts this node was split by at step t, and the side each half stands for: points in the
        # overlap belong to both halves, and each half follows its own side.
        self.forced = forced or {}
        self.seg = seg


class Segment:
    """One node of the proof's split tree: the initial states it stands for took ``actions`` at
    steps ``t0, t0 + 1, ...``; then (``split`` is a forest node index) the set was cut in two by
    that cut at step ``t0 + len(actions)``, the halves being ``children`` (``(True, i)``: the side
    ``w . x < b``, ``(False, i)``: ``>=``), or it ended (reached the horizon, or was left to Z3 on
    the box ``smt_box``). This is the evidence a certificate of a ``"reach"`` proof carries."""

    __slots__ = ("t0", "actions", "split", "children", "smt_box")

    def __init__(self, t0):
        self.t0, self.actions, self.split, self.children, self.smt_box = int(t0), [], None, [], None


class ProofTree:
    """The split tree of a ``"reach"`` proof, read up to ``horizon`` (the live segment list of the
    prover: a later horizon only appends to it, so the tree cut at ``horizon`` is that proof)."""

    __slots__ = ("segments", "horizon")

    def __init__(self, segments, horizon):
        self.segments, self.horizon = segments, int(horizon)

    def __repr__(self):
        return f"ProofTree({len(self.segments)} segments, horizon {self.horizon})"


class Reach:
    """Cell-exact propagation of the initial box; :meth:`advance` extends to longer horizons.

    A node is a polytope of initial states whose closed-loop trajectories took the same actions so
    far, so its states at step ``t`` are an affine image of it: no over-approximation. Its vertices
    give the exact range of every cut and safety row at once. Where a node's states straddle a cut
    that matters for the action, the node is cut in two by that cut's preimage (the halves overlap
    by a relative 1e-9, so that both the exact and the float64 semantics are covered).
    """

    def __init__(self, pb: Problem, *, max_nodes=200_000):
        self.pb = pb
        self.max_nodes = int(max_nodes)
        d = pb.A.shape[0]
        lo, hi = pb.lo_out, pb.hi_out
        V = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi)], indexing="ij")).reshape(d, -1).T
        act = np.hstack([V == lo, V == hi])
        self.proved = [_Node(V, act, np.eye(d), np.zeros(d), np.zeros(d), 0)]
        self.segments = [Segment(0)]  # the split tree of the proof (the root is the whole box)
        self.whole_smt = False  # set once Z3 has taken the whole box (the tree then proves nothing)
        self.open = []
        self.n_nodes = 1
        self.urnd = 1e-15 * max(d, 1)  # rounding of one float64 matrix-vector step, relative
        flat = pb.flat
        self._depths = {}
        for t in range(flat.n_trees):
            stack = [(int(flat.tree_offset[t]), 0)]
            while stack:
                n, dd = stack.pop()
                self._depths[n] = dd
                if flat.left[n] >= 0:
                    stack += [(int(flat.left[n]), dd + 1), (int(flat.left[n]) + 1, dd + 1)]

    def _states(self, nd):
        return nd.V @ nd.M.T + nd.v

    def _unsafe(self, nd, X):
        pb = self.pb
        Y = X @ pb.C.T
        top = Y.max(axis=0) + pb.absC @ nd.err
        mag = np.abs(X).max(axis=0) + nd.err
        top = top + _PAD * (pb.absC @ mag)
        bad = np.flatnonzero(top > pb.dd)
        if not bad.size:
            return None
        row = int(bad[np.argmax(top[bad] - pb.dd[bad])])
        return row, nd.V[int(np.argmax(Y[:, row]))]

    def _decide(self, nd, X):
        """The node's single action, or the cut to split it by (None: a tie left to Z3)."""
        pol = self.pb.pol
        E = X @ pol.W.T
        e_err = pol.absW @ nd.err
        mag = np.abs(X).max(axis=0) + nd.err
        lo = E.min(axis=0) - e_err
        hi = E.max(axis=0) + e_err
        gl, gr = pol.sides((lo + hi) / 2, (hi - lo) / 2, mag)
        for k, left in nd.forced.items():
            gl[k], gr[k] = left, not left
        leaves, undecided = pol.leaves(gl, gr)
        acts = pol.actions(leaves)
        tol = _CUT_TOL * (pol.absWt @ mag + pol.absb)
        if len(acts) == 1:
            return acts[0], None, tol
        if not undecided:
            return None, None, tol
        # Split by the undecided cut nearest a root: it decides the most below it.
        return None, min(undecided, key=self._depths.__getitem__), tol

    def _step(self, nd, X, a):
        pb = self.pb
        mag = np.abs(X).max(axis=0) + nd.err
        err = pb.absA @ nd.err + self.urnd * (pb.absA @ mag + np.abs(pb.B[:, a]))
        seg = self.segments[nd.seg]
        if seg.t0 + len(seg.actions) == nd.t:  # else: a longer horizon re-walks a recorded step
            seg.actions.append(int(a))
        return _Node(nd.V, nd.act, pb.A @ nd.M, pb.A @ nd.v + pb.B[:, a], err, nd.t + 1, seg=nd.seg)

    def _split(self, nd, k, tol):
        pol = self.pb.pol
        g = pol.W[k] @ nd.M
        beta = float(pol.b[k] - pol.W[k] @ nd.v)
        slack = float(pol.absW[k] @ nd.err) + float(tol[k])
        out = []
        seg = self.segments[nd.seg]
        seg.split = int(k)
        for gg, bb, left in ((g, beta + slack, True), (-g, -beta + slack, False)):
            cut = _clip(nd.V, nd.act, gg, bb)
            if cut is not None:
                self.segments.append(Segment(nd.t))
                seg.children.append((left, len(self.segments) - 1))
                out.append(_Node(cut[0], cut[1], nd.M, nd.v, nd.err, nd.t, {**nd.forced, int(k): left},
                                 seg=len(self.segments) - 1))
        self.n_nodes += len(out)
        return out

    def advance(self, horizon, ef, deadline=None):
        """Prove every node safe up to ``horizon``.

        Returns ``("verified" | "counterexample" | "open" | "timeout" | "budget", trajectory or
        None)``; ``"open"`` means a node may be unsafe but the vertex that violates most does not
        replay (a boundary case, left to Z3).
        """
        work, self.proved = self.proved, []
        self.pb.T = horizon
        while work:
            if deadline is not None and time.perf_counter() > deadline:
                self.proved += work
                return "timeout", None
            if self.n_nodes > self.max_nodes:
                self.proved += work
                return "budget", None
            nd = work.pop()
            X = self._states(nd)
            if nd.t == 0:
                bad = self._unsafe(nd, X)
                if bad is not None:
                    hit = self._replay(bad[1], ef, nd)
                    if hit is not None:
                        return "counterexample", hit
                    self.open.append(nd)
                    continue
            while nd is not None and nd.t < horizon:
                a, k, tol = self._decide(nd, X)
                if a is None:
                    if k is None:  # several actions tie within tolerance: a boundary left to Z3
                        self.open.append(nd)
                    else:
                        work += self._split(nd, k, tol)
                    nd = None
                    break
                nd = self._step(nd, X, a)
                X = self._states(nd)
                bad = self._unsafe(nd, X)
                if bad is not None:
                    hit = self._replay(bad[1], ef, nd)
                    if hit is not None:
                        return "counterexample", hit
                    self.open.append(nd)
                    nd = None
            if nd is not None:
                self.proved.append(nd)
        return ("open" if self.open else "verified"), None

    def _replay(self, s0, ef, nd=None):
        """Replay the most violating vertex, then points pulled slightly into the node: a vertex on a
        split's hyperplane belongs, in float64, to the neighbouring node and may not violate."""
        s0 = np.asarray(s0, dtype=np.float64)
        tries = [s0]
        if nd is not None:
            centre = nd.V.mean(axis=0)
            tries += [s0 + f * (centre - s0) for f in (1e-9, 1e-7, 1e-5, 1e-3, 1e-2, 0.1)]
        for x in tries:
            hit = _confirm(self.pb, ef, np.clip(x, self.pb.lo_in, self.pb.hi_in))
            if hit is not None:
                return hit
        return None
