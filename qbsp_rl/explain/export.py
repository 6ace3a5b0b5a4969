"""Reading a forest: text rules, JSON, Graphviz DOT and 2-D partition plots.

Everything here reads the frozen :class:`~qbsp_rl.model.flat.FlatForest` (``forest.flat()`` for a
:class:`~qbsp_rl.model.forest.QBSPForest`); no function re-derives a cut. A cut of node ``k`` is printed
as the raw-unit inequality that prediction evaluates, ``w1[k]*x[f1[k]] + w2[k]*x[f2[k]] < b[k]``
(true: left child; false: right child), so a reader who evaluates the printed rules by hand gets
the forest's actions. A forest with derived features (``QBSPForest(n_directions=...)``) prints each
of them once, before the trees, as ``z[j] = D[j, 0]*x[0] + ...`` over the raw features (zero
coefficients dropped, summed left to right as prediction sums them); its cuts then name ``z[j]`` like
any feature. With ``precision=None`` every number is printed with Python's shortest round-trip
``repr``, which makes hand evaluation bit-exact.

Every public function accepts a ``QBSPForest`` (anything with a ``.flat()`` method) or a
``FlatForest``. matplotlib is imported only by :func:`plot_partition`.
"""
from __future__ import annotations

import math

import numpy as np

from ..model._reading import _as_flat, env_info_of, named  # noqa: F401  (env_info_of re-exported)
from ._partition import plot_partition  # noqa: F401  (re-exported)
from ..env_info import KNOWN_ACTION_NAMES, KNOWN_FEATURE_NAMES  # noqa: F401  (re-exported)
from ..model._json import JSON_FORMAT, JSON_VERSION, from_json, to_json  # noqa: F401  (re-exported)
from ..model._load import load_forest  # noqa: F401  (re-exported)
from ..deploy import export_c, export_onnx, export_python  # noqa: F401  (re-exported)
from ..model.flat import FlatForest

__all__ = [
    "export_text",
    "export_graphviz",
    "to_json",
    "from_json",
    "plot_partition",
    "load_forest",
    "KNOWN_FEATURE_NAMES",
    "KNOWN_ACTION_NAMES",
    "env_info_of",
    "export_onnx",
    "export_c",
    "export_python",
]

def _fmt(v: float, precision) -> str:
    v = float(v)
    if precision is None:
        return repr(v)
    return f"{v:.{int(precision)}g}"


def _check_precision(precision):
    if precision is not None and (
        isinstance(precision, bool) or not isinstance(precision, (int, np.integer)) or precision < 1
    ):
        raise ValueError(f"'precision' must be None or an int >= 1. Got {precision!r} instead.")


def _cut_lhs(flat: FlatForest, k: int, fnames, precision) -> str:
    """Left-hand side of node k's cut (``fnames``: the raw features' names, then the derived ones')."""
    return _linear_text([(flat.w1[k], fnames[flat.f1[k]]), (flat.w2[k], fnames[flat.f2[k]])], precision)


def _linear_text(terms, precision) -> str:
    """``w0*n0 + w1*n1 ...`` from (coefficient, name) pairs; a zero coefficient's term is dropped (exact:
    w*x + 0*y == w*x, up to the sign of a zero sum, which no comparison sees)."""
    terms = [(w, n) for w, n in terms if w != 0.0]
    if not terms:
        return "0"
    out = ""
    for i, (w, n) in enumerate(terms):
        neg = math.copysign(1.0, w) < 0
        mag = _fmt(abs(w), precision)
        if i == 0:
            out += f"{'-' if neg else ''}{mag}*{n}"
        else:
            out += f" {'-' if neg else '+'} {mag}*{n}"
    return out


def _derived_names(fnames, k: int) -> list:
    """Names of the k derived features: ``z[0]``, ``z[1]``, ... (primed until none clashes with a raw name)."""
    taken, p = set(fnames), "z"
    while any(f"{p}[{j}]" in taken for j in range(k)):
        p += "'"
    return [f"{p}[{j}]" for j in range(k)]


def _with_derived(flat: FlatForest, fnames, precision):
    """(names of all the features cuts read, one definition line per derived feature)."""
    k, d = flat.n_directions, flat.n_features
    znames = _derived_names(fnames, k)
    defs = [f"{znames[j]} = {_linear_text(list(zip(flat.directions[j], fnames[:d])), precision)}"
            for j in range(k)]
    return list(fnames) + znames, defs


def _cut_text(flat, k, fnames, precision, *, true_branch: bool) -> str:
    op = "<" if true_branch else ">="
    return f"{_cut_lhs(flat, k, fnames, precision)} {op} {_fmt(flat.b[k], precision)}"


def _value_text(row: np.ndarray, anames, precision) -> str:
    """A leaf's contribution: ``Q[a] += v`` (one action), ``Q[:] += v`` (all equal) or ``Q += [..]``."""
    nz = np.flatnonzero(row != 0.0)
    if nz.size == 0:
        return "Q += 0"
    if nz.size == 1 and row.size > 1:
        return f"Q[{anames[nz[0]]}] += {_fmt(row[nz[0]], precision)}"
    if np.all(row == row[0]):
        return f"Q[:] += {_fmt(row[0], precision)}"
    return "Q += [" + ", ".join(_fmt(v, precision) for v in row) + "]"


def _count(v: float) -> str:
    v = float(v)
    return str(int(v)) if v.is_integer() else f"{v:.3g}"


def _tree_title(flat: FlatForest, t: int, anames) -> str:
    kind = flat.tree_kind[t] if t < len(flat.tree_kind) else "tree"
    act = int(flat.tree_action[t]) if t < flat.tree_action.shape[0] else -1
    n_leaves = int(flat.n_leaves_per_tree()[t])
    what = f"{kind} of action {anames[act]}" if act >= 0 else kind
    return f"tree {t} ({what}, {n_leaves} leaves)"


# ---------------------------------------------------------------------------------------- text
def export_text(forest, *, feature_names=None, action_names=None, precision=4, show_samples=True) -> str:
    """The forest as nested if/else rules with raw-unit linear cuts and leaf Q-contributions.

    Each internal node prints two lines, its cut (taken to the left child) and the negated cut
    (taken to the right child), with the child's subtree indented below. A leaf prints what it
    adds to the Q-vector: ``Q[a] += v`` when only action ``a`` is affected (a per-action tree),
    ``Q[:] += v`` when every action gets the same amount (a value tree), ``Q += [v0, v1, ...]``
    otherwise. The Q-vector of a state is the printed bias plus what each tree's leaf adds; the
    greedy action is its argmax, ties to the lowest index. Derived features, if the forest has any,
    are defined after the bias line (``derived feature z[j] = ...``, a sum over the raw features).

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    feature_names : sequence of str, optional
        One per feature; default: the names the forest's ``env_info`` records, else ``x[0]``, ``x[1]``, ...
    action_names : sequence of str, optional
        One per action; default: the forest's ``env_info`` names, else ``0``, ``1``, ...
    precision : int or None, default 4
        Significant digits of every number; ``None`` prints the shortest round-trip repr, so the
        rules evaluate bit-exactly to the forest's predictions.
    show_samples : bool, default True
        Append each leaf's training-window count ``(n=...)``.

    Returns
    -------
    str

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[1, 0, 0], w1=[1.0, 0, 0], w2=[-2.0, 0, 0], b=[0.5, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 2.0]], bias=[0.0, 0.0], n_samples=[10, 4, 6],
    ...     sse=[5, 1, 1], lo=[0, 0], scale=[1, 1], tree_kind=("shared",), tree_action=[-1])
    >>> print(export_text(flat, feature_names=["pos", "vel"]))
    Q-BSP forest: 1 trees, 2 features, 2 actions. Q(x) = bias + the rows the leaves below add; action = argmax (ties: lowest).
    bias: Q = [0, 0]
    tree 0 (shared, 2 leaves)
    |--- 1*pos - 2*vel < 0.5
    |   |--- Q[0] += 1  (n=4)
    |--- 1*pos - 2*vel >= 0.5
    |   |--- Q[1] += 2  (n=6)
    """
    _check_precision(precision)
    flat, fnames, anames = named(forest, feature_names, action_names)
    fnames, defs = _with_derived(flat, fnames, precision)
    lines = [
        f"Q-BSP forest: {flat.n_trees} trees, {flat.n_features} features, {flat.n_actions} actions. "
        "Q(x) = bias + the rows the leaves below add; action = argmax (ties: lowest).",
        "bias: Q = [" + ", ".join(_fmt(v, precision) for v in flat.bias) + "]",
    ]
    lines += [f"derived feature {line}" for line in defs]
    for t in range(flat.n_trees):
        lines.append(_tree_title(flat, t, anames))
        # Explicit stack: trees can be deeper than Python's recursion limit allows comfortably.
        stack = [(int(flat.tree_offset[t]), 0, None)]
        while stack:
            k, depth, header = stack.pop()
            pad = "|   " * depth
            if header is not None:
                lines.append(pad + "|--- " + header)
                depth += 1
                pad = "|   " * depth
            if flat.left[k] >= 0:
                lft = int(flat.left[k])
                # Pushed in reverse so the true branch prints first.
                stack.append((lft + 1, depth, _cut_text(flat, k, fnames, precision, true_branch=False)))
                stack.append((lft, depth, _cut_text(flat, k, fnames, precision, true_branch=True)))
            else:
                leaf = _value_text(flat.value[k], anames, precision)
                if show_samples:
                    leaf += f"  (n={_count(flat.n_samples[k])})"
                if header is None:  # a single-leaf tree
                    lines.append("|--- " + leaf)
                else:
                    lines.append(pad + "|--- " + leaf)
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------- DOT
def _dot_escape(s: str) -> str:
    return s.replace("\\", "\\\\").replace('"', '\\"')


def export_graphviz(forest, *, feature_names=None, action_names=None, precision=4, trees=None) -> str:
    """The forest as a Graphviz DOT digraph, one cluster per tree.

    Internal nodes show their cut; the edge labelled ``true`` leads to the side where the cut holds
    (the left child). Leaves show what they add to the Q-vector and their window count. The graph's
    label holds the bias and the definitions of the derived features, if any.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    feature_names, action_names : sequence of str, optional
        Default: the names the forest's ``env_info`` records, else ``x[i]`` and the action indices.
    precision : int or None, default 4
    trees : sequence of int, optional
        Which trees to draw (default all).

    Returns
    -------
    str
        DOT source; render with ``dot -Tpng``.

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[1, 0, 0], w1=[1.0, 0, 0], w2=[-2.0, 0, 0], b=[0.5, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 2.0]], bias=[0.0, 0.0], n_samples=[10, 4, 6],
    ...     sse=[5, 1, 1], lo=[0, 0], scale=[1, 1], tree_kind=("shared",), tree_action=[-1])
    >>> dot = export_graphviz(flat)
    >>> dot.splitlines()[0], dot.count("->")
    ('digraph QBSPForest {', 2)
    """
    _check_precision(precision)
    flat, fnames, anames = named(forest, feature_names, action_names)
    fnames, defs = _with_derived(flat, fnames, precision)
    if trees is None:
        trees = range(flat.n_trees)
    else:
        trees = [int(t) for t in trees]
        bad = [t for t in trees if not 0 <= t < flat.n_trees]
        if bad:
            raise ValueError(f"'trees' must index 0..{flat.n_trees - 1}. Got {bad} instead.")
    out = [
        "digraph QBSPForest {",
        '  node [shape=box, style="rounded,filled", fillcolor="#ffffff", fontname="Helvetica"];',
        '  edge [fontname="Helvetica"];',
        f'  label="{_dot_escape("bias: Q = [" + ", ".join(_fmt(v, precision) for v in flat.bias) + "]")}'
        + "".join("\\n" + _dot_escape(line) for line in defs) + '";',
    ]
    for t in trees:
        out.append(f"  subgraph cluster_{t} {{")
        out.append(f'    label="{_dot_escape(_tree_title(flat, t, anames))}";')
        sl = flat.tree_nodes(t)
        for k in range(sl.start, sl.stop):
            if flat.left[k] >= 0:
                label = _dot_escape(_cut_text(flat, k, fnames, precision, true_branch=True))
                label += f"\\nn={_count(flat.n_samples[k])}"
                out.append(f'    n{k} [label="{label}"];')
                lft = int(flat.left[k])
                out.append(f'    n{k} -> n{lft} [label="true"];')
                out.append(f'    n{k} -> n{lft + 1} [label="false"];')
            else:
                label = _dot_escape(_value_text(flat.value[k], anames, precision))
                label += f"\\nn={_count(flat.n_samples[k])}"
                out.append(f'    n{k} [label="{label}", fillcolor="#e8f0fe"];')
        out.append("  }")
    out.append("}")
    return "\n".join(out)
