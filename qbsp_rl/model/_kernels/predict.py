"""Batch and single-state prediction over the frozen, flat view of a forest.

Every kernel takes the same cut decision at a node: go right iff ``w1 * x[f1] + w2 * x[f2] >= b``,
evaluated in float64 as two products and one sum (no fastmath, no fused multiply-add), so all of them
reach the same leaf as the plain reading of :class:`qbsp_rl.model.flat.FlatForest` and as export/Z3. The
Q-estimate is then ``bias`` plus the trees' leaf rows, added in tree order, so batch and single-state
results agree bit for bit.

Three layouts, all built once per view by :meth:`FlatForest._pack`:

* **Bit-vector (QuickScorer-style) batch kernels** ``qs_predict_*`` for forests whose trees have at
  most 64 leaves (every default forest: ``max_leaves="auto"`` is ``max(32, 8 d)``). A tree's leaves are
  numbered left to right; an internal node ``k`` carries ``mask[k]`` = all leaves except those of its
  left subtree. A state starts with all 64 bits set and, for every internal node whose cut sends it
  right, ands in ``mask[k]``; its exit leaf is the lowest bit left (the leftmost leaf not ruled out).
  Every internal node is evaluated for a block of 128 states at once over the block's transposed
  features, four nodes per pass, a loop without dependent loads or branches that the compiler
  vectorises; the cost is the node count, whatever the trees' shape or depth (a deep, unbalanced tree
  costs no more than a balanced one). The same kernel gives the greedy actions directly (batch
  ``act``), without an (n, m) array.
  ``qs_f`` (Ni, 3) float64 ``[w1, w2, b]``, ``qs_i`` (Ni, 2) int32 ``[f1, f2]``, ``qs_mask`` (Ni,)
  int64, ``qs_tree`` (T, 3) int64 ``[first internal row, end row, first leaf]``, ``qs_leaf`` (L,)
  int64: the node row of every leaf, in left-to-right order (values are read from ``value``).
* **Traversal batch kernels** ``predict_*`` (any tree size): ``node_i`` (N, 3) int32
  ``[next, f1, f2]`` where ``next`` is the left child of an internal node and the node itself for a
  leaf; ``node_f`` (N, 3) float64 ``[w1, w2, b]``, with ``w1 = w2 = 0, b = 1`` for a leaf. One descent
  step is then branch-free for both kinds of node: ``k = next[k] + (w1 * x[f1] + w2 * x[f2] >= b)``
  (a leaf maps to itself), and a tree is traversed with exactly ``depth`` steps; ``tinfo`` (T, 2)
  int64 holds the root row and depth of every tree. Blocks of states are interleaved so the CPU
  overlaps their memory loads.
  They serve forests with a tree of more than 64 leaves.
* **One packed buffer for a single state** (``act_one``): dispatching a numba call costs a few
  hundred nanoseconds per array argument, so the state and one float64 buffer are all it takes (see
  :func:`pack_act_buffer`); node records of 32 bytes, two per cache line, and trees descended two at
  a time so the two chains of dependent loads overlap.

**Derived features** (``QBSPForest(n_directions=...)``): a cut may read feature ``f >= d``, the linear
feature ``z = D[f - d] . x`` of the raw state. :func:`cut_features` writes ``[x, D x]`` for a batch (the
batch kernels then read it as states of ``d + k`` features) and :func:`act_one` computes the same sums in
the same order (a plain loop over j, no BLAS), so batch and single-state results still agree bit for bit.

Batch kernels also check that every state is finite (they return the number of non-finite entries),
so the caller makes no extra pass over the states. Batch ``act`` and ``act_one`` sum the same trees
(those that can change the argmax) in the same order, so they agree bit for bit, ties included.
"""
import types

import numpy as np
from numba import njit, prange
from numba.cpython.unsafe.numbers import trailing_zeros

_BLOCK = 16
_QS_BLOCK = 128
_QS_CHUNK = 64  # blocks per parallel task


def _twins(impl):
    """``(serial, parallel)`` compiled from one Python function, each cached under its own name.

    numba keys a cached function by its module, qualified name, first line and bytecode, not by its
    compile options (numba issue #6845): two ``njit(cache=True)`` of the same function, one with
    ``parallel=True``, share one cache index, and whichever twin a process compiles second loads the
    first one's machine code. The serial twin then ran the parallel twin's parfor code (measured: the
    bit-vector kernel at 10-17 M states/s instead of 26-28). Each twin therefore compiles a copy of
    ``impl`` renamed ``<name>_serial`` / ``<name>_parallel``, which gets its own cache files.
    """
    out = []
    for suffix, parallel in (("_serial", False), ("_parallel", True)):
        name = impl.__name__ + suffix
        fn = types.FunctionType(impl.__code__.replace(co_name=name, co_qualname=name), impl.__globals__, name,
                                impl.__defaults__, impl.__closure__)
        fn.__qualname__ = name
        fn.__doc__ = impl.__doc__
        out.append(njit(cache=True, nogil=True, parallel=parallel)(fn))
    return tuple(out)


# ---------------------------------------------------------------------------- bit-vector batch kernels
@njit(cache=True, nogil=True, inline="always")
def _qs_cuts(mk, off, xt, qs_f, qs_i, qs_mask, k, k1):
    """And into mk[off:off + _QS_BLOCK] the masks of internal nodes k..k1-1 whose cut sends the
    block's states right, four (then two, then one) nodes per pass over the block."""
    while k + 3 < k1:
        w1, w2, b = qs_f[k, 0], qs_f[k, 1], qs_f[k, 2]
        f1, f2, m1 = qs_i[k, 0], qs_i[k, 1], qs_mask[k]
        u1, u2, c = qs_f[k + 1, 0], qs_f[k + 1, 1], qs_f[k + 1, 2]
        g1, g2, m2 = qs_i[k + 1, 0], qs_i[k + 1, 1], qs_mask[k + 1]
        v1, v2, e = qs_f[k + 2, 0], qs_f[k + 2, 1], qs_f[k + 2, 2]
        h1, h2, m3 = qs_i[k + 2, 0], qs_i[k + 2, 1], qs_mask[k + 2]
        z1, z2, g = qs_f[k + 3, 0], qs_f[k + 3, 1], qs_f[k + 3, 2]
        l1, l2, m4 = qs_i[k + 3, 0], qs_i[k + 3, 1], qs_mask[k + 3]
        for j in range(_QS_BLOCK):
            mk[off + j] &= (((m1 if w1 * xt[f1, j] + w2 * xt[f2, j] >= b else -1)
                             & (m2 if u1 * xt[g1, j] + u2 * xt[g2, j] >= c else -1))
                            & ((m3 if v1 * xt[h1, j] + v2 * xt[h2, j] >= e else -1)
                               & (m4 if z1 * xt[l1, j] + z2 * xt[l2, j] >= g else -1)))
        k += 4
    while k + 1 < k1:
        w1, w2, b = qs_f[k, 0], qs_f[k, 1], qs_f[k, 2]
        f1, f2, m1 = qs_i[k, 0], qs_i[k, 1], qs_mask[k]
        u1, u2, c = qs_f[k + 1, 0], qs_f[k + 1, 1], qs_f[k + 1, 2]
        g1, g2, m2 = qs_i[k + 1, 0], qs_i[k + 1, 1], qs_mask[k + 1]
        for j in range(_QS_BLOCK):
            mk[off + j] &= ((m1 if w1 * xt[f1, j] + w2 * xt[f2, j] >= b else -1)
                            & (m2 if u1 * xt[g1, j] + u2 * xt[g2, j] >= c else -1))
        k += 2
    if k < k1:
        w1, w2, b = qs_f[k, 0], qs_f[k, 1], qs_f[k, 2]
        f1, f2, m1 = qs_i[k, 0], qs_i[k, 1], qs_mask[k]
        for j in range(_QS_BLOCK):
            mk[off + j] &= m1 if w1 * xt[f1, j] + w2 * xt[f2, j] >= b else -1


@njit(cache=True, nogil=True)
def _qs_chunk(X, qs_f, qs_i, qs_mask, qs_tree, qs_leaf, value, bias, out, acts, ch):
    """Blocks ch * _QS_CHUNK ... of the batch (see :func:`_qs_predict_impl`); the number of non-finite
    entries among their states. A function of its own, so the parallel twin runs the same compiled
    (vectorised) loops as the serial one instead of a parfor body."""
    n, d = X.shape
    m = value.shape[1]
    T = qs_tree.shape[0]
    n_blocks = (n + _QS_BLOCK - 1) // _QS_BLOCK
    stride = _QS_BLOCK + 8  # padded rows: feature rows and mask rows do not alias modulo 4 KiB
    act = acts.shape[0] == n
    # one scratch allocation per chunk of blocks: a block's transposed features, every tree's masks
    work = np.zeros((d + T) * stride + m)
    xt = work[:d * stride].reshape((d, stride))
    mk = work[d * stride:(d + T) * stride].view(np.int64)
    qa = work[(d + T) * stride:]
    nbad = 0
    for blk in range(ch * _QS_CHUNK, min(n_blocks, (ch + 1) * _QS_CHUNK)):
        i0 = blk * _QS_BLOCK
        nb = min(n, i0 + _QS_BLOCK) - i0
        for j in range(nb):
            for f in range(d):
                xt[f, j] = X[i0 + j, f]
        for f in range(d):
            for j in range(nb, _QS_BLOCK):
                xt[f, j] = 0.0  # a short last block: finite padding
            for j in range(_QS_BLOCK):
                nbad += 0 if abs(xt[f, j]) <= 1.7976931348623157e308 else 1  # NaN and inf fail
        for t in range(T):
            off = t * stride
            for j in range(_QS_BLOCK):
                mk[off + j] = -1
            _qs_cuts(mk, off, xt, qs_f, qs_i, qs_mask, qs_tree[t, 0], qs_tree[t, 1])
        # exit leaf = lowest bit left; rows added to the bias in tree order
        if m == 2:
            for j in range(nb):
                s0 = bias[0]
                s1 = bias[1]
                for t in range(T):
                    row = qs_leaf[qs_tree[t, 2] + trailing_zeros(mk[t * stride + j])]
                    s0 += value[row, 0]
                    s1 += value[row, 1]
                if act:
                    acts[i0 + j] = 1 if s1 > s0 else 0
                else:
                    out[i0 + j, 0] = s0
                    out[i0 + j, 1] = s1
        else:
            for j in range(nb):
                for a in range(m):
                    qa[a] = bias[a]
                for t in range(T):
                    row = qs_leaf[qs_tree[t, 2] + trailing_zeros(mk[t * stride + j])]
                    for a in range(m):
                        qa[a] += value[row, a]
                if act:
                    best = 0
                    for a in range(1, m):
                        if qa[a] > qa[best]:
                            best = a
                    acts[i0 + j] = best
                else:
                    for a in range(m):
                        out[i0 + j, a] = qa[a]
    return nbad


def _qs_predict_impl(X, qs_f, qs_i, qs_mask, qs_tree, qs_leaf, value, bias, out, acts):
    """Q-estimates into out (n, m); or, if acts has n rows, only the greedy actions (ties to the lowest
    index) into acts, out then being ignored. Returns the number of non-finite entries of X."""
    n_blocks = (X.shape[0] + _QS_BLOCK - 1) // _QS_BLOCK
    n_chunks = (n_blocks + _QS_CHUNK - 1) // _QS_CHUNK
    bad = 0
    for ch in prange(n_chunks):
        bad += _qs_chunk(X, qs_f, qs_i, qs_mask, qs_tree, qs_leaf, value, bias, out, acts, ch)
    return bad


# One Python function, two compiled twins (serial / parallel over blocks); results are identical.
qs_predict_serial, qs_predict_parallel = _twins(_qs_predict_impl)


# ---------------------------------------------------------------------------- traversal batch kernels
@njit(cache=True, nogil=True)
def _trav_chunk(X, node_i, node_f, value, tinfo, bias, out, ch):
    """Blocks ch * _QS_CHUNK ... of the traversal kernel (blocks of _BLOCK states descended side by
    side, so the CPU overlaps their loads); the number of non-finite states among them."""
    n, d = X.shape
    m = value.shape[1]
    n_blocks = (n + _BLOCK - 1) // _BLOCK
    ks = np.empty(_BLOCK, np.int64)
    nbad = 0
    for blk in range(ch * _QS_CHUNK, min(n_blocks, (ch + 1) * _QS_CHUNK)):
        i0 = blk * _BLOCK
        nb = min(n, i0 + _BLOCK) - i0
        for j in range(nb):
            ok = True
            for f in range(d):
                ok = ok and np.isfinite(X[i0 + j, f])
            if not ok:
                nbad += 1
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
    return nbad


def _predict_impl(X, node_i, node_f, value, tinfo, bias, out):
    """Q-estimates into out (n, m) by traversal; the number of non-finite states of X."""
    n_blocks = (X.shape[0] + _BLOCK - 1) // _BLOCK
    n_chunks = (n_blocks + _QS_CHUNK - 1) // _QS_CHUNK
    bad = 0
    for ch in prange(n_chunks):
        bad += _trav_chunk(X, node_i, node_f, value, tinfo, bias, out, ch)
    return bad


predict_serial, predict_parallel = _twins(_predict_impl)


# ---------------------------------------------------------------------------- one state
# Buffer layout (float64, with an int64 view of the same memory):
#   ints [0:8]         : n_features d (-1: no fast path), n_actions m, number of trees T, node offset,
#                        value offset, bias offset, number of derived features k, their offset
#   float [dir offset + d j : + d] : the coefficients of derived feature j (z_j = D[j] . x)
#   ints [8:8+2T]      : root record and depth of every tree that can change the argmax
#   node record r at node offset + 4 r: [w1, w2, b, (next << 32) | (f1 << 16) | f2]
#                        (a leaf: w1 = w2 = 0, b = 1, next = r, so a step stays there)
#   value row of record r at value offset + m r; bias at bias offset.
_HDR = 8


def pack_act_buffer(node_i, node_f, value, tinfo, bias, n_features, directions=None):
    """The single float64 buffer :func:`act_one` reads (``tinfo``: root and depth of the trees to sum;
    ``directions`` (k, n_features): the derived features' coefficients, if any)."""
    n, m = value.shape
    T = tinfo.shape[0]
    D = np.zeros((0, n_features)) if directions is None else np.asarray(directions, np.float64)
    k = D.shape[0]
    node_off = _HDR + 2 * T
    node_off += node_off % 2  # 16-byte aligned records: two per cache line
    val_off = node_off + 4 * n
    bias_off = val_off + m * n
    dir_off = bias_off + m
    buf = np.zeros(dir_off + D.size)
    bi = buf.view(np.int64)
    fast = n_features + k < 1 << 16
    bi[:8] = (n_features if fast else -1, m, T, node_off, val_off, bias_off, k, dir_off)
    buf[dir_off:] = D.ravel()
    bi[_HDR:_HDR + 2 * T] = np.asarray(tinfo, np.int64).ravel()
    rec = buf[node_off:val_off].reshape(n, 4)
    rec[:, :3] = node_f
    code = (node_i[:, 0].astype(np.int64) << 32) | (node_i[:, 1].astype(np.int64) << 16) | node_i[:, 2]
    bi[node_off:val_off].reshape(n, 4)[:, 3] = code
    buf[val_off:bias_off] = value.ravel()
    buf[bias_off:dir_off] = bias
    return buf


@njit(cache=True, nogil=True, inline="always")
def _step(x, buf, bi, o):
    code = bi[o + 3]
    v = buf[o] * x[(code >> 16) & 0xFFFF] + buf[o + 1] * x[code & 0xFFFF]
    return (code >> 32) + np.int64(v >= buf[o + 2])


@njit(cache=True, nogil=True, inline="always")
def _descend_pair(x, buf, bi, t, T):
    """Leaves (records) of trees t and t + 1 (-1 if t is the last tree), descended side by side."""
    node_off = bi[3]
    k = bi[_HDR + 2 * t]
    if t + 1 < T:
        k2 = bi[_HDR + 2 * t + 2]
        for _ in range(max(bi[_HDR + 2 * t + 1], bi[_HDR + 2 * t + 3])):
            k = _step(x, buf, bi, node_off + 4 * k)
            k2 = _step(x, buf, bi, node_off + 4 * k2)
        return k, k2
    for _ in range(bi[_HDR + 2 * t + 1]):
        k = _step(x, buf, bi, node_off + 4 * k)
    return k, -1


@njit(cache=True, nogil=True)
def act_one(x, buf):
    """Greedy action for one raw state (ties to the lowest index); -1 if x has a non-finite entry,
    -2 if it does not have n_features entries (or the buffer has no fast path).

    Trees are descended two at a time with a fixed number of branch-free steps, so the two chains of
    dependent loads overlap; their rows are added in tree order, as the batch kernels add them.
    """
    bi = buf.view(np.int64)
    d = bi[0]
    if x.shape[0] != d:
        return -2
    for j in range(d):
        if not np.isfinite(x[j]):
            return -1
    k = bi[6]
    if k == 0:
        return _act_core(x, buf, bi)
    xa = np.empty(d + k)
    _augment_row(x, buf[bi[7]:bi[7] + k * d], d, k, xa)
    return _act_core(xa, buf, bi)


@njit(cache=True, nogil=True, inline="always")
def _augment_row(x, dflat, d, k, out):
    """``out = [x, D x]`` for one state, D (k, d) read row-major from ``dflat``; sums in j order."""
    for j in range(d):
        out[j] = x[j]
    for i in range(k):
        z = 0.0
        for j in range(d):
            z += dflat[i * d + j] * x[j]
        out[d + i] = z


def with_derived(X, D):
    """``[X, X D^T]`` (n, d + k) through :func:`cut_features`, or X itself when D has no rows."""
    if D.shape[0] == 0:
        return X
    out = np.empty((X.shape[0], X.shape[1] + D.shape[0]))
    cut_features(np.ascontiguousarray(X, dtype=np.float64), D, out)
    return out


@njit(cache=True, nogil=True)
def cut_features(X, D, out):
    """``out[i] = [X[i], D X[i]]`` (n, d + k): the features the cuts read, summed as :func:`act_one` sums them."""
    n, d = X.shape
    k = D.shape[0]
    dflat = D.ravel()
    for i in range(n):
        _augment_row(X[i], dflat, d, k, out[i])


@njit(cache=True, nogil=True)
def _act_core(x, buf, bi):
    m = bi[1]
    T = bi[2]
    val_off = bi[4]
    bias_off = bi[5]
    if m == 2:  # the common case, without a scratch array
        q0 = buf[bias_off]
        q1 = buf[bias_off + 1]
        for t in range(0, T, 2):
            k, k2 = _descend_pair(x, buf, bi, t, T)
            q0 += buf[val_off + 2 * k]
            q1 += buf[val_off + 2 * k + 1]
            if k2 >= 0:
                q0 += buf[val_off + 2 * k2]
                q1 += buf[val_off + 2 * k2 + 1]
        return 1 if q1 > q0 else 0
    q = np.empty(m)
    for a in range(m):
        q[a] = buf[bias_off + a]
    for t in range(0, T, 2):
        k, k2 = _descend_pair(x, buf, bi, t, T)
        for a in range(m):
            q[a] += buf[val_off + m * k + a]
        if k2 >= 0:
            for a in range(m):
                q[a] += buf[val_off + m * k2 + a]
    best = 0
    for a in range(1, m):
        if q[a] > q[best]:
            best = a
    return best


# ---------------------------------------------------------------------------- leaf indices
def _apply_impl(X, node_i, node_f, tinfo, out):
    for i in prange(X.shape[0]):
        for t in range(tinfo.shape[0]):
            k = tinfo[t, 0]
            for _ in range(tinfo[t, 1]):
                v = node_f[k, 0] * X[i, node_i[k, 1]] + node_f[k, 1] * X[i, node_i[k, 2]]
                k = node_i[k, 0] + (1 if v >= node_f[k, 2] else 0)
            out[i, t] = k - tinfo[t, 0]


apply_serial, apply_parallel = _twins(_apply_impl)
