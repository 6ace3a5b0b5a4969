"""QBSPForest: the facade over the Q-BSP kernels (parameters, validation, partial_fit / predict / act,
save / load).

Training per ``partial_fit`` (docs/bsp-process.md §6): the batch joins a FIFO window; every stored tree is extended
online with the batch (Alg. 2 as corrected in docs/bsp-process.md §4.3); then Ordered SMC (Alg. 3) re-cuts the
window with each extended tree as its reference, weighing particles by marginal-likelihood ratios mixed with the
ranking loss over all actions' predictions: the action trees one after another in a fixed Gauss-Seidel order for
``n_sweeps`` sweeps, the value trees (no ranking term) beside them. See ``docs/algorithm.md`` §3.6.
"""
from __future__ import annotations

from dataclasses import dataclass
from numbers import Integral

import numpy as np
from numpy.typing import ArrayLike

from . import _directions, _fitting, _flatten, _persist, _ranking, _smc
from ._kernels.predict import with_derived as _with_derived
from ._persist import FORMAT_NAME, FORMAT_VERSION  # noqa: F401  (re-exported)
from .._validation import check_float, check_int, check_option, param_message, ParameterTypeError, ParameterValueError
from .buffer import TransitionBuffer
from ..env_info import EnvInfo
from .flat import FlatForest
from ._rates import thinned_rates

__all__ = ["QBSPForest", "NotFittedError"]


_TARGETS = ("q", "advantage", "shared")
_PROPOSALS = ("posterior", "prior")
_LEAF_VALUES = ("posterior", "tilted")
_STRUCTURAL = ("n_actions", "target", "trees_per_action", "window", "seed", "n_directions")
_AUTO_PARTICLES = {"posterior": 1, "prior": 20}  # n_particles="auto" (docs/algorithm.md §7.1)
# n_candidates="auto": about this many candidate directions per leaf, shared out over the pairs with at least
# 4 and at most 16 angles per pair (docs/algorithm.md §7.1, session 11)
_AUTO_CANDIDATE_BUDGET = 96
_SPLIT_RATES = ("auto", "exact", "thinned")
_CANDIDATE_PAIRS = ("screened", "prior")
# with thinned rates (split_rate="auto": above _rates.AUTO_THINNED_PAIRS pairs, docs/algorithm.md §8.4), this many
# candidates per leaf in all when n_candidates="auto"
_AUTO_THINNED_CANDIDATES = 96
# max_leaves="auto" never passes this: a policy a person can read, at any number of features (§8.4)
_AUTO_LEAVES_MAX = 64
_AUTO_CANDIDATES_PER_PAIR = (4, 16)


class NotFittedError(ValueError, AttributeError):
    """Raised when a forest is used before its first ``partial_fit``."""


def _is_int(v):
    return isinstance(v, Integral) and not isinstance(v, bool)


@dataclass
class _Slot:
    kind: str            # "q", "advantage", "value", "shared"
    action: int          # regressed action, -1 for value / shared trees
    amap: np.ndarray     # (mo, m) map from the tree's outputs to actions
    weight: float        # forest averaging weight (1 / trees_per_action)
    tree: _smc.StoredTree
    sigma2: np.ndarray   # (mo,) current noise variance (Gibbs state)

    @property
    def mo(self) -> int:
        return self.amap.shape[0]

    def copy(self) -> "_Slot":
        return _Slot(self.kind, self.action, self.amap.copy(), self.weight, self.tree.copy(), self.sigma2.copy())


class QBSPForest:
    """A Q-BSP forest regressing a teacher's Q-values, trained online; ``act`` is the argmax.

    Parameters
    ----------
    n_actions : int
        Number of discrete actions m.
    target : {"advantage", "shared", "q"}, default "advantage"
        ``"q"`` is the paper: one tree per action regressing Q(s, a). ``"advantage"``: per-action trees
        on A(s, a) = Q(s, a) - mean_b Q(s, b), plus a value tree on mean_b Q(s, b) so that ``predict``
        returns Q-values (the value tree adds the same number to every action, so it never changes
        ``act``). ``"shared"``: one partition for all actions with an m-vector of advantages per leaf
        (Gaussian likelihood summed over the outputs), plus the value tree. The advantage target suits a
        teacher, whose actions' values share a state value; when they are unrelated functions of the state,
        each A(s, a) reads every action's features and ``"q"`` regresses better (a synthetic stream whose three
        actions share nothing, 4 to 128 features: 0.61-0.79x CART's RMSE with ``"q"``, 1.38-1.49x with
        ``"advantage"``; docs/algorithm.md §8.6).
    trees_per_action : int, default 1
        M trees per role; a role's prediction is the average of its M trees, each grown independently
        on the same targets with full-scale priors (the paper's forest, docs/bsp-process.md §6 averaging mode).
    max_leaves : int, "auto" or None, default "auto"
        Leaf control: the budget is re-calibrated on every window so that the *prior* mean leaf count
        is ``max_leaves``, and no tree grows past ``max_leaves`` leaves. ``"auto"`` is
        ``min(64, max(32, 8 * n_features))``, fixed at the first batch (:attr:`max_leaves_`): 32 for CartPole-v1 and
        MountainCar-v0, 64 for LunarLander-v3 and for every wider state (docs/algorithm.md §7, §8.4). ``None``
        needs ``budget``.
    budget : float or None, default None
        A fixed budget B (the paper's behaviour). When given, leaf control does not calibrate; a given
        ``max_leaves`` still caps the leaves.
    proposal : {"posterior", "prior"}, default "posterior"
        How a cut is drawn when a leaf splits. ``"prior"`` is the paper: pair ∝ projection perimeter,
        θ ∝ l(θ), offset uniform, and the SMC weight is the cut's marginal-likelihood ratio.
        ``"posterior"`` keeps the prior's pairs and angles as candidates but draws the offset from the
        exact interval posterior and decides split / no split per leaf with the likelihood (largest gain
        first); each stage's winner is selected by its realised likelihood gain (docs/algorithm.md §3). Measured: Q-RMSE 0.76 x CART's at
        equal leaves on the CartPole-v1 stream (window 30,000) against 1.4-2.3 x for the prior.
    n_candidates : int or "auto", default "auto"
        K: candidate angles per dimension pair for each leaf (``proposal="posterior"``); M = K P in all,
        for the P = c (c - 1) / 2 pairs of the c features the cuts read (d raw, plus the derived ones of
        ``n_directions``). ``"auto"`` spends about 96 candidates per leaf: K = floor(96 / P) clipped to
        [4, 16] (:attr:`n_candidates_`): 16 up to c = 4 (MountainCar-v0 16 candidates per leaf, CartPole-v1
        96), 4 on Acrobot-v1 (8 cut features: 112) and LunarLander-v3 (11 cut features: 220). Measured
        against the previous 4 per pair: MountainCar-v0 Q-RMSE 0.97x CART's instead of 1.05x; CartPole-v1
        0.66x instead of 0.81x, ``distill(mode="teacher")`` >= 400 on 9 of 10 seeds instead of 5 (its
        best-iterate selection finds the good iterates; the last one plays no better) and agreement 0.843
        instead of 0.853, at 1.2x the CartPole stream's time (docs/algorithm.md §7.1, session 11; with the
        session-14 ranking tilt, agreement 0.880 and teacher mode >= 400 on 17 to 20 seeds in 20: session 15).
    split_rate : {"auto", "exact", "thinned"}, default "auto"
        How a leaf's cut rate r = Σ_p PE_p (the prior's measure of the lines that cut it, summed over its
        P feature pairs) is used. ``"exact"`` builds the 2-D hull of every pair (cost and memory per leaf
        grow with P = c (c - 1) / 2). ``"thinned"`` builds none: the prior's lines are drawn by thinning
        against the leaf's feature box (exactly the prior's law), the K = ``n_candidates`` candidates are K
        such lines over all pairs, and r enters the split decision through unbiased estimates
        (docs/algorithm.md §8), so a leaf costs O(n c + K n), not O(P n). ``"auto"``: thinned above 55 pairs
        (from 12 cut features on), exact below (:attr:`split_rate_`): LunarLander-v3's 11 cut features stay
        exact, which measured 0.87x CART's RMSE against 0.99x thinned (docs/algorithm.md §8.4).
    candidate_pairs : {"screened", "prior"}, default "screened"
        Where thinned rates take their candidates: ``"prior"`` K of the prior's lines (pairs ∝ perimeter, the
        paper's law); ``"screened"`` a data-aware proposal, pairs of features with high screening scores (the
        best one-feature split of the leaf's subsample) mixed with uniformly drawn pairs, each candidate weighted
        by its prior-to-proposal density ratio so that the target stays the paper's posterior (docs/algorithm.md
        §8.2): with few of many features that matter, prior lines rarely touch them. Ignored with exact rates.
    n_particles : int or "auto", default "auto"
        Free SMC particles R per stage (the reference is one more). ``"auto"`` is 1 with the posterior
        proposal and 20 with the prior one (the paper's setting). One free particle measured as well as
        2 or 4 with the posterior proposal (fidelity and play, docs/algorithm.md §7.1) at a quarter of
        the cost of 4: the candidates do the searching that many blind particles did.
    n_stages : int, default 8
        SMC stages S. Stage i ends where the prior mean leaf count reaches 1 + i (L - 1) / S, and
        with the posterior proposal it may grow the tree to ceil(i max_leaves / S) leaves.
    ranking_weight : float in [0, 1], default 0.9
        α of the Mode-A mixture W = (1 - α) softmax(log-likelihood ratio) + α softmax(-η N ρ), where ρ
        is the ranking loss over all actions (docs/bsp-process.md §3.3). 0 is pure regression; the default 0.9 played
        best on CartPole-v1 under DAgger (docs/algorithm.md, "How the defaults were chosen").
    ranking_temperature : float > 0, default 1.0
        η: each mis-ordered state (m = 2) costs a factor e^{-η} in the ranking weight. The posterior
        proposal's cuts are drawn from the tilted posterior p(T | y) exp(-κ R(T)), κ = 30 η / R_max, where a
        state whose actions a tree puts in reverse order (R_max: 2, 8, 20 for 2, 3, 4 actions) costs
        e^{-30 η} (docs/algorithm.md §3.6; measured in §7.1, session 14).
    ranking_loss : {"rank", "top1", "regret"}, default "rank"
        What the ranking term counts per state (:func:`qbsp_rl.model._ranking.ranking_table`): ``"rank"`` the squared differences
        between the teacher's and the forest's action ranks (paper §3.3's rank loss), ``"top1"`` whether the
        forest's argmax is a teacher argmax, ``"regret"`` the teacher's Q-value lost by the forest's argmax
        (normalised over the window). All three coincide for two actions up to ties and the regret weights.
    leaf_values : {"posterior", "tilted"}, default "posterior"
        The value of each leaf of a ranked tree (every action tree when ``ranking_weight > 0`` and the
        posterior proposal is used): ``"posterior"`` the Normal posterior mean of its targets, ``"tilted"``
        the MAP of the same tilted posterior the cuts are drawn from, given the cuts and the other trees: the
        posterior mean moved as far as the ranking loss of the leaf's states pays for (k posterior standard
        deviations cost k² / 2 against κ times the loss saved; docs/algorithm.md §3.7). ``"tilted"`` orders the window's actions
        better; in play it measured no better than the posterior means (LunarLander-v3, 10 seeds).
    n_directions : int or "auto", default "auto"
        Derived features: k linear combinations of the state, fixed at the first batch, that the pairwise
        cuts may read beside the raw features (a cut on a derived feature is an oblique cut over all the
        features it combines). The directions are the leading singular vectors of a least-squares fit of
        the first batch's advantages on the scaled state (:mod:`qbsp_rl.model._directions`): where a linear model
        of the teacher's action preferences changes. ``"auto"`` is min(m - 1, d - 2) from d = 6 features on
        and 0 below (:attr:`n_directions_`): 3 on LunarLander-v3, 2 on Acrobot-v1, none on CartPole-v1 and
        MountainCar-v0. ``0`` is the paper's raw-feature cuts. Measured (``distill`` defaults, 100
        episodes, seeds 0-9, docs/algorithm.md §7.1): LunarLander-v3 223.9 with three, >= 200 on 10 of 10
        (200.5 and 6 of 10 without); CartPole-v1 with one, teacher mode 387 against 444 without, hence
        none below six features. The flat view, export, importance and verification express such cuts
        over the raw state (:meth:`FlatForest.cut_weights <qbsp_rl.model.flat.FlatForest.cut_weights>`). The
        directions never change after the first batch: distilling a DQN that is still learning (the SB3
        callback on a fresh model) fits them to its early Q-values, so there pass ``n_directions=0`` or
        attach the callback once the teacher plays well.
    window : int, default 30000
        FIFO window of (state, Q-vector) rows that SMC re-cuts each batch. ``window`` equal to the
        batch size reproduces the paper's literal "the buffer is cleared" reading. The cost per batch grows
        as about window^0.46; with 30,000 (the paper's whole stream) the defaults regress CartPole-v1 with
        0.88x CART's RMSE at equal leaves (10,000 gave 1.15x before the selection fix of docs/algorithm.md
        §3.5; §7.1).
    min_leaf_samples : int, default 6
        A leaf holding fewer points is never cut (its cut rate is 0).
    min_child_samples : int, default 1
        With the posterior proposal, cuts leaving a child with fewer points have zero likelihood.
    n_sweeps : int, default 1
        Gauss-Seidel sweeps over the action trees per batch (the value tree is trained once).
    feature_bounds : tuple (low, high) or None
        Fixes the affine feature scaling x' = (x - low) / (high - low); non-finite entries (and
        ``None``) fall back to the 1 % / 99 % quantiles of the first batch. Fixed after the first fit.
    seed : int or None
        Seed of every random stream; ``None`` draws fresh entropy at the first fit (kept on save).
    n_jobs : int, default -1
        Threads for the independent work of a batch: the calibration's prior trees, the online expansion
        of every tree, the value trees beside the action trees, a tree's reference truncation beside its
        clones (and ``predict`` / ``act`` on batches of 8,192 states or more). ``-1`` is every core this
        process may use. Results with a fixed seed are identical whatever ``n_jobs`` is. On two cores the
        CartPole-v1 stream is learnt about 1.3x faster in wall time than with ``n_jobs=1``
        (docs/algorithm.md §7.1).

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(-1, 1, size=(400, 2))
    >>> Q = np.stack([X[:, 0] + X[:, 1], -X[:, 0]], axis=1)
    >>> forest = QBSPForest(2, max_leaves=8, n_particles=4, n_stages=3, window=400, seed=0)
    >>> forest = forest.partial_fit(X, Q)
    >>> forest.predict(X[:3]).shape, forest.act(X[0]) in (0, 1)
    ((3, 2), True)
    """

    def __init__(self, n_actions, *, target="advantage", trees_per_action=1, max_leaves="auto", budget=None,
                 proposal="posterior", n_candidates="auto", split_rate="auto", candidate_pairs="screened",
                 n_particles="auto", n_stages=8,
                 ranking_weight=0.9,
                 ranking_temperature=1.0, ranking_loss="rank", leaf_values="posterior", n_directions="auto",
                 window=30_000,
                 min_leaf_samples=6, min_child_samples=1, n_sweeps=1, feature_bounds=None, seed=None, n_jobs=-1):
        self.n_actions = n_actions
        self.target = target
        self.trees_per_action = trees_per_action
        self.max_leaves = max_leaves
        self.budget = budget
        self.proposal = proposal
        self.n_candidates = n_candidates
        self.split_rate = split_rate
        self.candidate_pairs = candidate_pairs
        self.n_particles = n_particles
        self.n_stages = n_stages
        self.ranking_weight = ranking_weight
        self.ranking_temperature = ranking_temperature
        self.ranking_loss = ranking_loss
        self.leaf_values = leaf_values
        self.n_directions = n_directions
        self.window = window
        self.min_leaf_samples = min_leaf_samples
        self.min_child_samples = min_child_samples
        self.n_sweeps = n_sweeps
        self.feature_bounds = feature_bounds
        self.seed = seed
        self.n_jobs = n_jobs

    # ------------------------------------------------------------------ parameters
    def get_params(self) -> dict:
        """Constructor parameters (a JSON-able copy)."""
        fb = self.feature_bounds
        if fb is not None:
            fb = [np.asarray(fb[0], dtype=float).tolist(), np.asarray(fb[1], dtype=float).tolist()]
        return {
            "n_actions": self.n_actions, "target": self.target, "trees_per_action": self.trees_per_action,
            "max_leaves": self.max_leaves, "budget": self.budget, "proposal": self.proposal,
            "n_candidates": self.n_candidates, "split_rate": self.split_rate,
            "candidate_pairs": self.candidate_pairs, "n_particles": self.n_particles,
            "n_stages": self.n_stages, "ranking_weight": self.ranking_weight,
            "ranking_temperature": self.ranking_temperature, "ranking_loss": self.ranking_loss,
            "leaf_values": self.leaf_values, "n_directions": self.n_directions, "window": self.window,
            "min_leaf_samples": self.min_leaf_samples, "min_child_samples": self.min_child_samples,
            "n_sweeps": self.n_sweeps, "feature_bounds": fb,
            "seed": self.seed, "n_jobs": self.n_jobs,
        }

    def _validate_params(self) -> None:
        # one message form and one rule for the error kind (qbsp_rl._validation): a wrong type raises
        # TypeError, a right type outside the allowed values ValueError
        owner = "QBSPForest"
        check_int(self.n_actions, "n_actions", owner, low=1)
        check_option(self.target, "target", owner, _TARGETS)
        check_option(self.proposal, "proposal", owner, _PROPOSALS)
        check_option(self.split_rate, "split_rate", owner, _SPLIT_RATES)
        check_option(self.candidate_pairs, "candidate_pairs", owner, _CANDIDATE_PAIRS)
        check_option(self.ranking_loss, "ranking_loss", owner, _ranking.LOSSES)
        check_option(self.leaf_values, "leaf_values", owner, _LEAF_VALUES)
        for name in ("trees_per_action", "n_stages", "window", "min_leaf_samples", "min_child_samples",
                     "n_sweeps"):
            check_int(getattr(self, name), name, owner, low=1)
        if isinstance(self.n_directions, str):
            if self.n_directions != "auto":
                raise ParameterValueError(param_message("n_directions", owner, "an int >= 0 or 'auto'",
                                                        self.n_directions))
        else:
            check_int(self.n_directions, "n_directions", owner, low=0)
        for name in ("n_candidates", "n_particles"):
            value = getattr(self, name)
            if isinstance(value, str):
                if value != "auto":
                    raise ParameterValueError(param_message(name, owner, "an int >= 1 or 'auto'", value))
            else:
                check_int(value, name, owner, low=1)
        if self.max_leaves is None and self.budget is None:
            raise ParameterValueError(param_message("max_leaves", owner, "an int >= 1 when 'budget' is None",
                                                    self.max_leaves))
        if isinstance(self.max_leaves, str) and self.max_leaves != "auto":
            raise ParameterValueError(param_message("max_leaves", owner, "an int >= 1, 'auto' or None",
                                                    self.max_leaves))
        if self.max_leaves != "auto":
            check_int(self.max_leaves, "max_leaves", owner, low=1, allow_none=True)
        check_float(self.budget, "budget", owner, low=0, low_open=True, allow_none=True)
        check_float(self.ranking_weight, "ranking_weight", owner, low=0, high=1)
        check_float(self.ranking_temperature, "ranking_temperature", owner, low=0, low_open=True)
        check_int(self.seed, "seed", owner, low=0, allow_none=True)
        if not (isinstance(self.n_jobs, Integral) and not isinstance(self.n_jobs, bool)):
            raise ParameterTypeError(param_message("n_jobs", owner, "an int >= 1 or -1", self.n_jobs))
        if self.n_jobs < 1 and self.n_jobs != -1:
            raise ParameterValueError(param_message("n_jobs", owner, "an int >= 1 or -1", self.n_jobs))
        if self.feature_bounds is not None:
            fb = self.feature_bounds
            if not (isinstance(fb, (tuple, list)) and len(fb) == 2):
                raise ParameterTypeError(param_message("feature_bounds", owner, "a (low, high) pair or None", fb))

    def _resolve_particles(self) -> int:
        if isinstance(self.n_particles, str):  # "auto" (validated)
            return _AUTO_PARTICLES[self.proposal]
        return int(self.n_particles)

    def _resolve_thinned(self, n_features) -> bool:
        return thinned_rates(self.split_rate, n_features)

    @property
    def split_rate_(self) -> str:
        """The leaves' cut rates in use, ``"exact"`` or ``"thinned"`` (``"auto"`` resolved for this forest's cut
        features, raw and derived: thinned above 55 feature pairs, i.e. from 12 cut features on)."""
        self._check_fitted()
        return "thinned" if self._resolve_thinned(self._lo.shape[0]) else "exact"

    def _resolve_candidates(self, n_features) -> int:
        if isinstance(self.n_candidates, str) and self._resolve_thinned(n_features):
            return _AUTO_THINNED_CANDIDATES
        if isinstance(self.n_candidates, str):  # "auto" (validated)
            n_pairs = max(1, int(n_features) * (int(n_features) - 1) // 2)
            low, high = _AUTO_CANDIDATES_PER_PAIR
            return min(high, max(low, _AUTO_CANDIDATE_BUDGET // n_pairs))
        return int(self.n_candidates)

    @property
    def n_candidates_(self) -> int:
        """Candidates in use: per dimension pair with exact rates, in all with thinned ones (:attr:`split_rate_`):
        ``n_candidates``, or what ``"auto"`` resolved to for this forest's cut features, raw and derived
        (exact: 16 per pair up to four, 9 for five, 6 for six, 4 for seven or eight; thinned: 96 in all)."""
        self._check_fitted()
        return self._resolve_candidates(self._lo.shape[0])

    def _resolve_max_leaves(self, n_features):
        if isinstance(self.max_leaves, str):  # "auto" (validated)
            return min(_AUTO_LEAVES_MAX, max(32, 8 * int(n_features)))
        return self.max_leaves

    @property
    def n_directions_(self) -> int:
        """Derived features in use (``n_directions``, or what ``"auto"`` resolved to, capped by the rank of the
        first batch's linear fit)."""
        self._check_fitted()
        return int(self._directions.shape[0])

    @property
    def max_leaves_(self) -> int | None:
        """The leaf cap in use: ``max_leaves``, or what ``"auto"`` resolved to for this forest's features."""
        self._check_fitted()
        return self._resolve_max_leaves(self.n_features_in_)

    # ------------------------------------------------------------------ environment information
    @property
    def env_info(self) -> EnvInfo:
        """What the forest knows of its environment (:class:`~qbsp_rl.env_info.EnvInfo`): env id, feature and
        action names, observation shape and bounds. Saved with the forest; export, importance, verification and
        the command line use it as their defaults. Assign an ``EnvInfo`` or a dict of its fields."""
        return getattr(self, "_env_info", None) or EnvInfo()

    @env_info.setter
    def env_info(self, value) -> None:
        if value is None:
            value = EnvInfo()
        elif isinstance(value, dict):
            value = EnvInfo.from_dict(value)
        elif not isinstance(value, EnvInfo):
            raise TypeError(f"env_info must be an EnvInfo, a dict of its fields or None. Got {type(value).__name__}.")
        value.check(n_features=getattr(self, "n_features_in_", None),
                    n_actions=self.n_actions if _is_int(self.n_actions) else None)
        self._env_info = value

    def _check_structure(self) -> None:
        fixed = getattr(self, "_structure", None)
        if fixed is None:
            return
        for name in _STRUCTURAL:
            if getattr(self, name) != fixed[name]:
                raise ValueError(
                    f"The '{name}' parameter of QBSPForest cannot change after the first partial_fit "
                    f"(fitted with {fixed[name]!r}, now {getattr(self, name)!r})."
                )

    # ------------------------------------------------------------------ input checks
    def _as_states(self, X, what="states"):
        arr = np.asarray(X)
        if arr.dtype == object or not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise TypeError(f"{what} must be a numeric (int or float) array. Got dtype {arr.dtype} instead.")
        return arr.astype(np.float64, copy=False)

    def _validate_batch(self, X, Q):
        X = self._as_states(X)
        Q = self._as_states(Q, "q_values")
        if X.ndim != 2:
            raise ValueError(f"states must be a 2-D array (n, n_features). Got shape {X.shape} instead.")
        if Q.ndim != 2:
            raise ValueError(f"q_values must be a 2-D array (n, n_actions). Got shape {Q.shape} instead.")
        if X.shape[0] != Q.shape[0]:
            raise ValueError(
                f"states and q_values must have the same number of rows. Got {X.shape[0]} and {Q.shape[0]} instead."
            )
        if Q.shape[1] != self.n_actions:
            raise ValueError(
                f"q_values must have n_actions={self.n_actions} columns. Got {Q.shape[1]} instead."
            )
        d = getattr(self, "n_features_in_", None)
        if d is not None and X.shape[1] != d:
            raise ValueError(f"states must have {d} features, as in the first batch. Got {X.shape[1]} instead.")
        if X.shape[1] < 1:
            raise ValueError("states must have at least 1 feature. Got 0 instead.")
        if not np.all(np.isfinite(X)):
            raise ValueError("states must be finite. Got NaN or inf.")
        if not np.all(np.isfinite(Q)):
            raise ValueError("q_values must be finite. Got NaN or inf.")
        return np.ascontiguousarray(X), np.ascontiguousarray(Q)

    def _check_fitted(self):
        if getattr(self, "flat_", None) is None:
            raise NotFittedError("This QBSPForest is not fitted yet: call partial_fit with some data first.")

    # ------------------------------------------------------------------ learning
    def _init_scaling(self, X, bounds=True):
        d = X.shape[1]
        q_lo = np.quantile(X, 0.01, axis=0)
        q_hi = np.quantile(X, 0.99, axis=0)
        lo = q_lo.copy()
        hi = q_hi.copy()
        if bounds and self.feature_bounds is not None:
            b_lo = np.broadcast_to(np.asarray(self.feature_bounds[0], dtype=np.float64), (d,))
            b_hi = np.broadcast_to(np.asarray(self.feature_bounds[1], dtype=np.float64), (d,))
            ok = np.isfinite(b_lo) & np.isfinite(b_hi) & (b_hi > b_lo)
            lo[ok] = b_lo[ok]
            hi[ok] = b_hi[ok]
        span = hi - lo
        narrow = ~(span > 1e-12)
        if np.any(narrow):
            full = X.max(axis=0) - X.min(axis=0)
            span[narrow] = np.where(full[narrow] > 1e-12, full[narrow], 1.0)
        return lo, span

    def _resolve_directions(self, n_features) -> int:
        if isinstance(self.n_directions, str):  # "auto" (validated)
            return _directions.auto_directions(n_features, self.n_actions)
        return int(self.n_directions)

    def _init_features(self, X, Q):
        """The first batch fixes the features the trees cut: the raw ones' scaling, the derived features'
        directions (:mod:`qbsp_rl.model._directions`) and their scaling (the same quantile rule, no bounds)."""
        lo, scale = self._init_scaling(X)
        D = _directions.fit_directions(X, Q, lo, scale, self._resolve_directions(X.shape[1]))
        if D.shape[0]:
            zlo, zscale = self._init_scaling(_with_derived(X, D)[:, X.shape[1]:], bounds=False)
            lo, scale = np.concatenate([lo, zlo]), np.concatenate([scale, zscale])
        self._lo, self._scale, self._directions = lo, scale, D

    def _make_slots(self):
        m = self.n_actions
        M = self.trees_per_action
        slots = []
        w = 1.0 / M
        P = self._pairs.shape[0]

        def slot(kind, action, amap):
            mo = amap.shape[0]
            return _Slot(kind, action, amap, w, _smc.StoredTree(8, P, mo), np.ones(mo))

        if self.target in ("advantage", "shared"):
            for _ in range(M):
                slots.append(slot("value", -1, np.ones((1, m))))
        for _ in range(M):
            if self.target == "shared":
                slots.append(slot("shared", -1, np.eye(m)))
            else:
                for a in range(m):
                    amap = np.zeros((1, m))
                    amap[0, a] = 1.0
                    slots.append(slot(self.target, a, amap))
        return slots

    def partial_fit(self, states: ArrayLike, q_values: ArrayLike) -> "QBSPForest":
        """Learn from a batch: extend every tree online, then re-cut the window with Ordered SMC.

        Parameters
        ----------
        states : array-like (n, n_features)
        q_values : array-like (n, n_actions)
            The teacher's full Q-vector for every state.

        Returns
        -------
        self

        Bad input raises before anything changes; an empty batch is a no-op. The update is
        transactional: if it is interrupted (e.g. Ctrl-C), the forest is as it was before the call.
        """
        self._validate_params()
        self._check_structure()
        X, Q = self._validate_batch(states, q_values)
        if X.shape[0] == 0:
            return self
        fitted = getattr(self, "flat_", None) is not None
        if not fitted:
            self.env_info.check(n_features=X.shape[1])
        if not fitted:
            entropy = self.seed if self.seed is not None else int(np.random.SeedSequence().entropy)
            self._entropy = entropy
            self._init_features(X, Q)
            c = self._lo.shape[0]  # raw and derived features: the cuts' dimension pairs range over both
            self._pairs = (np.array([(i, j) for i in range(c) for j in range(i + 1, c)], dtype=np.int64)
                           if c >= 2 else np.zeros((1, 2), np.int64))
            d = X.shape[1]
            self._slots = self._make_slots()
            self._window = TransitionBuffer(self.window, d, self.n_actions)
            self._n_batches = 0
            slots, window = self._slots, self._window
        else:
            slots = [s.copy() for s in self._slots]
            window = self._window.copy()
        try:
            state = self._fit_batch(X, Q, slots, window, not fitted, self._resolve_max_leaves(X.shape[1]))
        except BaseException:
            if not fitted:
                for name in ("_entropy", "_lo", "_scale", "_directions", "_pairs", "_slots", "_window",
                             "_n_batches"):
                    self.__dict__.pop(name, None)
            raise
        # commit
        self._slots = slots
        self._window = window
        self._n_batches += 1
        self.budget_ = state["budget"]
        self.n_features_in_ = X.shape[1]
        self.n_inserted_ = state["n_inserted"]
        self._calibration = state["calibration"]
        self._commit_structure()
        return self

    def _commit_structure(self) -> None:
        """Record the structural parameters the trees were built with and freeze the prediction view."""
        self._structure = {name: getattr(self, name) for name in _STRUCTURAL}
        self.flat_ = _flatten.flatten(self._slots, self._lo, self._scale, self._pairs, self._directions,
                                      self.n_actions)

    def _seed_key(self, *key):
        return (self._n_batches,) + tuple(int(k) for k in key)

    def _scale_x(self, X):
        """Raw states (n, d) → the scaled features the trees cut: raw then derived, (n, d + k)."""
        return np.ascontiguousarray((_with_derived(X, self._directions) - self._lo) / self._scale)

    def _fit_batch(self, X, Q, slots, window, first, max_leaves_cap):
        """One batch on ``slots`` / ``window`` (copies): :func:`qbsp_rl.model._fitting.fit_batch`."""
        return _fitting.fit_batch(self, X, Q, slots, window, first, max_leaves_cap)

    # ------------------------------------------------------------------ the frozen view
    def flat(self) -> FlatForest:
        """The frozen, raw-unit view of the forest (what export, verification and deployment read)."""
        self._check_fitted()
        return self.flat_

    # ------------------------------------------------------------------ prediction
    def predict(self, states: ArrayLike) -> np.ndarray:
        """Q-value estimates, shape (n, n_actions); a single state (n_features,) gives (n_actions,)."""
        self._check_fitted()
        return self.flat_.predict(self._as_states(states), n_jobs=1 if self.n_jobs == 1 else -1)

    def act(self, states: ArrayLike) -> int | np.ndarray:
        """Greedy actions (argmax of ``predict``, ties to the lowest index); a single state gives an int."""
        flat = getattr(self, "flat_", None)
        if flat is None:
            self._check_fitted()
        if type(states) is np.ndarray and states.ndim == 1 and states.dtype is flat._f64:
            a = flat._act1(states, flat._act_buf)  # the one-state kernel (validates the state itself)
            return a if a >= 0 else flat.act(states)  # (flat.act raises the right error)
        return flat.act(self._as_states(states), n_jobs=1 if self.n_jobs == 1 else -1)

    @property
    def n_leaves(self) -> np.ndarray:
        """Leaves of the tree(s) regressing each action, shape (n_actions,) (mean over trees_per_action).

        For ``target="shared"`` every action reports the shared trees' count. The value trees of the
        advantage / shared targets are not included (they never change ``act``); see ``n_leaves_total``.
        """
        self._check_fitted()
        m = self.n_actions
        per_action = np.zeros(m)
        count = np.zeros(m)
        for s in self._slots:
            if s.kind == "value":
                continue
            acts = range(m) if s.kind == "shared" else [s.action]
            for a in acts:
                per_action[a] += s.tree.n_leaves
                count[a] += 1
        return per_action / np.maximum(count, 1)

    @property
    def n_leaves_total(self) -> int:
        """Leaves summed over every tree of the forest (value trees included)."""
        self._check_fitted()
        return int(sum(s.tree.n_leaves for s in self._slots))

    @property
    def n_batches_(self) -> int:
        self._check_fitted()
        return self._n_batches

    # ------------------------------------------------------------------ persistence
    def save(self, path) -> None:
        """Write the forest (parameters, window, trees) to ``path``: a zip of NumPy arrays plus JSON
        metadata, no pickle, written atomically (a temporary file renamed into place)."""
        self._check_fitted()
        _persist.write_forest(self, path)

    @classmethod
    def load(cls, path) -> "QBSPForest":
        """Read a forest written by :meth:`save` (format versions 1 to the current one). Corrupted, truncated
        or newer files raise ValueError."""
        return _persist.read_forest(cls, _Slot, path)

    def __repr__(self) -> str:
        fitted = getattr(self, "flat_", None) is not None
        extra = f", fitted on {self._window.n_seen} rows" if fitted else ""
        return f"QBSPForest(n_actions={self.n_actions}, target={self.target!r}, max_leaves={self.max_leaves}{extra})"
