"""2-D partition plots of a forest (:func:`plot_partition`, re-exported by :mod:`qbsp_rl.explain.export`): the leaf
cells of every tree in a slice, clipped exactly from the cut lines, over the greedy action. matplotlib is
imported only when a plot is drawn."""
from __future__ import annotations

import math

import numpy as np

from .._io import atomic_write
from ..model._reading import _as_flat, named
from ..model.flat import FlatForest


def _clip(poly: list, a: float, b: float, c: float) -> list:
    """Sutherland-Hodgman: the part of convex polygon ``poly`` where ``a*u + b*v <= c``."""
    out = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        fp = a * p[0] + b * p[1] - c
        fq = a * q[0] + b * q[1] - c
        if fp <= 0:
            out.append(p)
        if (fp < 0 < fq) or (fq < 0 < fp):
            s = fp / (fp - fq)
            out.append((p[0] + s * (q[0] - p[0]), p[1] + s * (q[1] - p[1])))
    return out


def _leaf_polygons(flat: FlatForest, t: int, i: int, j: int, x0: np.ndarray, box) -> list:
    """(leaf, polygon) for tree t's leaves in the slice through x0 spanned by features i (u) and j (v).

    A cut reading features other than i and j is a line in the slice with those features held at x0; a cut on
    a derived feature is taken in its dense form over the raw state (:meth:`FlatForest.cut_weights`), so it
    becomes the line ``W[i] u + W[j] v < b - sum of W[f] x0[f] over the other features``.
    """
    (u0, u1), (v0, v1) = box
    d = flat.n_features
    W = flat.cut_weights()[0] if flat.n_directions else None
    derived = flat.derived_cuts()
    polys = []
    stack = [(int(flat.tree_offset[t]), [(u0, v0), (u1, v0), (u1, v1), (u0, v1)])]
    while stack:
        k, poly = stack.pop()
        if len(poly) < 3:
            continue
        if flat.left[k] < 0:
            polys.append((k, poly))
            continue
        a = b = 0.0
        c = float(flat.b[k])
        if derived[k]:
            a, b = float(W[k, i]), float(W[k, j])
            c -= sum(float(W[k, f] * x0[f]) for f in range(d) if f != i and f != j and W[k, f] != 0.0)
        else:
            for w, f in ((flat.w1[k], flat.f1[k]), (flat.w2[k], flat.f2[k])):
                if f == i:
                    a += w
                elif f == j:
                    b += w
                else:
                    c -= w * x0[f]
        lft = int(flat.left[k])
        if a == 0.0 and b == 0.0:  # the cut does not vary in this slice: one side takes everything
            stack.append((lft if c > 0 else lft + 1, poly))
            continue
        stack.append((lft, _clip(poly, a, b, c)))
        stack.append((lft + 1, _clip(poly, -a, -b, -c)))
    return polys


def _slice(flat: FlatForest, i: int, j: int, fixed, bounds):
    """(x0, box) of a 2-D slice: the fixed state (default the centre of the training range) and the
    ranges of features i and j (default their training ranges)."""
    d = flat.n_features
    x0 = flat.lo[:d] + flat.scale[:d] / 2.0  # lo and scale go on with the derived features' ranges
    if isinstance(fixed, dict):
        x0 = x0.copy()
        for f, v in fixed.items():
            if not 0 <= int(f) < d:
                raise ValueError(f"'fixed' keys must be features in 0..{d - 1}. Got {f!r} instead.")
            x0[int(f)] = float(v)
    elif fixed is not None:
        x0 = np.asarray(fixed, dtype=np.float64).copy()
        if x0.shape != (d,):
            raise ValueError(f"'fixed' must have shape ({d},) or be a dict. Got shape {x0.shape} instead.")
    if not np.all(np.isfinite(x0)):
        raise ValueError("'fixed' must be finite.")
    if bounds is None:
        box = ((flat.lo[i], flat.lo[i] + flat.scale[i]), (flat.lo[j], flat.lo[j] + flat.scale[j]))
    else:
        try:
            box = tuple((float(lo), float(hi)) for lo, hi in bounds)
        except (TypeError, ValueError):
            raise ValueError(f"'bounds' must be ((umin, umax), (vmin, vmax)). Got {bounds!r} instead.") from None
        if len(box) != 2:
            raise ValueError(f"'bounds' must be ((umin, umax), (vmin, vmax)). Got {bounds!r} instead.")
    for lo, hi in box:
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"Each bound must be finite with min < max. Got {box!r} instead.")
    return x0, box


def plot_partition(
    forest,
    dims=(0, 1),
    fixed=None,
    *,
    bounds=None,
    resolution: int = 300,
    path=None,
    ax=None,
    feature_names=None,
    action_names=None,
    show_cells: bool = True,
    title=None,
    dpi: int = 120,
):
    """Draw a 2-D slice of the partition and the greedy action in each point of it.

    The slice varies features ``dims = (i, j)`` and holds every other feature at ``fixed``. The
    background colour is the greedy action (``forest.act`` on a ``resolution`` x ``resolution``
    grid of cell centres); the outlines are every tree's leaf cells in the slice, clipped exactly
    from the cut lines (so overlapping trees show the overlay of their partitions). A cut on a derived
    feature (a linear combination of raw features) is the line its dense raw form
    (:meth:`~qbsp_rl.model.flat.FlatForest.cut_weights`) draws in the slice.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    dims : (int, int), default (0, 1)
        Features on the horizontal and vertical axes.
    fixed : array-like (d,) or dict {feature: value}, optional
        Values of the other features; default the centre ``lo + scale / 2`` of the range the
        forest learned in (entries at ``dims`` are ignored).
    bounds : ((float, float), (float, float)), optional
        Axis ranges; default ``[lo, lo + scale]`` of each plotted feature.
    resolution : int, default 300
    path : str or PathLike, optional
        Write a PNG there (atomically).
    ax : matplotlib Axes, optional
        Draw into this Axes instead of a new figure.
    feature_names, action_names : sequence of str, optional
        Default: the names the forest's ``env_info`` records, else ``x[i]`` and the action indices.
    show_cells : bool, default True
        Outline every tree's leaf cells (thin black).
    title : str, optional
    dpi : int, default 120

    Returns
    -------
    matplotlib.figure.Figure

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[1, 0, 0], w1=[1.0, 0, 0], w2=[-1.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 2.0]], bias=[0.0, 0.0], n_samples=[10, 4, 6],
    ...     sse=[5, 1, 1], lo=[0, 0], scale=[1, 1], tree_kind=("shared",), tree_action=[-1])
    >>> fig = plot_partition(flat, dims=(0, 1), resolution=20)
    >>> fig.axes[0].get_xlabel()
    'x[0]'
    """
    flat = _as_flat(forest)
    d = flat.n_features
    try:
        i, j = (int(v) for v in dims)
    except (TypeError, ValueError):
        raise ValueError(f"'dims' must be two feature indices. Got {dims!r} instead.") from None
    if not (0 <= i < d and 0 <= j < d) or i == j:
        raise ValueError(f"'dims' must be two different features in 0..{d - 1}. Got {dims!r} instead.")
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 2:
        raise ValueError(f"'resolution' must be an int >= 2. Got {resolution!r} instead.")
    x0, box = _slice(flat, i, j, fixed, bounds)
    _, fnames, anames = named(forest, feature_names, action_names)

    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.patches import Patch

    (u0, u1), (v0, v1) = box
    n = int(resolution)
    us = u0 + (np.arange(n) + 0.5) * (u1 - u0) / n
    vs = v0 + (np.arange(n) + 0.5) * (v1 - v0) / n
    uu, vv = np.meshgrid(us, vs)
    grid = np.repeat(x0[None, :], n * n, axis=0)
    grid[:, i] = uu.ravel()
    grid[:, j] = vv.ravel()
    actions = flat.act(grid).reshape(n, n)

    if ax is None:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        # A bare Figure on the Agg canvas: no pyplot, so the caller's backend and figure registry are untouched.
        fig = Figure(figsize=(6.0, 5.0), dpi=dpi)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
    else:
        fig = ax.figure
    base = [
        "#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860", "#da8bc3", "#8c8c8c", "#ccb974", "#64b5cd",
    ]
    colours = [base[a % len(base)] for a in range(flat.n_actions)]
    cmap = ListedColormap(colours)
    norm = BoundaryNorm(np.arange(flat.n_actions + 1) - 0.5, flat.n_actions)
    ax.imshow(
        actions, origin="lower", extent=(u0, u1, v0, v1), aspect="auto", cmap=cmap, norm=norm,
        interpolation="nearest", alpha=0.55,
    )
    if show_cells:
        for t in range(flat.n_trees):
            for _, poly in _leaf_polygons(flat, t, i, j, x0, box):
                xs = [p[0] for p in poly] + [poly[0][0]]
                ys = [p[1] for p in poly] + [poly[0][1]]
                ax.plot(xs, ys, color="k", linewidth=0.6, alpha=0.7)
    ax.set_xlim(u0, u1)
    ax.set_ylim(v0, v1)
    ax.set_xlabel(fnames[i])
    ax.set_ylabel(fnames[j])
    present = sorted(set(np.unique(actions).tolist()))
    ax.legend(
        handles=[Patch(facecolor=colours[a], alpha=0.55, label=f"action {anames[a]}") for a in present],
        loc="upper right", fontsize="small", framealpha=0.8,
    )
    if title is None:
        others = [f"{fnames[k]}={x0[k]:.3g}" for k in range(d) if k not in (i, j)]
        title = "greedy action" + (" at " + ", ".join(others) if others else "")
    ax.set_title(title, fontsize="medium")
    if path is not None:
        atomic_write(path, lambda fh: fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight"))
    return fig
