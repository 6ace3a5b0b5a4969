"""Feature influence for Tables IV-V: the benchmark's own small fallback implementation.

Used by :mod:`benchmarks.paper` only when ``qbsp_rl.importance`` does not exist; the results page says
which one produced the table. Each measure is normalised to sum to 1, as in the paper.

``split_importance(flat)`` (the paper's GI column)
    For every internal node ``k`` of every tree the impurity decrease ``sse[k] - sse[left] - sse[right]``
    (window points, the tree's targets), shared between the cut's two features in proportion to the
    squares of its scaled-unit coefficients (``cos² θ`` and ``sin² θ``, which sum to 1): an oblique cut
    leaning on one feature credits mostly that feature.
``permutation_importance(predict, X, Q)`` (MDA)
    Increase of the mean squared error against the teacher's Q-values when one feature column is permuted
    (averaged over ``n_repeats`` permutations; negative increases count as 0).
``integrated_gradients(q_net, X)`` (IG, of the teacher)
    Sundararajan et al. (2017) with the all-zeros baseline, on the greedy action's Q-value, a Riemann
    midpoint sum of ``steps`` points; mean absolute attribution over the states.
"""
from __future__ import annotations

import numpy as np

__all__ = ["split_importance", "permutation_importance", "integrated_gradients"]


def _normalise(v):
    v = np.clip(np.asarray(v, dtype=np.float64), 0.0, None)
    s = v.sum()
    return v / s if s > 0 else v


def split_importance(flat) -> np.ndarray:
    """Impurity-decrease importance of a :class:`qbsp_rl.flat.FlatForest`, shape ``(n_features,)``."""
    imp = np.zeros(flat.n_features)
    left = np.asarray(flat.left)
    for k in np.flatnonzero(left >= 0):
        lc = left[k]
        gain = max(float(flat.sse[k] - flat.sse[lc] - flat.sse[lc + 1]), 0.0)
        c = flat.w1[k] * flat.scale[flat.f1[k]]
        s = flat.w2[k] * flat.scale[flat.f2[k]]
        norm = c * c + s * s
        if norm <= 0:
            continue
        imp[flat.f1[k]] += gain * c * c / norm
        imp[flat.f2[k]] += gain * s * s / norm
    return _normalise(imp)


def permutation_importance(predict, X, Q, *, n_repeats: int = 5, seed: int = 0) -> np.ndarray:
    """Mean increase of the MSE of ``predict(X)`` against ``Q`` when a feature is permuted."""
    rng = np.random.default_rng(seed)
    X = np.asarray(X, dtype=np.float64)
    Q = np.asarray(Q, dtype=np.float64)
    base = np.mean((predict(X) - Q) ** 2)
    out = np.zeros(X.shape[1])
    for j in range(X.shape[1]):
        for _ in range(n_repeats):
            Xp = X.copy()
            Xp[:, j] = X[rng.permutation(len(X)), j]
            out[j] += np.mean((predict(Xp) - Q) ** 2) - base
    return _normalise(out / n_repeats)


def integrated_gradients(q_values_torch, X, *, steps: int = 50) -> np.ndarray:
    """IG of the greedy action's Q-value from the zero baseline; ``q_values_torch`` maps a float tensor
    ``(n, d)`` to ``(n, m)``."""
    import torch

    X = torch.as_tensor(np.asarray(X, dtype=np.float32))
    with torch.no_grad():
        action = q_values_torch(X).argmax(dim=1)
    total = torch.zeros_like(X)
    for alpha in (np.arange(steps) + 0.5) / steps:
        xs = (alpha * X).requires_grad_(True)
        q = q_values_torch(xs).gather(1, action[:, None]).sum()
        (grad,) = torch.autograd.grad(q, xs)
        total += grad
    attributions = X * total / steps
    return _normalise(attributions.abs().mean(dim=0).numpy())
