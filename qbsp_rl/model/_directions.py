"""Derived features: the few linear combinations of the state that a teacher's action preferences follow.

A pairwise cut reads two features, so a policy that switches on a linear form of four or more features
(LunarLander's teacher steers on the tilt it should have given x and vx, against its angle and angular
velocity) costs a staircase of cuts. ``QBSPForest(n_directions=k)`` appends k derived features
z_j = D_j · x to every state, fixed at the first batch, and the pairwise cuts then range over the raw and
the derived features alike (a cut on (x_i, z_j) is an oblique cut over all of z_j's features).

The directions are those along which a linear model of the advantages varies most: with x' the forest's
scaled state ((x - lo) / scale, so every feature spans about [0, 1]) and A(s, a) = Q(s, a) - mean_b Q(s, b),
ordinary least squares A ≈ c + x' B gives a (d, m) coefficient matrix B whose column space is where the
linear model's action preferences change; its leading left singular vectors u_1, …, u_k (singular values
above 10⁻⁸ of the largest) are the directions, returned in raw units D_j = u_j / scale (up to a constant
that the forest's own scaling of z_j absorbs). A linear model of m advantages that sum to zero has rank at
most m - 1, hence ``"auto"``'s k = min(m - 1, d - 2), from six features on (docs/algorithm.md §6).
"""
from __future__ import annotations

import numpy as np

_RELATIVE_RANK_TOL = 1e-8


def fit_directions(X: np.ndarray, Q: np.ndarray, lo: np.ndarray, scale: np.ndarray, k: int) -> np.ndarray:
    """At most ``k`` derived-feature directions (rows, raw units) from states X (n, d) and Q-values Q (n, m).

    Fewer rows come back when the linear fit has lower rank (or there are fewer than d + 2 states); the sign
    of each row is fixed so that its largest scaled entry is positive, so the result depends on the data only.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, size=(200, 4))
    >>> z = X @ np.array([1.0, 2.0, 0.0, -1.0])
    >>> Q = np.stack([z, -z], axis=1)
    >>> D = fit_directions(X, Q, np.full(4, -1.0), np.full(4, 2.0), k=2)
    >>> D.shape, (np.round(D[0] / D[0, 1], 3) + 0.0).tolist()
    ((1, 4), [0.5, 1.0, 0.0, -0.5])
    """
    n, d = X.shape
    if k <= 0 or n < d + 2:
        return np.zeros((0, d))
    Xs = (X - lo) / scale
    A = Q - Q.mean(axis=1, keepdims=True)
    design = np.column_stack([np.ones(n), Xs - Xs.mean(axis=0)])
    coef, *_ = np.linalg.lstsq(design, A - A.mean(axis=0), rcond=None)
    U, sv, _ = np.linalg.svd(coef[1:], full_matrices=False)
    if sv.size == 0 or not sv[0] > 0:
        return np.zeros((0, d))
    keep = min(int(k), int(np.sum(sv > _RELATIVE_RANK_TOL * sv[0])))
    Us = U[:, :keep].T.copy()
    for j in range(keep):
        if Us[j, np.argmax(np.abs(Us[j]))] < 0:
            Us[j] = -Us[j]
    return np.ascontiguousarray(Us / scale)


#: ``n_directions="auto"`` adds derived features from this many raw features on (docs/algorithm.md §6, §7.1)
AUTO_MIN_FEATURES = 6


def auto_directions(n_features: int, n_actions: int) -> int:
    """``n_directions="auto"``: min(m - 1, d - 2) from d = 6 features on, none below. Measured: on CartPole-v1
    (d = 4) one derived feature regressed a little better but played worse in teacher mode (387 against 444
    over ten seeds); on LunarLander-v3 (d = 8) three lifted ``distill`` from 200.5 to 223.9.

    >>> auto_directions(8, 4), auto_directions(6, 3), auto_directions(4, 2), auto_directions(2, 3)
    (3, 2, 0, 0)
    """
    if int(n_features) < AUTO_MIN_FEATURES:
        return 0
    return max(0, min(int(n_actions) - 1, int(n_features) - 2))
