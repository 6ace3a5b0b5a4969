"""Particles, stored trees and the Ordered SMC stage loop (paper Alg. 3; docs/algorithm.md §3).

The loop over stages and particles stays in Python (R + 1 kernel calls per stage) so that threads can
grow particles beside the reference's truncation, and the calibration's prior trees side by side
(``n_jobs``); the inner work is in :mod:`qbsp_rl.model._kernels`. Every particle and every calibration tree draws
from its own random stream, keyed by (batch, tree, sweep, stage, particle), and every leaf's candidates from
a stream of the particle's key and its node id, so leaves born together are prepared side by side
(:meth:`Particle.grow`) and the result does not depend on ``n_jobs``.
"""
from __future__ import annotations

import threading

import numpy as np

from ._kernels import extend as _ek
from ._kernels import extend_thin as _etk
from ._kernels import grow as _gk
from ._kernels import posterior as _pk
from ._kernels import layout as _lay
from ._kernels import reference as _rk
from ._kernels import rng as _rng
from ._ranking import rank_breakpoints

# Leaves born together (a split's two children, a truncated reference's leaves) are prepared side by side
# in the pool when they hold at least this many points between them (below, a handover costs more than it
# saves)
_DEFER_POINTS = 2048

_STORED_NODE_FIELDS = ("left", "right", "parent", "pair", "cc", "ss", "uu", "tsplit", "hx", "hy", "hlen",
                       "mu", "cnt", "sse")
# a thinned stored tree keeps no hull: per node its points' feature box and their range in its permutation
_THIN_NODE_FIELDS = ("blo", "bhi", "pstart", "pend")
_STORED_FILL = {"left": -1, "right": -1, "parent": -1, "pair": -1, "tsplit": np.inf}
_STORED_DTYPES = {"left": np.int32, "right": np.int32, "parent": np.int32, "pair": np.int32, "hlen": np.int32,
                  "tst": np.int64, "pstart": np.int64, "pend": np.int64, "pperm": np.int64}


class TreeData:
    """What every particle of one tree's SMC reads (shared, read-only), and its configuration.

    ``n_candidates`` K selects the cut proposal: 0 is the paper's prior proposal, K >= 1 the posterior
    proposal with K prior (pair, θ) candidates per cut. ``min_child`` only matters for K >= 1. ``hulls``: the
    window's hulls from :func:`window_hulls` (shared by the trees of a batch), read by the roots.
    """

    def __init__(self, X, Y, pairs, m0, tau2, sigma2, min_leaf, max_leaves, use_rank, base, amapw, trank,
                 n_candidates=0, min_child=1, subsample=_lay.SUBSAMPLE, rank_tilt=0.0, rank_mode=0,
                 hulls=None, thinned=False, screen=False):
        N = X.shape[0]
        base = np.ascontiguousarray(base, np.float64)
        amapw = np.ascontiguousarray(amapw, np.float64)
        trank = np.ascontiguousarray(trank, np.float64)
        tilted = use_rank and rank_tilt > 0 and n_candidates > 0
        tilt = rank_breakpoints(base, amapw, trank, rank_mode) if tilted else None
        if tilt is None:
            kappa, t0, pos, val, dlt = 0.0, np.zeros(N), np.zeros((N, 0), np.int64), np.zeros(0), np.zeros((N, 0))
        else:
            kappa = float(rank_tilt)
            t0, pos, val, dlt = tilt
        self.m0 = np.asarray(m0, np.float64)
        tau2 = np.ascontiguousarray(tau2, np.float64)
        sigma2 = np.ascontiguousarray(sigma2, np.float64)
        lgn, qcoef = _gk.count_tables(N, tau2, sigma2)
        self.win = _lay.Window(np.ascontiguousarray(X, np.float64), np.ascontiguousarray(Y, np.float64),
                               np.ascontiguousarray(pairs, np.int64), tau2, sigma2,
                               base, amapw, trank, lgn, qcoef, int(rank_mode), kappa, t0, pos, val, dlt,
                               *(hulls if hulls is not None else (np.zeros(0), np.zeros(0), np.zeros(0, np.int64))))
        if thinned and X.shape[1] < 2:
            raise ValueError(f"thinned rates need at least 2 features. Got {X.shape[1]} instead.")
        self.cfg = _lay.Config(int(min_leaf), int(min_child), int(max_leaves), bool(use_rank), int(n_candidates),
                               int(subsample), bool(thinned), bool(thinned and screen))
        self._const = None
        self._scratch = threading.local()

    # convenient read-only views
    X = property(lambda self: self.win.X)
    Y = property(lambda self: self.win.Y)
    pairs = property(lambda self: self.win.pairs)
    tau2 = property(lambda self: self.win.tau2)
    sigma2 = property(lambda self: self.win.sigma2)
    base = property(lambda self: self.win.base)
    max_leaves = property(lambda self: self.cfg.max_leaves)
    use_rank = property(lambda self: self.cfg.use_rank)

    @property
    def N(self) -> int:
        return self.win.X.shape[0]

    @property
    def mo(self) -> int:
        return self.win.Y.shape[1]

    @property
    def const(self) -> float:
        if self._const is None:
            self._const = float(_gk.window_constant(self.win))
        return self._const

    def scratch(self, cap: int) -> _lay.Scratch:
        """This thread's scratch space (re-made when a particle needs a larger node capacity)."""
        sc = getattr(self._scratch, "sc", None)
        if sc is None or sc.absr.shape[0] < cap:
            sc = _lay.make_scratch(self.N, self.pairs.shape[0], self.mo, self.base.shape[1],
                                   self.cfg.n_candidates, max(cap, 16), self.win.rk_val.shape[0],
                                   self.win.X.shape[1], self.win.rk_pos.shape[1], self.cfg.thinned)
            self._scratch.sc = sc
        return sc


class Particle:
    """One SMC particle: a :class:`~qbsp_rl.model._kernels.layout.Particle` bundle whose node capacity doubles
    on demand."""

    __slots__ = ("a",)

    def __init__(self, arrays: _lay.Particle):
        self.a = arrays

    def __getattr__(self, name):
        return getattr(self.a, name)

    @classmethod
    def empty(cls, data: TreeData, cap: int) -> "Particle":
        # thinned rates keep no perimeter per pair: one column, so a particle's size does not follow P
        return cls(_lay.empty_particle(cap, data.N, 1 if data.cfg.thinned else data.pairs.shape[0], data.mo))

    def copy(self) -> "Particle":
        return Particle(_lay.Particle(*(f.copy() for f in self.a)))

    def enlarge(self) -> None:
        cap = self.a.left.shape[0]
        fields = {}
        for name in _lay.NODE_FIELDS:
            a = getattr(self.a, name)
            b = np.empty((2 * cap,) + a.shape[1:], a.dtype)
            b[:cap] = a
            fields[name] = b
        self.a = self.a._replace(**fields)

    @property
    def loglik(self) -> float:
        """Log marginal likelihood of the window under this tree (every output, exact)."""
        return float(self.a.st[1])

    @property
    def rank_sum(self) -> float:
        return float(self.a.st[2])

    @property
    def stage_logw(self) -> float:
        return float(self.a.st[3])

    @property
    def n_leaves(self) -> int:
        return int(self.a.ist[1])

    @property
    def n_nodes(self) -> int:
        return int(self.a.ist[0])

    # ------------------------------------------------------------------ kernels
    @classmethod
    def root(cls, data: TreeData, cap: int) -> "Particle":
        p = cls.empty(data, cap)
        _gk.init_root(data.win, data.cfg, p.a, data.scratch(cap))
        return p

    def grow(self, data: TreeData, t_end: float, rng_state: np.ndarray, quota: int | None = None,
             prior_cuts: bool = False, pool=None) -> None:
        """Grow up to time ``t_end`` with the tree's proposal (the posterior one stops at ``quota`` leaves;
        ``prior_cuts`` makes a posterior-path particle draw its cuts from the prior). With a ``pool``, the
        posterior proposal prepares the candidates of leaves born together side by side (the same tree:
        every leaf draws them from its own stream)."""
        if data.cfg.n_candidates > 0:
            q = int(data.max_leaves if quota is None else min(quota, data.max_leaves))
            key = np.uint64(_rng.next_u64(rng_state))  # the leaves' candidate streams of this call
            defer = _DEFER_POINTS if (pool is not None and not prior_cuts) else 0
            pend = np.empty(self.a.left.shape[0] + 1, np.int64)
            while True:
                status = _pk.grow_stage_posterior(data.win, data.cfg, self.a, float(t_end), q, rng_state,
                                                  data.scratch(1), bool(prior_cuts), key, defer, pend)
                if status == 1:
                    self.enlarge()
                    pend = np.empty(self.a.left.shape[0] + 1, np.int64)
                elif status == 3:
                    self._prepare_side_by_side(data, pend[1:1 + pend[0]].copy(), key, pool)
                else:
                    return
        while True:
            status = _gk.grow_stage(data.win, data.cfg, self.a, float(t_end), rng_state,
                                    data.scratch(self.a.left.shape[0]))
            if status != 1:
                return
            self.enlarge()

    def _prepare_side_by_side(self, data: TreeData, ids: np.ndarray, key, pool) -> None:
        """The candidates of leaves ``ids`` in two shares of about equal points, one in this thread and one
        in the pool (taken back and done here if no worker has started it: the pool may be busy)."""
        sizes = self.a.end[ids] - self.a.start[ids]
        mine, theirs, n_mine, n_theirs = [], [], 0, 0
        for i in np.argsort(-sizes, kind="stable"):  # largest first, each to the lighter share
            if n_mine <= n_theirs:
                mine.append(ids[i])
                n_mine += sizes[i]
            else:
                theirs.append(ids[i])
                n_theirs += sizes[i]
        mine, theirs = np.array(mine, np.int64), np.array(theirs, np.int64)

        def work(part):
            _pk.prepare_leaves(data.win, data.cfg, self.a, part, key, data.scratch(1))

        fut = pool.submit(work, theirs)
        work(mine)
        result_or_run(fut, lambda: work(theirs))

    def finish_rates(self, data: TreeData, all_leaves: bool = False) -> None:
        """Exact rates for the leaves that only carry a bound (or for every leaf)."""
        _gk.finish_rates(data.win, data.cfg, self.a, all_leaves, data.scratch(self.a.left.shape[0]))


class StoredTree:
    """A tree kept between batches: cuts, split times, node statistics and what online expansion reads: per-node
    hulls (fixed slots of ``HULL_MAX`` vertices, :mod:`qbsp_rl.model._kernels.extend`), or with thinned rates
    (``thinned``) per-node feature boxes and the fit-time points' ranges in ``pperm``, a permutation of the window
    the tree was fitted on (:mod:`qbsp_rl.model._kernels.extend_thin`)."""

    def __init__(self, cap: int, P: int, mo: int, _empty: bool = False, d: int = 0, thinned: bool = False):
        self.thinned = bool(thinned)
        if _empty:
            return
        H = _ek.HULL_MAX
        if thinned:
            P = 0  # no hull slots
            self.blo = np.zeros((cap, d))
            self.bhi = np.zeros((cap, d))
            self.pstart = np.zeros(cap, np.int64)
            self.pend = np.zeros(cap, np.int64)
            self.pperm = np.zeros(0, np.int64)
        self.left = np.full(cap, -1, np.int32)
        self.right = np.full(cap, -1, np.int32)
        self.parent = np.full(cap, -1, np.int32)
        self.pair = np.full(cap, -1, np.int32)
        self.cc = np.zeros(cap)
        self.ss = np.zeros(cap)
        self.uu = np.zeros(cap)
        self.tsplit = np.full(cap, np.inf)
        self.hx = np.zeros((cap, P, H))
        self.hy = np.zeros((cap, P, H))
        self.hlen = np.zeros((cap, P), np.int32)
        self.mu = np.zeros((cap, mo))
        self.cnt = np.zeros(cap)
        self.sse = np.zeros(cap)
        self.tst = np.array([1], np.int64)  # a single empty root leaf

    @property
    def n_nodes(self) -> int:
        return int(self.tst[0])

    @property
    def n_leaves(self) -> int:
        return int(np.sum(self.left[: self.n_nodes] < 0))

    def _node_fields(self) -> tuple:
        return _STORED_NODE_FIELDS + (_THIN_NODE_FIELDS if self.thinned else ())

    @property
    def nbytes(self) -> int:
        extra = ("pperm",) if self.thinned else ()
        return int(sum(getattr(self, f).nbytes for f in self._node_fields() + ("tst",) + extra))

    def copy(self) -> "StoredTree":
        """A copy of the used nodes only (the slack that online expansion reserved is not kept)."""
        new = StoredTree(0, 0, 0, _empty=True, thinned=self.thinned)
        nn = self.n_nodes
        for f in self._node_fields():
            setattr(new, f, getattr(self, f)[:nn].copy())
        new.tst = self.tst.copy()
        if self.thinned:
            new.pperm = self.pperm.copy()
        return new

    def ensure_nodes(self, n_more: int) -> None:
        need = self.n_nodes + n_more
        cap = self.left.shape[0]
        if need <= cap:
            return
        new_cap = max(2 * cap, need)
        for f in self._node_fields():
            a = getattr(self, f)
            b = np.full((new_cap,) + a.shape[1:], _STORED_FILL.get(f, 0), a.dtype)
            b[:cap] = a
            setattr(self, f, b)

    def compact(self) -> None:
        """Drop unused node capacity."""
        nn = self.n_nodes
        for f in self._node_fields():
            setattr(self, f, np.ascontiguousarray(getattr(self, f)[:nn]))

    def extend(self, Xnew: np.ndarray, order: np.ndarray, budget: float, pairs: np.ndarray,
               rng_state: np.ndarray, Xold: np.ndarray | None = None) -> int:
        """Online expansion with the new (scaled) points; returns how many cuts were inserted. A thinned tree
        also reads ``Xold``, the (scaled) window it was fitted on, rows in the same order."""
        if self.thinned:
            return self._extend_thinned(Xnew, order, budget, pairs, rng_state, Xold)
        n_ins = 0
        done = 0
        while done < len(order):
            # room for a fraction of the worst case (2 nodes per point); the kernel stops when it is used up
            self.ensure_nodes(2 * max(32, (len(order) - done) // 8))
            ins, done = _ek.extend_batch(
                Xnew, order, done, float(budget), pairs, rng_state, self.left, self.right, self.parent,
                self.pair, self.cc, self.ss, self.uu, self.tsplit, self.hx, self.hy, self.hlen, self.tst)
            n_ins += ins
        self.compact()
        return int(n_ins)

    def _extend_thinned(self, Xnew, order, budget, pairs, rng_state, Xold) -> int:
        if Xold is None or Xold.ndim != 2 or Xold.shape[0] != self.pperm.shape[0] or Xold.shape[1] != Xnew.shape[1]:
            found = None if Xold is None else Xold.shape
            raise ValueError(f"a thinned stored tree extends against the {self.pperm.shape[0]} rows it was fitted on. "
                             f"Got {found} instead.")
        d = Xnew.shape[1]
        n = len(order)
        ehead = np.full(self.left.shape[0], -1, np.int64)
        enext = np.empty(0, np.int64)
        epoint = np.empty(0, np.int64)
        est = np.zeros(1, np.int64)
        lo_s, hi_s = np.empty(d), np.empty(d)
        n_ins = 0
        done = 0
        while done < n:
            self.ensure_nodes(2 * max(32, (n - done) // 8))
            if ehead.shape[0] < self.left.shape[0]:
                ehead = np.concatenate([ehead, np.full(self.left.shape[0] - ehead.shape[0], -1, np.int64)])
            need = int(est[0]) + 2 * self.left.shape[0] + n + 2
            if enext.shape[0] < need:
                size = max(2 * enext.shape[0], need, 1024)
                enext = np.concatenate([enext, np.empty(size - enext.shape[0], np.int64)])
                epoint = np.concatenate([epoint, np.empty(size - epoint.shape[0], np.int64)])
            ins, done = _etk.extend_batch_thinned(
                np.ascontiguousarray(Xold, np.float64), Xnew, order, done, float(budget), pairs, rng_state, self.left,
                self.right, self.parent, self.pair, self.cc, self.ss, self.uu, self.tsplit, self.blo, self.bhi,
                self.pstart, self.pend, self.pperm, ehead, enext, epoint, est, self.tst, lo_s, hi_s)
            n_ins += ins
        self.compact()
        return int(n_ins)

    @classmethod
    def from_particle(cls, p: Particle, data: TreeData) -> "StoredTree":
        nn = p.n_nodes
        N = data.N
        sc = data.scratch(1)  # this thread's: its gathered-node buffers
        if data.cfg.thinned:
            t = cls(nn, 0, data.mo, d=data.X.shape[1], thinned=True)
            pairs = np.zeros((0, 2), np.int64)  # node statistics only: the hull loops run over no pair
        else:
            t = cls(nn, data.pairs.shape[0], data.mo)
            pairs = data.pairs
        _ek.persist(data.X, pairs, data.m0, data.tau2, data.sigma2, data.Y,
                    p.left, p.right, p.pair, p.cc, p.ss, p.uu, p.tsplit, p.start, p.end, p.S, p.perm, nn,
                    t.left, t.right, t.parent, t.pair, t.cc, t.ss, t.uu, t.tsplit, t.hx, t.hy, t.hlen, t.mu,
                    t.cnt, t.sse, t.tst, np.empty(2 * _ek.HULL_MAX), np.empty(2 * _ek.HULL_MAX),
                    np.empty(N + 2 * _ek.HULL_MAX + 1), np.empty(N + 2 * _ek.HULL_MAX + 1),
                    np.empty(N + 2 * _ek.HULL_MAX, np.int64), sc.xt, sc.ext_hi, sc.ext_lo)
        if data.cfg.thinned:
            t.pperm = np.empty(N, np.int64)
            _etk.persist_boxes(data.X, p.left, p.right, p.start, p.end, p.perm, nn, t.blo, t.bhi, t.pstart, t.pend,
                               t.pperm)
        t.tsplit[t.left < 0] = np.inf  # particles keep a leaf's settled time there; stored leaves have none
        return t

    def materialize(self, data: TreeData) -> Particle:
        """Route the window through this tree: a particle with every node (for reference weights)."""
        nn = self.n_nodes
        p = Particle.empty(data, max(nn, 1))
        _rk.materialize(data.win, self.left[:nn], self.right[:nn], self.pair[:nn], self.cc[:nn], self.ss[:nn],
                        self.uu[:nn], self.tsplit[:nn], p.a)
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
        out = {f"{prefix}{f}": getattr(self, f)[:nn] for f in self._node_fields()}
        out[f"{prefix}tst"] = self.tst
        if self.thinned:
            out[f"{prefix}pperm"] = self.pperm
        return out

    @classmethod
    def from_arrays(cls, arrays: dict, prefix: str, version: int = 2) -> "StoredTree":
        t = cls(0, 0, 0, _empty=True, thinned=f"{prefix}pperm" in arrays)
        if version < 2:
            return cls._from_v1_arrays(arrays, prefix)
        for f in t._node_fields() + ("tst",) + (("pperm",) if t.thinned else ()):
            setattr(t, f, np.array(arrays[f"{prefix}{f}"], dtype=_STORED_DTYPES.get(f, np.float64)))
        if t.hx.ndim != 3 or t.hx.shape[2] != _ek.HULL_MAX:
            raise ValueError(f"stored hull slots must have {_ek.HULL_MAX} vertices. Got shape {t.hx.shape} instead.")
        return t

    @classmethod
    def _from_v1_arrays(cls, arrays: dict, prefix: str) -> "StoredTree":
        """Format 1 kept every hull in one vertex pool (offsets ``hoff``, lengths ``hlen``): move each
        into its fixed slot (reduced to HULL_MAX vertices if it had more)."""
        hoff = np.asarray(arrays[f"{prefix}hoff"], np.int64)
        hlen = np.asarray(arrays[f"{prefix}hlen"], np.int64)
        poolx = np.asarray(arrays[f"{prefix}poolx"], np.float64)
        pooly = np.asarray(arrays[f"{prefix}pooly"], np.float64)
        C, P = hoff.shape
        mo = np.asarray(arrays[f"{prefix}mu"]).shape[1]
        t = cls(C, P, mo)
        for f in ("left", "right", "parent", "pair", "cc", "ss", "uu", "tsplit", "mu", "cnt", "sse"):
            setattr(t, f, np.array(arrays[f"{prefix}{f}"], dtype=_STORED_DTYPES.get(f, np.float64)))
        for k in range(C):
            for p in range(P):
                o, h = hoff[k, p], hlen[k, p]
                t.hlen[k, p] = _ek.reduce_hull(poolx[o:o + h], pooly[o:o + h], h, t.hx[k, p], t.hy[k, p])
        t.tst = np.array([np.asarray(arrays[f"{prefix}tst"])[0]], np.int64)
        return t


def window_hulls(X: np.ndarray, pairs: np.ndarray) -> tuple:
    """(pool_x, pool_y, off): the hull of all the rows of X for every pair
    (:func:`qbsp_rl.model._kernels.grow.window_hulls`), computed once per batch for the roots of all its trees."""
    N, d = X.shape
    return _gk.window_hulls(X, pairs, np.empty((d, N)), np.zeros(d, np.int64), np.zeros(d, np.int64),
                            np.empty(N + 1), np.empty(N + 1), np.empty(N, np.int64))


def result_or_run(future, fn):
    """The result of ``future``, or of ``fn()`` called here if no worker has started the future yet (the
    pool may be busy with other work: the calling thread never waits behind a queue)."""
    return fn() if future.cancel() else future.result()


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


def _streams(entropy, key, n_stages, n_streams) -> np.ndarray:
    """(n_stages, n_streams, 4) xoshiro states for one tree's SMC, from one SeedSequence keyed by ``key``
    (a SeedSequence per particle and stage cost a third of a millisecond each)."""
    s = np.random.SeedSequence(entropy, spawn_key=tuple(int(k) for k in key)).generate_state(
        4 * n_stages * n_streams, np.uint64).reshape(n_stages, n_streams, 4)
    zero = ~s.any(axis=2)
    s[zero, 0] = np.uint64(1)  # never an all-zero state (probability 2**-256 per stream)
    return s


def ordered_smc(data: TreeData, reference: StoredTree | None, *, budget: float, n_particles: int,
                n_stages: int, ranking_weight: float, eta: float, seed_key, entropy, pool=None,
                bounds=None, weighting: str = "normaliser", prior_share: float = 0.0) -> Particle:
    """Ordered SMC for one tree (Alg. 3 with the corrections of docs/algorithm.md §3, Mode A weights).

    ``bounds`` are the stage ends B_1..B_S (default: equal time intervals of ``budget``).
    ``weighting="normaliser"`` weighs a particle by its incremental importance weight (the SMC of the
    paper); ``"realised"`` by the log marginal likelihood its tree reaches at the stage end, every candidate
    (the reference too) against the stage's starting tree, which selects the best-fitting candidate
    (docs/algorithm.md §3.5).

    Every stage clones the last winner R times, grows each clone on (B_{i-1}, B_i] and weighs it by the
    log incremental weights of its new cuts (log ρ under the prior proposal, log Ẑ under the posterior
    proposal); the reference truncated at B_i is particle R + 1, weighed on the same footing. The
    normalised likelihood weights are mixed with normalised ranking weights,
    W = (1 - α) softmax(ℓ) + α softmax(-η N ρ), and one winner is drawn. Particles over
    ``data.max_leaves`` leaves get weight 0.
    """
    N = data.N
    m = data.base.shape[1]
    # trees with a ranking loss give a share of their particles prior cuts: the likelihood-driven cuts
    # of the posterior proposal ignore the action order, and these clones give the ranking term
    # something to choose from (docs/algorithm.md §3.6)
    n_prior = int(round(prior_share * n_particles)) if (data.use_rank and ranking_weight > 0) else 0
    cap0 = int(min(max(2 * data.max_leaves + 1, 8), 2 * N + 1, 4096))
    winner = Particle.root(data, cap0)
    full_ref = reference.materialize(data) if reference is not None and reference.n_nodes > 1 else None
    pick_rng = np.random.default_rng(np.random.SeedSequence(entropy, spawn_key=tuple(seed_key) + (1 << 20,)))
    if bounds is None:
        bounds = budget * np.arange(1, n_stages + 1) / n_stages  # the paper's equal time intervals
    b_prev = 0.0
    states = _streams(entropy, tuple(seed_key) + (1 << 19,), len(bounds), n_particles + 1)
    for i, b_i in enumerate(bounds):
        # the winner is left alone as the stage's no-change candidate would be a clone; clones get
        # their own arrays (a clone's growth rewrites perm / pred / rterm in place)
        clones = [winner.copy() for _ in range(n_particles)]
        for c in clones:
            c.a.st[0] = b_prev
            c.a.st[3] = 0.0

        quota = int(np.ceil((i + 1) * data.max_leaves / n_stages))

        def run(r, inner=None):
            clones[r].grow(data, float(b_i), states[i, r], quota, prior_cuts=r < n_prior, pool=inner)

        def reference_at(b_i=b_i, b_prev=b_prev, i=i):
            if full_ref is None:
                ref = Particle.root(data, cap0)
                ref.a.st[0] = float(b_i)
                return ref
            ref = Particle.empty(data, max(full_ref.n_nodes, 1))
            sc = data.scratch(ref.a.left.shape[0])
            _rk.truncate(float(b_i), data.win, data.cfg, full_ref.a, ref.a, sc, data.const)
            if weighting != "realised":
                # the incremental weight (12 % of a CartPole fit) is only read by the normaliser weighting
                ref.a.st[3] = _rk.reference_logw(data.win, data.cfg, full_ref.a, b_prev, float(b_i),
                                                 states[i, n_particles], sc)
            return ref

        if pool is not None:
            # the reference is truncated beside the clones' growth (independent work, per-thread scratch);
            # the first clone grows in this thread, so it never waits behind other work queued in the pool
            pending = pool.submit(reference_at)
            others = [(pool.submit(run, r), r) for r in range(1, n_particles)]
            run(0, pool)  # only this thread hands work to the pool: a worker never waits on the pool
            for f, r in others:
                result_or_run(f, lambda r=r: run(r))
            ref = result_or_run(pending, reference_at)
        else:
            for r in range(n_particles):
                run(r)
            ref = reference_at()
        cands = clones + [ref]
        if weighting == "realised":
            # the log marginal likelihood each candidate reaches at the stage end, against the common base of
            # the stage's starting tree. (The reference used to be scored by its own gain over the stage: a
            # reference whose split times lie mostly beyond this batch's budget catches up by many cuts in
            # one stage and out-gained a clone that fitted far better, and the forest kept a 12-leaf tree;
            # docs/algorithm.md §3.5.)
            ell = np.array([c.loglik - winner.loglik for c in clones] + [ref.loglik - winner.loglik])
        else:
            ell = np.array([c.stage_logw for c in cands])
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
        winner = cands[w]
        # the winner's leaves get exact rates once here rather than in each of the next R clones
        if data.cfg.n_candidates <= 0:
            winner.finish_rates(data, all_leaves=(w == n_particles and full_ref is not None))
        b_prev = float(b_i)
    return winner


def calibration_cap(target_leaves: float | None, cap: int) -> int:
    """Leaves at which the calibration's prior trees stop (their split-time rows have ``cap - 1`` entries)."""
    return int(max(2, 2 * target_leaves + 2)) if target_leaves is not None else int(cap)


def prior_split_times(X: np.ndarray, pairs: np.ndarray, *, min_leaf: int, cap: int, streams, pool=None,
                      thinned: bool = False) -> np.ndarray:
    """(len(streams), cap - 1) split times of prior trees grown on X, one per random stream, each stopped at
    ``cap`` leaves (global-clock trees are nested in time, so one growth gives the whole leaves(B) curve).
    Every tree has its own stream, so with a ``pool`` they grow side by side and the times are the same.
    ``thinned``: the prior grown by thinning against the leaves' feature boxes (the same law, no hull)."""
    N = X.shape[0]
    data = TreeData(X, np.zeros((N, 1)), pairs, np.zeros(1), np.ones(1), np.ones(1), min_leaf, cap, False,
                    np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)), n_candidates=0, thinned=thinned)

    def grow(ss):
        p = Particle.empty(data, 2 * cap + 1)
        return _gk.prior_split_times(data.win, data.cfg, p.a, _rng.make_state(ss), 1, data.scratch(2 * cap + 1))

    return np.concatenate(list(pool.map(grow, streams)) if pool is not None else [grow(ss) for ss in streams])


def schedule_from_times(times: np.ndarray, *, n_stages: int, target_leaves: float | None = None,
                        budget: float | None = None) -> tuple[float, np.ndarray]:
    """(budget B, stage ends B_1 <= ... <= B_S = B) from the split times of prior trees (§1.8).

    Without a fixed ``budget``, B is the smallest split time at which the mean leaf count over the trees
    (non-decreasing in B) reaches ``target_leaves``. Stage i ends where the prior mean leaf count reaches
    1 + i (leaves(B) - 1) / S, so every stage adds about the same number of cuts (the paper's equal time
    intervals put most cuts in the last stages, because the total cut rate grows with the number of leaves).
    """
    finite = np.sort(times[np.isfinite(times)])
    if finite.size == 0:
        # nothing can be cut (too few distinct points): any budget gives one leaf
        B = 1.0 if budget is None else float(budget)
        return B, B * np.arange(1, n_stages + 1) / n_stages
    # mean leaf count just after each split time
    counts = 1.0 + np.arange(1, finite.size + 1) / times.shape[0]
    if budget is None:
        hit = np.flatnonzero(counts >= target_leaves)
        B = float(finite[hit[0]] if hit.size else finite[-1])
    else:
        B = float(budget)
    at_b = 1.0 + np.sum(finite <= B) / times.shape[0]
    bounds = np.empty(n_stages)
    for i in range(1, n_stages):
        goal = 1.0 + i * (at_b - 1.0) / n_stages
        hit = np.flatnonzero(counts >= goal)
        bounds[i - 1] = min(float(finite[hit[0]]) if hit.size else B, B)
    bounds[n_stages - 1] = B
    return B, np.maximum.accumulate(bounds)
