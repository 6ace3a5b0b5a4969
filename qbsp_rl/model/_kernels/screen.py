"""The screened candidate proposal of thinned rates (docs/algorithm.md §8.2): each feature's screening score on
the leaf's subsample, the feature law made from the scores, and M (pair, θ) candidates drawn from it, each with its
exact prior-to-proposal factor, so that the selection of :mod:`.posterior` still targets the paper's posterior.
"""
import numpy as np
from numba import njit

from .rng import categorical, uniform
from .thin import pair_index

SCREEN_UNIFORM = 0.1  # share of the screened candidates whose pair is drawn uniformly (q covers every pair)
SCREEN_BASE_Q = 0.25   # noise baseline of the screening scores: this quantile of the varying features' scores
SCREEN_POWER = 2.0     # screening weight = (score - baseline)_+ ** SCREEN_POWER
SCREEN_FLOOR = 0.05    # share of the screening mass spread evenly over the varying features
SCREEN_AXIS = 0.5      # share of screened angles drawn near an axis, the axis of x_i or x_j by their weights
SCREEN_AXIS_HALF = 0.1  # half-width (radians) of an axis window


@njit(cache=True, nogil=True)
def feature_scores(m, d, sc, out):
    """Each feature's screening score on the gathered subsample: the largest drop of the summed squared error
    of the targets that one axis split on that feature gives (0 for a feature constant there)."""
    mo = sc.sy.shape[1]
    tot = np.zeros(mo)
    for i in range(m):
        for o in range(mo):
            tot[o] += sc.sy[i, o]
    base = 0.0
    for o in range(mo):
        base += tot[o] * tot[o] / m
    left = np.zeros(mo)
    for f in range(d):
        order = np.argsort(sc.sx[f, :m])
        for o in range(mo):
            left[o] = 0.0
        best = 0.0
        for r in range(m - 1):
            q = order[r]
            for o in range(mo):
                left[o] += sc.sy[q, o]
            if sc.sx[f, order[r + 1]] <= sc.sx[f, q]:
                continue  # no split between equal values
            nl = r + 1
            nr = m - nl
            g = 0.0
            for o in range(mo):
                rt = tot[o] - left[o]
                g += left[o] * left[o] / nl + rt * rt / nr
            if g - base > best:
                best = g - base
        out[f] = best


@njit(cache=True, nogil=True)
def screen_weights(d, blo, bhi, pi):
    """Turn the features' screening scores ``pi`` into the screened proposal's feature law, in place: a feature
    constant in the box (``bhi <= blo``) gets 0; the others (score − baseline)_+ ** SCREEN_POWER, the baseline the
    SCREEN_BASE_Q quantile of their scores (the best split a feature that does not matter finds by chance), plus
    an even share SCREEN_FLOOR of the mass, so that every varying feature keeps weight; normalised to sum 1
    (uniform over the varying features when no score stands out)."""
    n_live = 0
    for f in range(d):
        if bhi[f] > blo[f]:
            n_live += 1
    if n_live == 0:
        for f in range(d):
            pi[f] = 1.0 / d
        return
    live = np.empty(n_live)
    k = 0
    for f in range(d):
        if bhi[f] > blo[f]:
            live[k] = pi[f]
            k += 1
    live.sort()
    base = live[min(int(SCREEN_BASE_Q * n_live), n_live - 1)]
    tot = 0.0
    for f in range(d):
        if bhi[f] > blo[f]:
            v = pi[f] - base
            pi[f] = v ** SCREEN_POWER if v > 0.0 else 0.0
            tot += pi[f]
        else:
            pi[f] = 0.0
    even = SCREEN_FLOOR * tot / n_live if tot > 0.0 else 1.0
    tot2 = 0.0
    for f in range(d):
        if bhi[f] > blo[f]:
            pi[f] += even
            tot2 += pi[f]
    for f in range(d):
        pi[f] /= tot2


@njit(cache=True, nogil=True)
def _screened_candidates(w, cfg, perm, a, b, m, fixed_p, fixed_c, fixed_s, r_pilot, rng, sc):
    """The thinned rate's data-aware candidates (docs/algorithm.md §8.2): M = ``cfg.n_candidates`` (pair, θ) from
    q = (1 − ε) q_screen + ε q_uniform, ε = SCREEN_UNIFORM: q_screen draws i, then j ≠ i, ∝ the features'
    screening scores on the subsample (:func:`feature_scores`, floored so that every varying feature keeps mass),
    q_uniform a pair uniformly; θ given the pair follows its box's width. Each candidate's log factor
    ``sc.cand_w`` = log(l_p(θ) / (r̂ q(p, θ))): the prior's density over q's, l_p(θ) the points' projection width,
    r̂ the pilot rate (a common factor: it cancels in the selection and is undone in the weight). The sample
    (box, subsample) must be drawn: ``sc.blo, sc.bhi``, ``sc.sx``."""
    M = cfg.n_candidates
    d = w.X.shape[1]
    P = w.pairs.shape[0]
    pi = sc.fscore
    feature_scores(m, d, sc, pi)
    screen_weights(d, sc.blo, sc.bhi, pi)
    for j in range(M):
        if j == 0 and fixed_p >= 0:
            pp = fixed_p
            i1 = w.pairs[pp, 0]
            i2 = w.pairs[pp, 1]
            c = fixed_c
            s = fixed_s
            wa = sc.bhi[i1] - sc.blo[i1]
            wb = sc.bhi[i2] - sc.blo[i2]
        else:
            if uniform(rng) < SCREEN_UNIFORM:
                pp = min(int(uniform(rng) * P), P - 1)
                i1 = w.pairs[pp, 0]
                i2 = w.pairs[pp, 1]
            else:
                i1 = categorical(rng, pi, d)
                rest = 1.0 - pi[i1]
                if rest <= 0.0:
                    i2 = (i1 + 1) % d
                else:
                    old = pi[i1]
                    pi[i1] = 0.0
                    i2 = categorical(rng, pi, d)
                    pi[i1] = old
                if i2 < i1:
                    i1, i2 = i2, i1
                pp = pair_index(i1, i2, d)
            wa = sc.bhi[i1] - sc.blo[i1]
            wb = sc.bhi[i2] - sc.blo[i2]
            if not wa + wb > 0.0:
                sc.cand_p[j] = pp
                sc.cand_c[j] = 1.0
                sc.cand_s[j] = 0.0
                sc.cand_w[j] = -np.inf  # a pair on which the points do not vary: no line cuts them
                continue
            if uniform(rng) < SCREEN_AXIS:  # near an axis: x_i1's (θ near 0 ≡ π) or x_i2's (θ near π / 2)
                if uniform(rng) * (pi[i1] + pi[i2]) < pi[i1]:
                    theta = (SCREEN_AXIS_HALF * (2.0 * uniform(rng) - 1.0)) % np.pi
                else:
                    theta = 0.5 * np.pi + SCREEN_AXIS_HALF * (2.0 * uniform(rng) - 1.0)
            else:
                phi = np.arccos(1.0 - 2.0 * uniform(rng))
                if uniform(rng) * (wa + wb) < wa:
                    theta = (phi + 0.5 * np.pi) % np.pi
                else:
                    theta = phi
            if theta <= 0.0:
                theta = np.pi
            c = np.cos(theta)
            s = np.sin(theta)
        q_scr = 0.0
        if pi[i1] < 1.0 and pi[i2] < 1.0:
            q_scr = pi[i1] * pi[i2] * (1.0 / (1.0 - pi[i1]) + 1.0 / (1.0 - pi[i2]))
        # θ's proposal density given the pair: the box's width law, mixed with the two axis windows in proportion
        # to the features' weights (a constant feature has weight 0: its window is never taken)
        th = np.arctan2(s, c) % np.pi
        if th <= 0.0:
            th = np.pi
        pab = pi[i1] + pi[i2]
        ga = SCREEN_AXIS * pi[i1] / pab if pab > 0.0 else 0.0
        gb = SCREEN_AXIS * pi[i2] / pab if pab > 0.0 else 0.0
        g = (1.0 - SCREEN_AXIS) * (wa * abs(c) + wb * abs(s)) / (2.0 * (wa + wb)) if wa + wb > 0.0 else 0.0
        if ga > 0.0 and (th <= SCREEN_AXIS_HALF or th > np.pi - SCREEN_AXIS_HALF):
            g += ga / (2.0 * SCREEN_AXIS_HALF)
        if gb > 0.0 and abs(th - 0.5 * np.pi) <= SCREEN_AXIS_HALF:
            g += gb / (2.0 * SCREEN_AXIS_HALF)
        q = ((1.0 - SCREEN_UNIFORM) * q_scr + SCREEN_UNIFORM / P) * g
        zlo = np.inf
        zhi = -np.inf
        for k in range(a, b):
            z = c * w.X[perm[k], i1] + s * w.X[perm[k], i2]
            zlo = min(zlo, z)
            zhi = max(zhi, z)
        sc.cand_p[j] = pp
        sc.cand_c[j] = c
        sc.cand_s[j] = s
        sc.cand_w[j] = np.log((zhi - zlo) / (r_pilot * q)) if (zhi > zlo and q > 0.0) else -np.inf
