"""Particles, stored trees and the Ordered SMC stage loop (paper Alg. 3, spec §3).

The loop over stages and particles stays in Python (cheap: R + 1 kernel calls per stage) so that
threads can grow particles side by side (``n_jobs``); the inner work is in :mod:`qbsp_rl._kernels`.
Every particle draws from its own random stream, keyed by (batch, tree, sweep, stage, particle), so
the result does not depend on ``n_jobs``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._kernels import extend as _ek
from ._kernels import grow as _gk
from ._kernels.rng import make_state

_PARTICLE_FIELDS = ("left", "right", "pair", "cc", "ss", "uu", "tsplit", "start", "end",
                    "S", "Q2", "logm", "pe", "rate")
_STORED_NODE_FIELDS = ("left", "right", "parent", "pair", "cc", "ss", "uu", "tsplit",
                       "hoff", "hlen", "mu", "cnt", "sse")


@dataclass
class TreeData:
    """What every particle of one tree's SMC reads (shared, read-only)."""

    X: np.ndarray        # (N, d) scaled window states
    Y: np.ndarray        # (N, mo) targets shifted by m0
    pairs: np.ndarray    # (P, 2) int64
    m0: np.ndarray       # (mo,)
    tau2: np.ndarray     # (mo,)
    sigma2: np.ndarray   # (mo,)
    min_leaf: int
    max_leaves: int
    use_rank: bool
    base: np.ndarray     # (N, m) other trees' contribution to Q̂ on the window, plus this tree's m0 mapped
    amapw: np.ndarray    # (mo, m) weighted map from this tree's outputs to actions
    trank: np.ndarray    # (N, m) teacher ranks

    @property
    def N(self) -> int:
        return self.X.shape[0]


class Particle:
    """One SMC particle: node arrays (capacity doubles on demand) plus per-point state."""

    def __init__(self, cap: int, N: int, P: int, mo: int, _empty: bool = False):
        if _empty:
            return
        self.left = np.empty(cap, np.int32)
        self.right = np.empty(cap, np.int32)
        self.pair = np.empty(cap, np.int32)
        self.cc = np.empty(cap)
        self.ss = np.empty(cap)
        self.uu = np.empty(cap)
        self.tsplit = np.empty(cap)
        self.start = np.empty(cap, np.int64)
        self.end = np.empty(cap, np.int64)
        self.S = np.empty((cap, mo))
        self.Q2 = np.empty((cap, mo))
        self.logm = np.empty(cap)
        self.pe = np.empty((cap, P))
        self.rate = np.empty(cap)
        self.perm = np.empty(N, np.int64)
        self.pred = np.empty((N, mo))
        self.rterm = np.zeros(N)
        self.st = np.zeros(3)
        self.ist = np.zeros(2, np.int64)

    def arrays(self):
        return tuple(getattr(self, f) for f in _PARTICLE_FIELDS) + (
            self.perm, self.pred, self.rterm, self.st, self.ist)

    def copy(self) -> "Particle":
        new = Particle(0, 0, 0, 0, _empty=True)
        for f in _PARTICLE_FIELDS + ("perm", "pred", "rterm", "st", "ist"):
            setattr(new, f, getattr(self, f).copy())
        return new

    def enlarge(self) -> None:
        cap = self.left.shape[0]
        for f in _PARTICLE_FIELDS:
            a = getattr(self, f)
            b = np.empty((2 * cap,) + a.shape[1:], a.dtype)
            b[:cap] = a
            setattr(self, f, b)

    @property
    def loglik(self) -> float:
        return float(self.st[1])

    @property
    def rank_sum(self) -> float:
        return float(self.st[2])

    @property
    def n_leaves(self) -> int:
        return int(self.ist[1])

    @property
    def n_nodes(self) -> int:
        return int(self.ist[0])

    # ------------------------------------------------------------------ kernels
    @classmethod
    def root(cls, data: TreeData, cap: int) -> "Particle":
        p = cls(cap, data.N, data.pairs.shape[0], data.Y.shape[1])
        _gk.init_root(data.X, data.Y, data.pairs, data.tau2, data.sigma2, data.min_leaf, data.use_rank,
                      data.base, data.amapw, data.trank, *p.arrays())
        return p

    def grow(self, data: TreeData, t_end: float, rng_state: np.ndarray) -> None:
        while True:
            status = _gk.grow_stage(data.X, data.Y, data.pairs, data.tau2, data.sigma2, data.min_leaf,
                                    data.max_leaves, data.use_rank, data.base, data.amapw, data.trank,
                                    t_end, rng_state, *self.arrays())
            if status != 1:
                return
            self.enlarge()

    def finish_rates(self, data: TreeData, all_leaves: bool = False) -> None:
        """Exact rates for the leaves that only carry a bound (or for every leaf)."""
        _gk.finish_rates(data.X, data.pairs, data.min_leaf, self.left, self.start, self.end, self.pe,
                         self.rate, self.perm, self.ist, all_leaves)


class StoredTree:
    """A tree kept between batches: cuts, split times, per-node hulls and node statistics."""

    def __init__(self, cap: int, P: int, mo: int, pool_cap: int = 64, _empty: bool = False):
        if _empty:
            return
        self.left = np.full(cap, -1, np.int32)
        self.right = np.full(cap, -1, np.int32)
        self.parent = np.full(cap, -1, np.int32)
        self.pair = np.full(cap, -1, np.int32)
        self.cc = np.zeros(cap)
        self.ss = np.zeros(cap)
        self.uu = np.zeros(cap)
        self.tsplit = np.full(cap, np.inf)
        self.hoff = np.zeros((cap, P), np.int64)
        self.hlen = np.zeros((cap, P), np.int64)
        self.mu = np.zeros((cap, mo))
        self.cnt = np.zeros(cap)
        self.sse = np.zeros(cap)
        self.poolx = np.empty(pool_cap)
        self.pooly = np.empty(pool_cap)
        self.tst = np.array([1, 0], np.int64)  # a single empty root leaf

    @property
    def n_nodes(self) -> int:
        return int(self.tst[0])

    @property
    def n_leaves(self) -> int:
        return int(np.sum(self.left[: self.n_nodes] < 0))

    def copy(self) -> "StoredTree":
        new = StoredTree(0, 0, 0, _empty=True)
        for f in _STORED_NODE_FIELDS + ("poolx", "pooly", "tst"):
            setattr(new, f, getattr(self, f).copy())
        return new

    def ensure_nodes(self, n_more: int) -> None:
        need = self.n_nodes + n_more
        cap = self.left.shape[0]
        if need <= cap:
            return
        new_cap = max(2 * cap, need)
        for f in _STORED_NODE_FIELDS:
            a = getattr(self, f)
            fill = {"left": -1, "right": -1, "parent": -1, "pair": -1, "tsplit": np.inf}.get(f, 0)
            b = np.full((new_cap,) + a.shape[1:], fill, a.dtype)
            b[:cap] = a
            setattr(self, f, b)

    def extend(self, Xnew: np.ndarray, order: np.ndarray, budget: float, pairs: np.ndarray,
               rng_state: np.ndarray) -> int:
        """Online expansion with the new (scaled) points; returns how many cuts were inserted."""
        self.ensure_nodes(2 * len(order))
        self.poolx, self.pooly, n_ins = _ek.extend_batch(
            Xnew, order, float(budget), pairs, rng_state, self.left, self.right, self.parent, self.pair,
            self.cc, self.ss, self.uu, self.tsplit, self.hoff, self.hlen, self.poolx, self.pooly, self.tst)
        return int(n_ins)

    @classmethod
    def from_particle(cls, p: Particle, data: TreeData) -> "StoredTree":
        nn = p.n_nodes
        P = data.pairs.shape[0]
        mo = data.Y.shape[1]
        t = cls(nn, P, mo, pool_cap=max(64, nn * P * 8))
        t.poolx, t.pooly = _ek.persist(
            data.X, data.pairs, data.m0, data.tau2, data.sigma2, data.Y,
            p.left, p.right, p.pair, p.cc, p.ss, p.uu, p.tsplit, p.start, p.end, p.S, p.Q2, p.perm, nn,
            t.left, t.right, t.parent, t.pair, t.cc, t.ss, t.uu, t.tsplit, t.hoff, t.hlen, t.mu, t.cnt,
            t.sse, t.poolx, t.pooly, t.tst)
        return t

    def materialize(self, data: TreeData) -> Particle:
        """Route the window through this tree: a particle with every node (for reference weights)."""
        nn = self.n_nodes
        p = Particle(max(nn, 1), data.N, data.pairs.shape[0], data.Y.shape[1])
        _gk.materialize(data.X, data.Y, data.tau2, data.sigma2, data.use_rank, data.base, data.amapw,
                        data.trank, self.left[:nn], self.right[:nn], self.pair[:nn], self.cc[:nn],
                        self.ss[:nn], self.uu[:nn], self.tsplit[:nn], data.pairs, *p.arrays())
        return p

    def leaves_of(self, X: np.ndarray, pairs: np.ndarray) -> np.ndarray:
        out = np.empty(X.shape[0], np.int64)
        nn = self.n_nodes
        _gk.leaf_of_points(X, self.left[:nn], self.right[:nn], self.pair[:nn], self.cc[:nn], self.ss[:nn],
                           self.uu[:nn], pairs, out)
        return out

    # ------------------------------------------------------------------ persistence
    def to_arrays(self, prefix: str) -> dict:
        nn = self.n_nodes
        used = int(self.tst[1])
        out = {f"{prefix}{f}": getattr(self, f)[:nn] for f in _STORED_NODE_FIELDS}
        out[f"{prefix}poolx"] = self.poolx[:used]
        out[f"{prefix}pooly"] = self.pooly[:used]
        out[f"{prefix}tst"] = self.tst
        return out

    @classmethod
    def from_arrays(cls, arrays: dict, prefix: str) -> "StoredTree":
        t = cls(0, 0, 0, _empty=True)
        dtypes = {"left": np.int32, "right": np.int32, "parent": np.int32, "pair": np.int32,
                  "hoff": np.int64, "hlen": np.int64, "tst": np.int64}
        for f in _STORED_NODE_FIELDS + ("poolx", "pooly", "tst"):
            a = np.array(arrays[f"{prefix}{f}"], dtype=dtypes.get(f, np.float64))
            setattr(t, f, a)
        if t.poolx.shape[0] == 0:
            t.poolx = np.empty(64)
            t.pooly = np.empty(64)
        return t


def _softmax(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    finite = np.isfinite(v)
    out = np.zeros_like(v)
    if not finite.any():
        return out
    z = v[finite] - v[finite].max()
    e = np.exp(z)
    out[finite] = e / e.sum()
    return out


def ordered_smc(data: TreeData, reference: StoredTree | None, *, budget: float, n_particles: int,
                n_stages: int, ranking_weight: float, eta: float, seed_key, entropy, pool=None) -> Particle:
    """Ordered SMC for one tree (Alg. 3 with the corrections of spec §3.2-3.4, Mode A weights).

    Every stage clones the last winner R times, grows each clone on (B_{i-1}, B_i], weighs it by its
    marginal-likelihood ratio, adds the reference truncated at B_i, mixes the normalised likelihood
    weights with normalised ranking weights, W = (1 - α) softmax(ℓ) + α softmax(-η N ρ), and draws one
    winner. Particles over ``data.max_leaves`` leaves get weight 0.
    """
    N = data.N
    m = data.base.shape[1]
    cap0 = int(min(max(2 * data.max_leaves + 1, 8), 2 * N + 1, 4096))
    winner = Particle.root(data, cap0)
    full_ref = reference.materialize(data) if reference is not None else None
    ref_prev_ll = winner.loglik
    pick_rng = np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=tuple(seed_key) + (1 << 20,)))
    bounds = budget * np.arange(1, n_stages + 1) / n_stages
    b_prev = 0.0
    for i, b_i in enumerate(bounds):
        clones = [winner.copy() for _ in range(n_particles)]
        states = [make_state(np.random.SeedSequence(entropy, spawn_key=tuple(seed_key) + (i, r)))
                  for r in range(n_particles)]
        for c in clones:
            c.st[0] = b_prev

        def run(r):
            clones[r].grow(data, float(b_i), states[r])

        if pool is not None:
            list(pool.map(run, range(n_particles)))
        else:
            for r in range(n_particles):
                run(r)
        if full_ref is not None:
            ref = Particle(max(full_ref.n_nodes, 1), N, data.pairs.shape[0], data.Y.shape[1])
            fr = full_ref
            _gk.truncate(float(b_i), data.use_rank, data.base, data.amapw, data.trank, data.tau2, data.sigma2,
                         fr.left, fr.right, fr.pair, fr.cc, fr.ss, fr.uu, fr.tsplit, fr.start, fr.end, fr.S,
                         fr.Q2, fr.logm, fr.perm, *ref.arrays())
        else:
            ref = Particle.root(data, cap0)
            ref.st[0] = float(b_i)
        cands = clones + [ref]
        ell = np.array([c.loglik - winner.loglik for c in clones] + [ref.loglik - ref_prev_ll])
        over = np.array([c.n_leaves > data.max_leaves for c in cands])
        ell[over] = -np.inf
        W = _softmax(ell)
        if ranking_weight > 0.0 and data.use_rank:
            score = np.array([-eta * c.rank_sum / m for c in cands])
            score[over] = -np.inf
            W = (1.0 - ranking_weight) * W + ranking_weight * _softmax(score)
        if W.sum() <= 0:
            W = np.where(over, 0.0, 1.0)
        W = W / W.sum()
        w = int(pick_rng.choice(len(cands), p=W))
        ref_prev_ll = ref.loglik
        winner = cands[w]
        # the winner's leaves get exact rates once here rather than in each of the next R clones
        winner.finish_rates(data, all_leaves=(w == n_particles and full_ref is not None))
        b_prev = float(b_i)
    return winner


def calibrate_budget(X: np.ndarray, pairs: np.ndarray, *, target_leaves: float, max_leaves: int,
                     min_leaf: int, n_replicates: int, rng_state: np.ndarray) -> float:
    """Budget B whose prior mean leaf count on X is ``target_leaves`` (spec §1.8, findings §3).

    One prior growth per replicate gives the whole leaves(B) step function; the mean over replicates
    is non-decreasing in B, and B is the smallest split time at which it reaches the target (trees
    capped at ``max_leaves`` count as ``max_leaves`` beyond their last split).
    """
    cap = int(max(2, min(max_leaves, 2 * target_leaves + 2)))
    times = _gk.prior_split_times(X, pairs, int(min_leaf), cap, rng_state, int(n_replicates))
    finite = np.sort(times[np.isfinite(times)])
    if finite.size == 0:
        return 1.0  # nothing can be cut (too few distinct points): any budget gives one leaf
    for t in finite:
        mean_leaves = 1.0 + np.mean(np.sum(times <= t, axis=1))
        if mean_leaves >= target_leaves:
            return float(t)
    return float(finite[-1])
