"""Argsort of float64 keys into caller-owned scratch (no allocation): insertion sort for short ranges,
a stable LSD radix sort (six 11-bit digits of the order-preserving integer image) otherwise. numba's
``np.argsort`` allocates and was 5x slower on 10,000 keys here; the posterior proposal sorts every
candidate direction's projections, so this is on the hot path."""
import numpy as np
from numba import njit

_BITS = 11
_NB = 1 << _BITS
_PASSES = 6
_SMALL = 48


def radix_scratch(N):
    """(k1, k2, i2, hist) scratch for :func:`argsort_into` of up to N keys."""
    return (np.empty(N, np.uint64), np.empty(N, np.uint64), np.empty(N, np.int64),
            np.empty((_PASSES, _NB), np.int64))


@njit(cache=True, nogil=True)
def argsort_into(z, n, out, k1, k2, i2, hist):
    """Write into out[:n] a stable argsort of z[:n] (-0.0 sorts before +0.0; no NaN expected)."""
    if n <= _SMALL:
        for i in range(n):
            out[i] = i
        for i in range(1, n):
            j = i
            v = out[i]
            zv = z[v]
            while j > 0 and z[out[j - 1]] > zv:
                out[j] = out[j - 1]
                j -= 1
            out[j] = v
        return
    mask = np.uint64(_NB - 1)
    sign = np.uint64(1) << np.uint64(63)
    hist[:, :] = 0
    zb = z[:n].view(np.uint64)
    for i in range(n):
        b = zb[i]
        if b & sign:
            b = ~b
        else:
            b = b | sign
        k1[i] = b
        out[i] = i
        for p in range(_PASSES):
            hist[p, (b >> np.uint64(p * _BITS)) & mask] += 1
    src_k, dst_k, src_i, dst_i = k1, k2, out, i2
    swapped = False
    for p in range(_PASSES):
        h = hist[p]
        skip = False
        for d in range(_NB):
            if h[d] == n:
                skip = True  # every key has the same digit: this pass would not move anything
                break
            if h[d] != 0:
                break
        if skip:
            continue
        tot = 0
        for d in range(_NB):
            c = h[d]
            h[d] = tot
            tot += c
        sh = np.uint64(p * _BITS)
        for i in range(n):
            b = src_k[i]
            d = (b >> sh) & mask
            pos = h[d]
            h[d] = pos + 1
            dst_k[pos] = b
            dst_i[pos] = src_i[i]
        src_k, dst_k = dst_k, src_k
        src_i, dst_i = dst_i, src_i
        swapped = not swapped
    if swapped:
        for i in range(n):
            out[i] = i2[i]
