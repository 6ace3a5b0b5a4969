"""The frozen, flat view of a trained forest: what prediction, export and verification read.

A :class:`FlatForest` is plain arrays with cuts in raw (unscaled) units. It is enough to deploy a
policy (``act`` / ``predict``) without the training state (hulls, window, priors), and it is the one
description that :mod:`qbsp_rl.explain.export` and :mod:`qbsp_rl.verify` read, so none of them re-derive cuts.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field, fields

import numpy as np

from ._file_checks import check_flat_file
from ._kernels import predict as _pk

__all__ = ["FlatForest"]

_F64 = np.dtype(np.float64)
# below this many rows the threaded kernels cost more to start than they save (they give the same numbers)
_PARALLEL_ROWS = 8192


# numba's default threading layer without TBB or OpenMP ("workqueue") aborts the process when two threads
# launch parallel kernels at once: the threaded twins run one call at a time, whoever calls them
_PARALLEL_LOCK = threading.Lock()


def _run(n_jobs: int, twins: tuple, X, *args):
    """One batch kernel call on states X: the serial twin, or (``n_jobs != 1`` and at least
    ``_PARALLEL_ROWS`` rows) the threaded one, one call at a time."""
    serial, parallel = twins
    if n_jobs == 1 or X.shape[0] < _PARALLEL_ROWS:
        return serial(X, *args)
    with _PARALLEL_LOCK:
        return parallel(X, *args)


_INT_FIELDS = ("tree_offset", "left", "f1", "f2")
_FLOAT_FIELDS = ("w1", "w2", "b", "value", "bias", "n_samples", "sse", "lo", "scale")


@dataclass(frozen=True, eq=False)
class FlatForest:
    """Concatenated trees with raw-unit pairwise cuts.

    Node ``k`` of the concatenation is internal iff ``left[k] >= 0``; its children are ``left[k]``
    (taken when ``w1[k] * x[f1[k]] + w2[k] * x[f2[k]] < b[k]``) and ``left[k] + 1`` (otherwise).
    ``x`` is the raw state followed by its derived features, if the forest has any: feature
    ``d + j`` is ``directions[j] @ state`` (:meth:`cut_features`); :meth:`cut_weights` gives every cut
    as one inequality over the raw state.
    Tree ``t`` owns rows ``tree_offset[t]:tree_offset[t + 1]``, its root first.

    The Q-estimate is ``bias + sum_t value[leaf_t(x)]``: ``value[k]`` is the contribution of the
    tree owning ``k`` to each action's Q-value (forest averaging weights already applied), so a
    per-action tree has one non-zero column, a value tree a constant row, a shared tree a full row.
    Internal nodes also carry the value they would have as a leaf (useful for reading the rules).

    Attributes
    ----------
    n_features, n_actions : int
    tree_offset : (T + 1,) int32
    left, f1, f2 : (N,) int32
    w1, w2, b : (N,) float64
    value : (N, n_actions) float64
    bias : (n_actions,) float64
    n_samples : (N,) float64
        Number of window points routed to each node at the last fit.
    sse : (N,) float64
        Sum over those points and the tree's outputs of squared deviations of the tree's targets from
        the node mean (the node's "impurity" mass; a cut's gain is ``sse[k] - sse[L] - sse[R]``).
    lo, scale : (n_features + k,) float64
        The fixed affine map the forest learned in: ``x_scaled = (x - lo) / scale``, for the raw features
        then the k derived ones. A cut's coefficients in scaled units are ``w1 * scale[f1]`` and
        ``w2 * scale[f2]`` (= cos θ, sin θ).
    tree_kind : tuple of str
        Per tree: ``"q"``, ``"advantage"``, ``"value"`` or ``"shared"``.
    tree_action : (T,) int32
        The action a per-action tree regresses, -1 for value and shared trees.
    directions : (k, n_features) float64
        The derived features' coefficients (``QBSPForest(n_directions=...)``); k = 0 (the default) when the
        cuts read raw features only.
    """

    n_features: int
    n_actions: int
    tree_offset: np.ndarray
    left: np.ndarray
    f1: np.ndarray
    f2: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    b: np.ndarray
    value: np.ndarray
    bias: np.ndarray
    n_samples: np.ndarray
    sse: np.ndarray
    lo: np.ndarray
    scale: np.ndarray
    tree_kind: tuple = field(default_factory=tuple)
    tree_action: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    directions: np.ndarray = None

    # the one-state kernel and the dtype it takes, reachable from QBSPForest.act in one attribute look-up
    _act1 = staticmethod(_pk.act_one)
    _f64 = _F64

    def __getstate__(self):  # (pickle / deepcopy) the public fields; the kernels' layouts are rebuilt
        return {f.name: getattr(self, f.name) for f in fields(self)}

    def __setstate__(self, state):
        for name, v in state.items():
            object.__setattr__(self, name, v)
        self.__post_init__()

    def __post_init__(self):
        for name in _INT_FIELDS:
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.int32))
        for name in _FLOAT_FIELDS:
            object.__setattr__(self, name, np.ascontiguousarray(getattr(self, name), dtype=np.float64))
        object.__setattr__(self, "tree_action", np.ascontiguousarray(self.tree_action, dtype=np.int32))
        object.__setattr__(self, "tree_kind", tuple(str(k) for k in self.tree_kind))
        d = int(self.n_features)
        D = np.zeros((0, d)) if self.directions is None else np.asarray(self.directions, dtype=np.float64)
        if D.size == 0:
            D = np.zeros((0, d))
        if D.ndim != 2 or D.shape[1] != d or not np.all(np.isfinite(D)):
            raise ValueError(f"FlatForest.directions must be a finite (k, {d}) array. Got shape {D.shape} instead.")
        object.__setattr__(self, "directions", np.ascontiguousarray(D))
        nc = d + D.shape[0]
        for name in ("lo", "scale"):
            if getattr(self, name).shape != (nc,):
                raise ValueError(f"FlatForest.{name} must have shape ({nc},) (the {d} features and "
                                 f"{D.shape[0]} derived ones). Got {getattr(self, name).shape} instead.")
        n = self.left.shape[0]
        if self.value.shape != (n, self.n_actions):
            raise ValueError(
                f"FlatForest.value must have shape ({n}, {self.n_actions}). Got {self.value.shape} instead."
            )
        if self.tree_offset.shape[0] < 2 or self.tree_offset[-1] != n:
            raise ValueError(
                f"FlatForest.tree_offset must end at the node count {n}. Got {self.tree_offset.tolist()} instead."
            )
        internal = self.left >= 0
        if np.any(self.left[internal] + 1 >= n):
            raise ValueError("FlatForest.left points past the last node.")
        for name in ("f1", "f2"):
            f = getattr(self, name)[internal]
            if f.size and (f.min() < 0 or f.max() >= nc):
                raise ValueError(f"FlatForest.{name} must index features 0..{nc - 1}.")
        self._pack()

    def _pack(self):
        """Build the kernels' layouts (see :mod:`qbsp_rl.model._kernels.predict`): the packed, self-looping
        traversal form, the bit-vector form and the one-state buffer. Private: the public fields and the
        saved format are unchanged."""
        n = self.left.shape[0]
        internal = self.left >= 0
        node_i = np.empty((n, 3), np.int32)
        node_i[:, 0] = np.where(internal, self.left, np.arange(n, dtype=np.int32))
        node_i[:, 1] = np.where(internal, self.f1, 0)
        node_i[:, 2] = np.where(internal, self.f2, 0)
        node_f = np.empty((n, 3))
        node_f[:, 0] = np.where(internal, self.w1, 0.0)
        node_f[:, 1] = np.where(internal, self.w2, 0.0)
        node_f[:, 2] = np.where(internal, self.b, 1.0)
        T = self.n_trees
        tinfo = np.empty((T, 2), np.int64)
        for t in range(T):
            lo, hi = int(self.tree_offset[t]), int(self.tree_offset[t + 1])
            if hi <= lo:
                raise ValueError(f"FlatForest tree {t} has no nodes.")
            depth = 0
            seen = 0
            frontier = [lo]
            while frontier:
                seen += len(frontier)
                if seen > hi - lo:
                    raise ValueError(f"FlatForest tree {t} is not a tree (a node is reached twice).")
                nxt = []
                for k in frontier:
                    if self.left[k] >= 0:
                        c = int(self.left[k])
                        if not (lo <= c and c + 1 < hi):
                            raise ValueError(f"FlatForest tree {t}: node {k}'s children lie outside the tree.")
                        nxt += [c, c + 1]
                if nxt:
                    depth += 1
                frontier = nxt
            tinfo[t] = (lo, depth)
        rows_vary = np.array([np.ptp(self.value[self.tree_nodes(t)], axis=1).max() > 0 for t in range(T)],
                             dtype=bool)
        object.__setattr__(self, "_node_i", node_i)
        object.__setattr__(self, "_node_f", node_f)
        object.__setattr__(self, "_tinfo", tinfo)
        # trees whose every node adds the same amount to all actions cannot change the argmax
        object.__setattr__(self, "_tinfo_act", np.ascontiguousarray(tinfo[rows_vary]))
        self._pack_bitvector(rows_vary)
        # the one-state buffer (features are packed in 16 bits: wider states take the batch path). value and
        # bias become views of its value and bias sections, so every kernel reads one copy of them and an
        # in-place edit of flat.value or flat.bias reaches act and predict alike, as it always did.
        buf = _pk.pack_act_buffer(node_i, node_f, self.value, tinfo[rows_vary], self.bias, self.n_features,
                                  self.directions)
        val_off, bias_off = (int(v) for v in buf.view(np.int64)[4:6])
        m = self.n_actions
        object.__setattr__(self, "_act_buf", buf)
        object.__setattr__(self, "value", buf[val_off:bias_off].reshape(n, m))
        object.__setattr__(self, "bias", buf[bias_off:bias_off + m])

    def _pack_bitvector(self, rows_vary):
        """The bit-vector layout (see :mod:`qbsp_rl.model._kernels.predict`), or None if a tree has > 64 leaves."""
        T = self.n_trees
        if np.max(self.n_leaves_per_tree()) > 64:
            object.__setattr__(self, "_qs", None)
            return
        rows_f, rows_i, masks, leaf_rows, tree = [], [], [], [], np.empty((T, 3), np.int64)
        for t in range(T):
            lo, hi = int(self.tree_offset[t]), int(self.tree_offset[t + 1])
            # leaves numbered left to right; span[k] = (first leaf, leaf count) of the subtree at k
            span = {}
            first_leaf = len(leaf_rows)
            stack = [(lo, False)]
            while stack:
                k, done = stack.pop()
                if self.left[k] < 0:
                    span[k] = (len(leaf_rows), 1)
                    leaf_rows.append(k)
                    continue
                c = int(self.left[k])
                if done:
                    span[k] = (span[c][0], span[c][1] + span[c + 1][1])
                else:
                    stack += [(k, True), (c + 1, False), (c, False)]
            tree[t] = (len(masks), 0, first_leaf)
            for k in range(lo, hi):
                if self.left[k] >= 0 and k in span:  # (rows no root reaches are left out)
                    c = int(self.left[k])
                    start, cnt = span[c]
                    bits = ((1 << cnt) - 1) << (start - first_leaf)
                    mask = ~bits & ((1 << 64) - 1)
                    masks.append(mask - (1 << 64) if mask >= 1 << 63 else mask)
                    rows_f.append((self.w1[k], self.w2[k], self.b[k]))
                    rows_i.append((self.f1[k], self.f2[k]))
            tree[t, 1] = len(masks)
        qs = dict(
            qs_f=np.array(rows_f, np.float64).reshape(-1, 3),
            qs_i=np.array(rows_i, np.int32).reshape(-1, 2),
            qs_mask=np.array(masks, np.int64),
            qs_tree=tree,
            qs_leaf=np.array(leaf_rows, np.int64),
        )
        object.__setattr__(self, "_qs", qs)
        object.__setattr__(self, "_qs_tree_act", np.ascontiguousarray(tree[rows_vary]))

    # ------------------------------------------------------------------ queries
    @property
    def n_trees(self) -> int:
        return int(self.tree_offset.shape[0] - 1)

    def tree_nodes(self, t: int) -> slice:
        """Rows of tree ``t`` in the concatenated arrays."""
        return slice(int(self.tree_offset[t]), int(self.tree_offset[t + 1]))

    @property
    def n_directions(self) -> int:
        """Number k of derived features (linear combinations of the raw state that cuts may read)."""
        return int(self.directions.shape[0])

    def cut_features(self, X) -> np.ndarray:
        """``[X, X @ directions.T]`` (n, n_features + k): the features the cuts read, computed exactly as
        prediction computes them (X itself when there are no derived features)."""
        X, single = self._states(X)
        out = self._cut_x(X)
        return out[0] if single else out

    def _cut_x(self, X):
        return _pk.with_derived(X, self.directions)

    def feature_basis(self) -> np.ndarray:
        """(n_features + k, n_features): row f is cut feature f as a vector over the raw state (the identity's
        rows, then ``directions``)."""
        return np.vstack([np.eye(int(self.n_features)), self.directions])

    def derived_cuts(self) -> np.ndarray:
        """(N,) bool: the internal nodes whose cut reads a derived feature."""
        d = int(self.n_features)
        return (self.left >= 0) & ((self.f1 >= d) | (self.f2 >= d))

    def cut_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Every cut as one inequality over the raw state: ``(W, b)`` with W (N, n_features), b (N,), such
        that internal node k sends x left iff ``W[k] @ x < b[k]`` (up to float rounding: prediction sums
        ``w1 x[f1] + w2 x[f2]`` with derived features computed first). Leaves have ``W[k] = 0``.

        Examples
        --------
        >>> import numpy as np
        >>> flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
        ...     f1=[0, 0, 0], f2=[2, 0, 0], w1=[1.0, 0, 0], w2=[2.0, 0, 0], b=[0.5, 0, 0],
        ...     value=np.zeros((3, 2)), bias=np.zeros(2), n_samples=np.ones(3), sse=np.zeros(3),
        ...     lo=np.zeros(3), scale=np.ones(3), directions=[[1.0, -1.0]])
        >>> W, b = flat.cut_weights()
        >>> W[0].tolist(), float(b[0])
        ([3.0, -2.0], 0.5)
        """
        d = int(self.n_features)
        n = self.left.shape[0]
        basis = self.feature_basis()
        internal = self.left >= 0
        W = np.zeros((n, d))
        W[internal] = (self.w1[internal, None] * basis[self.f1[internal]]
                       + self.w2[internal, None] * basis[self.f2[internal]])
        return W, np.where(internal, self.b, 0.0)

    @property
    def n_features_in_(self) -> int:
        """Number of state features (the same name as on :class:`~qbsp_rl.QBSPForest`)."""
        return int(self.n_features)

    @property
    def n_leaves(self) -> np.ndarray:
        """Leaves of the tree(s) regressing each action, shape (n_actions,), as
        :attr:`QBSPForest.n_leaves <qbsp_rl.QBSPForest.n_leaves>`: the mean over an action's trees,
        shared trees counted for every action, value trees left out (they never change ``act``)."""
        m = self.n_actions
        per = np.zeros(m)
        cnt = np.zeros(m)
        leaves = self.n_leaves_per_tree()
        for t, kind in enumerate(self.tree_kind or ("q",) * self.n_trees):
            if kind == "value":
                continue
            acts = range(m) if (kind == "shared" or self.tree_action.size == 0 or self.tree_action[t] < 0) \
                else [int(self.tree_action[t])]
            for a in acts:
                per[a] += leaves[t]
                cnt[a] += 1
        return per / np.maximum(cnt, 1)

    @property
    def n_leaves_total(self) -> int:
        """Leaves summed over every tree (value trees included)."""
        return int(np.sum(self.left < 0))

    def flat(self) -> "FlatForest":
        """The frozen view of a frozen view is itself (so a consumer can call ``.flat()`` on either)."""
        return self

    def n_leaves_per_tree(self) -> np.ndarray:
        """Leaf count of every tree, shape (T,)."""
        is_leaf = (self.left < 0).astype(np.int64)
        return np.add.reduceat(is_leaf, self.tree_offset[:-1].astype(np.int64))

    def _states(self, X) -> tuple[np.ndarray, bool]:
        X = np.asarray(X, dtype=np.float64)
        single = X.ndim == 1
        if single:
            X = X[None, :]
        if X.ndim != 2 or X.shape[1] != self.n_features:
            raise ValueError(
                f"Expected states of shape (n, {self.n_features}) or ({self.n_features},). Got {X.shape} instead."
            )
        return np.ascontiguousarray(X), single

    def _check(self, X) -> tuple[np.ndarray, bool]:
        X, single = self._states(X)
        if not np.all(np.isfinite(X)):
            raise ValueError("States must be finite. Got NaN or inf.")
        return X, single

    def _q(self, X, n_jobs, for_act):
        """Q-estimates of contiguous float64 states X (the kernels check that they are finite); with
        ``for_act`` the greedy actions instead, from the trees that can change the argmax summed as
        :func:`~qbsp_rl.model._kernels.predict.act_one` sums them."""
        n, m = X.shape[0], self.n_actions
        X = self._cut_x(X)
        qs = self._qs
        if qs is not None:
            out = np.empty((0, m)) if for_act else np.empty((n, m))
            acts = np.empty(n if for_act else 0, np.int64)
            bad = _run(n_jobs, (_pk.qs_predict_serial, _pk.qs_predict_parallel), X, qs["qs_f"], qs["qs_i"],
                       qs["qs_mask"], self._qs_tree_act if for_act else qs["qs_tree"], qs["qs_leaf"], self.value,
                       self.bias, out, acts)
        else:
            out = np.empty((n, m))
            bad = _run(n_jobs, (_pk.predict_serial, _pk.predict_parallel), X, self._node_i, self._node_f,
                       self.value, self._tinfo_act if for_act else self._tinfo, self.bias, out)
            acts = np.argmax(out, axis=1) if for_act else None
        if bad:
            raise ValueError("States must be finite. Got NaN or inf.")
        return acts if for_act else out

    def predict(self, X, *, n_jobs: int = 1) -> np.ndarray:
        """Q-estimates, shape (n, n_actions); a single state (d,) gives (n_actions,)."""
        X, single = self._states(X)
        out = self._q(X, n_jobs, False)
        return out[0] if single else out

    def act(self, X, *, n_jobs: int = 1):
        """Greedy actions (ties to the lowest index); a single state gives an int.

        One state and a batch sum the same trees in the same order, so they agree bit for bit (the value
        tree of an advantage forest, which adds the same number to every action, is left out of both).
        """
        if type(X) is np.ndarray and X.ndim == 1:
            a = self._act1(X if X.dtype is _F64 else X.astype(np.float64), self._act_buf)
            if a >= 0:
                return a
            if a == -1:
                raise ValueError("States must be finite. Got NaN or inf.")
        X, single = self._states(X)  # (raises on a shape mismatch)
        acts = self._q(X, n_jobs, True)
        return int(acts[0]) if single else acts

    def apply(self, X, *, n_jobs: int = 1) -> np.ndarray:
        """Leaf reached in every tree, as a node index local to that tree; shape (n, T)."""
        X, _ = self._check(X)
        out = np.empty((X.shape[0], self.n_trees), dtype=np.int64)
        X = self._cut_x(X)
        _run(n_jobs, (_pk.apply_serial, _pk.apply_parallel), X, self._node_i, self._node_f, self._tinfo, out)
        return out

    # ------------------------------------------------------------------ (de)serialisation helpers
    def to_arrays(self) -> tuple[dict, dict]:
        """(metadata, arrays): JSON-able metadata and a dict of NumPy arrays."""
        meta = {
            "n_features": int(self.n_features),
            "n_actions": int(self.n_actions),
            "tree_kind": list(self.tree_kind),
        }
        arrays = {name: getattr(self, name) for name in _INT_FIELDS + _FLOAT_FIELDS}
        arrays["tree_action"] = self.tree_action
        if self.n_directions:
            arrays["directions"] = self.directions
        return meta, arrays

    @classmethod
    def from_arrays(cls, meta: dict, arrays: dict, *, where: str = "FlatForest.from_arrays") -> "FlatForest":
        """The FlatForest of :meth:`to_arrays` output, every field checked first
        (:func:`~qbsp_rl.model._file_checks.check_flat_file`: a ValueError naming the field)."""
        check_flat_file(meta, arrays, where)
        kw = {name: np.asarray(arrays[name]) for name in _INT_FIELDS + _FLOAT_FIELDS + ("tree_action",)}
        if "directions" in arrays:  # (written only by forests with derived features)
            kw["directions"] = np.asarray(arrays["directions"])
        return cls(
            n_features=int(meta["n_features"]),
            n_actions=int(meta["n_actions"]),
            tree_kind=tuple(meta["tree_kind"]),
            **kw,
        )
