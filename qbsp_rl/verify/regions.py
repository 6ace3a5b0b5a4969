"""The policy as regions: where each action wins, as exact polytopes.

The forest's greedy action is constant on each cell of the overlay of its policy trees' leaves (the
value tree never changes it). :func:`policy_regions` cuts a bounding box by the cuts that matter,
one at a time and only where the action is not yet decided (the shallowest undecided cut first),
so a region is split only when the action differs inside it. Each region is a polytope kept as its
vertices; its printed constraints are its facets (constraints met by at least ``d`` vertices),
so redundant cuts on its path are dropped. Regions are not merged across branches: two regions
with the same action that touch are listed separately.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model._reading import _as_flat
from ._reach import FloatPolicy, _clip

__all__ = ["PolicyRegion", "policy_regions", "export_policy_text", "region_polygons", "plot_policy_regions"]


@dataclass(frozen=True)
class PolicyRegion:
    """One region of the policy.

    Attributes
    ----------
    action : int
    constraints : list of (dict, float, str)
        Facets as ``({feature: coefficient}, bound, op)`` with op ``"<"`` (a cut's true side),
        ``">="`` (its false side), or a box bound (``"<="`` / ``">="`` on one feature). Features are raw
        ones: a cut on a derived feature is given by its dense form over the raw state
        (:meth:`~qbsp_rl.model.flat.FlatForest.cut_weights`, zero coefficients dropped).
    vertices : ndarray (k, d)
    """

    action: int
    constraints: list
    vertices: np.ndarray

    def contains(self, X) -> np.ndarray:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        ok = np.ones(X.shape[0], dtype=bool)
        for coef, bound, op in self.constraints:
            e = sum(c * X[:, f] for f, c in coef.items())
            ok &= {"<": e < bound, ">=": e >= bound, "<=": e <= bound}[op]
        return ok


def _box(flat, bounds):
    d = flat.n_features
    if bounds is None:  # the raw features' training range (lo and scale continue with the derived features')
        lo = np.asarray(flat.lo[:d], dtype=np.float64)
        return lo, lo + np.asarray(flat.scale[:d], dtype=np.float64)
    b = np.asarray(bounds, dtype=np.float64)
    if b.shape != (d, 2) or not np.all(b[:, 0] < b[:, 1]):
        raise ValueError(f"'bounds' must have shape ({d}, 2) with low < high per feature. Got {b.tolist()} instead.")
    return b[:, 0].copy(), b[:, 1].copy()


def policy_regions(forest, bounds=None, *, max_regions: int = 100_000) -> list:
    """The regions of ``bounds`` where each action is greedy.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    bounds : (d, 2) array, optional
        The box of raw states to describe; default ``[lo, lo + scale]`` over the raw features, the range the
        forest was trained on.
    max_regions : int

    Returns
    -------
    list of PolicyRegion
        Together they cover the box; inside a region (up to points within a relative 1e-9 of a
        cut, where two neighbouring regions overlap) every state takes the region's action.

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> cut = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
    ...     lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1])
    >>> [(r.action, r.constraints) for r in policy_regions(cut)]
    [(1, [({0: 1.0}, 1.0, '<='), ({0: 1.0}, 0.0, '>=')]), (0, [({0: 1.0}, -1.0, '>='), ({0: 1.0}, 0.0, '<')])]
    """
    flat = _as_flat(forest)
    lo, hi = _box(flat, bounds)
    pol = FloatPolicy(flat)
    d = flat.n_features
    derived = flat.derived_cuts()
    depth = {}
    for t in range(flat.n_trees):
        stack = [(int(flat.tree_offset[t]), 0)]
        while stack:
            k, dd = stack.pop()
            depth[k] = dd
            if flat.left[k] >= 0:
                stack += [(int(flat.left[k]), dd + 1), (int(flat.left[k]) + 1, dd + 1)]
    V = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi)], indexing="ij")).reshape(d, -1).T
    # Facet labels: the 2d box bounds, then one per split (cut, side).
    labels = [("box", j, ">=") for j in range(d)] + [("box", j, "<=") for j in range(d)]
    work = [(V, np.hstack([V == lo, V == hi]), {}, list(range(2 * d)))]
    out = []
    while work:
        V, act, forced, cols = work.pop()
        E = V @ pol.W.T
        mag = np.abs(V).max(axis=0)
        gl, gr = pol.sides((E.min(axis=0) + E.max(axis=0)) / 2, (E.max(axis=0) - E.min(axis=0)) / 2, mag)
        for k, left in forced.items():
            gl[k], gr[k] = left, not left
        leaves, undecided = pol.leaves(gl, gr)
        acts = pol.actions(leaves)
        if len(acts) == 1 or not undecided:
            a = acts[0] if len(acts) == 1 else int(flat.act(V.mean(axis=0)))
            facets = [labels[c] for i, c in enumerate(cols) if act[:, i].sum() >= d]
            cons = []
            for kind, k, op in facets:
                if kind == "box":
                    cons.append(({k: 1.0}, float(lo[k] if op == ">=" else hi[k]), op))
                elif derived[k]:
                    # a cut on a derived feature: its dense form over the raw state, zero coefficients dropped
                    cons.append(({int(f): float(pol.W[k, f]) for f in np.flatnonzero(pol.W[k])}, float(flat.b[k]), op))
                else:
                    coef = {}
                    for f, w in ((int(flat.f1[k]), float(flat.w1[k])), (int(flat.f2[k]), float(flat.w2[k]))):
                        coef[f] = coef.get(f, 0.0) + w
                    cons.append((coef, float(flat.b[k]), op))
            out.append(PolicyRegion(int(a), cons, V))
            if len(out) > max_regions:
                raise ValueError(f"More than max_regions={max_regions} regions; pass a smaller 'bounds' or a larger limit.")
            continue
        k = min(undecided, key=depth.__getitem__)
        tol = 1e-9 * (pol.absWt[k] @ mag + pol.absb[k])
        labels_k = len(labels)
        labels += [("cut", k, "<"), ("cut", k, ">=")]
        for g, beta, left, lab in ((pol.W[k], pol.b[k] + tol, True, labels_k),
                                   (-pol.W[k], -pol.b[k] + tol, False, labels_k + 1)):
            cut = _clip(V, act, g, beta)
            if cut is not None:
                work.append((cut[0], cut[1], {**forced, int(k): left}, cols + [lab]))
    return out


def _term(coef, fnames, precision):
    parts = []
    for f, c in coef.items():
        if c == 0:
            continue
        cs = repr(c) if precision is None else f"{c:.{precision}g}"
        parts.append(f"{cs}*{fnames[f]}" if c != 1 else fnames[f])
    return " + ".join(parts).replace("+ -", "- ") or "0"


def export_policy_text(forest, bounds=None, *, feature_names=None, action_names=None, precision=4) -> str:
    """The policy as text: per action, its regions as conjunctions of facets (fewest facets first).

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> cut = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
    ...     lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1])
    >>> print(export_policy_text(cut, feature_names=["x"], action_names=["left", "right"]))
    policy on the box x in [-1, 1]: 2 regions (left: 1, right: 1)
    left if x < 0
    right if x >= 0
    """
    flat = _as_flat(forest)
    lo, hi = _box(flat, bounds)
    fnames = list(feature_names) if feature_names is not None else [f"x[{i}]" for i in range(flat.n_features)]
    anames = list(action_names) if action_names is not None else [str(a) for a in range(flat.n_actions)]
    regions = policy_regions(flat, bounds)
    counts = {a: sum(r.action == a for r in regions) for a in range(flat.n_actions)}
    box = ", ".join(f"{fnames[j]} in [{lo[j]:.{precision or 6}g}, {hi[j]:.{precision or 6}g}]" for j in range(len(lo)))
    lines = [f"policy on the box {box}: {len(regions)} regions ("
             + ", ".join(f"{anames[a]}: {c}" for a, c in counts.items() if c) + ")"]
    for a in range(flat.n_actions):
        rows = []
        for r in regions:
            if r.action != a:
                continue
            rows.append([f"{_term(c, fnames, precision)} {op} {b:.{precision}g}" if precision is not None
                         else f"{_term(c, fnames, None)} {op} {b!r}" for c, b, op in r.constraints
                         if not (len(c) == 1 and op in ("<=", ">=") and _on_box(c, b, lo, hi))])
        for cons in sorted(rows, key=len):  # simplest regions first
            lines.append(f"{anames[a]} if " + (" and ".join(cons) if cons else "anywhere in the box"))
    return "\n".join(lines)


def _on_box(coef, bound, lo, hi):
    (f, c), = coef.items()
    return c == 1.0 and (bound == lo[f] or bound == hi[f])


def region_polygons(forest, dims, x0, box) -> list:
    """(action, polygon) for every policy region in the 2-D slice through ``x0`` spanned by ``dims``.

    ``box`` is ``((umin, umax), (vmin, vmax))`` for the two features; the other features are fixed at
    ``x0``. :func:`plot_policy_regions` draws them.
    """
    from ..explain._partition import _clip as _clip2d

    flat = _as_flat(forest)
    i, j = (int(v) for v in dims)
    x0 = np.asarray(x0, dtype=np.float64)
    b = np.empty((flat.n_features, 2))
    for k in range(flat.n_features):
        pad = 1e-9 * (1.0 + abs(x0[k]))
        b[k] = (x0[k] - pad, x0[k] + pad)
    b[i], b[j] = box[0], box[1]
    out = []
    for r in policy_regions(flat, b):
        (u0, u1), (v0, v1) = box
        poly = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
        for coef, bound, op in r.constraints:
            a = float(coef.get(i, 0.0))
            c2 = float(coef.get(j, 0.0))
            rhs = bound - sum(w * x0[f] for f, w in coef.items() if f not in (i, j))
            if a == 0.0 and c2 == 0.0:
                continue  # a bound on a fixed feature: x0 satisfies it (the slab is inside it)
            poly = _clip2d(poly, a, c2, rhs) if op in ("<", "<=") else _clip2d(poly, -a, -c2, -rhs)
            if len(poly) < 3:
                break
        if len(poly) >= 3:
            out.append((r.action, poly))
    return out


def plot_policy_regions(forest, dims=(0, 1), fixed=None, *, bounds=None, path=None, **kwargs):
    """:func:`qbsp_rl.explain.export.plot_partition` with the policy regions of the slice outlined.

    The regions are drawn thick, in their action's colour, over the trees' leaf cells (thin, black;
    ``show_cells=False`` hides them): where each action wins, without the cells that do not change
    it. ``dims``, ``fixed``, ``bounds`` and ``kwargs`` are :func:`~qbsp_rl.explain.export.plot_partition`'s.

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[1, 0, 0], w1=[1.0, 0, 0], w2=[-1.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 2.0]], bias=[0.0, 0.0], n_samples=[10, 4, 6],
    ...     sse=[5, 1, 1], lo=[0, 0], scale=[1, 1], tree_kind=("shared",), tree_action=[-1])
    >>> fig = plot_policy_regions(flat, resolution=20, show_cells=False)
    >>> len(fig.axes[0].lines)
    2
    """
    from ..explain._partition import _slice, plot_partition

    flat = _as_flat(forest)
    fig = plot_partition(flat, dims, fixed, bounds=bounds, **kwargs)
    ax = fig.axes[0]
    i, j = (int(v) for v in dims)
    x0, box = _slice(flat, i, j, fixed, bounds)
    cmap = ax.images[0].cmap
    for a, poly in region_polygons(flat, (i, j), x0, box):
        xs = [p[0] for p in poly] + [poly[0][0]]
        ys = [p[1] for p in poly] + [poly[0][1]]
        ax.plot(xs, ys, color=cmap(a), linewidth=2.0)
    if path is not None:
        from .._io import atomic_write

        dpi = kwargs.get("dpi", 120)
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight"))
    return fig
