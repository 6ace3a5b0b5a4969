"""How far can an observation move before the policy's action changes?

For a forest the answer is exact. The greedy action is constant on each cell of the overlay of the
policy trees' leaves, and every cell is a polyhedron, so the ε-ball (``norm="inf"``: a box) around a
state is cut by the cuts that cross it until every piece has one action (the vertex polytopes of
:mod:`qbsp_rl.verify._reach`). Either every piece keeps the state's action (**certified**), or a
piece takes another one and an interior point of it is a **flip**, replayed through ``forest.act``
before it is reported. Pieces whose action ties within a relative 1e-9 go to Z3, which decides them
in exact rational arithmetic. The certified radius is found by bisection on that exact decision.

For a DQN teacher there is no such decision, only attacks: :func:`pgd_attack` is projected gradient
ascent (in torch) on the margin ``max_{b != a} Q_b - Q_a`` inside the same ball. A failed attack
proves nothing.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..model._reading import _as_flat
from ._reach import FloatPolicy, _clip

__all__ = ["RobustnessResult", "robustness", "certify_ball", "AttackResult", "pgd_attack"]

_NORMS = ("inf",)


@dataclass(frozen=True)
class RobustnessResult:
    """Per-state robustness of a forest's greedy action on L∞ balls.

    Attributes
    ----------
    eps : float
    norm : str
    actions : ndarray (n,)
        ``forest.act`` at the given states.
    certified : ndarray (n,) bool
        The action is the same at every state of the closed ball of radius ``eps``.
    flips : ndarray (n, d)
        A state within ``eps`` whose action differs (``forest.act(flips[i]) != actions[i]``, checked),
        NaN where certified.
    flip_actions : ndarray (n,)
        ``forest.act(flips[i])``, -1 where certified.
    radius : ndarray (n,) or None
        Certified radius: the action is constant on the ball of this radius (a proved lower bound;
        ``max_radius`` where no flip exists within it).
    radius_upper : ndarray (n,) or None
        A flip exists at this distance (inf where none exists within ``max_radius``); the exact
        radius lies in ``[radius, radius_upper]``, an interval of relative width <= ``rtol``.
    n_smt : int
        Balls (or pieces) Z3 had to decide.
    seconds : float
    """

    eps: float
    norm: str
    actions: np.ndarray
    certified: np.ndarray
    flips: np.ndarray
    flip_actions: np.ndarray
    radius: np.ndarray | None
    radius_upper: np.ndarray | None
    n_smt: int
    seconds: float

    @property
    def fraction_certified(self) -> float:
        return float(np.mean(self.certified)) if self.certified.size else float("nan")

    @property
    def mean_radius(self) -> float:
        return float(np.mean(self.radius)) if self.radius is not None and self.radius.size else float("nan")

    def __str__(self) -> str:
        s = f"{self.certified.sum()}/{self.certified.size} states certified at eps = {self.eps:g} (L{self.norm})"
        if self.radius is not None:
            s += f"; mean certified radius {self.mean_radius:.4g}"
        return s


def _check_eps(eps, name="eps"):
    if isinstance(eps, bool) or not isinstance(eps, (int, float, np.floating, np.integer)) \
            or not np.isfinite(eps) or eps < 0:
        raise ValueError(f"'{name}' must be a finite number >= 0. Got {eps!r} instead.")
    return float(eps)


def _states(states, d):
    X = np.asarray(states, dtype=np.float64)
    if X.ndim == 1:
        X = X[None, :]
    if X.ndim != 2 or X.shape[1] != d:
        raise ValueError(f"'states' must have shape (n, {d}). Got {np.shape(states)} instead.")
    if not np.all(np.isfinite(X)):
        raise ValueError("'states' must be finite. Got NaN or inf.")
    return X


class _Ball:
    """The exact decision "is the action constant on the box?", reusable across states."""

    def __init__(self, flat):
        self.flat = flat
        self.pol = FloatPolicy(flat)
        self.n_smt = 0
        self._depth = {}
        for t in range(flat.n_trees):
            stack = [(int(flat.tree_offset[t]), 0)]
            while stack:
                k, dd = stack.pop()
                self._depth[k] = dd
                if flat.left[k] >= 0:
                    stack += [(int(flat.left[k]), dd + 1), (int(flat.left[k]) + 1, dd + 1)]

    def decide(self, lo, hi, a0):
        """(True, None) if every state of [lo, hi] takes a0, else (False, a flip state)."""
        pol, flat = self.pol, self.flat
        d = lo.shape[0]
        V = np.array(np.meshgrid(*[[a, b] for a, b in zip(lo, hi)], indexing="ij")).reshape(d, -1).T
        work = [(V, np.hstack([V == lo, V == hi]), {})]
        while work:
            V, act, forced = work.pop()
            E = V @ pol.W.T
            mag = np.abs(V).max(axis=0)
            gl, gr = pol.sides((E.min(axis=0) + E.max(axis=0)) / 2, (E.max(axis=0) - E.min(axis=0)) / 2, mag)
            for k, left in forced.items():
                gl[k], gr[k] = left, not left
            leaves, undecided = pol.leaves(gl, gr)
            acts = pol.actions(leaves)
            if acts == [a0]:
                continue
            if len(acts) == 1 or not undecided:
                # One other action (or a tie): an interior point is a flip if it replays.
                for x in [V.mean(axis=0)] + list(V):
                    x = np.clip(x, lo, hi)
                    if flat.act(x) != a0:
                        return False, x
                ok, x = self._smt(np.maximum(V.min(axis=0), lo), np.minimum(V.max(axis=0), hi), a0)
                if not ok:
                    return False, x
                continue
            k = min(undecided, key=self._depth.__getitem__)
            tol = 1e-9 * (pol.absWt[k] @ mag + pol.absb[k])
            for g, beta, left in ((pol.W[k], pol.b[k] + tol, True), (-pol.W[k], -pol.b[k] + tol, False)):
                cut = _clip(V, act, g, beta)
                if cut is not None:
                    work.append((cut[0], cut[1], {**forced, int(k): left}))
        return True, None

    def _smt(self, lo, hi, a0):
        """Z3 on the box: does some state take another action than a0? (exact)"""
        from ._linear import verify_linear

        self.n_smt += 1
        flat = self.flat
        d, m = flat.n_features, flat.n_actions
        K = 4.0 * (1.0 + float(np.abs(lo[0])) + float(np.abs(hi[0])))
        B = np.zeros((d, m))
        B[0, [a for a in range(m) if a != a0]] = K  # s_1 = K e_0 exactly when the action is not a0
        res = verify_linear(flat, np.zeros((d, d)), B, init_low=lo, init_high=hi, safe_C=np.eye(d)[:1],
                            safe_d=[K / 2], horizon=1, strategy="smt")
        if res.status == "verified":
            return True, None
        if res.status == "counterexample" and np.isfinite(res.margin) and flat.act(res.counterexample[0]) != a0:
            return False, res.counterexample[0]
        raise RuntimeError(
            f"Z3 could not decide the robustness of action {a0} on the box [{lo.tolist()}, {hi.tolist()}] "
            f"(status {res.status!r}, {res.reason or 'no reason'}); the state lies on a decision boundary."
        )


def certify_ball(forest, state, eps, *, norm="inf"):
    """Decide whether ``forest.act`` is constant on the ball of radius ``eps`` around ``state``.

    Returns
    -------
    (bool, ndarray or None)
        ``(True, None)`` if certified, else ``(False, flip)`` with ``forest.act(flip) !=
        forest.act(state)`` and ``max |flip - state| <= eps``.

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> cut = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
    ...     lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1])
    >>> certify_ball(cut, [-0.5], 0.4)
    (True, None)
    >>> ok, flip = certify_ball(cut, [-0.5], 0.6); ok, cut.act(flip)
    (False, 1)
    """
    flat = _as_flat(forest)
    _check_norm(norm)
    x = _states(state, flat.n_features)[0]
    e = _check_eps(eps)
    return _Ball(flat).decide(x - e, x + e, int(flat.act(x)))


def _check_norm(norm):
    if norm not in _NORMS:
        raise ValueError(f"'norm' must be one of {', '.join(map(repr, _NORMS))} (L-infinity balls, boxes). "
                         f"Got {norm!r} instead.")


def robustness(forest, states, eps, *, norm="inf", radius: bool = True, max_radius: float = 1.0,
               rtol: float = 1e-3) -> RobustnessResult:
    """Exact robustness of the greedy action on L∞ balls around each state.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    states : (n, d) array
        In raw units, like the forest's cuts; the ball is ``max_j |x'_j - x_j| <= eps``.
    eps : float
    norm : {"inf"}
    radius : bool, default True
        Also find each state's certified radius by bisection, to relative precision ``rtol``.
    max_radius : float, default 1.0
        Bisection range ``[0, max_radius]``.
    rtol : float, default 1e-3

    Returns
    -------
    RobustnessResult

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> cut = FlatForest(n_features=1, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0], n_samples=[2, 1, 1], sse=[0, 0, 0],
    ...     lo=[-1.0], scale=[2.0], tree_kind=("shared",), tree_action=[-1])
    >>> res = robustness(cut, [[-0.5], [0.3]], 0.4)
    >>> res.certified.tolist(), [round(float(r), 3) for r in res.radius]
    ([True, False], [0.5, 0.3])
    """
    t0 = time.perf_counter()
    flat = _as_flat(forest)
    _check_norm(norm)
    X = _states(states, flat.n_features)
    e = _check_eps(eps)
    rmax = _check_eps(max_radius, "max_radius")
    if not (isinstance(rtol, (int, float)) and 0 < rtol < 1):
        raise ValueError(f"'rtol' must be a number in (0, 1). Got {rtol!r} instead.")
    n, d = X.shape
    acts = np.array([flat.act(x) for x in X], dtype=np.int64)
    ball = _Ball(flat)
    certified = np.zeros(n, dtype=bool)
    flips = np.full((n, d), np.nan)
    flip_actions = np.full(n, -1, dtype=np.int64)
    rad_lo = np.zeros(n) if radius else None
    rad_hi = np.full(n, np.inf) if radius else None
    for i, x in enumerate(X):
        a0 = int(acts[i])
        ok, flip = ball.decide(x - e, x + e, a0)
        if ok:
            certified[i] = True
        else:
            flips[i], flip_actions[i] = flip, flat.act(flip)
            if flat.act(flip) == a0 or np.max(np.abs(flip - x)) > e:
                raise RuntimeError("Internal error: a reported flip does not replay; please report this.")
        if radius:
            lo_r, hi_r = (e, np.inf) if ok else (0.0, float(np.max(np.abs(flip - x))))
            if ok and e < rmax:
                ok2, f2 = ball.decide(x - rmax, x + rmax, a0)
                if ok2:
                    lo_r = rmax
                else:
                    hi_r = float(np.max(np.abs(f2 - x)))
            while np.isfinite(hi_r) and hi_r - lo_r > rtol * hi_r:
                mid = (lo_r + hi_r) / 2
                ok3, f3 = ball.decide(x - mid, x + mid, a0)
                if ok3:
                    lo_r = mid
                else:
                    hi_r = min(float(np.max(np.abs(f3 - x))), mid)
            rad_lo[i], rad_hi[i] = lo_r, hi_r
    return RobustnessResult(e, norm, acts, certified, flips, flip_actions, rad_lo, rad_hi, ball.n_smt,
                            time.perf_counter() - t0)


# ---------------------------------------------------------------------------------------- the teacher
@dataclass(frozen=True)
class AttackResult:
    """Outcome of :func:`pgd_attack`.

    Attributes
    ----------
    eps : float
    actions : ndarray (n,)
        The teacher's greedy actions at the clean states.
    success : ndarray (n,) bool
        The attack found a state within ``eps`` where the greedy action differs (checked by a
        fresh forward pass).
    adversarial : ndarray (n, d)
        The best state found (the clean state where the attack failed).
    """

    eps: float
    actions: np.ndarray
    success: np.ndarray
    adversarial: np.ndarray

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.success)) if self.success.size else float("nan")


def _q_module(teacher):
    import torch

    if isinstance(teacher, torch.nn.Module):
        return teacher
    q_net = getattr(teacher, "q_net", None)
    if isinstance(q_net, torch.nn.Module):
        env = getattr(teacher, "env", None)
        if env is not None and type(env).__name__ == "VecNormalize":
            raise TypeError("pgd_attack does not undo VecNormalize; pass a module that maps raw states to Q-values.")
        return q_net
    raise TypeError(
        "pgd_attack needs a differentiable teacher: an SB3 DQN (with .q_net) or a torch.nn.Module mapping "
        f"(n, d) float states to (n, m) Q-values. Got {type(teacher).__name__} instead."
    )


def pgd_attack(teacher, states, eps, *, steps: int = 50, step_size=None, restarts: int = 2, seed=0) -> AttackResult:
    """L∞ projected gradient ascent on the teacher's action margin (Madry et al., 2018).

    From the clean state and ``restarts - 1`` uniform random starts in the ball, ``steps`` signed
    gradient steps of ``step_size`` (default ``2.5 * eps / steps``) ascend
    ``max_{b != a} Q_b(x') - Q_a(x')`` (``a`` the clean greedy action), each projected back to the
    ball. Success means a forward pass at the returned state picks another action.

    Parameters
    ----------
    teacher : SB3 DQN or torch.nn.Module
    states : (n, d) array
    eps : float
    steps, restarts : int
    step_size : float, optional
    seed : int

    Returns
    -------
    AttackResult

    Examples
    --------
    >>> import torch
    >>> net = torch.nn.Linear(1, 2)
    >>> with torch.no_grad():
    ...     _ = net.weight.copy_(torch.tensor([[-1.0], [1.0]])); _ = net.bias.zero_()
    >>> res = pgd_attack(net, [[-0.5], [-0.05]], 0.1)
    >>> res.success.tolist()
    [False, True]
    """
    import torch

    net = _q_module(teacher)
    X = np.asarray(states, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"'states' must have shape (n, d). Got {X.shape} instead.")
    e = _check_eps(eps)
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"'steps' must be an int >= 1. Got {steps!r} instead.")
    if isinstance(restarts, bool) or not isinstance(restarts, int) or restarts < 1:
        raise ValueError(f"'restarts' must be an int >= 1. Got {restarts!r} instead.")
    alpha = 2.5 * e / steps if step_size is None else float(step_size)
    params = list(net.parameters())
    device = params[0].device if params else torch.device("cpu")
    was_training = net.training
    net.train(False)
    gen = torch.Generator().manual_seed(int(seed))
    try:
        x0 = torch.as_tensor(X, dtype=torch.float32, device=device)
        with torch.no_grad():
            a0 = net(x0).argmax(dim=1)
        m = int(net(x0[:1]).shape[1])
        other = torch.ones((X.shape[0], m), dtype=torch.bool, device=device)
        other[torch.arange(X.shape[0]), a0] = False
        best = x0.clone()
        success = torch.zeros(X.shape[0], dtype=torch.bool, device=device)
        for r in range(restarts):
            if r == 0:
                delta = torch.zeros_like(x0)
            else:
                delta = (torch.rand(x0.shape, generator=gen) * 2 - 1).to(device) * e
            for _ in range(steps):
                delta.requires_grad_(True)
                q = net(x0 + delta)
                margin = q.masked_fill(~other, -float("inf")).max(dim=1).values - q.gather(1, a0[:, None])[:, 0]
                (grad,) = torch.autograd.grad(margin.sum(), delta)
                with torch.no_grad():
                    delta = (delta + alpha * grad.sign()).clamp(-e, e)
                    flipped = net(x0 + delta).argmax(dim=1) != a0
                    new = flipped & ~success
                    best[new] = (x0 + delta)[new]
                    success |= flipped
        with torch.no_grad():  # replay: a fresh forward pass at the returned states
            replay = net(best).argmax(dim=1) != a0
        if bool((success & ~replay).any()):
            raise RuntimeError("Internal error: an adversarial state does not replay; please report this.")
    finally:
        net.train(was_training)
    return AttackResult(e, a0.cpu().numpy().astype(np.int64), success.cpu().numpy(), best.detach().cpu().numpy().astype(np.float64))
