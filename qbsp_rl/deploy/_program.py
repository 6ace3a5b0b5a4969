"""What every export writes out: a FlatForest reduced to the operations prediction performs, in their order.

The three exports (:mod:`._c`, :mod:`._python`, :mod:`._onnx`) print the same :class:`Program`, so they cannot
disagree about which trees ``act`` sums, where a leaf's row lives or how a derived feature is formed. The order
of every float64 operation follows :mod:`qbsp_rl.model._kernels.predict`:

1. derived feature ``z_i = ((0.0 + D[i, 0] * x[0]) + D[i, 1] * x[1]) + ...`` (a plain loop over j, no BLAS);
2. at internal node k: ``v = w1[k] * c[f1[k]] + w2[k] * c[f2[k]]`` (two products, one sum, no fused
   multiply-add) and the state goes right iff ``v >= b[k]`` (so a NaN ``v``, which only an overflow of a finite
   state can produce, goes left, as in every kernel);
3. ``q = bias``, then each tree's leaf row added in tree order;
4. ``act``: the same sum over only the trees whose rows are not constant across actions (a tree that adds the
   same amount to every action cannot change the argmax, and the kernels leave it out, which changes the
   rounding of the sums), then the first index of the maximum (``q[a] > q[best]``: ties go to the lowest index).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._io import atomic_write
from .._version import __version__
from ..model._reading import _as_flat, env_info_of

__all__ = ["Program", "program_of", "check_path", "write_bytes"]


@dataclass(frozen=True)
class Program:
    """A forest as the tables an exported policy reads.

    Node rows are the FlatForest's own (node k here is node k in ``export_text`` and the JSON file).

    Attributes
    ----------
    n_features, n_actions, n_directions : int
        d, m and the number k of derived features (cuts read ``d + k`` features).
    directions : (k, d) float64
    left : (N,) int64
        An internal node's left child (the right one is ``left + 1``); ``-(slot + 1)`` for a leaf whose Q-row is
        ``leaf_value[slot]``.
    f1, f2 : (N,) int64
        The cut features (0 at a leaf).
    w1, w2, b : (N,) float64
        The cut coefficients (0, 0 and 1 at a leaf, so a branch-free step stays on a leaf).
    value : (N, m) float64
        The FlatForest's rows (a traversal that ends on node k adds ``value[k]``).
    leaf_value : (L, m) float64
        The leaves' rows only, by slot.
    roots, depths : (T,) int64
        Every tree's root row and depth (the steps a branch-free descent needs).
    act_trees : (T_act,) int64
        The trees ``act`` sums, in tree order (indices into ``roots``).
    bias : (m,) float64
    feature_names, action_names : tuple of str or None
        The names the forest records, for comments only.
    version : str
        The qbsp-rl version that wrote the export.
    """

    n_features: int
    n_actions: int
    n_directions: int
    directions: np.ndarray
    left: np.ndarray
    f1: np.ndarray
    f2: np.ndarray
    w1: np.ndarray
    w2: np.ndarray
    b: np.ndarray
    value: np.ndarray
    leaf_value: np.ndarray
    roots: np.ndarray
    depths: np.ndarray
    act_trees: np.ndarray
    bias: np.ndarray
    feature_names: tuple | None
    action_names: tuple | None
    version: str

    @property
    def n_cut_features(self) -> int:
        """d + k: the raw features, then the derived ones."""
        return self.n_features + self.n_directions

    @property
    def n_trees(self) -> int:
        return int(self.roots.shape[0])


def _depth(flat, t: int) -> int:
    """Depth of tree t (root alone: 0), walked from its root as FlatForest._pack walks it."""
    depth, frontier = 0, [int(flat.tree_offset[t])]
    while True:
        nxt = []
        for k in frontier:
            c = int(flat.left[k])
            if c >= 0:
                nxt += [c, c + 1]
        if not nxt:
            return depth
        depth += 1
        frontier = nxt


def program_of(forest) -> Program:
    """The :class:`Program` of a ``QBSPForest`` or ``FlatForest``.

    Raises ``TypeError`` for anything else (a forest that has not been fitted raises its own error from
    ``.flat()``).

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0],
    ...     f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.5, 0, 0], value=[[0, 0], [1, 0], [0, 1]],
    ...     bias=[0, 0], n_samples=np.ones(3), sse=np.zeros(3), lo=[0.0], scale=[1.0])
    >>> p = program_of(flat)
    >>> p.left.tolist(), p.leaf_value.tolist(), p.depths.tolist()
    ([1, -1, -2], [[1.0, 0.0], [0.0, 1.0]], [1])
    """
    flat = _as_flat(forest)
    info = env_info_of(forest)
    internal = flat.left >= 0
    n = flat.left.shape[0]
    leaves = np.flatnonzero(~internal)
    slot = np.full(n, -1, np.int64)
    slot[leaves] = np.arange(leaves.size)
    T = flat.n_trees
    # the trees act sums: the same test FlatForest._pack applies (a row that varies across actions, anywhere)
    varies = [bool(np.ptp(flat.value[flat.tree_nodes(t)], axis=1).max() > 0) for t in range(T)]
    names = info.feature_names if info.feature_names is not None and \
        len(info.feature_names) == flat.n_features else None
    actions = info.action_names if info.action_names is not None and \
        len(info.action_names) == flat.n_actions else None
    return Program(
        n_features=int(flat.n_features),
        n_actions=int(flat.n_actions),
        n_directions=int(flat.n_directions),
        directions=np.array(flat.directions, np.float64).reshape(flat.n_directions, flat.n_features),
        left=np.where(internal, flat.left, -(slot + 1)).astype(np.int64),
        f1=np.where(internal, flat.f1, 0).astype(np.int64),
        f2=np.where(internal, flat.f2, 0).astype(np.int64),
        w1=np.where(internal, flat.w1, 0.0),
        w2=np.where(internal, flat.w2, 0.0),
        b=np.where(internal, flat.b, 1.0),
        value=np.array(flat.value, np.float64),
        leaf_value=np.array(flat.value[leaves], np.float64).reshape(leaves.size, flat.n_actions),
        roots=np.asarray(flat.tree_offset[:-1], np.int64),
        depths=np.array([_depth(flat, t) for t in range(T)], np.int64),
        act_trees=np.array([t for t in range(T) if varies[t]], np.int64),
        bias=np.array(flat.bias, np.float64),
        feature_names=None if names is None else tuple(str(s) for s in names),
        action_names=None if actions is None else tuple(str(s) for s in actions),
        version=__version__,
    )


def check_path(path):
    """``path`` as a Path, or None; a clear error before any work for something that cannot be written to."""
    if path is None:
        return None
    if isinstance(path, bool) or not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"'path' must be None, a str or a path-like object. Got {type(path).__name__} instead.")
    path = Path(path)
    if str(path) == "" or path.is_dir():
        raise ValueError(f"'path' must name a file to write. Got {str(path)!r}, which is a directory.")
    return path


def write_bytes(path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (a failed write leaves whatever was there)."""
    atomic_write(path, lambda fh: fh.write(data))
