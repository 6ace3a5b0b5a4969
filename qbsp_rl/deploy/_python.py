"""The policy as one dependency-free Python module (:func:`export_python`)."""
from __future__ import annotations

from ._program import Program, check_path, program_of, write_bytes

__all__ = ["export_python"]


def _tuple(values, per_line: int = 6, indent: str = "    ") -> str:
    # repr is the shortest string that reads back as the same double: the module holds the forest's bits
    items = [repr(float(v)) if isinstance(v, float) else repr(v) for v in values]
    if not items:
        return "()"
    lines = [", ".join(items[i:i + per_line]) + "," for i in range(0, len(items), per_line)]
    return "(\n" + "".join(f"{indent}{line}\n" for line in lines) + ")"


def _floats(a):
    return [float(v) for v in a]


def _ints(a):
    return [int(v) for v in a]


def export_python(forest, path=None) -> str:
    """The policy as one dependency-free Python module.

    The module needs only the standard library's ``math`` and runs under ``python -I -S``. It defines
    ``act(x) -> int`` and ``q_values(x) -> list[float]`` for one state (any sequence of
    ``N_FEATURES`` numbers), which reproduce ``forest.act`` bit for bit and ``forest.predict`` exactly: the
    same float64 operations in the same order. A state with a NaN or infinite entry, or of the wrong length,
    raises ``ValueError``, as the forest does.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    path : str or path-like, optional
        Also write the module there (atomically).

    Returns
    -------
    str
        The module's source.

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0],
    ...     f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.5, 0, 0], value=[[0, 0], [1, 0], [0, 1]],
    ...     bias=[0, 0], n_samples=np.ones(3), sse=np.zeros(3), lo=[0.0], scale=[1.0])
    >>> policy = {}
    >>> exec(export_python(flat), policy)
    >>> policy["act"]([0.0]), policy["act"]([0.5]), policy["q_values"]([0.0])
    (0, 1, [1.0, 0.0])
    """
    path = check_path(path)
    p = program_of(forest)
    text = _source(p)
    if path is not None:
        write_bytes(path, text.encode("utf-8"))
    return text


def _source(p: Program) -> str:
    d, m, k = p.n_features, p.n_actions, p.n_directions
    names = "" if p.feature_names is None else "\nFeatures: " + ", ".join(
        f"x[{i}] = {s}" for i, s in enumerate(p.feature_names)) + "."
    actions = "" if p.action_names is None else "\nActions: " + ", ".join(
        f"{i} = {s}" for i, s in enumerate(p.action_names)) + "."
    derived = "" if not k else f"""
    for i in range({k}):
        z = 0.0
        for j in range({d}):
            z += _DIR[i * {d} + j] * c[j]
        c.append(z)"""
    return f'''"""A Q-BSP tree policy, exported by qbsp-rl {p.version} (qbsp_rl.deploy.export_python).

{d} state features, {m} actions, {p.n_trees} trees, {p.left.shape[0]} nodes, {k} derived features.{names}{actions}

act(x) is the greedy action (ties go to the lowest index) and q_values(x) the {m} Q-estimates of one state x,
a sequence of N_FEATURES numbers. Plain Python floats are IEEE doubles and every operation below is the one
qbsp-rl's kernels perform, in the same order, so both answer as the forest does, bit for bit. Standard library
only; runs under ``python -I -S``.
"""
import math

__all__ = ["act", "q_values", "N_FEATURES", "N_ACTIONS"]

N_FEATURES = {d}
N_ACTIONS = {m}

# node n: internal iff _LEFT[n] >= 0; then x goes to _LEFT[n] if _W1[n]*c[_F1[n]] + _W2[n]*c[_F2[n]] < _B[n], else
# to _LEFT[n] + 1 (c: the state, then its derived features). A leaf has _LEFT[n] = -(s + 1), its Q-row _LEAF_Q[s].
_LEFT = {_tuple(_ints(p.left), 16)}
_F1 = {_tuple(_ints(p.f1), 16)}
_F2 = {_tuple(_ints(p.f2), 16)}
_W1 = {_tuple(_floats(p.w1))}
_W2 = {_tuple(_floats(p.w2))}
_B = {_tuple(_floats(p.b))}
_LEAF_Q = (
{"".join(f"    {tuple(_floats(row))!r},{chr(10)}" for row in p.leaf_value)})
_BIAS = {tuple(_floats(p.bias))!r}
_ROOTS = {tuple(_ints(p.roots))!r}
# the trees act sums: those whose rows differ across actions (a constant row cannot change the argmax)
_ACT_TREES = {tuple(_ints(p.act_trees))!r}
# derived feature i = _DIR[i*d + 0]*x[0] + _DIR[i*d + 1]*x[1] + ..., summed left to right
_DIR = {_tuple(_floats(p.directions.ravel()))}


def _features(x):
    """[x, derived features] as floats; ValueError for a wrong length or a NaN or infinite entry."""
    c = [float(v) for v in x]
    if len(c) != {d}:
        raise ValueError(f"Expected a state of {d} numbers. Got {{len(c)}} instead.")
    for v in c:
        if not math.isfinite(v):
            raise ValueError("States must be finite. Got NaN or inf.")
    {derived.strip() if derived else "pass"}
    return c


def _leaf(c, n):
    """The leaf slot the tree rooted at node n sends c to."""
    left, f1, f2, w1, w2, b = _LEFT, _F1, _F2, _W1, _W2, _B
    while True:
        nxt = left[n]
        if nxt < 0:
            return -nxt - 1
        n = nxt + (w1[n] * c[f1[n]] + w2[n] * c[f2[n]] >= b[n])


def q_values(x):
    """The {m} Q-estimates of one state x: the bias, then every tree's leaf row, added in tree order."""
    c = _features(x)
    q = list(_BIAS)
    for root in _ROOTS:
        row = _LEAF_Q[_leaf(c, root)]
        for a in range({m}):
            q[a] += row[a]
    return q


def act(x):
    """The greedy action of one state x (ties go to the lowest index)."""
    c = _features(x)
    q = list(_BIAS)
    for t in _ACT_TREES:
        row = _LEAF_Q[_leaf(c, _ROOTS[t])]
        for a in range({m}):
            q[a] += row[a]
    best = 0
    for a in range(1, {m}):
        if q[a] > q[best]:
            best = a
    return best
'''
