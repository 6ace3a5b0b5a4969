"""Typed bundles of the arrays the kernels share (numba accepts named tuples of arrays as arguments).

Passing one named tuple instead of thirty positional arrays means a field cannot slip out of order:
kernels read ``p.left``, ``w.X``, ``s.z`` by name. The tuples are immutable, the arrays inside are not;
growing a particle's node capacity builds a new tuple around the enlarged arrays.

``Window``  — what every particle of one tree's SMC reads (shared, read-only):
    X (N, d) scaled states; Y (N, mo) targets shifted by the tree's prior mean; pairs (P, 2);
    tau2, sigma2 (mo,) prior and noise variances; base (N, m) the other trees' contribution to Q̂ plus
    this tree's prior mean mapped to actions; amapw (mo, m) the weighted map from this tree's outputs to
    actions; trank (N, m) what the ranking loss reads (:func:`qbsp_rl.model._ranking.ranking_table`): the
    teacher's action ranks (rk_mode 0) or each action's cost as the forest's argmax (rk_mode 1); lgn, qcoef
    (N + 1, mo) the per-count constants of the leaf marginal likelihood
    (:func:`qbsp_rl.model._kernels.grow.count_tables`);
    the ranking tilt of the posterior proposal (docs/algorithm.md §3.6): rk_kappa (float, 0 = off), the
    weight κ of the ranking loss in the interval scores; each point's ranking term as a step function of
    this tree's (single) output v: rk_t0 (N,) its value below every breakpoint, rk_pos (N, B) the global
    positions of its B breakpoints (m - 1 under rk_mode 0, 1 under rk_mode 1) in rk_val (N B,) (all
    breakpoints, sorted), rk_dlt (N, B) the increments at them;
    wh_x, wh_y, wh_off: the hull of the whole window for every pair (pair p's vertices at
    wh_off[p]:wh_off[p + 1], :func:`qbsp_rl.model._kernels.grow.window_hulls`), computed once per batch for all the
    trees, whose roots hold every point of the window (wh_off empty: each root computes its own).
``Config``  — scalars: min_leaf (leaves with fewer points are never cut), min_child (the posterior
    proposal gives zero likelihood to cuts leaving a child with fewer points), max_leaves, use_rank,
    n_candidates (K: 0 = the paper's prior proposal, K >= 1 = the posterior proposal with K candidate
    angles per dimension pair, or K candidates in all when thinned), subsample (points the candidates are
    scored on), thinned (the leaves' rates and the prior's lines by thinning against the feature box, no
    hull per pair: docs/algorithm.md §8; ``pe`` is then unused and may have a single column), screen (thinned:
    candidates from the data-aware proposal of screened features instead of the prior's lines).
``Particle`` — one SMC particle's nodes (capacity C) and per-point state:
    left, right (int32, -1 = leaf), pair (int32), cc, ss, uu (cut: left iff cc x[d1] + ss x[d2] < uu),
    tsplit (+inf for leaves), start, end (int64 ranges into perm), S (C, mo) sums of shifted targets,
    logm (C,) the partition-dependent part g of the leaf's log marginal likelihood, pe (C, P) projection
    perimeters, rate (C,) cut rate (a negative value -r means "not computed, at most r": thinning),
    zhat (C,) log Ẑ, the leaf's estimate of E_prior[ρ] (NaN until drawn), cand_p / cand_c / cand_s / cand_u (C,)
    the cut (pair, cos θ, sin θ, offset) its candidates selected, perm (N,), pred (N, mo) posterior mean of each
    point's leaf, rterm (N,) each point's ranking term,
    st = [clock, Σ leaf logm, Σ rterm, log weight accumulated in the current stage],
    ist = [n_nodes, n_leaves].
``Scratch`` — per-thread work space (never shared between threads running at once). The ranking tilt
    works on the breakpoints of one point set at a time, compressed to their own order
    (:func:`qbsp_rl.model._kernels.rank.local_breakpoints`): lk_val their sorted values, lk_pos the local
    position of every (point slot, breakpoint), fen_a prefix sums over them; g_val, g_start, g_of, g_sum their
    groups of equal value (:func:`qbsp_rl.model._kernels.rank.value_groups`) and the left child's sum per group.
    xt (d, N): one node's points gathered feature by feature (:func:`qbsp_rl.model._kernels.grow.gather_node`), so
    the hulls of all pairs read contiguous rows instead of gathering through perm pair after pair; ext_hi,
    ext_lo (d,) the local index of each feature's first largest and smallest value there (the hulls' axis
    extremes, found once for all pairs); hlen (N + 1,) the edge lengths of the hull in hx / hy; blo, bhi (d,)
    the feature box of the leaf being prepared or decided (thinned rates); fscore (d,) the features' screening
    weights (screened candidates).
    sx (d, S), sy (S, mo), sdlt (S, B): the rows of a leaf's scoring subsample (S = SUBSAMPLE),
    gathered once for its M candidates (:func:`qbsp_rl.model._kernels.posterior.gather_subsample`); bsum, bacc
    (B bins) and q_* (the 2 (B - 1) rank queries of one candidate and their order): the work space of
    :func:`qbsp_rl.model._kernels.posterior.direction_score`; pos_pt, pos_dlt (S B): the subsample's breakpoints in
    sorted order, whose slot and what increment each is.
"""
from collections import namedtuple

import numpy as np

from .sort import radix_scratch

SCORE_BINS = 32  # bins of the candidates' selection scores (posterior.direction_score)

Window = namedtuple("Window", ["X", "Y", "pairs", "tau2", "sigma2", "base", "amapw", "trank", "lgn", "qcoef",
                               "rk_mode", "rk_kappa", "rk_t0", "rk_pos", "rk_val", "rk_dlt", "wh_x", "wh_y",
                               "wh_off"])
Config = namedtuple("Config", ["min_leaf", "min_child", "max_leaves", "use_rank", "n_candidates", "subsample",
                               "thinned", "screen"])
Particle = namedtuple("Particle", ["left", "right", "pair", "cc", "ss", "uu", "tsplit", "start", "end", "S",
                                   "logm", "pe", "rate", "zhat", "cand_p", "cand_c", "cand_s", "cand_u",
                                   "perm", "pred", "rterm", "st", "ist"])
Scratch = namedtuple("Scratch", ["bufx", "bufy", "hx", "hy", "work", "z", "zs", "order", "idx", "lw", "SL", "SR",
                                 "cand_p", "cand_c", "cand_s", "cand_lz", "cand_w", "qbuf", "rbuf", "pair_w",
                                 "absr", "rk1", "rk2", "ri2", "rhist", "sub", "SS", "fen_a", "bcnt", "blw",
                                 "lk_z", "lk_idx", "lk_k1", "lk_k2", "lk_i2", "lk_hist", "lk_pos", "lk_val",
                                 "xt", "sx", "sy", "sdlt", "bsum", "bacc", "q_k", "q_at", "q_sign",
                                 "q_ord", "pos_pt", "pos_dlt", "g_val", "g_start", "g_of", "g_sum",
                                 "ext_hi", "ext_lo", "hlen", "blo", "bhi", "fscore"])

# The node fields of a particle (capacity-sized; the rest are point-sized or fixed)
NODE_FIELDS = ("left", "right", "pair", "cc", "ss", "uu", "tsplit", "start", "end", "S", "logm", "pe", "rate", "zhat",
               "cand_p", "cand_c", "cand_s", "cand_u")


def empty_particle(cap: int, N: int, P: int, mo: int) -> Particle:
    return Particle(
        left=np.empty(cap, np.int32), right=np.empty(cap, np.int32), pair=np.empty(cap, np.int32),
        cc=np.empty(cap), ss=np.empty(cap), uu=np.empty(cap), tsplit=np.empty(cap),
        start=np.empty(cap, np.int64), end=np.empty(cap, np.int64), S=np.empty((cap, mo)),
        logm=np.empty(cap), pe=np.empty((cap, P)), rate=np.empty(cap), zhat=np.empty(cap),
        cand_p=np.empty(cap, np.int64), cand_c=np.empty(cap), cand_s=np.empty(cap), cand_u=np.empty(cap),
        perm=np.empty(N, np.int64), pred=np.empty((N, mo)), rterm=np.zeros(N), st=np.zeros(4),
        ist=np.zeros(2, np.int64))


SUBSAMPLE = 256  # points on which the posterior proposal scores candidate directions (docs/algorithm.md §3.2)


def make_scratch(N: int, P: int, mo: int, m: int, K: int, cap: int, n_breaks: int, d: int,
                 nb: int = 0, thinned: bool = False) -> Scratch:
    K = (max(int(K), 1) if thinned else max(int(K), 1) * P) + 1  # thinned: K candidates in all, else K per pair
    rk1, rk2, ri2, rhist = radix_scratch(N)
    lk1, lk2, li2, lhist = radix_scratch(n_breaks)
    return Scratch(
        bufx=np.empty(N), bufy=np.empty(N), hx=np.empty(N + 1), hy=np.empty(N + 1), work=np.empty(N, np.int64),
        z=np.empty(N), zs=np.empty(N), order=np.empty(N, np.int64), idx=np.empty(N, np.int64), lw=np.empty(N),
        SL=np.empty(mo), SR=np.empty(mo), cand_p=np.empty(K, np.int64), cand_c=np.empty(K), cand_s=np.empty(K),
        cand_lz=np.empty(K), cand_w=np.empty(K), qbuf=np.empty(m), rbuf=np.empty(m), pair_w=np.empty(P),
        absr=np.empty(cap), rk1=rk1, rk2=rk2, ri2=ri2, rhist=rhist, sub=np.empty(SUBSAMPLE, np.int64),
        SS=np.empty(mo), fen_a=np.zeros(n_breaks + 1),
        bcnt=np.empty(SCORE_BINS, np.int64), blw=np.empty(SCORE_BINS),
        lk_z=np.empty(n_breaks), lk_idx=np.empty(n_breaks, np.int64), lk_k1=lk1, lk_k2=lk2, lk_i2=li2,
        lk_hist=lhist, lk_pos=np.empty(n_breaks, np.int64), lk_val=np.empty(n_breaks), xt=np.empty((d, N)),
        sx=np.empty((d, SUBSAMPLE)), sy=np.empty((SUBSAMPLE, mo)),
        sdlt=np.empty((SUBSAMPLE, nb)), bsum=np.empty((SCORE_BINS, mo)),
        bacc=np.empty(SCORE_BINS), q_k=np.empty(2 * SCORE_BINS, np.int64), q_at=np.empty(2 * SCORE_BINS, np.int64),
        q_sign=np.empty(2 * SCORE_BINS), q_ord=np.empty(2 * SCORE_BINS, np.int64),
        pos_pt=np.empty(SUBSAMPLE * nb, np.int64),
        pos_dlt=np.empty(SUBSAMPLE * nb), g_val=np.empty(n_breaks), g_start=np.empty(n_breaks + 1, np.int64),
        g_of=np.empty(n_breaks, np.int64), g_sum=np.empty(n_breaks),
        ext_hi=np.zeros(d, np.int64), ext_lo=np.zeros(d, np.int64), hlen=np.empty(N + 1), blo=np.empty(d),
        bhi=np.empty(d), fscore=np.empty(d))
