"""A trained forest's stored trees as one :class:`~qbsp_rl.model.flat.FlatForest`: nodes relabelled breadth first,
cuts rewritten from scaled to raw units, leaf values mapped to actions."""
from __future__ import annotations

import numpy as np

from .flat import FlatForest


def flatten(slots, lo, scale, pairs, directions, n_actions: int) -> FlatForest:
    """The frozen view of ``slots`` (each with ``tree``, ``weight``, ``amap``, ``kind``, ``action``), the states
    having been extended by their derived features ``directions @ x`` (k, d), scaled as x' = (x - lo) / scale
    and cut on the dimension ``pairs`` (indices into the d + k features)."""
    m = n_actions
    offsets = [0]
    cols = {k: [] for k in ("left", "f1", "f2", "w1", "w2", "b", "value", "n_samples", "sse")}
    kinds, actions = [], []
    for s in slots:
        t = s.tree
        # breadth-first relabelling so that every node's children sit side by side (right = left + 1)
        order = [0]
        new_id = {0: 0}
        i = 0
        while i < len(order):
            k = order[i]
            if t.left[k] >= 0:
                for c in (int(t.left[k]), int(t.right[k])):
                    new_id[c] = len(order)
                    order.append(c)
            i += 1
        order = np.array(order, dtype=np.int64)
        left = np.array([new_id[int(t.left[k])] if t.left[k] >= 0 else -1 for k in order], dtype=np.int32)
        pr = np.where(t.pair[order] >= 0, t.pair[order], 0)
        f1 = pairs[pr, 0]
        f2 = pairs[pr, 1]
        internal = left >= 0
        c = np.where(internal, t.cc[order], 0.0)
        sn = np.where(internal, t.ss[order], 0.0)
        u = np.where(internal, t.uu[order], 0.0)
        # raw-unit form of c x'_1 + s x'_2 < u with x' = (x - lo) / scale   (docs/bsp-process.md §1.5)
        w1 = c / scale[f1]
        w2 = sn / scale[f2]
        b = u + c * lo[f1] / scale[f1] + sn * lo[f2] / scale[f2]
        if pairs[0, 0] == pairs[0, 1]:  # d = 1: both coefficients act on the same feature
            w1, w2 = w1 + w2, np.zeros_like(w2)
        cols["left"].append(left + offsets[-1] * internal)
        cols["f1"].append(f1)
        cols["f2"].append(f2)
        cols["w1"].append(w1)
        cols["w2"].append(w2)
        cols["b"].append(b)
        cols["value"].append(s.weight * (t.mu[order] @ s.amap))
        cols["n_samples"].append(t.cnt[order])
        cols["sse"].append(t.sse[order])
        offsets.append(offsets[-1] + len(order))
        kinds.append(s.kind)
        actions.append(s.action)
    cat = {k: np.concatenate(v) for k, v in cols.items()}
    cat["left"] = np.where(cat["left"] >= 0, cat["left"], -1)
    return FlatForest(
        n_features=int(directions.shape[1]), directions=directions,
        n_actions=m, tree_offset=np.array(offsets), left=cat["left"], f1=cat["f1"], f2=cat["f2"],
        w1=cat["w1"], w2=cat["w2"], b=cat["b"], value=cat["value"], bias=np.zeros(m),
        n_samples=cat["n_samples"], sse=cat["sse"], lo=lo, scale=scale, tree_kind=tuple(kinds),
        tree_action=np.array(actions))
