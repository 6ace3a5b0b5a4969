"""The BSP process on a global clock (paper Alg. 1; docs/bsp-process.md §1.3a) over SMC particles,
with conjugate-Normal marginal likelihoods (§2), the incremental ranking loss (§3.2) and the paper's
prior cut proposal. The posterior ("locally optimal") proposal of docs/algorithm.md §3 is in
:mod:`.posterior`.

Particles, windows, configurations and scratch space are the named tuples of :mod:`.layout`.
Targets are shifted by the tree's prior mean, so the leaf prior is N(0, τ²) in shifted units.

The marginal likelihood of a leaf with n points, sums S = Σy and Q = Σy² (per output o) is

    log m = -n/2 log(2πσ²) - Q/(2σ²) + g(n, S),   g(n, S) = -½ log(1 + nτ²/σ²) + S² τ² / (2σ²(σ² + nτ²)),

and only g depends on the partition (Σ over leaves of the other two terms is the same for every tree
of the window). Particles store g per leaf (``logm``) and the exact total in ``st[1]``.
"""
import numpy as np
from numba import njit

from .geometry import perimeter, sample_cut
from .hull import convex_hull, convex_hull_axes
from .rng import categorical, exponential, uniform
from .thin import box_rate, hits, leaf_box, pair_index, propose_line

_LOG2PI = np.log(2.0 * np.pi)


def count_tables(N, tau2, sigma2):
    """(lgn, qcoef), shape (N + 1, mo): ½ log(1 + nτ²/σ²) and τ² / (2σ²(σ² + nτ²)) for n = 0..N."""
    n = np.arange(N + 1, dtype=np.float64)[:, None]
    t2 = np.asarray(tau2, np.float64)[None, :]
    s2 = np.asarray(sigma2, np.float64)[None, :]
    lgn = 0.5 * np.log1p(n * t2 / s2)
    qcoef = t2 / (2.0 * s2 * (s2 + n * t2))
    return np.ascontiguousarray(lgn), np.ascontiguousarray(qcoef)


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
    """Σ over outputs of the full log marginal likelihood of a Normal leaf, μ ~ N(0, τ²), noise σ² (§2.2)."""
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
def leaf_g(n, S_row, lgn, qcoef):
    """The partition-dependent part g(n, S) of a leaf's log marginal likelihood, summed over outputs."""
    total = 0.0
    for o in range(S_row.shape[0]):
        total += -lgn[n, o] + S_row[o] * S_row[o] * qcoef[n, o]
    return total


@njit(cache=True, nogil=True, inline="always")
def post_mean(n, S_o, tau2_o, sigma2_o):
    """Posterior mean of a leaf (shifted units)."""
    if n <= 0:
        return 0.0
    return (S_o / sigma2_o) / (1.0 / tau2_o + n / sigma2_o)


@njit(cache=True, nogil=True, inline="always")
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


# inlined (with average_ranks) into the per-point loops of split_leaf and rank_total: as a call, its array
# arguments are increfed and decrefed once per point
@njit(cache=True, nogil=True, inline="always")
def point_rank_term(i, pred, base, amapw, trank, mode, qbuf, rbuf):
    """Point i's ranking loss at the forest's Q̂ (the other trees' ``base`` plus this tree's ``pred``).

    mode 0: Σ_a (trank_ia - rank_a(Q̂))², average ranks on ties. mode 1: ``trank`` holds the cost of each
    action as the forest's choice, and the term is the cost of the argmax of Q̂ (the mean over tied maxima).
    """
    m = base.shape[1]
    mo = pred.shape[1]
    for a in range(m):
        q = base[i, a]
        for o in range(mo):
            q += pred[i, o] * amapw[o, a]
        qbuf[a] = q
    if mode == 1:
        return argmax_cost(qbuf, trank, i)
    average_ranks(qbuf, rbuf)
    t = 0.0
    for a in range(m):
        d = trank[i, a] - rbuf[a]
        t += d * d
    return t


@njit(cache=True, nogil=True, inline="always")
def argmax_cost(q, cost, i):
    """The mean of cost[i, a] over the actions a that attain max q."""
    m = q.shape[0]
    best = q[0]
    for a in range(1, m):
        if q[a] > best:
            best = q[a]
    t = 0.0
    k = 0
    for a in range(m):
        if q[a] == best:
            t += cost[i, a]
            k += 1
    return t / k


@njit(cache=True, nogil=True)
def pair_hull(X, perm, a, b, d1, d2, sc):
    """Hull of the points perm[a:b] projected on (d1, d2), into sc.hx / sc.hy; returns h."""
    n = b - a
    for i in range(n):
        sc.bufx[i] = X[perm[a + i], d1]
        sc.bufy[i] = X[perm[a + i], d2]
    return convex_hull(sc.bufx, sc.bufy, n, sc.hx, sc.hy, sc.work)


@njit(cache=True, nogil=True)
def gather_node(X, perm, a, b, sc):
    """The points perm[a:b] into sc.xt feature by feature (one pass over their rows of X), with the first
    local index of each feature's largest and smallest value in sc.ext_hi / sc.ext_lo."""
    gather_rows(X, perm, a, b, sc.xt, sc.ext_hi, sc.ext_lo)


@njit(cache=True, nogil=True)
def gather_rows(X, perm, a, b, xt, hi, lo):
    """:func:`gather_node` on explicit buffers: xt (>= d, >= b - a), hi and lo (d,)."""
    d = X.shape[1]
    if xt.shape[0] < d or xt.shape[1] < b - a:  # numba does not check bounds: never write past the buffer
        raise ValueError("gather_rows: the buffer is smaller than the node")
    for f in range(d):
        hi[f] = 0
        lo[f] = 0
    for i in range(b - a):
        q = perm[a + i]
        for f in range(d):
            v = X[q, f]
            xt[f, i] = v
            if v > xt[f, hi[f]]:
                hi[f] = i
            if v < xt[f, lo[f]]:
                lo[f] = i


@njit(cache=True, nogil=True, inline="always")
def gathered_hull(n, d1, d2, sc):
    """Hull of the gathered node (:func:`gather_node`) projected on (d1, d2): :func:`pair_hull`'s points
    in the same order, so the same hull."""
    return convex_hull_axes(sc.xt[d1], sc.xt[d2], n, sc.ext_hi[d1], sc.ext_lo[d1], sc.ext_hi[d2], sc.ext_lo[d2],
                            sc.hx, sc.hy, sc.work)


@njit(cache=True, nogil=True)
def window_hulls(X, pairs, xt, hi, lo, hx, hy, work):
    """The hull of all the rows of X, in their order, for every pair (the root's hulls, as :func:`gathered_hull`
    computes them): (pool_x, pool_y, off), pair p's vertices at pool_x / pool_y[off[p]:off[p + 1]]. ``xt, hi, lo``
    are :func:`gather_rows`'s buffers for all N rows, ``hx, hy`` (N + 1) and ``work`` (N) the hull's."""
    N = X.shape[0]
    P = pairs.shape[0]
    gather_rows(X, np.arange(N), 0, N, xt, hi, lo)
    cap = 64 * P
    pool_x = np.empty(cap)
    pool_y = np.empty(cap)
    off = np.zeros(P + 1, np.int64)
    for p in range(P):
        d1 = pairs[p, 0]
        d2 = pairs[p, 1]
        h = convex_hull_axes(xt[d1], xt[d2], N, hi[d1], lo[d1], hi[d2], lo[d2], hx, hy, work)
        o = off[p]
        if o + h > cap:  # many vertices (points on a circle, such as cos / sin features): a larger pool
            cap = max(2 * cap, o + h)
            grown_x = np.empty(cap)
            grown_y = np.empty(cap)
            grown_x[:o] = pool_x[:o]
            grown_y[:o] = pool_y[:o]
            pool_x = grown_x
            pool_y = grown_y
        for i in range(h):
            pool_x[o + i] = hx[i]
            pool_y[o + i] = hy[i]
        off[p + 1] = o + h
    return pool_x[:off[P]].copy(), pool_y[:off[P]].copy(), off


@njit(cache=True, nogil=True)
def node_perimeters(X, perm, a, b, pairs, pe_row, sc):
    """Perimeter of the 2-D hull of the points perm[a:b] for every pair; returns their sum."""
    total = 0.0
    n = b - a
    gather_node(X, perm, a, b, sc)
    for p in range(pairs.shape[0]):
        h = gathered_hull(n, pairs[p, 0], pairs[p, 1], sc)
        pe = perimeter(sc.hx, sc.hy, h)
        pe_row[p] = pe
        total += pe
    return total


@njit(cache=True, nogil=True)
def set_leaf(k, w, p):
    """Sums, g and leaf predictions of node k of particle p from its points."""
    a = p.start[k]
    b = p.end[k]
    mo = w.Y.shape[1]
    for o in range(mo):
        p.S[k, o] = 0.0
    for i in range(a, b):
        j = p.perm[i]
        for o in range(mo):
            p.S[k, o] += w.Y[j, o]
    n = b - a
    p.logm[k] = leaf_g(n, p.S[k], w.lgn, w.qcoef)
    for o in range(mo):
        mu = post_mean(n, p.S[k, o], w.tau2[o], w.sigma2[o])
        for i in range(a, b):
            p.pred[p.perm[i], o] = mu


@njit(cache=True, nogil=True)
def window_constant(w):
    """Σ_o [-N/2 log(2πσ²_o) - Σ_i y_io² / (2σ²_o)]: the partition-free part of every tree's log m."""
    N = w.X.shape[0]
    total = 0.0
    for o in range(w.Y.shape[1]):
        q = 0.0
        for i in range(N):
            q += w.Y[i, o] * w.Y[i, o]
        s2 = w.sigma2[o]
        total += -0.5 * N * (_LOG2PI + np.log(s2)) - q / (2.0 * s2)
    return total


@njit(cache=True, nogil=True)
def rank_total(w, p, sc):
    rs = 0.0
    for i in range(w.X.shape[0]):
        p.rterm[i] = point_rank_term(i, p.pred, w.base, w.amapw, w.trank, w.rk_mode, sc.qbuf, sc.rbuf)
        rs += p.rterm[i]
    return rs


@njit(cache=True, nogil=True)
def init_root(w, cfg, p, sc):
    """A one-leaf particle holding every point (clock 0). Under the posterior proposal the root's rate is left
    to its candidates (rate < 0: they draw their angles from the same hulls that give the perimeters), so the
    window's P hulls are computed once per tree, not twice."""
    N = w.X.shape[0]
    for i in range(N):
        p.perm[i] = i
    p.left[0] = -1
    p.right[0] = -1
    p.pair[0] = -1
    p.tsplit[0] = 0.0  # a leaf's tsplit is the time up to which it is known to stay whole (its birth)
    p.start[0] = 0
    p.end[0] = N
    set_leaf(0, w, p)
    if N < cfg.min_leaf:
        p.rate[0] = 0.0
    elif cfg.n_candidates > 0:
        p.rate[0] = -1.0
    elif cfg.thinned:
        p.rate[0] = box_rate(leaf_box(w.X, p.perm, 0, N, sc.blo, sc.bhi), w.X.shape[1])
    else:
        p.rate[0] = node_perimeters(w.X, p.perm, 0, N, w.pairs, p.pe[0], sc)
    p.zhat[0] = np.nan
    p.st[0] = 0.0
    p.st[1] = window_constant(w) + p.logm[0]
    p.st[2] = rank_total(w, p, sc) if cfg.use_rank else 0.0
    p.st[3] = 0.0
    p.ist[0] = 1
    p.ist[1] = 1


@njit(cache=True, nogil=True)
def split_leaf(w, cfg, p, k, pp, c, s, u, t, sc):
    """Cut leaf k at time t; children get bounded rates (thinning). Returns log ρ of the cut."""
    nn = p.ist[0]
    a = p.start[k]
    b = p.end[k]
    mid = partition_range(p.perm, a, b, w.X, w.pairs[pp, 0], w.pairs[pp, 1], c, s, u)
    L = nn
    R = nn + 1
    p.left[k] = L
    p.right[k] = R
    p.pair[k] = pp
    p.cc[k] = c
    p.ss[k] = s
    p.uu[k] = u
    p.tsplit[k] = t
    p.rate[k] = 0.0
    g_parent = p.logm[k]
    p.st[1] -= g_parent
    P = w.pairs.shape[0]
    for child, ca, cb in ((L, a, mid), (R, mid, b)):
        p.left[child] = -1
        p.right[child] = -1
        p.pair[child] = -1
        p.tsplit[child] = np.inf
        p.start[child] = ca
        p.end[child] = cb
        set_leaf(child, w, p)
        p.st[1] += p.logm[child]
        p.zhat[child] = np.nan
        if cfg.thinned:
            # no hulls: the prior's global clock runs on the box rate, the posterior's candidates draw the pilot
            if (cb - ca) < cfg.min_leaf:
                p.rate[child] = 0.0
            elif cfg.n_candidates > 0:
                p.rate[child] = -1.0
            else:
                p.rate[child] = box_rate(leaf_box(w.X, p.perm, ca, cb, sc.blo, sc.bhi), w.X.shape[1])
            continue
        # every pair's perimeter is bounded by the parent's (stored negated: not computed) and so is the rate
        bound = 0.0
        for q in range(P):
            v = abs(p.pe[k, q])
            p.pe[child, q] = -v
            bound += v
        p.rate[child] = -bound if (cb - ca) >= cfg.min_leaf else 0.0
    if cfg.use_rank:
        for ii in range(a, b):
            q = p.perm[ii]
            new_t = point_rank_term(q, p.pred, w.base, w.amapw, w.trank, w.rk_mode, sc.qbuf, sc.rbuf)
            p.st[2] += new_t - p.rterm[q]
            p.rterm[q] = new_t
    p.ist[0] = nn + 2
    p.ist[1] += 1
    return p.logm[L] + p.logm[R] - g_parent


@njit(cache=True, nogil=True)
def grow_stage(w, cfg, p, t_end, rng, sc):
    """Grow the particle on the global clock from st[0] up to t_end (§1.3a), adding each cut's log
    incremental weight to st[3].

    Returns 0 when the stage is over (clock := t_end, exact by memorylessness), 1 when the node arrays
    are full (nothing drawn yet: the caller enlarges them and calls again), 2 when ``max_leaves`` is
    reached or no leaf can be cut.

    Thinning (exact for a Poisson clock with piecewise-constant rates), pair by pair: a new leaf's
    perimeters are not computed at its birth; its parent's bound them (a child's hulls lie inside the
    parent's, so every projection perimeter is smaller), stored negated in its ``pe`` row, and their sum
    bounds its rate. An event picks a leaf ∝ its rate or bound and a pair ∝ its perimeter or bound; a
    bounded pair gets its exact perimeter from its hull (the leaf's bound tightens) and the cut is made
    with probability exact / bound. Each (leaf, pair) is then cut at exactly its rate PE_p, and a leaf
    pays for the hulls of the pairs its events picked, not for all P (docs/algorithm.md §7.1, session 15:
    the budget's prior trees computed 55 hulls per node on LunarLander-v3).
    """
    cap = p.left.shape[0]
    P = w.pairs.shape[0]
    while True:
        if p.ist[1] >= cfg.max_leaves:
            return 2
        if p.ist[0] + 2 > cap:
            return 1
        nn = p.ist[0]
        lam = 0.0
        for k in range(nn):
            a_r = abs(p.rate[k])
            sc.absr[k] = a_r
            lam += a_r
        if lam <= 0.0:
            p.st[0] = t_end
            return 2
        t = p.st[0] + exponential(rng) / lam
        if t > t_end:
            p.st[0] = t_end
            return 0
        p.st[0] = t
        if cfg.thinned:
            # every leaf's rate is its box rate R_B >= Σ_p PE: a box line of a leaf ∝ R_B is kept iff it hits
            # the leaf's points, so each leaf is cut at exactly Σ_p PE, by the prior's lines (docs/algorithm.md §8.1)
            k = categorical(rng, sc.absr, nn)
            W = leaf_box(w.X, p.perm, p.start[k], p.end[k], sc.blo, sc.bhi)
            i1, i2, c, s, u = propose_line(sc.blo, sc.bhi, W, rng)
            if not hits(w.X, p.perm, p.start[k], p.end[k], i1, i2, c, s, u):
                continue                                     # a thinned (rejected) event
            p.st[3] += split_leaf(w, cfg, p, k, pair_index(i1, i2, w.X.shape[1]), c, s, u, t, sc)
            continue
        k = categorical(rng, sc.absr, nn)                    # leaf ∝ Σ_p PE (Alg. 1 l. 7)
        for q in range(P):
            sc.pair_w[q] = abs(p.pe[k, q])
        pp = categorical(rng, sc.pair_w, P)                  # pair ∝ PE (l. 8), or its bound
        h = pair_hull(w.X, p.perm, p.start[k], p.end[k], w.pairs[pp, 0], w.pairs[pp, 1], sc)
        if p.pe[k, pp] < 0.0:
            # a bound: the pair's exact perimeter, a tighter bound for the leaf (exact once every pair
            # is), and the event kept with probability exact / bound
            bound = -p.pe[k, pp]
            exact = perimeter(sc.hx, sc.hy, h)
            p.pe[k, pp] = exact
            tot = 0.0
            known = True
            for q in range(P):
                tot += abs(p.pe[k, q])
                known = known and p.pe[k, q] >= 0.0
            p.rate[k] = tot if known else -tot
            if uniform(rng) * bound >= exact:
                continue                                     # a thinned (rejected) event
        theta, c, s, u = sample_cut(sc.hx, sc.hy, h, rng)    # θ ∝ l(θ), u uniform (l. 9-11)
        p.st[3] += split_leaf(w, cfg, p, k, pp, c, s, u, t, sc)


@njit(cache=True, nogil=True)
def finish_rates(w, cfg, p, all_leaves, sc):
    """Exact perimeters and cut rates of the leaves whose rate is only bounded (rate < 0), or of every
    leaf when ``all_leaves`` (a truncated reference that won a stage has none computed)."""
    for k in range(p.ist[0]):
        if p.left[k] >= 0:
            p.rate[k] = 0.0
            continue
        if not all_leaves and p.rate[k] >= 0.0:
            continue
        a = p.start[k]
        b = p.end[k]
        if cfg.thinned:
            tot = box_rate(leaf_box(w.X, p.perm, a, b, sc.blo, sc.bhi), w.X.shape[1])
        else:
            tot = node_perimeters(w.X, p.perm, a, b, w.pairs, p.pe[k], sc)
        p.rate[k] = tot if (b - a) >= cfg.min_leaf else 0.0


@njit(cache=True, nogil=True)
def prior_split_times(w, cfg, p, rng, n_replicates, sc):
    """Split times of prior trees grown from 0 until ``cfg.max_leaves`` leaves (or no cut is possible).

    Global-clock trees are nested in time, so one growth per replicate gives the whole leaves(B)
    curve: leaves(B) = 1 + #{splits with time <= B} (§1.8). ``p`` must have room for
    2 max_leaves + 1 nodes and ``cfg`` must select the prior proposal without ranking.
    Returns (n_replicates, max_leaves - 1) times padded with +inf.
    """
    out = np.full((n_replicates, max(cfg.max_leaves - 1, 1)), np.inf)
    for r in range(n_replicates):
        init_root(w, cfg, p, sc)
        grow_stage(w, cfg, p, np.inf, rng, sc)
        c = 0
        for k in range(p.ist[0]):
            if p.left[k] >= 0:
                out[r, c] = p.tsplit[k]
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
