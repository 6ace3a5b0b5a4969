"""Batch and single-state prediction over the frozen, flat view of a forest.

Layout (see :class:`qbsp_rl.flat.FlatForest`): all trees' nodes are concatenated; tree ``t`` owns
rows ``tree_offset[t]:tree_offset[t+1]`` and its root is the first of them. An internal node has
``left >= 0`` and its right child is ``left + 1`` (children are stored side by side), which makes the
descent branch-free: ``k = left[k] + (w1 * x[f1] + w2 * x[f2] >= b)``. Cuts are in raw units.
The prediction is ``bias + sum_t value[leaf_t(x)]``: each node's ``value`` row already holds that
tree's (weighted) contribution to every action's Q-value.
"""
import numpy as np
from numba import njit, prange


@njit(cache=True, nogil=True, inline="always")
def _leaf(root, x, left, f1, f2, w1, w2, b):
    k = root
    while left[k] >= 0:
        go_right = w1[k] * x[f1[k]] + w2[k] * x[f2[k]] >= b[k]
        k = left[k] + np.int32(go_right)
    return k


def _predict_impl(X, tree_offset, left, f1, f2, w1, w2, b, value, bias, out):
    n = X.shape[0]
    m = value.shape[1]
    n_trees = tree_offset.shape[0] - 1
    for i in prange(n):
        x = X[i]
        for a in range(m):
            out[i, a] = bias[a]
        for t in range(n_trees):
            k = _leaf(tree_offset[t], x, left, f1, f2, w1, w2, b)
            for a in range(m):
                out[i, a] += value[k, a]


# One Python function, two compiled twins (serial / parallel); results are identical.
predict_serial = njit(cache=True, nogil=True)(_predict_impl)
predict_parallel = njit(cache=True, nogil=True, parallel=True)(_predict_impl)


@njit(cache=True, nogil=True)
def act_one(x, tree_offset, left, f1, f2, w1, w2, b, value, bias):
    """Greedy action for one raw state (ties to the lowest index); -1 if x has a non-finite entry."""
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            return -1
    m = value.shape[1]
    q = bias.copy()
    for t in range(tree_offset.shape[0] - 1):
        k = _leaf(tree_offset[t], x, left, f1, f2, w1, w2, b)
        for a in range(m):
            q[a] += value[k, a]
    best = 0
    for a in range(1, m):
        if q[a] > q[best]:
            best = a
    return best


def _apply_impl(X, tree_offset, left, f1, f2, w1, w2, b, out):
    for i in prange(X.shape[0]):
        for t in range(tree_offset.shape[0] - 1):
            out[i, t] = _leaf(tree_offset[t], X[i], left, f1, f2, w1, w2, b) - tree_offset[t]


apply_serial = njit(cache=True, nogil=True)(_apply_impl)
apply_parallel = njit(cache=True, nogil=True, parallel=True)(_apply_impl)
