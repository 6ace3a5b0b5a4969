"""Argsort of float64 keys into caller-owned scratch (no allocation): insertion sort for short ranges, a
quicksort on (key, index) for up to ``_QUICK`` keys, a stable LSD radix sort (six 11-bit digits of the
order-preserving integer image) beyond. All three give the same, stable order. numba's
``np.argsort`` allocates and was 5x slower on 10,000 keys here; the posterior proposal sorts every
candidate direction's projections, so this is on the hot path."""
import numpy as np
from numba import njit

_BITS = 11
_NB = 1 << _BITS
_PASSES = 6
_SMALL = 48
_QUICK = 1024


def radix_scratch(N):
    """(k1, k2, i2, hist) scratch for :func:`argsort_into` of up to N keys."""
    return (np.empty(N, np.uint64), np.empty(N, np.uint64), np.empty(N, np.int64),
            np.empty((_PASSES, _NB), np.int64))


@njit(cache=True, nogil=True, inline="always")
def _before(k1, out, i, j):
    """Position i sorts before position j: by key, then by original index (so the order is stable)."""
    return k1[i] < k1[j] or (k1[i] == k1[j] and out[i] < out[j])


@njit(cache=True, nogil=True, inline="always")
def _swap(k1, out, i, j):
    t = k1[i]
    k1[i] = k1[j]
    k1[j] = t
    u = out[i]
    out[i] = out[j]
    out[j] = u


@njit(cache=True, nogil=True)
def _quicksort_pairs(k1, out, n, stack):
    """Sort positions 0..n-1 of (k1, out) by (key, index): introsort-free quicksort with median-of-three
    pivots and insertion sort below 16 elements; ``stack`` holds the pending ranges (2 log2 n entries:
    the larger side is pushed, the smaller one handled first)."""
    top = 0
    lo = 0
    hi = n - 1
    while True:
        while hi - lo >= 16:
            mid = (lo + hi) >> 1
            if _before(k1, out, mid, lo):
                _swap(k1, out, mid, lo)
            if _before(k1, out, hi, lo):
                _swap(k1, out, hi, lo)
            if _before(k1, out, hi, mid):
                _swap(k1, out, hi, mid)
            # pivot (the median) parked at hi - 1; lo <= pivot <= hi already hold
            _swap(k1, out, mid, hi - 1)
            pk = k1[hi - 1]
            pi = out[hi - 1]
            i = lo
            j = hi - 1
            while True:
                i += 1
                while k1[i] < pk or (k1[i] == pk and out[i] < pi):
                    i += 1
                j -= 1
                while pk < k1[j] or (k1[j] == pk and pi < out[j]):
                    j -= 1
                if i >= j:
                    break
                _swap(k1, out, i, j)
            _swap(k1, out, i, hi - 1)
            if i - lo < hi - i:
                stack[top] = i + 1
                stack[top + 1] = hi
                hi = i - 1
            else:
                stack[top] = lo
                stack[top + 1] = i - 1
                lo = i + 1
            top += 2
        for a in range(lo + 1, hi + 1):
            kv = k1[a]
            ov = out[a]
            b = a
            while b > lo and (k1[b - 1] > kv or (k1[b - 1] == kv and out[b - 1] > ov)):
                k1[b] = k1[b - 1]
                out[b] = out[b - 1]
                b -= 1
            k1[b] = kv
            out[b] = ov
        if top == 0:
            return
        top -= 2
        lo = stack[top]
        hi = stack[top + 1]


@njit(cache=True, nogil=True)
def argsort_into(z, n, out, k1, k2, i2, hist):
    """Write into out[:n] a stable argsort of z[:n] (-0.0 sorts before +0.0; no NaN expected)."""
    mask = np.uint64(_NB - 1)
    sign = np.uint64(1) << np.uint64(63)
    if n <= _SMALL:
        # insertion sort on the same integer image (so -0.0 < +0.0 here too)
        zb = z[:n].view(np.uint64)
        for i in range(n):
            b = zb[i]
            kv = ~b if b & sign else b | sign
            j = i
            while j > 0 and k1[j - 1] > kv:
                k1[j] = k1[j - 1]
                out[j] = out[j - 1]
                j -= 1
            k1[j] = kv
            out[j] = i
        return
    if n <= _QUICK:
        # below a few thousand keys, clearing and scanning the 6 x 2048 histogram costs more than sorting
        zb = z[:n].view(np.uint64)
        for i in range(n):
            b = zb[i]
            k1[i] = ~b if b & sign else b | sign
            out[i] = i
        _quicksort_pairs(k1, out, n, i2)
        return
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
