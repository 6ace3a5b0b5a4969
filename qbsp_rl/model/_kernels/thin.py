"""The BSP prior's lines without a hull per pair: Poisson thinning against the leaf's feature box
(docs/algorithm.md §8, ``split_rate="thinned"``).

A leaf's cut rate is r = Σ_p PE(H_p), the measure of the lines that hit the 2-D hulls of its points, summed
over the P = d(d − 1)/2 feature pairs. The axis box of a pair {i, j} contains its hull, and the lines that hit
the box have the closed-form measure 2 (w_i + w_j), w the features' ranges over the leaf; summed over pairs,
R_B = 2 (d − 1) Σ_i w_i ≥ r ≥ R_B / √2 (each edge of a convex polygon adds |Δx| + |Δy| ≤ √2 × its length to the
box's perimeter). A line drawn from the box's measure (:func:`propose_line`: pair ∝ w_i + w_j, θ ∝ the box's
width in direction θ, u uniform on the box's projection) hits the hull iff the leaf's points lie on both sides
of it (:func:`hits`, O(n) with an early exit and no hull): accepted lines are exact draws from the prior's line
measure, and at least 1 / √2 of the proposals are accepted whatever the data.

What the posterior proposal needs from r comes as estimates: :func:`rate_estimate` (R_B × the accepted
fraction, unbiased), :func:`survival_estimate` (the Poisson estimator of e^{−r Δ}, unbiased, in [0, 1]); the
prior's split time, exactly (:func:`first_hit`, :func:`first_hit_given_hit`). No kernel here reads ``pairs``:
the pair {i, j}, i < j, has index :func:`pair_index` in the lexicographic list the forest builds.
"""
import numpy as np
from numba import njit

from .rng import exponential, uniform, uniform_pos

_PI = np.pi
# The Poisson estimator's proposal rate is GAMMA × R_B: its factors are 1 − 1/GAMMA for a hit, and its relative
# variance about e^{r Δ / GAMMA} − 1 (docs/algorithm.md §8.3)
SURVIVAL_GAMMA = 4.0
# once the running product is below this, the estimate is 0 (a bias of at most this much in e^{−r Δ}; it bounds
# the work of a leaf whose r Δ is large: about 240 hits at GAMMA = 4)
SURVIVAL_FLOOR = 1e-30
PILOT_LINES = 16  # proposals behind a leaf's pilot rate (it steers the split decision only)


@njit(cache=True, nogil=True, inline="always")
def pair_index(i, j, d):
    """Index of the pair (i, j), i < j, in the lexicographic list [(0, 1), (0, 2), ..., (d − 2, d − 1)]."""
    return i * (2 * d - i - 1) // 2 + (j - i - 1)


@njit(cache=True, nogil=True)
def leaf_box(X, perm, a, b, lo, hi):
    """Each feature's smallest and largest value over the points perm[a:b] into ``lo``, ``hi``; returns the
    sum of the ranges, Σ w_i (the box rate is 2 (d − 1) Σ w_i)."""
    d = X.shape[1]
    for f in range(d):
        lo[f] = np.inf
        hi[f] = -np.inf
    for i in range(a, b):
        q = perm[i]
        for f in range(d):
            v = X[q, f]
            if v < lo[f]:
                lo[f] = v
            if v > hi[f]:
                hi[f] = v
    tot = 0.0
    for f in range(d):
        if hi[f] > lo[f]:
            tot += hi[f] - lo[f]
    return tot


@njit(cache=True, nogil=True, inline="always")
def box_rate(W, d):
    """R_B = Σ_{i<j} 2 (w_i + w_j) = 2 (d − 1) Σ_i w_i."""
    return 2.0 * (d - 1) * W


@njit(cache=True, nogil=True)
def propose_line(lo, hi, W, rng):
    """A line from the box measure: (i, j, cos θ, sin θ, u) with i < j; the line is cos θ x_i + sin θ x_j = u.

    The pair {i, j} has probability (w_i + w_j) / ((d − 1) W) (i ∝ w_i, then j uniform among the other
    features); θ ∈ (0, π] has density ∝ w_i |cos θ| + w_j |sin θ| (the box's width in direction θ: a mixture of
    |cos| and |sin|); u is uniform on the box's projection.
    """
    d = lo.shape[0]
    target = uniform(rng) * W
    acc = 0.0
    i = -1
    for f in range(d):
        wf = hi[f] - lo[f]
        if wf > 0.0:
            i = f
            acc += wf
            if target < acc:
                break
    j = int(uniform(rng) * (d - 1))
    if j >= d - 1:
        j = d - 2
    if j >= i:
        j += 1
    a = min(i, j)
    b = max(i, j)
    wa = hi[a] - lo[a] if hi[a] > lo[a] else 0.0
    wb = hi[b] - lo[b] if hi[b] > lo[b] else 0.0
    phi = np.arccos(1.0 - 2.0 * uniform(rng))  # density |sin φ| / 2 on [0, π]
    if uniform(rng) * (wa + wb) < wa:
        theta = (phi + 0.5 * _PI) % _PI        # density |cos θ| / 2
    else:
        theta = phi
    if theta <= 0.0:
        theta = _PI
    c = np.cos(theta)
    s = np.sin(theta)
    if c >= 0.0:
        zlo = c * lo[a]
        zhi = c * hi[a]
    else:
        zlo = c * hi[a]
        zhi = c * lo[a]
    if s >= 0.0:
        zlo += s * lo[b]
        zhi += s * hi[b]
    else:
        zlo += s * hi[b]
        zhi += s * lo[b]
    u = zlo + uniform_pos(rng) * (zhi - zlo)
    return a, b, c, s, u


@njit(cache=True, nogil=True)
def hits(X, perm, a, b, i, j, c, s, u):
    """True if the cut c x_i + s x_j < u puts points of perm[a:b] on both sides (the line hits their hull and
    would split them: the same arithmetic as the partition)."""
    left = False
    right = False
    for k in range(a, b):
        q = perm[k]
        if c * X[q, i] + s * X[q, j] < u:
            left = True
        else:
            right = True
        if left and right:
            return True
    return False


@njit(cache=True, nogil=True)
def rate_estimate(X, perm, a, b, lo, hi, W, n_lines, rng):
    """(R_B × accepted / n_lines, accepted): an unbiased estimate of the leaf's rate r from ``n_lines``
    proposals."""
    d = lo.shape[0]
    acc = 0
    for _ in range(n_lines):
        i, j, c, s, u = propose_line(lo, hi, W, rng)
        if hits(X, perm, a, b, i, j, c, s, u):
            acc += 1
    return box_rate(W, d) * acc / n_lines, acc


@njit(cache=True, nogil=True)
def pilot_rate(X, perm, a, b, lo, hi, W, rng):
    """A positive rate estimate that steers the split decision (half a hit when none was seen: the leaf's rate
    is at least R_B / √2 > 0)."""
    d = lo.shape[0]
    r, acc = rate_estimate(X, perm, a, b, lo, hi, W, PILOT_LINES, rng)
    if acc == 0:
        r = box_rate(W, d) * 0.5 / PILOT_LINES
    return r


@njit(cache=True, nogil=True)
def survival_estimate(X, perm, a, b, lo, hi, W, dt, rng):
    """The Poisson estimator of e^{−r dt}: N ~ Poisson(γ R_B dt) box lines, ê = Π (1 − 1/γ)^{hits}.

    E[ê] = exp(−γ R_B dt × (r / R_B) / γ) = e^{−r dt} and 0 <= ê <= 1 (so 1 − ê is an unbiased, non-negative
    estimate of the split probability 1 − e^{−r dt}); γ = SURVIVAL_GAMMA.
    """
    d = lo.shape[0]
    RB = box_rate(W, d)
    if not RB > 0.0 or not dt > 0.0:
        return 1.0
    lam = SURVIVAL_GAMMA * RB
    f = 1.0 - 1.0 / SURVIVAL_GAMMA
    e = 1.0
    t = exponential(rng) / lam
    while t <= dt:
        i, j, c, s, u = propose_line(lo, hi, W, rng)
        if hits(X, perm, a, b, i, j, c, s, u):
            e *= f
            if e < SURVIVAL_FLOOR:
                return 0.0
        t += exponential(rng) / lam
    return e


@njit(cache=True, nogil=True)
def split_probability_estimate(X, perm, a, b, lo, hi, W, dt, r_pilot, rng):
    """An unbiased, non-negative estimate of 1 − e^{−r dt}.

    For small r dt, dt r̂ ê(U dt) (1 − e^{−r dt} = ∫_0^dt r e^{−r s} ds = dt E_U[r e^{−r U dt}], with independent
    unbiased r̂ and ê): its relative error stays bounded as r dt → 0, where 1 − ê(dt) is mostly 0. For large r dt,
    1 − ê(dt). Which one is chosen from the pilot rate, before either is drawn, so both are unbiased.
    """
    if r_pilot * dt <= 1.0:
        r_hat, _ = rate_estimate(X, perm, a, b, lo, hi, W, PILOT_LINES, rng)
        if r_hat <= 0.0:
            return 0.0
        return dt * r_hat * survival_estimate(X, perm, a, b, lo, hi, W, uniform(rng) * dt, rng)
    return 1.0 - survival_estimate(X, perm, a, b, lo, hi, W, dt, rng)


@njit(cache=True, nogil=True)
def first_hit(X, perm, a, b, lo, hi, W, t0, t1, rng):
    """The prior's first cut of the leaf after t0: (t, i, j, c, s, u), t = +inf when none comes by t1.

    Box lines arrive at rate R_B; the first one that hits the points is the prior's cut (thinning), at the
    prior's split time."""
    d = lo.shape[0]
    RB = box_rate(W, d)
    if not RB > 0.0:
        return np.inf, -1, -1, 0.0, 0.0, 0.0
    t = t0 + exponential(rng) / RB
    while t <= t1:
        i, j, c, s, u = propose_line(lo, hi, W, rng)
        if hits(X, perm, a, b, i, j, c, s, u):
            return t, i, j, c, s, u
        t += exponential(rng) / RB
    return np.inf, -1, -1, 0.0, 0.0, 0.0


@njit(cache=True, nogil=True)
def first_hit_given_hit(X, perm, a, b, lo, hi, W, t0, t1, rng):
    """The prior's first cut time in (t0, t1] given that one comes (R_B > 0 required): the box-line process
    conditioned on at least one proposal in the interval (its first arrival a truncated exponential), kept when
    a proposal hits. Exact; each try succeeds with probability (1 − e^{−r Δ}) / (1 − e^{−R_B Δ}) >= about 1 / √2
    for small Δ and → 1 for large Δ."""
    d = lo.shape[0]
    RB = box_rate(W, d)
    dt = t1 - t0
    p_any = -np.expm1(-RB * dt)
    while True:
        t = t0 - np.log1p(-uniform(rng) * p_any) / RB
        if t > t1:
            t = t1
        while True:
            i, j, c, s, u = propose_line(lo, hi, W, rng)
            if hits(X, perm, a, b, i, j, c, s, u):
                return t
            t += exponential(rng) / RB
            if t > t1:
                break


@njit(cache=True, nogil=True)
def split_weight_estimate(X, perm, a, b, lo, hi, W, dt, r_pilot, screened, rng):
    """The factor of the split branch's weight that multiplies exp(log Ẑ), unbiased: with prior candidates Ẑ is
    unbiased for Z, and this is :func:`split_probability_estimate` (for 1 − e^{−r dt}); with screened ones
    Ẑ = Ŷ / r_pilot, Ŷ unbiased for Y = r Z, and this is r_pilot dt ê(U dt), unbiased for r_pilot (1 − e^{−r dt}) / r
    (docs/algorithm.md §8.3)."""
    if screened:
        return r_pilot * dt * survival_estimate(X, perm, a, b, lo, hi, W, uniform(rng) * dt, rng)
    return split_probability_estimate(X, perm, a, b, lo, hi, W, dt, r_pilot, rng)
