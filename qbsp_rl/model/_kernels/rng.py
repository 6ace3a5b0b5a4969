"""Explicit random state for kernels: xoshiro256** over a uint64[4] array.

Kernels never touch numba's global generator (style.md): every stream is a state array derived from
the forest's seed with ``numpy.random.SeedSequence``, so a result depends only on the seed, not on the
thread that computed it or on ``n_jobs``.
"""
import numpy as np
from numba import njit

_U11 = np.uint64(11)
_U17 = np.uint64(17)
_U45 = np.uint64(45)
_U7 = np.uint64(7)
_U5 = np.uint64(5)
_U9 = np.uint64(9)
_U64 = np.uint64(64)
_TWO53 = 1.0 / 9007199254740992.0  # 2**-53


def make_state(seed_seq: np.random.SeedSequence) -> np.ndarray:
    """A fresh uint64[4] state from a SeedSequence (never all zero)."""
    s = seed_seq.generate_state(4, np.uint64)
    if not s.any():  # pragma: no cover - probability 2**-256
        s[0] = np.uint64(1)
    return s


@njit(cache=True, nogil=True, inline="always")
def _rotl(x, k):
    return (x << k) | (x >> (_U64 - k))


@njit(cache=True, nogil=True)
def next_u64(s):
    result = _rotl(s[1] * _U5, _U7) * _U9
    t = s[1] << _U17
    s[2] ^= s[0]
    s[3] ^= s[1]
    s[1] ^= s[2]
    s[0] ^= s[3]
    s[2] ^= t
    s[3] = _rotl(s[3], _U45)
    return result


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_U30 = np.uint64(30)
_U27 = np.uint64(27)
_U31 = np.uint64(31)


@njit(cache=True, nogil=True, inline="always")
def _splitmix(x):
    z = (x ^ (x >> _U30)) * _MIX1
    z = (z ^ (z >> _U27)) * _MIX2
    return z ^ (z >> _U31)


@njit(cache=True, nogil=True)
def node_stream(key, q, s):
    """Fill ``s`` (uint64[4]) with the state of the stream of node ``q`` under the 64-bit ``key``: a
    SplitMix64 sequence started at a mix of both (the standard way to seed xoshiro256**). Different
    nodes of one key get unrelated streams, so a node's draws do not depend on the order in which the
    nodes are visited, nor on the thread that visits them."""
    x = _splitmix(np.uint64(key) ^ (np.uint64(q) * _GOLDEN))
    nz = np.uint64(0)
    for i in range(4):
        x = x + _GOLDEN
        s[i] = _splitmix(x)
        nz |= s[i]
    if nz == np.uint64(0):  # pragma: no cover - probability 2**-256
        s[0] = np.uint64(1)


@njit(cache=True, nogil=True)
def uniform(s):
    """U ~ Uniform[0, 1)."""
    return np.float64(next_u64(s) >> _U11) * _TWO53


@njit(cache=True, nogil=True)
def uniform_pos(s):
    """U ~ Uniform(0, 1]: safe for log(U) and for strictly-inside cut offsets."""
    return (np.float64(next_u64(s) >> _U11) + 1.0) * _TWO53


@njit(cache=True, nogil=True)
def exponential(s):
    """E ~ Exp(1)."""
    return -np.log(uniform_pos(s))


@njit(cache=True, nogil=True)
def categorical(s, weights, n):
    """Index in [0, n) drawn proportionally to non-negative ``weights[:n]`` (their sum must be > 0)."""
    total = 0.0
    for i in range(n):
        total += weights[i]
    target = uniform(s) * total
    acc = 0.0
    last = -1
    for i in range(n):
        if weights[i] > 0.0:
            last = i
            acc += weights[i]
            if target < acc:
                return i
    return last  # rounding at the top end


@njit(cache=True, nogil=True)
def standard_normal(s):
    """N(0, 1) by Box-Muller (one draw per call)."""
    u1 = uniform_pos(s)
    u2 = uniform(s)
    return np.sqrt(-2.0 * np.log(u1)) * np.cos(2.0 * np.pi * u2)
