"""The rank terms of the ranking tilt (docs/algorithm.md §3.6): every point's rank loss as a step function of
a tree's output (:func:`rank_steps`), a leaf's breakpoints compressed to its own order
(:func:`local_breakpoints`) and grouped by value (:func:`value_groups`), and the galloping search the sorted
passes of :mod:`.posterior` use to find a child's value among them.
"""
import numpy as np
from numba import njit

from .sort import argsort_into


@njit(cache=True, nogil=True, inline="always")
def count_below(vals, L, v, h):
    """Number of entries of the sorted ``vals[:L]`` below v (``np.searchsorted``'s left side), searched
    outward from a guess h in [0, L]: O(log |answer - h|) where a binary search costs O(log L) with a
    branch miss per step (a child's posterior mean, hence its position, moves little from one interval
    to the next)."""
    if h < L and vals[h] < v:
        lo = h + 1
        step = 1
        while True:
            probe = h + step
            if probe >= L:
                hi = L
                break
            if vals[probe] >= v:
                hi = probe
                break
            lo = probe + 1
            step *= 2
    elif h > 0 and vals[h - 1] >= v:
        hi = h - 1
        step = 1
        while True:
            probe = h - 1 - step
            if probe < 0:
                lo = 0
                break
            if vals[probe] < v:
                lo = probe + 1
                break
            hi = probe
            step *= 2
    else:
        return h
    # the first entry >= v in [lo, hi) (np.searchsorted's left side on the slice, without making the slice: a
    # view and a library call per query cost more than the few steps left)
    while lo < hi:
        mid = (lo + hi) >> 1
        if vals[mid] < v:
            lo = mid + 1
        else:
            hi = mid
    return lo


@njit(cache=True, nogil=True)
def local_breakpoints(w, ids, n, sc):
    """Compress the rank breakpoints of the points ``ids[:n]`` to their own sorted order (§3.6).

    Slot ``i * B + k`` is point ``ids[i]``'s k-th breakpoint: ``sc.lk_pos[slot]`` its position among the
    L = n B breakpoints of these points, ``sc.lk_val[:L]`` their values sorted (ties in the global order),
    ``sc.fen_a[:L + 1]`` prefix sums of their increments in that order. A leaf's rank sums then work in
    arrays of its own size instead of the window's. Under the rank loss the increments are multiples of 1/4,
    so every sum is exact and equals the one over the window's breakpoints (under the argmax-cost losses, up
    to rounding).
    Returns L.
    """
    B = w.rk_pos.shape[1]
    L = n * B
    # the global positions as exact float keys, sorted by the radix argsort of the projections
    for i in range(n):
        q = ids[i]
        for k in range(B):
            sc.lk_z[i * B + k] = w.rk_pos[q, k]
    argsort_into(sc.lk_z, L, sc.lk_idx, sc.lk_k1, sc.lk_k2, sc.lk_i2, sc.lk_hist)
    pre = sc.fen_a
    pre[0] = 0.0
    for r in range(L):
        slot = sc.lk_idx[r]
        q = ids[slot // B] if B > 1 else ids[slot]
        k = slot - (slot // B) * B if B > 1 else 0
        sc.lk_pos[slot] = r
        sc.lk_val[r] = w.rk_val[w.rk_pos[q, k]]
        pre[r + 1] = pre[r] + w.rk_dlt[q, k]
    return L


@njit(cache=True, nogil=True)
def value_groups(vals, L, sc):
    """Group the sorted ``vals[:L]`` by value: ``sc.g_val[g]`` the g-th distinct value, ``sc.g_start[g]`` the
    position of its first entry (``sc.g_start[G] = L``), ``sc.g_of[r]`` the group of entry r, ``sc.g_sum[:G]``
    zeroed. ``count_below(g_val, G, v)`` groups lie below v, i.e. the first ``g_start[that]`` entries.
    Returns G."""
    G = 0
    for r in range(L):
        if r == 0 or vals[r] > vals[r - 1]:
            sc.g_val[G] = vals[r]
            sc.g_start[G] = r
            sc.g_sum[G] = 0.0
            G += 1
        sc.g_of[r] = G - 1
    sc.g_start[G] = L
    return G


@njit(cache=True, nogil=True)
def rank_steps(base, a, wa, trank, c, t0, dlt):
    """Every point's rank term as a step function of the output v of a tree feeding action a with
    weight wa > 0 (Q̂_a = base_a + wa v, the other actions fixed): c (N, m - 1) its sorted breakpoints
    (base_b - base_a) / wa, t0 (N,) the term below all of them and dlt (N, m - 1) its increments at them.
    The term of a segment is evaluated at one v inside it (below all, midway, above all)."""
    N, m = base.shape
    B = m - 1
    q = np.empty(m)
    for i in range(N):
        j = 0
        for b in range(m):
            if b != a:
                c[i, j] = (base[i, b] - base[i, a]) / wa
                j += 1
        for j in range(1, B):  # insertion sort of the row (m - 1 <= a few values; no view, no call)
            v = c[i, j]
            k = j
            while k > 0 and c[i, k - 1] > v:
                c[i, k] = c[i, k - 1]
                k -= 1
            c[i, k] = v
        span = 0.0
        for j in range(B):
            span = max(span, abs(c[i, j]))
        span += 1.0
        prev = 0.0
        for seg in range(m):
            if seg == 0:
                v = c[i, 0] - span
            elif seg == B:
                v = c[i, B - 1] + span
            else:
                v = 0.5 * (c[i, seg] + c[i, seg - 1])
            for b in range(m):
                q[b] = base[i, b]
            q[a] += wa * v
            term = 0.0
            for x in range(m):
                gt = 0
                eq = 0
                for y in range(m):
                    gt += 1 if q[y] > q[x] else 0
                    eq += 1 if q[y] == q[x] else 0
                r = trank[i, x] - (1.0 + gt + 0.5 * (eq - 1))
                term += r * r
            if seg == 0:
                t0[i] = term
            else:
                dlt[i, seg - 1] = term - prev
            prev = term


@njit(cache=True, nogil=True)
def cost_steps(base, a, wa, cost, c, t0, dlt):
    """Every point's argmax cost (``point_rank_term`` mode 1) as a step function of the output v of a tree
    feeding action a with weight wa > 0: one breakpoint per point, c (N, 1) = (max_{b != a} base_b -
    base_a) / wa, where action a overtakes the best other action; t0 (N,) the cost below it (the best other
    action's, the mean over ties) and dlt (N, 1) the change to action a's cost above it. Crossings among the
    other actions do not move their argmax, so they are not breakpoints."""
    N, m = base.shape
    for i in range(N):
        best = -np.inf
        for b in range(m):
            if b != a and base[i, b] > best:
                best = base[i, b]
        t = 0.0
        k = 0
        for b in range(m):
            if b != a and base[i, b] == best:
                t += cost[i, b]
                k += 1
        c[i, 0] = (best - base[i, a]) / wa
        t0[i] = t / k
        dlt[i, 0] = cost[i, a] - t0[i]


@njit(cache=True, nogil=True)
def tilted_leaf_values(order, starts, c, dlt, mu, sd, kappa, out):
    """Each leaf's value v minimising (v - μ)² / (2 s²) + κ R(v), R the summed ranking term of its points
    (docs/algorithm.md §3.7).

    ``order`` lists the points leaf by leaf, leaf k being ``order[starts[k]:starts[k + 1]]``; c, dlt (N, B)
    every point's breakpoints and increments (:func:`rank_steps` / :func:`cost_steps`: R(v) = Σ t0 + Σ of
    the increments of the breakpoints below v); mu, sd (L,) the leaves' Normal posterior means and standard
    deviations. Breakpoints equal up to rounding (points routed to the same leaves of the other trees share
    them) merge into one step. Within each interval between steps the quadratic's minimum is taken, kept a
    quarter of the interval (a quarter s.d. on the unbounded ends) inside it, so that no training point sits
    on a tie; the best interval's value goes to out[k]. (A margin of s / 100 played worse on LunarLander-v3,
    docs/algorithm.md §7.1.)
    """
    L = starts.shape[0] - 1
    B = c.shape[1]
    for k in range(L):
        a = starts[k]
        n = starts[k + 1] - a
        nb = n * B
        cs = np.empty(nb)
        ds = np.empty(nb)
        for i in range(n):
            q = order[a + i]
            for b in range(B):
                cs[i * B + b] = c[q, b]
                ds[i * B + b] = dlt[q, b]
        o = np.argsort(cs, kind="mergesort")
        m_ = mu[k]
        s_ = sd[k]
        inv = 1.0 / (2.0 * s_ * s_)
        best_v = m_
        best_j = np.inf
        lo = -np.inf
        R = 0.0
        j = 0
        while True:
            # the interval (lo, hi): hi the next step's breakpoint, or +inf after the last
            if j < nb:
                hi = cs[o[j]]
            else:
                hi = np.inf
            # (merged clusters leave hi > lo + rounding, so every interval holds its margins)
            mg = 0.25 * s_ if (lo == -np.inf or hi == np.inf) else 0.25 * (hi - lo)
            v = min(max(m_, lo + mg), hi - mg)
            J = (v - m_) * (v - m_) * inv + kappa * R
            if J < best_j:
                best_j = J
                best_v = v
            if j >= nb:
                break
            # the step at hi: every breakpoint equal to it up to rounding
            step = 0.0
            while j < nb and cs[o[j]] - hi <= 1e-9 * (1.0 + abs(cs[o[j]])):
                step += ds[o[j]]
                j += 1
            # the next interval starts above the cluster's last member
            lo = cs[o[j - 1]]
            R += step
        out[k] = best_v
