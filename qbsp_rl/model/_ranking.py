"""What the ranking term reads and its step functions (docs/algorithm.md §3.6–3.7): the per-state table of
each ranking loss, every point's term as a step function of one tree's output (the posterior proposal's
tilt), and the leaf values that minimise the tilted posterior given the cuts."""
from __future__ import annotations

import numpy as np

from ._kernels import rank as _rank

#: ``QBSPForest(ranking_loss=...)``
LOSSES = ("rank", "top1", "regret")


def ranking_table(DQ: np.ndarray, loss: str) -> tuple[np.ndarray, int]:
    """The per-state, per-action table the ranking term reads, and its kernel mode (docs/algorithm.md §3.6).

    ``"rank"`` (mode 0): the teacher's action ranks (average ranks on ties, 1 = best); a state's loss is
    Σ_a (rank_teacher - rank_forest)². ``"top1"`` and ``"regret"`` (mode 1): the cost of each action as the
    forest's argmax, scaled by m so that the selection's η N ρ / m keeps its meaning and a wrong argmax is the
    largest term, m, as :func:`worst_term` counts it for the tilt (with two actions every loss is 2 per state
    whose argmax is wrong). ``"top1"``: m · [a is not a teacher argmax].
    ``"regret"``: m · (max_b Q_b - Q_a) / s, with s chosen so that a uniformly random action has the same mean
    cost over the window as under ``"top1"`` ((m - 1) / m before the factor m): states where the teacher's
    Q-values are far apart count more, as in VIPER's weighting and AggreVaTe's cost-sensitive loss.
    """
    DQ = np.asarray(DQ, np.float64)
    m = DQ.shape[1]
    if loss == "rank":
        gt = (DQ[:, None, :] > DQ[:, :, None]).sum(axis=2)
        eq = (DQ[:, None, :] == DQ[:, :, None]).sum(axis=2) - 1
        return np.ascontiguousarray(1.0 + gt + 0.5 * eq, dtype=np.float64), 0
    regret = DQ.max(axis=1, keepdims=True) - DQ
    if loss == "top1":
        return np.ascontiguousarray(m * (regret > 0), dtype=np.float64), 1
    scale = regret.mean() * m / max(m - 1, 1)
    if not scale > 0:
        return np.zeros_like(DQ), 1
    return np.ascontiguousarray(m * regret / scale), 1


def worst_term(loss: str, m: int) -> float:
    """The largest ranking term one state can carry (m >= 2 actions), the unit of the posterior proposal's tilt
    κ: under ``"rank"`` the squared rank differences of the reversed order, Σ_a (m + 1 - 2a)² = m (m² - 1) / 3
    (2, 8, 20 for 2, 3, 4 actions); under ``"top1"`` a wrong argmax, m. ``"regret"`` takes top1's unit (its
    table has top1's mean cost for a random action; one state's regret can exceed it). With two actions the rank
    and top1 losses both give 2."""
    return m * (m * m - 1) / 3.0 if loss == "rank" else float(m)


def point_steps(base, amapw, trank, mode=0):
    """Every point's ranking term as a step function of the output v of a tree with one output feeding one
    action a with a positive weight (Q̂_a = base_a + w v): (c, t0, dlt), c and dlt (N, B) the breakpoints and
    the increments at them, t0 (N,) the term below them; B = m - 1 under mode 0, 1 under mode 1
    (:func:`rank_breakpoints`). ``None`` for any other tree (no tilt)."""
    N, m = base.shape
    if amapw.shape[0] != 1 or m < 2:
        return None
    nz = np.flatnonzero(amapw[0])
    if nz.size != 1 or not amapw[0, nz[0]] > 0:
        return None
    a = int(nz[0])
    wa = float(amapw[0, a])
    B = 1 if mode == 1 else m - 1
    c = np.empty((N, B))
    t0 = np.empty(N)
    dlt = np.empty((N, B))
    if mode == 1:
        _rank.cost_steps(base, a, wa, trank, c, t0, dlt)
    else:
        _rank.rank_steps(base, a, wa, trank, c, t0, dlt)
    return c, t0, dlt


def rank_breakpoints(base, amapw, trank, mode=0):
    """Each point's ranking loss as a step function of the tree's output v, for a tree with one output
    that feeds one action a (Q̂_a = base_a + w v, the other actions fixed): the value t0 below every
    breakpoint, and the breakpoints with the increments at them, positioned in one sorted array of all
    breakpoints (docs/algorithm.md §3.6). Mode 0 (rank loss Σ_a (trank_a - rank(Q̂)_a)²): m - 1 breakpoints
    c_b = (base_b - base_a) / w. Mode 1 (``trank`` is a cost per action, the loss the argmax's cost): one
    breakpoint, where action a overtakes the best other action. ``None`` when the tree has several outputs
    or feeds several actions (no tilt).
    """
    steps = point_steps(base, amapw, trank, mode)
    if steps is None:
        return None
    c, t0, dlt = steps
    N, B = c.shape
    flat = c.reshape(-1)
    order = np.argsort(flat, kind="stable")
    pos = np.empty(N * B, np.int64)
    pos[order] = np.arange(N * B)
    return t0, np.ascontiguousarray(pos.reshape(N, B)), np.ascontiguousarray(flat[order]), dlt


class LeafGroups:
    """A tree's window points grouped by leaf, with each leaf's Normal posterior mean μ and s.d. s in shifted
    units (prior N(0, τ²), noise σ²): what the leaf-value passes re-read against each new base."""

    def __init__(self, leaf, Y, tau2, sigma2):
        N = leaf.shape[0]
        self.order = np.argsort(leaf, kind="stable").astype(np.int64)
        ls = leaf[self.order]
        first = np.flatnonzero(np.concatenate(([True], ls[1:] != ls[:-1])))
        self.ids = ls[first]
        self.starts = np.append(first, N).astype(np.int64)
        n = np.diff(self.starts).astype(np.float64)
        prec = 1.0 / float(tau2[0]) + n / float(sigma2[0])
        self.mu = (np.add.reduceat(Y[self.order, 0], first) / float(sigma2[0])) / prec
        self.sd = np.sqrt(1.0 / prec)


def tilted_leaf_values(groups, base, amapw, trank, mode, kappa):
    """The MAP leaf values of the tilted posterior p(T | y) exp(-κ R(T)) given the tree's cuts and the other
    trees (docs/algorithm.md §3.7): for each leaf of ``groups`` (:class:`LeafGroups`), argmin_v (v - μ)² /
    (2 s²) + κ R_leaf(v), R_leaf its points' ranking loss as a step function of v (:func:`point_steps`).
    Returns the values in the order of ``groups.ids``, or ``None`` when the tree has several outputs or feeds
    several actions.
    """
    steps = point_steps(base, amapw, trank, mode)
    if steps is None:
        return None
    c, _, dlt = steps
    out = np.empty(groups.ids.size)
    _rank.tilted_leaf_values(groups.order, groups.starts, c, dlt, groups.mu, groups.sd, float(kappa), out)
    return out


def tilt_leaf_values(slots, contrib, total, info, DX, pairs, trank, mode, passes):
    """With every tree's cuts fixed, move the ranked trees' leaf values (``info``: slot index -> (m0, τ², σ², Y,
    κ) of its fit) to the MAP of the tilted posterior, coordinate by coordinate, each tree against the others'
    current values, ``passes`` times. Updates the trees' leaf means and ``contrib`` in place; returns the new
    total."""
    groups = {}  # the cuts stay fixed, so each tree's grouping and posteriors are computed once
    for t in info:
        m0, tau2, sigma2, Y, _ = info[t]
        leaf = slots[t].tree.leaves_of(DX, pairs)
        groups[t] = (leaf, LeafGroups(leaf, Y, tau2, sigma2))
    for _ in range(passes):
        for t in sorted(info):
            s = slots[t]
            m0, _, _, _, kappa = info[t]
            leaf, g = groups[t]
            base = np.ascontiguousarray(total - contrib[t] + s.weight * (m0 @ s.amap))
            v = tilted_leaf_values(g, base, np.ascontiguousarray(s.weight * s.amap), trank, mode, kappa)
            if v is None:
                continue
            s.tree.mu[g.ids, 0] = m0[0] + v
            contrib[t] = s.weight * (s.tree.mu[leaf] @ s.amap)
            total = np.sum(contrib, axis=0)
    return total
