"""Batch and single-state prediction over the frozen, flat view of a forest.

The kernels read a packed form of :class:`qbsp_rl.flat.FlatForest` (built once per view):

* ``node_i`` (N, 3) int32: ``[next, f1, f2]`` where ``next`` is the left child of an internal node and
  the node itself for a leaf; ``node_f`` (N, 3) float64: ``[w1, w2, b]``, with ``w1 = w2 = 0, b = 1``
  for a leaf. One descent step is then branch-free for both kinds of node:
  ``k = next[k] + (w1 * x[f1] + w2 * x[f2] >= b)`` (a leaf maps to itself), and a tree is traversed
  with exactly ``depth`` steps. Children sit side by side: the right child is ``left + 1``.
* ``tinfo`` (T, 2) int64: root row and depth of every tree.

Batches are processed tree by tree over blocks of states: the block's descents are independent, so
the CPU overlaps their memory loads instead of waiting on one chain of dependent loads.
"""
import numpy as np
from numba import njit, prange

_BLOCK = 16


def _predict_impl(X, node_i, node_f, value, tinfo, bias, out):
    n = X.shape[0]
    m = value.shape[1]
    n_blocks = (n + _BLOCK - 1) // _BLOCK
    for blk in prange(n_blocks):
        i0 = blk * _BLOCK
        i1 = min(n, i0 + _BLOCK)
        nb = i1 - i0
        ks = np.empty(_BLOCK, np.int64)
        for j in range(nb):
            for a in range(m):
                out[i0 + j, a] = bias[a]
        for t in range(tinfo.shape[0]):
            root = tinfo[t, 0]
            for j in range(nb):
                ks[j] = root
            for _ in range(tinfo[t, 1]):
                for j in range(nb):
                    k = ks[j]
                    v = node_f[k, 0] * X[i0 + j, node_i[k, 1]] + node_f[k, 1] * X[i0 + j, node_i[k, 2]]
                    ks[j] = node_i[k, 0] + (1 if v >= node_f[k, 2] else 0)
            for j in range(nb):
                k = ks[j]
                for a in range(m):
                    out[i0 + j, a] += value[k, a]


# One Python function, two compiled twins (serial / parallel over blocks); results are identical.
predict_serial = njit(cache=True, nogil=True)(_predict_impl)
predict_parallel = njit(cache=True, nogil=True, parallel=True)(_predict_impl)


@njit(cache=True, nogil=True)
def act_one(x, node_i, node_f, value, tinfo, bias):
    """Greedy action for one raw state (ties to the lowest index); -1 if x has a non-finite entry.

    ``tinfo`` may list only the trees that can change the argmax (value trees add the same number to
    every action and are left out by the caller).
    """
    for j in range(x.shape[0]):
        if not np.isfinite(x[j]):
            return -1
    m = value.shape[1]
    q = bias.copy()
    for t in range(tinfo.shape[0]):
        k = tinfo[t, 0]
        for _ in range(tinfo[t, 1]):
            v = node_f[k, 0] * x[node_i[k, 1]] + node_f[k, 1] * x[node_i[k, 2]]
            k = node_i[k, 0] + (1 if v >= node_f[k, 2] else 0)
        for a in range(m):
            q[a] += value[k, a]
    best = 0
    for a in range(1, m):
        if q[a] > q[best]:
            best = a
    return best


def _apply_impl(X, node_i, node_f, tinfo, out):
    for i in prange(X.shape[0]):
        for t in range(tinfo.shape[0]):
            k = tinfo[t, 0]
            for _ in range(tinfo[t, 1]):
                v = node_f[k, 0] * X[i, node_i[k, 1]] + node_f[k, 1] * X[i, node_i[k, 2]]
                k = node_i[k, 0] + (1 if v >= node_f[k, 2] else 0)
            out[i, t] = k - tinfo[t, 0]


apply_serial = njit(cache=True, nogil=True)(_apply_impl)
apply_parallel = njit(cache=True, nogil=True, parallel=True)(_apply_impl)
