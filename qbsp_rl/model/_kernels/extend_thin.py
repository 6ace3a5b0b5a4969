"""Stored trees without hulls, and their online expansion by thinning (ExtendBSP, docs/bsp-process.md §4.3,
with ``split_rate="thinned"``: docs/algorithm.md §8.5).

A thinned stored tree keeps, per node, the feature box of its points (``blo, bhi`` (C, d)) and the range
``pstart[k]:pend[k]`` of its fit-time points in the tree's own permutation ``pperm`` of the window it was fitted
on (the window before the next batch joins it, rows in the same order): memory O(d) per node and O(N) per tree,
whatever the number of pairs. A new point's points-so-far at a node are those fit-time points plus the batch's
earlier points routed through it, kept in a linked list of entries (``ehead`` per node, ``enext``, ``epoint``).

ExtendBSP needs, at each node on a new point x's path, the lines that separate x from the node's points (their
measure is Σ_p the perimeter increase of the pair hulls). They are drawn by thinning: lines of the box of the
points and x arrive at its rate 2 (d − 1) Σ w_i (the box grown by x contains every grown hull), and a line is
kept iff x lies strictly on one side and every point of the node on the other (:func:`separates`). The first kept
line within the node's time window (t_parent, t_k) is the inserted cut, at its time: the exact law of §4.3-4.4.
"""
import numpy as np
from numba import njit

from .extend import child_of, cut_above, move_down
from .rng import exponential
from .thin import box_rate, pair_index, propose_line

# Box lines drawn at one node for one new point at most (the clock stops there, as if no line came in time): on a
# valid tree the expected count is R_B (t_k - t_parent), the prior's expected number of cuts of the node's box in
# its lifetime; this bound only stops a stored tree whose boxes or times were made to run the clock for ever.
MAX_LINES_PER_VISIT = 1 << 14


@njit(cache=True, nogil=True)
def persist_boxes(X, p_left, p_right, p_start, p_end, p_perm, n_nodes, blo, bhi, pstart, pend, pperm):
    """A particle's point ranges and node boxes into a thinned stored tree (children come after their parent, so a
    reverse sweep builds each internal box from its children's)."""
    d = X.shape[1]
    for i in range(p_perm.shape[0]):
        pperm[i] = p_perm[i]
    for k in range(n_nodes - 1, -1, -1):
        pstart[k] = p_start[k]
        pend[k] = p_end[k]
        if p_left[k] >= 0:
            L = p_left[k]
            R = p_right[k]
            for f in range(d):
                blo[k, f] = min(blo[L, f], blo[R, f])
                bhi[k, f] = max(bhi[L, f], bhi[R, f])
            continue
        for f in range(d):
            blo[k, f] = np.inf
            bhi[k, f] = -np.inf
        for i in range(p_start[k], p_end[k]):
            q = p_perm[i]
            for f in range(d):
                v = X[q, f]
                if v < blo[k, f]:
                    blo[k, f] = v
                if v > bhi[k, f]:
                    bhi[k, f] = v


@njit(cache=True, nogil=True)
def separates(Xold, pperm, a, b, Xnew, ehead_k, enext, epoint, x, i, j, c, s, u):
    """True if the cut c x_i + s x_j < u puts ``x`` alone on its side: every fit-time point pperm[a:b] of Xold and
    every new point in the node's entry list on the other side (early exit at the first one on x's side)."""
    x_left = c * x[i] + s * x[j] < u
    for k in range(a, b):
        q = pperm[k]
        if (c * Xold[q, i] + s * Xold[q, j] < u) == x_left:
            return False
    e = ehead_k
    while e >= 0:
        q = epoint[e]
        if (c * Xnew[q, i] + s * Xnew[q, j] < u) == x_left:
            return False
        e = enext[e]
    return True


@njit(cache=True, nogil=True)
def _push(k, q, ehead, enext, epoint, est):
    e = est[0]
    epoint[e] = q
    enext[e] = ehead[k]
    ehead[k] = e
    est[0] = e + 1


@njit(cache=True, nogil=True)
def extend_batch_thinned(Xold, Xnew, order, start, budget, pairs, rng, left, right, parent, pair, cc, ss, uu, tsplit,
                         blo, bhi, pstart, pend, pperm, ehead, enext, epoint, est, tst, lo_s, hi_s):
    """ExtendBSP by thinning for the rows Xnew[order[start:]], one point at a time.

    A point adds at most 2 nodes and at most (depth + 1) + (entries of the node it is inserted above) list
    entries, the latter at most the batch's points before it (``order[:oi]``, whichever call routed them); the
    kernel stops before a point when fewer than 2 nodes, or fewer entries than the current tree could need, are
    free. Returns (insertions, index into ``order`` of the first point not processed): the caller
    enlarges the arrays and calls again from there (the random state carries over). ``lo_s, hi_s`` (d,) are
    scratch.
    """
    d = Xnew.shape[1]
    n_inserted = 0
    node_cap = left.shape[0]
    ent_cap = enext.shape[0]
    for oi in range(start, order.shape[0]):
        if tst[0] + 2 > node_cap:
            return n_inserted, oi
        # entries: one per node on the path (at most the node count) plus, on insertion, a copy of a node's list
        # of this batch's points (at most the oi points before this one, in this call or an earlier one)
        if est[0] + 2 * tst[0] + oi + 2 > ent_cap:
            return n_inserted, oi
        qx = order[oi]
        x = Xnew[qx]
        k = 0
        t_par = 0.0
        while True:
            for f in range(d):
                lo_s[f] = min(blo[k, f], x[f])
                hi_s[f] = max(bhi[k, f], x[f])
            W = 0.0
            for f in range(d):
                if hi_s[f] > lo_s[f]:
                    W += hi_s[f] - lo_s[f]
            RB = box_rate(W, d)
            t_k = tsplit[k] if left[k] >= 0 else budget
            inserted = False
            empty = pend[k] <= pstart[k] and ehead[k] < 0
            if RB > 0.0 and not empty:
                t = t_par + exponential(rng) / RB
                n_lines = 0
                while t < t_k and n_lines < MAX_LINES_PER_VISIT:
                    n_lines += 1
                    i, j, c, s, u = propose_line(lo_s, hi_s, W, rng)
                    if separates(Xold, pperm, pstart[k], pend[k], Xnew, ehead[k], enext, epoint, x, i, j, c, s, u):
                        inserted = True
                        nn = tst[0]
                        k2 = nn          # the old node k moves here, keeping its subtree, points and box
                        lf = nn + 1      # the new leaf holding the point
                        move_down(k, k2, left, right, parent, pair, cc, ss, uu, tsplit)
                        pstart[k2] = pstart[k]
                        pend[k2] = pend[k]
                        ehead[k2] = ehead[k]
                        for f in range(d):
                            blo[k2, f] = blo[k, f]
                            bhi[k2, f] = bhi[k, f]
                        # k (now the new parent) holds k2's points and x: a copy of k2's entry list, x added below
                        ehead[k] = -1
                        e = ehead[k2]
                        while e >= 0:
                            _push(k, epoint[e], ehead, enext, epoint, est)
                            e = enext[e]
                        pstart[lf] = 0
                        pend[lf] = 0
                        ehead[lf] = -1
                        _push(lf, qx, ehead, enext, epoint, est)
                        for f in range(d):
                            blo[lf, f] = x[f]
                            bhi[lf, f] = x[f]
                        cut_above(k, k2, lf, pair_index(i, j, d), c, s, u, t, c * x[i] + s * x[j] < u,
                                  left, right, parent, pair, cc, ss, uu, tsplit)
                        tst[0] = nn + 2
                        n_inserted += 1
                        break
                    t += exponential(rng) / RB
            # the node (the new parent when a cut was inserted) now holds the point: its box and its list
            for f in range(d):
                blo[k, f] = lo_s[f]
                bhi[k, f] = hi_s[f]
            _push(k, qx, ehead, enext, epoint, est)
            if inserted or left[k] < 0:
                break
            t_par = tsplit[k]
            k = child_of(k, x, pairs, pair, cc, ss, uu, left, right)
    return n_inserted, order.shape[0]
