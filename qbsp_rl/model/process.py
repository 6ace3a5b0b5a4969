"""The BSP-tree generative process, exposed for study and tests.

These functions run the same numba kernels the forest trains with, on data *as given* (no feature
rescaling), without any likelihood: they sample from the prior of docs/bsp-process.md §1 (Alg. 1 of the paper) and
from its online expansion (docs/bsp-process.md §4.3).

Examples
--------
>>> import numpy as np
>>> from qbsp_rl.model import process
>>> square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
>>> theta, u = process.sample_cut(square, 0)
>>> 0.0 < theta <= np.pi
True
>>> X = np.random.default_rng(0).uniform(size=(200, 2))
>>> leaves = process.sample_partition(X, budget=1.0, seed=0)
>>> leaves.shape, int(leaves.min())
((200,), 0)
"""
from __future__ import annotations

import numpy as np

from . import _smc
from ._kernels import geometry as _geo
from ._kernels import hull as _hull
from ._kernels.rng import make_state

__all__ = ["convex_hull", "perimeter", "width", "sample_theta", "sample_cut", "sample_partition",
           "sample_tree", "ProcessTree"]


def _rng_state(rng) -> np.ndarray:
    """A kernel random state from an int seed or a numpy Generator (which is advanced)."""
    if isinstance(rng, np.random.Generator):
        return make_state(np.random.SeedSequence(int(rng.integers(0, 2**63 - 1))))
    if isinstance(rng, (int, np.integer)) and not isinstance(rng, bool) and rng >= 0:
        return make_state(np.random.SeedSequence(int(rng)))
    raise TypeError(f"rng must be a numpy.random.Generator or an int seed >= 0. Got {rng!r} instead.")


def _polygon(vertices) -> tuple[np.ndarray, np.ndarray, int]:
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 1:
        raise ValueError(f"vertices must be an (h, 2) array with h >= 1. Got shape {v.shape} instead.")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices must be finite. Got NaN or inf.")
    return np.ascontiguousarray(v[:, 0]), np.ascontiguousarray(v[:, 1]), v.shape[0]


def convex_hull(points) -> np.ndarray:
    """Vertices of the convex hull of 2-D points, counter-clockwise, collinear points dropped."""
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points must be an (n, 2) array. Got shape {p.shape} instead.")
    n = p.shape[0]
    ox = np.empty(n + 1)
    oy = np.empty(n + 1)
    h = _hull.convex_hull(np.ascontiguousarray(p[:, 0]), np.ascontiguousarray(p[:, 1]), n, ox, oy,
                          np.empty(max(n, 1), np.int64))
    return np.stack([ox[:h], oy[:h]], axis=1)


def perimeter(vertices) -> float:
    """Perimeter of a convex polygon (CCW vertices); a segment counts twice its length."""
    vx, vy, h = _polygon(vertices)
    return float(_geo.perimeter(vx, vy, h))


def width(vertices, theta) -> float:
    """l(θ): length of the polygon's projection onto the direction (cos θ, sin θ)."""
    vx, vy, h = _polygon(vertices)
    return float(_geo.width(vx, vy, h, float(theta)))


def sample_theta(vertices, rng, size: int = 1) -> np.ndarray:
    """``size`` draws of θ ∈ (0, π] with density l(θ) / perimeter (the exact sampler of docs/bsp-process.md §1.4)."""
    vx, vy, h = _polygon(vertices)
    if h < 2:
        raise ValueError("sample_theta needs a polygon with a positive perimeter (h >= 2 vertices).")
    return _geo.sample_theta_many(vx, vy, h, _rng_state(rng), int(size))


def sample_cut(vertices, rng) -> tuple[float, float]:
    """One cut (θ, u) of a convex polygon given by CCW vertices (Alg. 1 ll. 9-11).

    θ ∈ (0, π] has density l(θ) / perimeter and u is uniform on the projection of the polygon onto
    (cos θ, sin θ); the cut line is {z : cos θ z_1 + sin θ z_2 = u}. ``rng`` is a
    ``numpy.random.Generator`` or an int seed.
    """
    vx, vy, h = _polygon(vertices)
    if h < 2 or _geo.perimeter(vx, vy, h) <= 0.0:
        raise ValueError("sample_cut needs a polygon with a positive perimeter (at least 2 distinct vertices).")
    theta, _c, _s, u = _geo.sample_cut(vx, vy, h, _rng_state(rng))
    return float(theta), float(u)


def _check_X(X) -> np.ndarray:
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] < 1 or X.shape[1] < 1:
        raise ValueError(f"X must be a non-empty 2-D array (n, d). Got shape {X.shape} instead.")
    if not np.all(np.isfinite(X)):
        raise ValueError("X must be finite. Got NaN or inf.")
    return np.ascontiguousarray(X)


def _pairs(d: int) -> np.ndarray:
    if d == 1:
        return np.zeros((1, 2), np.int64)
    return np.array([(i, j) for i in range(d) for j in range(i + 1, d)], dtype=np.int64)


def _prior_data(X: np.ndarray, min_leaf_samples: int) -> _smc.TreeData:
    N = X.shape[0]
    return _smc.TreeData(X=X, Y=np.zeros((N, 1)), pairs=_pairs(X.shape[1]), m0=np.zeros(1), tau2=np.ones(1),
                         sigma2=np.ones(1), min_leaf=int(min_leaf_samples), max_leaves=N + 1, use_rank=False,
                         base=np.zeros((1, 1)), amapw=np.zeros((1, 1)), trank=np.zeros((1, 1)))


class ProcessTree:
    """A BSP tree sampled from the prior on some data, which can be extended online (docs/bsp-process.md §4.3)."""

    def __init__(self, tree: _smc.StoredTree, pairs: np.ndarray, budget: float):
        self._tree = tree
        self._pairs = pairs
        self.budget = float(budget)

    @property
    def n_leaves(self) -> int:
        return self._tree.n_leaves

    def apply(self, X) -> np.ndarray:
        """Leaf (node id) of every row, routed by the cut lines."""
        X = _check_X(X)
        return self._tree.leaves_of(X, self._pairs)

    def extend(self, X_new, *, seed) -> "ProcessTree":
        """Add points one at a time in the given order (in place); returns self."""
        X_new = _check_X(X_new)
        self._tree.extend(X_new, np.arange(X_new.shape[0], dtype=np.int64), self.budget, self._pairs,
                          _rng_state(seed))
        return self


def sample_tree(X, budget: float, *, seed, min_leaf_samples: int = 1) -> ProcessTree:
    """A BSP tree from the prior with hulls restricted to X (Alg. 1 on a global clock up to ``budget``)."""
    X = _check_X(X)
    if not budget > 0 or not np.isfinite(budget):
        raise ValueError(f"budget must be a finite float > 0. Got {budget!r} instead.")
    data = _prior_data(X, min_leaf_samples)
    p = _smc.Particle.root(data, 16)
    p.grow(data, float(budget), _rng_state(seed))
    return ProcessTree(_smc.StoredTree.from_particle(p, data), data.pairs, budget)


def sample_partition(X, budget: float, *, seed, min_leaf_samples: int = 1) -> np.ndarray:
    """Leaf index (0..L-1, in order of first appearance) of every row of X under one prior BSP tree.

    The process runs on X as given (no rescaling): cut rates are sums of the 2-D hull perimeters of
    each leaf's points, and leaves holding fewer than ``min_leaf_samples`` points are never cut.
    """
    X = _check_X(X)
    if not budget > 0 or not np.isfinite(budget):
        raise ValueError(f"budget must be a finite float > 0. Got {budget!r} instead.")
    data = _prior_data(X, min_leaf_samples)
    p = _smc.Particle.root(data, 16)
    p.grow(data, float(budget), _rng_state(seed))
    labels = np.empty(X.shape[0], np.int64)
    nxt = 0
    for k in range(p.n_nodes):
        if p.left[k] < 0:
            labels[p.perm[p.start[k]:p.end[k]]] = nxt
            nxt += 1
    _, first = np.unique(labels, return_index=True)
    order = np.argsort(first)
    remap = np.empty_like(order)
    remap[order] = np.arange(order.size)
    return remap[labels]
