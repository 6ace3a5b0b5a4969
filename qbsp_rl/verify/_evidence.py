"""Evidence of a ``"reach"`` proof, for a certificate that is checked without proving again.

The prover (:class:`qbsp_rl.verify._reach.Reach`) records its split tree of the initial box: each
segment is a set of initial states that took the same actions for some steps and was then cut in two
by one of the forest's cuts (or reached the horizon, or was left to Z3). :func:`build_evidence` turns
that tree into the evidence a certificate carries:

* the tree itself: per segment its first step, the actions its states take, the forest node it is
  split by and its two halves (``w . x < b`` and ``w . x >= b`` at that step, exact complements);
* for every claim the checker will have to make about a segment at a step (a cut of a policy tree
  that all its states pass on one side; a safety row that none of them violates), a vector of
  non-negative multipliers over the segment's path constraints: a hint for an LP-duality bound.

The hints are computed here in float64 from the vertices of each segment's polytope; they are
untrusted. :func:`qbsp_rl.verify.certificate.check_certificate` recomputes every bound from the
forest, the dynamics and the hints in exact rational arithmetic. Any non-negative multipliers
give a valid bound, so a wrong hint can only make the check fail, never make it pass.
"""
from __future__ import annotations

import numpy as np

from ._reach import FloatPolicy, _clip

KIND = "split-tree"
_HINT_TOL = 1e-11  # relative clearance for a cut to be reported decided (the prover uses 1e-9)


def _nnls(N, g, iters=60):
    """min ||N.T @ lam - g|| over lam >= 0 (Lawson-Hanson; N is m x d with m small)."""
    m = N.shape[0]
    lam = np.zeros(m)
    passive = np.zeros(m, dtype=bool)
    for _ in range(iters):
        w = N @ (g - N.T @ lam)
        cand = np.flatnonzero(~passive & (w > 1e-14 * (1 + np.abs(g).sum())))
        if not cand.size:
            break
        passive[cand[np.argmax(w[cand])]] = True
        while True:
            P = np.flatnonzero(passive)
            z = np.zeros(m)
            z[P] = np.linalg.lstsq(N[P].T, g, rcond=None)[0]
            if np.all(z[P] > 0):
                lam = z
                break
            neg = P[z[P] <= 0]
            alpha = np.min(lam[neg] / (lam[neg] - z[neg] + 1e-300))
            lam = lam + alpha * (z - lam)
            passive &= lam > 1e-300
            if not passive.any():
                break
    return lam


class _Cell:
    """A segment's polytope of initial states (vertex form, facet incidence) and its path constraints."""

    __slots__ = ("V", "act", "normals")

    def __init__(self, V, act, normals):
        self.V, self.act, self.normals = V, act, normals  # normals: (n_path, d) in s0 coordinates


def _hint(cell, box_normals, g, vertex):
    """Multipliers over the cell's path constraints for an upper bound of ``g . s0`` over the cell,
    from the facets active at its maximising vertex; sparse list of [index, value]."""
    d = g.shape[0]
    act = cell.act[vertex]
    if not act[2 * d:].any():  # only box faces are active: the box alone gives the bound
        return []
    cols = np.flatnonzero(act)
    N = np.vstack([box_normals, cell.normals])[cols]
    lam = None
    if cols.size == d:  # a simple vertex: g is a non-negative combination of its d facets' normals
        try:
            lam = np.linalg.solve(N.T, g)
        except np.linalg.LinAlgError:
            lam = None
        if lam is not None and not np.all(lam >= -1e-12 * (1 + np.abs(lam).max())):
            lam = None
    if lam is None:
        lam = _nnls(N, g)
    out = []
    for c, v in zip(cols, lam):
        if c >= 2 * d and v > 0:
            out.append([int(c - 2 * d), float(v)])
    return out


def build_evidence(flat, sy, tree) -> dict | None:
    """The JSON-able evidence of a ``"reach"`` proof (None if its tree cannot serve as evidence)."""
    pol = FloatPolicy(flat)
    A, B, C = sy.Af, sy.Bf, sy.Cf
    d = A.shape[0]
    H = tree.horizon
    segs = tree.segments
    lo = np.array([float(v) for v in sy.lo])
    hi = np.array([float(v) for v in sy.hi])
    V = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi)], indexing="ij")).reshape(d, -1).T
    act = np.hstack([V == lo, V == hi])
    box_normals = np.vstack([-np.eye(d), np.eye(d)])
    out = [None] * len(segs)
    # (segment, cell, M, v, path: list of (t, k, left))
    stack = [(0, _Cell(V, act, np.zeros((0, d))), np.eye(d), np.zeros(d), [])]
    while stack:
        i, cell, M, v, path = stack.pop()
        seg = segs[i]
        t0 = seg.t0
        n_act = min(len(seg.actions), max(H - t0, 0))
        t1 = t0 + n_act
        cuts, safe = [], []
        for t in range(t0, t1 + 1):
            X = cell.V @ M.T + v
            if t > t0 or i == 0:
                Y = X @ C.T
                for r in range(C.shape[0]):
                    lam = _hint(cell, box_normals, C[r] @ M, int(np.argmax(Y[:, r])))
                    if lam:
                        safe.append([t, r, lam])
            if t == t1:
                break
            same_step = {k: left for (tt, k, left) in path if tt == t}
            for root in pol.trees:
                todo = [root]
                while todo:
                    k = todo.pop()
                    lk = int(pol.left[k])
                    if lk < 0:
                        continue
                    if k in same_step:
                        left = same_step[k]
                        idx = max(j for j, (tt, kk, _) in enumerate(path) if tt == t and kk == k)
                        cuts.append([t, k, "L" if left else "R", [[idx, 1.0]]])
                        todo.append(lk if left else lk + 1)
                        continue
                    e = X @ pol.W[k]
                    tol = _HINT_TOL * (pol.absWt[k] @ np.abs(X).max(axis=0) + pol.absb[k])
                    g = pol.W[k] @ M
                    if e.max() < pol.b[k] - tol:
                        cuts.append([t, k, "L", _hint(cell, box_normals, g, int(np.argmax(e)))])
                        todo.append(lk)
                    elif e.min() >= pol.b[k] + tol:
                        cuts.append([t, k, "R", _hint(cell, box_normals, -g, int(np.argmin(e)))])
                        todo.append(lk + 1)
                    else:
                        todo += [lk, lk + 1]
            a = seg.actions[t - t0]
            M, v = A @ M, A @ v + B[:, a]
        rec = {"t0": t0, "a": [int(x) for x in seg.actions[:n_act]], "cuts": cuts, "safe": safe}
        if t1 < H:
            if seg.split is not None:
                k = seg.split
                if len(seg.children) != 2:
                    return None  # a half was empty in the prover's (overlapping) split
                g = pol.W[k] @ M
                beta = float(pol.b[k] - pol.W[k] @ v)
                rec["split"] = int(k)
                rec["kids"] = []
                for left, j in seg.children:
                    gg, bb = (g, beta) if left else (-g, -beta)
                    clipped = _clip(cell.V, cell.act, gg, bb)
                    if clipped is None:  # empty in float64: keep a sliver so the hints can be formed
                        clipped = _clip(cell.V, cell.act, gg, bb + 1e-9 * (np.abs(gg).sum() + abs(bb)))
                        if clipped is None:
                            return None
                    normals = np.vstack([cell.normals, gg[None, :]])
                    rec["kids"].append([1 if left else 0, int(j)])
                    stack.append((j, _Cell(clipped[0], clipped[1], normals), M, v, path + [(t1, int(k), bool(left))]))
            elif seg.smt_box is not None:
                blo, bhi = (np.asarray(x, dtype=np.float64) for x in seg.smt_box)
                rec["box"] = [[float(x).hex() for x in blo], [float(x).hex() for x in bhi]]
                inside = []
                for j in range(d):
                    e = np.zeros(d)
                    e[j] = 1.0
                    inside.append([j, 1, _hint(cell, box_normals, e, int(np.argmax(cell.V[:, j])))])
                    inside.append([j, 0, _hint(cell, box_normals, -e, int(np.argmin(cell.V[:, j])))])
                rec["inside"] = inside
            else:
                return None  # the tree does not reach the horizon here: not a proof of it
        out[i] = rec
    # Keep only the segments of this horizon's tree, renumbered in visiting order.
    keep = [i for i, r in enumerate(out) if r is not None]
    new_id = {old: n for n, old in enumerate(keep)}
    segments = []
    for old in keep:
        r = out[old]
        if "kids" in r:
            r["kids"] = [[side, new_id[j]] for side, j in r["kids"]]
        segments.append(r)
    return {"kind": KIND, "version": 1, "horizon": H, "segments": segments}
