"""Fidelity of a student's Q-values to a teacher's (MAE, RMSE, action agreement) and the size of a forest.

:func:`fidelity` implements the paper's regression metrics exactly (Sec. V-A, eqs. (3)-(4)): with
``n`` states and ``m`` actions,

.. math::

    \\mathrm{MAE} = \\frac{1}{mn} \\sum_{a} \\sum_{j=1}^{n} |Q(s_j, a) - Q^*(s_j, a)|, \\qquad
    \\mathrm{RMSE} = \\sqrt{\\frac{1}{mn} \\sum_{a} \\sum_{j=1}^{n} (Q(s_j, a) - Q^*(s_j, a))^2},

plus the fraction of states on which both pick the same greedy action (ties to the lowest index, as
:meth:`QBSPForest.act` does). The paper notes that small regression error need not give a good policy,
which is why agreement and :func:`evaluate` (reward over 100 games, its "APER") matter.

These are pure functions of arrays: nothing here runs an environment. Reward over episodes
(:func:`qbsp_rl.evaluate`) lives in :mod:`qbsp_rl.online.rollout` with the rest of the env-running code; the
old path ``qbsp_rl.online.metrics.evaluate`` still works for one release, with a ``DeprecationWarning``.
"""
from __future__ import annotations

import numpy as np

__all__ = ["fidelity", "mae", "rmse", "agreement", "leaf_counts"]


def _pair(q_teacher, q_student):
    qt = np.asarray(q_teacher, dtype=np.float64)
    qs = np.asarray(q_student, dtype=np.float64)
    if qt.ndim == 1:
        qt = qt[None, :]
    if qs.ndim == 1:
        qs = qs[None, :]
    if qt.ndim != 2 or qt.shape != qs.shape:
        raise ValueError(
            "Expected teacher and student Q-values of the same shape (n, m). "
            f"Got {np.shape(q_teacher)} and {np.shape(q_student)} instead."
        )
    if qt.shape[0] == 0 or qt.shape[1] == 0:
        raise ValueError(f"Expected at least one state and one action. Got shape {qt.shape} instead.")
    if not (np.all(np.isfinite(qt)) and np.all(np.isfinite(qs))):
        raise ValueError("Q-values must be finite. Got NaN or inf.")
    return qt, qs


def mae(q_teacher, q_student) -> float:
    """Mean absolute error over all states and actions, the paper's eq. (3).

    Examples
    --------
    >>> mae([[1.0, 2.0]], [[1.5, 1.0]])
    0.75
    """
    qt, qs = _pair(q_teacher, q_student)
    return float(np.abs(qs - qt).mean())


def rmse(q_teacher, q_student) -> float:
    """Root mean squared error over all states and actions, the paper's eq. (4).

    Examples
    --------
    >>> rmse([[0.0, 0.0]], [[3.0, 4.0]]) == (12.5) ** 0.5
    True
    """
    qt, qs = _pair(q_teacher, q_student)
    return float(np.sqrt(((qs - qt) ** 2).mean()))


def agreement(q_teacher, q_student) -> float:
    """Fraction of states where the greedy actions agree (argmax ties go to the lowest index).

    Examples
    --------
    >>> agreement([[1.0, 0.0], [0.0, 1.0]], [[2.0, 1.0], [5.0, 1.0]])
    0.5
    """
    qt, qs = _pair(q_teacher, q_student)
    return float(np.mean(np.argmax(qt, axis=1) == np.argmax(qs, axis=1)))


def fidelity(q_teacher, q_student) -> dict:
    """MAE (eq. 3), RMSE (eq. 4) and action agreement of a student's Q-values against a teacher's.

    Parameters
    ----------
    q_teacher, q_student : array-like of shape (n, m)
        Q-values of the same ``n`` states for all ``m`` actions (a single row ``(m,)`` is accepted).

    Returns
    -------
    dict
        ``{"mae": float, "rmse": float, "agreement": float}``.

    Examples
    --------
    >>> fidelity([[1.0, 0.0], [0.0, 1.0]], [[1.0, 2.0], [0.0, 1.0]])
    {'mae': 0.5, 'rmse': 1.0, 'agreement': 0.5}
    """
    qt, qs = _pair(q_teacher, q_student)
    err = qs - qt
    return {
        "mae": float(np.abs(err).mean()),
        "rmse": float(np.sqrt((err ** 2).mean())),
        "agreement": float(np.mean(np.argmax(qt, axis=1) == np.argmax(qs, axis=1))),
    }


def leaf_counts(forest) -> dict:
    """Leaves per action (mean and largest, what size targets are stated in) and leaves in total.

    Works on anything with the policy interface's ``n_leaves`` (per action) and ``n_leaves_total``:
    a ``QBSPForest`` or its ``FlatForest``.

    Returns
    -------
    dict
        ``{"n_leaves": mean over actions, "n_leaves_max": largest, "n_leaves_total": every tree}``.

    Examples
    --------
    >>> class Sized:
    ...     n_leaves, n_leaves_total = np.array([3, 5]), 9
    >>> leaf_counts(Sized())
    {'n_leaves': 4.0, 'n_leaves_max': 5.0, 'n_leaves_total': 9.0}
    """
    leaves = np.asarray(forest.n_leaves, dtype=np.float64).reshape(-1)
    return {"n_leaves": float(leaves.mean()), "n_leaves_max": float(leaves.max()),
            "n_leaves_total": float(forest.n_leaves_total)}
