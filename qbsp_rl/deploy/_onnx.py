"""The policy as an ONNX model (:func:`export_onnx`; needs the ``deploy`` extra: ``onnx``).

Design: a tensor-based traversal, every tree at once. The state of the descent is one (n, T) int64 tensor of
node rows, started at the roots; one step gathers each node's cut (``Gather`` over the node tables,
``GatherElements`` over the states' features), evaluates ``w1 * c[f1] + w2 * c[f2] >= b`` with elementwise
``Mul``, ``Add`` and ``GreaterOrEqual`` and moves to ``next + (that, as 0 or 1)``, where a leaf's ``next`` is
itself and its cut ``0 * c + 0 * c >= 1`` is false, so it stays. The graph repeats the step as many times as
the deepest tree is deep. This is the traversal kernel of :mod:`qbsp_rl.model._kernels.predict` written in
tensors: the same operations in the same order, the graph's size grows with the depth rather than the node
count (a per-node decision and path-indicator scheme evaluates every node for every state, and needs a
product or a reduction to find the leaf), and no ``MatMul``, ``Gemm`` or reduction ever touches a cut sum,
a Q-value or the argmax (the one reduction, a sum of ``x - x`` per row that flags non-finite states, is exact in
any order: zeros, or NaN). The leaves' rows are then added to the bias one tree at a time, in tree
order, and the argmax is a chain of ``Greater`` / ``Where`` (the first maximum wins), not ``ArgMax``, whose
tie rule a runtime might implement otherwise.
"""
from __future__ import annotations

import numpy as np

from ._program import Program, check_path, program_of, write_bytes

__all__ = ["export_onnx", "OPSET", "IR_VERSION"]

OPSET = 17  # every op used here is in the default domain at opset 13 or earlier; 17 is widely supported
IR_VERSION = 8  # the IR that opset 17 came with: runtimes older than the onnx package that wrote the file read it

_DTYPES = ("float64", "float32")


def _require_onnx():
    try:
        import onnx
    except ImportError:  # pragma: no cover - depends on the environment
        raise ImportError("export_onnx needs the onnx package: pip install 'qbsp-rl[deploy]'.") from None
    return onnx


def export_onnx(forest, path=None, *, dtype: str = "float64") -> bytes:
    """The policy as an ONNX model (default domain, opset 17, elementwise float64 operations).

    The model has one input ``states`` (n, d) and two outputs: ``q_values`` (n, m) float64, equal to
    ``forest.predict`` exactly, and ``action`` (n,) int64, equal to ``forest.act`` (ties go to the lowest
    index). A state with a NaN or infinite entry gets action ``-1`` and NaN Q-values (the forest raises instead).

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    path : str or path-like, optional
        Also write the model there (atomically).
    dtype : {"float64", "float32"}, default "float64"
        The element type of ``states``. With ``"float32"`` the model casts the states to float64 first (exact),
        so it answers as ``forest.act(states.astype(np.float64))``.

    Returns
    -------
    bytes
        The serialised ``ModelProto``.

    Examples
    --------
    >>> import numpy as np, onnx
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0],
    ...     f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.5, 0, 0], value=[[0, 0], [1, 0], [0, 1]],
    ...     bias=[0, 0], n_samples=np.ones(3), sse=np.zeros(3), lo=[0.0], scale=[1.0])
    >>> model = onnx.load_from_string(export_onnx(flat))
    >>> [i.name for i in model.graph.input], [o.name for o in model.graph.output]
    (['states'], ['q_values', 'action'])
    """
    if dtype not in _DTYPES:
        raise ValueError(f"'dtype' must be one of {_DTYPES}. Got {dtype!r} instead.")
    path = check_path(path)
    p = program_of(forest)
    onnx = _require_onnx()
    model = _model(onnx, p, dtype)
    onnx.checker.check_model(model)
    data = model.SerializeToString()
    if path is not None:
        write_bytes(path, data)
    return data


class _Graph:
    """Nodes and initialisers under generated names."""

    def __init__(self, onnx):
        self.h = onnx.helper
        self.nh = onnx.numpy_helper
        self.nodes, self.inits, self._n = [], [], 0

    def const(self, array, name=None):
        self._n += 1
        name = name or f"c{self._n}"
        self.inits.append(self.nh.from_array(np.asarray(array), name))
        return name

    def op(self, kind, *inputs, **attrs):
        self._n += 1
        out = f"{kind.lower()}{self._n}"
        self.nodes.append(self.h.make_node(kind, list(inputs), [out], **attrs))
        return out


def _model(onnx, p: Program, dtype: str):
    g = _Graph(onnx)
    TP = onnx.TensorProto
    d, m, k, T = p.n_features, p.n_actions, p.n_directions, p.n_trees
    x = "states"
    if dtype == "float32":
        x = g.op("Cast", x, to=TP.DOUBLE)
    # a row with a NaN or infinite entry: x - x is NaN exactly there (0 elsewhere), and a sum with a NaN is NaN
    bad = g.op("IsNaN", g.op("ReduceSum", g.op("Sub", x, x), g.const(np.array([1], np.int64)), keepdims=1))
    n_rows = g.op("Slice", g.op("Shape", x), g.const(np.array([0], np.int64)), g.const(np.array([1], np.int64)))

    # the cut features [x, z]: z_i = ((0.0 + D[i,0] * x_0) + D[i,1] * x_1) + ..., as the kernels sum them
    c = x
    if k:
        z = g.const(np.zeros((1, k)), "zero_row")
        for j in range(d):
            xj = g.op("Slice", x, g.const(np.array([j], np.int64)), g.const(np.array([j + 1], np.int64)),
                      g.const(np.array([1], np.int64)))  # (n, 1)
            z = g.op("Add", z, g.op("Mul", g.const(p.directions[:, j].reshape(1, k).copy()), xj))
        c = g.op("Concat", x, z, axis=1)

    # the descent: leaves loop onto themselves (next = the leaf, cut 0 * c + 0 * c >= 1 false)
    shape_nT = g.op("Concat", n_rows, g.const(np.array([T], np.int64)), axis=0)
    node = g.op("Expand", g.const(p.roots.reshape(1, T).astype(np.int64), "roots"), shape_nT)  # (n, T)
    depth = int(p.depths.max(initial=0))
    if depth:  # (a forest of single leaves has no cut to read: no tables the runtime would drop unused)
        internal = p.left >= 0
        nxt = g.const(np.where(internal, p.left, np.arange(p.left.shape[0])).astype(np.int64), "next")
        f1, f2 = g.const(p.f1.astype(np.int64), "f1"), g.const(p.f2.astype(np.int64), "f2")
        w1, w2, b = g.const(p.w1, "w1"), g.const(p.w2, "w2"), g.const(p.b, "b")
    for _ in range(depth):
        v1 = g.op("Mul", g.op("Gather", w1, node), g.op("GatherElements", c, g.op("Gather", f1, node), axis=1))
        v2 = g.op("Mul", g.op("Gather", w2, node), g.op("GatherElements", c, g.op("Gather", f2, node), axis=1))
        right = g.op("Cast", g.op("GreaterOrEqual", g.op("Add", v1, v2), g.op("Gather", b, node)), to=TP.INT64)
        node = g.op("Add", g.op("Gather", nxt, node), right)

    # Q: the bias, then each tree's leaf row in tree order (the bias broadcast over the n rows)
    rows = g.op("Gather", g.const(p.value, "value"), node, axis=0)  # (n, T, m)
    bias = g.const(p.bias.reshape(1, m).copy(), "bias")
    per_tree = [g.op("Gather", rows, g.const(np.array(t, np.int64)), axis=1) for t in range(T)]  # (n, m) each

    def total(trees):
        q = g.op("Expand", bias, g.op("Concat", n_rows, g.const(np.array([m], np.int64)), axis=0))
        for t in trees:
            q = g.op("Add", q, per_tree[t])
        return q

    q = total(range(T))
    qa = total(int(t) for t in p.act_trees)
    # argmax, ties to the lowest index: best moves to a only where q_a > q_best
    best_q = g.op("Gather", qa, g.const(np.array(0, np.int64)), axis=1)  # (n,)
    best = g.op("Expand", g.const(np.array(0, np.int64)), n_rows)
    for a in range(1, m):
        q_a = g.op("Gather", qa, g.const(np.array(a, np.int64)), axis=1)
        gt = g.op("Greater", q_a, best_q)
        best = g.op("Where", gt, g.const(np.array(a, np.int64)), best)
        best_q = g.op("Where", gt, q_a, best_q)
    nan = g.const(np.array([[np.nan]]), "nan")
    g.nodes.append(g.h.make_node("Where", [bad, nan, q], ["q_values"]))
    g.nodes.append(g.h.make_node("Where", [g.op("Squeeze", bad, g.const(np.array([1], np.int64))),
                                           g.const(np.array(-1, np.int64)), best], ["action"]))

    in_type = TP.FLOAT if dtype == "float32" else TP.DOUBLE
    graph = g.h.make_graph(
        g.nodes, "qbsp_policy",
        [g.h.make_tensor_value_info("states", in_type, ["n", d])],
        [g.h.make_tensor_value_info("q_values", TP.DOUBLE, ["n", m]),
         g.h.make_tensor_value_info("action", TP.INT64, ["n"])],
        initializer=g.inits,
        doc_string=f"Q-BSP tree policy: {d} features, {m} actions, {T} trees, {k} derived features.",
    )
    model = g.h.make_model(graph, opset_imports=[g.h.make_opsetid("", OPSET)], producer_name="qbsp-rl",
                           producer_version=p.version, ir_version=IR_VERSION)
    meta = {"n_features": str(d), "n_actions": str(m), "tie_rule": "lowest index",
            "non_finite_states": "action -1, q_values NaN"}
    if p.feature_names is not None:
        meta["feature_names"] = ",".join(p.feature_names)
    if p.action_names is not None:
        meta["action_names"] = ",".join(p.action_names)
    g.h.set_model_props(model, meta)
    return model
