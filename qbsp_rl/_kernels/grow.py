"""The BSP process on a global clock (Alg. 1, spec §1.3a) over SMC particles, with conjugate-Normal
marginal likelihoods (spec §2) and the incremental ranking loss (spec §3.2).

A *particle* is a tree whose nodes own contiguous ranges of a point permutation ``perm``; it is a set
of arrays (see :mod:`qbsp_rl._smc` for the Python-side bundle):

  left, right (int32, -1 = leaf), pair (int32), cc, ss, uu (cut: left iff cc*x[d1] + ss*x[d2] < uu),
  tsplit (split time, +inf for leaves), start, end (int64 range in perm), S, Q2 (C, mo) sums of the
  shifted targets and their squares, logm (C,) log marginal likelihood, pe (C, P) projection perimeters,
  rate (C,) cut rate (0 for internal or ineligible leaves; a negative value -r means "not computed
  yet, at most r": see the thinning note in :func:`grow_stage`), perm (N,), pred (N, mo) the posterior
  mean of each point's leaf, rterm (N,) each point's squared rank difference,
  st = [clock, sum of leaf logm, sum of rterm], ist = [n_nodes, n_leaves].

Targets are shifted by the prior mean m0, so the leaf prior is N(0, τ²) in shifted units.
"""
import numpy as np
from numba import njit

from .geometry import convex_hull, perimeter, sample_cut
from .rng import categorical, exponential, uniform

_LOG2PI = np.log(2.0 * np.pi)


@njit(cache=True, nogil=True)
def hull_scratch(N):
    """Scratch arrays for hulls of up to N points: projections, hull output (N + 1), sort work."""
    return np.empty(N), np.empty(N), np.empty(N + 1), np.empty(N + 1), np.empty(N, np.int64)


@njit(cache=True, nogil=True)
def partition_range(perm, a, b, X, d1, d2, c, s, u):
    """Reorder perm[a:b] in place so the points left of the cut (c x_d1 + s x_d2 < u) come first;
    returns the first index of the right part."""
    i = a
    j = b - 1
    while i <= j:
        q = perm[i]
        if c * X[q, d1] + s * X[q, d2] < u:
            i += 1
        else:
            perm[i] = perm[j]
            perm[j] = q
            j -= 1
    return i


@njit(cache=True, nogil=True)
def leaf_logm(n, S, Q2, tau2, sigma2):
    """Σ over outputs of log m(y) for a Normal leaf, prior μ ~ N(0, τ²), noise σ² (spec §2.2)."""
    if n <= 0:
        return 0.0
    total = 0.0
    for o in range(S.shape[0]):
        ybar = S[o] / n
        ssw = max(Q2[o] - S[o] * ybar, 0.0)
        s2 = sigma2[o]
        t2 = tau2[o]
        total += (
            -0.5 * n * (_LOG2PI + np.log(s2))
            - 0.5 * np.log(1.0 + n * t2 / s2)
            - ssw / (2.0 * s2)
            - n * ybar * ybar / (2.0 * (s2 + n * t2))
        )
    return total


@njit(cache=True, nogil=True, inline="always")
def post_mean(n, S_o, tau2_o, sigma2_o):
    """Posterior mean of a leaf (shifted units)."""
    if n <= 0:
        return 0.0
    return (S_o / sigma2_o) / (1.0 / tau2_o + n / sigma2_o)


@njit(cache=True, nogil=True)
def average_ranks(v, out):
    """rank(v)_a = 1 + #{b: v_b > v_a} + ½ #{b ≠ a: v_b = v_a} (1 = best)."""
    m = v.shape[0]
    for a in range(m):
        r = 1.0
        for b in range(m):
            if b != a:
                if v[b] > v[a]:
                    r += 1.0
                elif v[b] == v[a]:
                    r += 0.5
        out[a] = r


@njit(cache=True, nogil=True)
def point_rank_term(i, pred, base, amapw, trank, qbuf, rbuf):
    m = base.shape[1]
    mo = pred.shape[1]
    for a in range(m):
        q = base[i, a]
        for o in range(mo):
            q += pred[i, o] * amapw[o, a]
        qbuf[a] = q
    average_ranks(qbuf, rbuf)
    t = 0.0
    for a in range(m):
        d = trank[i, a] - rbuf[a]
        t += d * d
    return t


@njit(cache=True, nogil=True)
def node_perimeters(X, perm, a, b, pairs, pe_row, bufx, bufy, hx, hy, work):
    """Perimeter of the 2-D hull of the points perm[a:b] for every pair; returns their sum."""
    n = b - a
    total = 0.0
    for p in range(pairs.shape[0]):
        d1 = pairs[p, 0]
        d2 = pairs[p, 1]
        for i in range(n):
            bufx[i] = X[perm[a + i], d1]
            bufy[i] = X[perm[a + i], d2]
        h = convex_hull(bufx, bufy, n, hx, hy, work)
        pe = perimeter(hx, hy, h)
        pe_row[p] = pe
        total += pe
    return total


@njit(cache=True, nogil=True)
def set_leaf_stats(k, X, Y, perm, start, end, S, Q2, logm, pred, tau2, sigma2, m0_unused):
    """Sufficient statistics and log m of node k from its points; writes their leaf prediction."""
    a = start[k]
    b = end[k]
    mo = Y.shape[1]
    for o in range(mo):
        S[k, o] = 0.0
        Q2[k, o] = 0.0
    for i in range(a, b):
        j = perm[i]
        for o in range(mo):
            y = Y[j, o]
            S[k, o] += y
            Q2[k, o] += y * y
    n = b - a
    logm[k] = leaf_logm(n, S[k], Q2[k], tau2, sigma2)
    for o in range(mo):
        mu = post_mean(n, S[k, o], tau2[o], sigma2[o])
        for i in range(a, b):
            pred[perm[i], o] = mu


@njit(cache=True, nogil=True)
def init_root(X, Y, pairs, tau2, sigma2, min_leaf, use_rank, base, amapw, trank,
              left, right, pair, cc, ss, uu, tsplit, start, end, S, Q2, logm, pe, rate,
              perm, pred, rterm, st, ist):
    """A one-leaf particle holding every point (clock 0)."""
    N = X.shape[0]
    for i in range(N):
        perm[i] = i
    left[0] = -1
    right[0] = -1
    pair[0] = -1
    tsplit[0] = np.inf
    start[0] = 0
    end[0] = N
    set_leaf_stats(0, X, Y, perm, start, end, S, Q2, logm, pred, tau2, sigma2, 0.0)
    bufx, bufy, hx, hy, work = hull_scratch(N)
    tot = node_perimeters(X, perm, 0, N, pairs, pe[0], bufx, bufy, hx, hy, work)
    rate[0] = tot if N >= min_leaf else 0.0
    rs = 0.0
    if use_rank:
        m = base.shape[1]
        qbuf = np.empty(m)
        rbuf = np.empty(m)
        for i in range(N):
            rterm[i] = point_rank_term(i, pred, base, amapw, trank, qbuf, rbuf)
            rs += rterm[i]
    st[0] = 0.0
    st[1] = logm[0]
    st[2] = rs
    ist[0] = 1
    ist[1] = 1


@njit(cache=True, nogil=True)
def grow_stage(X, Y, pairs, tau2, sigma2, min_leaf, max_leaves, use_rank, base, amapw, trank,
               t_end, rng,
               left, right, pair, cc, ss, uu, tsplit, start, end, S, Q2, logm, pe, rate,
               perm, pred, rterm, st, ist):
    """Grow the particle on the global clock from st[0] up to t_end (spec §1.3a).

    Returns 0 when the stage is over (clock := t_end, exact by memorylessness), 1 when the node arrays
    are full (nothing drawn yet: the caller enlarges them and calls again), 2 when ``max_leaves`` is
    reached or no leaf can be cut.
    """
    cap = left.shape[0]
    N = X.shape[0]
    m = base.shape[1]
    mo = Y.shape[1]
    bufx, bufy, hx, hy, work = hull_scratch(N)
    qbuf = np.empty(m)
    rbuf = np.empty(m)
    pair_w = np.empty(pairs.shape[0])
    absr = np.empty(cap)
    while True:
        if ist[1] >= max_leaves:
            return 2
        if ist[0] + 2 > cap:
            return 1
        nn = ist[0]
        # Thinning (exact for a Poisson clock with piecewise-constant rates): a new leaf's rate is not
        # computed at its birth; its parent's rate bounds it (a child's hulls lie inside the parent's,
        # so every projection perimeter is smaller). Events are drawn with the bounds; a bounded leaf
        # that is hit gets its exact rate r and is cut with probability r / bound. Only leaves that are
        # hit (or that survive into the next stage's winner) pay for their P hulls.
        lam = 0.0
        for k in range(nn):
            lam += abs(rate[k])
        if lam <= 0.0:
            st[0] = t_end
            return 2
        t = st[0] + exponential(rng) / lam
        if t > t_end:
            st[0] = t_end
            return 0
        st[0] = t
        for kk in range(nn):
            absr[kk] = abs(rate[kk])
        k = categorical(rng, absr, nn)                       # leaf ∝ Σ_p PE (Alg. 1 l. 7)
        if rate[k] < 0.0:
            bound = -rate[k]
            exact = node_perimeters(X, perm, start[k], end[k], pairs, pe[k], bufx, bufy, hx, hy, work)
            rate[k] = exact
            if uniform(rng) * bound >= exact:
                continue                                     # a thinned (rejected) event
        for p in range(pairs.shape[0]):
            pair_w[p] = pe[k, p]
        p = categorical(rng, pair_w, pairs.shape[0])          # pair ∝ PE (l. 8)
        d1 = pairs[p, 0]
        d2 = pairs[p, 1]
        a = start[k]
        b = end[k]
        n = b - a
        for i in range(n):
            bufx[i] = X[perm[a + i], d1]
            bufy[i] = X[perm[a + i], d2]
        h = convex_hull(bufx, bufy, n, hx, hy, work)
        theta, c, s, u = sample_cut(hx, hy, h, rng)           # θ ∝ l(θ), u uniform (l. 9-11)
        mid = partition_range(perm, a, b, X, d1, d2, c, s, u)
        L = nn
        R = nn + 1
        left[k] = L
        right[k] = R
        pair[k] = p
        cc[k] = c
        ss[k] = s
        uu[k] = u
        tsplit[k] = t
        parent_rate = rate[k]
        rate[k] = 0.0
        st[1] -= logm[k]
        for child, ca, cb in ((L, a, mid), (R, mid, b)):
            left[child] = -1
            right[child] = -1
            pair[child] = -1
            tsplit[child] = np.inf
            start[child] = ca
            end[child] = cb
            set_leaf_stats(child, X, Y, perm, start, end, S, Q2, logm, pred, tau2, sigma2, 0.0)
            st[1] += logm[child]
            rate[child] = -parent_rate if (cb - ca) >= min_leaf else 0.0
        if use_rank:
            for ii in range(a, b):
                q = perm[ii]
                new_t = point_rank_term(q, pred, base, amapw, trank, qbuf, rbuf)
                st[2] += new_t - rterm[q]
                rterm[q] = new_t
        ist[0] = nn + 2
        ist[1] += 1


@njit(cache=True, nogil=True)
def materialize(X, Y, tau2, sigma2, use_rank, base, amapw, trank,
                r_left, r_right, r_pair, r_cc, r_ss, r_uu, r_tsplit, pairs,
                left, right, pair, cc, ss, uu, tsplit, start, end, S, Q2, logm, pe, rate,
                perm, pred, rterm, st, ist):
    """Route the window through a stored tree (the reference), building a particle with all its nodes.

    Node arrays must have room for every node of the stored tree. Perimeters / rates are left at 0:
    :func:`truncate` makes the particle that competes, and :func:`finish_rates` gives it rates.
    """
    N = X.shape[0]
    for i in range(N):
        perm[i] = i
    stack_src = np.empty(r_left.shape[0], np.int64)
    stack_dst = np.empty(r_left.shape[0], np.int64)
    top = 0
    stack_src[0] = 0
    stack_dst[0] = 0
    start[0] = 0
    end[0] = N
    nn = 1
    top = 1
    nleaves = 0
    while top > 0:
        top -= 1
        v = stack_src[top]
        k = stack_dst[top]
        set_leaf_stats(k, X, Y, perm, start, end, S, Q2, logm, pred, tau2, sigma2, 0.0)
        rate[k] = 0.0
        for p in range(pe.shape[1]):
            pe[k, p] = 0.0
        if r_left[v] < 0:
            left[k] = -1
            right[k] = -1
            pair[k] = -1
            tsplit[k] = np.inf
            nleaves += 1
            continue
        p = r_pair[v]
        d1 = pairs[p, 0]
        d2 = pairs[p, 1]
        c = r_cc[v]
        s = r_ss[v]
        u = r_uu[v]
        a = start[k]
        b = end[k]
        i = partition_range(perm, a, b, X, d1, d2, c, s, u)
        L = nn
        R = nn + 1
        nn += 2
        left[k] = L
        right[k] = R
        pair[k] = p
        cc[k] = c
        ss[k] = s
        uu[k] = u
        tsplit[k] = r_tsplit[v]
        start[L] = a
        end[L] = i
        start[R] = i
        end[R] = b
        stack_src[top] = r_right[v]
        stack_dst[top] = R
        top += 1
        stack_src[top] = r_left[v]
        stack_dst[top] = L
        top += 1
    ist[0] = nn
    ist[1] = nleaves


@njit(cache=True, nogil=True)
def truncate(b_time, use_rank, base, amapw, trank, tau2, sigma2,
             f_left, f_right, f_pair, f_cc, f_ss, f_uu, f_tsplit, f_start, f_end, f_S, f_Q2, f_logm, f_perm,
             left, right, pair, cc, ss, uu, tsplit, start, end, S, Q2, logm, pe, rate,
             perm, pred, rterm, st, ist):
    """The materialised reference truncated at time b (internal nodes with tsplit <= b kept)."""
    N = f_perm.shape[0]
    mo = f_S.shape[1]
    m = base.shape[1]
    for i in range(N):
        perm[i] = f_perm[i]
    stack_src = np.empty(f_left.shape[0], np.int64)
    stack_dst = np.empty(f_left.shape[0], np.int64)
    stack_src[0] = 0
    stack_dst[0] = 0
    top = 1
    nn = 1
    nleaves = 0
    loglik = 0.0
    while top > 0:
        top -= 1
        v = stack_src[top]
        k = stack_dst[top]
        start[k] = f_start[v]
        end[k] = f_end[v]
        for o in range(mo):
            S[k, o] = f_S[v, o]
            Q2[k, o] = f_Q2[v, o]
        logm[k] = f_logm[v]
        rate[k] = 0.0
        for p in range(pe.shape[1]):
            pe[k, p] = 0.0
        if f_left[v] < 0 or f_tsplit[v] > b_time:
            left[k] = -1
            right[k] = -1
            pair[k] = -1
            tsplit[k] = np.inf
            nleaves += 1
            loglik += logm[k]
            n = end[k] - start[k]
            for o in range(mo):
                mu = post_mean(n, S[k, o], tau2[o], sigma2[o])
                for i in range(start[k], end[k]):
                    pred[perm[i], o] = mu
            continue
        L = nn
        R = nn + 1
        nn += 2
        left[k] = L
        right[k] = R
        pair[k] = f_pair[v]
        cc[k] = f_cc[v]
        ss[k] = f_ss[v]
        uu[k] = f_uu[v]
        tsplit[k] = f_tsplit[v]
        stack_src[top] = f_right[v]
        stack_dst[top] = R
        top += 1
        stack_src[top] = f_left[v]
        stack_dst[top] = L
        top += 1
    rs = 0.0
    if use_rank:
        qbuf = np.empty(m)
        rbuf = np.empty(m)
        for i in range(N):
            rterm[i] = point_rank_term(i, pred, base, amapw, trank, qbuf, rbuf)
            rs += rterm[i]
    st[0] = b_time
    st[1] = loglik
    st[2] = rs
    ist[0] = nn
    ist[1] = nleaves


@njit(cache=True, nogil=True)
def finish_rates(X, pairs, min_leaf, left, start, end, pe, rate, perm, ist, all_leaves):
    """Exact perimeters and cut rates of the leaves whose rate is only bounded (rate < 0), or of every
    leaf when ``all_leaves`` (a truncated reference that won a stage has none computed)."""
    N = X.shape[0]
    bufx, bufy, hx, hy, work = hull_scratch(N)
    for k in range(ist[0]):
        if left[k] >= 0:
            rate[k] = 0.0
            continue
        if not all_leaves and rate[k] >= 0.0:
            continue
        a = start[k]
        b = end[k]
        tot = node_perimeters(X, perm, a, b, pairs, pe[k], bufx, bufy, hx, hy, work)
        rate[k] = tot if (b - a) >= min_leaf else 0.0


@njit(cache=True, nogil=True)
def prior_split_times(X, pairs, min_leaf, max_leaves, rng, n_replicates):
    """Split times of prior trees grown from 0 until ``max_leaves`` leaves (or no cut is possible).

    Global-clock trees are nested in time, so one growth per replicate gives the whole leaves(B)
    curve: leaves(B) = 1 + #{splits with time <= B} (spec §1.8; prototype-findings §3).
    Returns (n_replicates, max_leaves - 1) times padded with +inf.
    """
    N = X.shape[0]
    P = pairs.shape[0]
    cap = 2 * max_leaves + 1
    out = np.full((n_replicates, max(max_leaves - 1, 1)), np.inf)
    Y = np.zeros((N, 1))
    tau2 = np.ones(1)
    sigma2 = np.ones(1)
    base = np.zeros((1, 1))
    amapw = np.zeros((1, 1))
    trank = np.zeros((1, 1))
    for r in range(n_replicates):
        left = np.empty(cap, np.int32)
        right = np.empty(cap, np.int32)
        pair = np.empty(cap, np.int32)
        cc = np.empty(cap)
        ss = np.empty(cap)
        uu = np.empty(cap)
        tsplit = np.empty(cap)
        start = np.empty(cap, np.int64)
        end = np.empty(cap, np.int64)
        S = np.empty((cap, 1))
        Q2 = np.empty((cap, 1))
        logm = np.empty(cap)
        pe = np.empty((cap, P))
        rate = np.empty(cap)
        perm = np.empty(N, np.int64)
        pred = np.empty((N, 1))
        rterm = np.empty(N)
        st = np.zeros(3)
        ist = np.zeros(2, np.int64)
        init_root(X, Y, pairs, tau2, sigma2, min_leaf, False, base, amapw, trank,
                  left, right, pair, cc, ss, uu, tsplit, start, end, S, Q2, logm, pe, rate,
                  perm, pred, rterm, st, ist)
        grow_stage(X, Y, pairs, tau2, sigma2, min_leaf, max_leaves, False, base, amapw, trank,
                   np.inf, rng, left, right, pair, cc, ss, uu, tsplit, start, end, S, Q2, logm, pe, rate,
                   perm, pred, rterm, st, ist)
        c = 0
        for k in range(ist[0]):
            if left[k] >= 0:
                out[r, c] = tsplit[k]
                c += 1
        out[r, :c].sort()
    return out


@njit(cache=True, nogil=True)
def leaf_of_points(X, left, right, pair, cc, ss, uu, pairs, out):
    """Node reached by every row of X in a stored tree (routing by the infinite cut lines, §4.5)."""
    for i in range(X.shape[0]):
        k = 0
        while left[k] >= 0:
            p = pair[k]
            if cc[k] * X[i, pairs[p, 0]] + ss[k] * X[i, pairs[p, 1]] < uu[k]:
                k = left[k]
            else:
                k = right[k]
        out[i] = k
