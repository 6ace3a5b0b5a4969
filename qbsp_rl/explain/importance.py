"""Feature influence: what the forest's cuts use, what its policy needs, what the teacher attends to.

The paper's Sec. V-C compares three importances and calls their agreement a measure of how much of
the network's reasoning the distillation transferred (Tables IV and V):

* :func:`gini_importance` -- the forest's impurity ("Gini") importance, adapted to pairwise cuts;
* :func:`permutation_importance` -- mean decrease in accuracy (MDA): how much the forest's greedy
  action stops agreeing with the teacher's when one feature is permuted (and how much its Q RMSE
  against the teacher grows);
* :func:`integrated_gradients` -- the teacher network's Integrated Gradients (Sundararajan et al.
  2017, via captum) for the Q-value of its greedy action.

:func:`relative_importance` normalises any of them to sum to 1, :func:`importance_ranks` turns
them into the paper's ranks (1 = most important), :func:`spearman` is the rank correlation, and
:func:`feature_influence` computes everything and prints the table.

Every function taking a forest accepts a ``QBSPForest`` (anything with ``.flat()``) or a
``FlatForest``. torch and captum are imported only by the Integrated-Gradients functions.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._validation import check_int, check_option

__all__ = [
    "gini_importance",
    "permutation_importance",
    "PermutationImportance",
    "integrated_gradients",
    "ig_importance",
    "relative_importance",
    "importance_ranks",
    "spearman",
    "feature_influence",
    "FeatureInfluence",
]


# ---------------------------------------------------------------------------------------- utilities
def relative_importance(values) -> np.ndarray:
    """Importances normalised to sum to 1 (negative entries, e.g. noisy permutation drops, count as 0).

    An all-zero vector stays all zero: nothing is important, and no normalisation can say otherwise.

    Examples
    --------
    >>> relative_importance([3.0, 1.0, -0.5, 0.0]).tolist()
    [0.75, 0.25, 0.0, 0.0]
    """
    v = np.clip(np.asarray(values, dtype=np.float64), 0.0, None)
    if v.ndim != 1:
        raise ValueError(f"Expected a 1-D vector of importances. Got shape {v.shape} instead.")
    if not np.all(np.isfinite(v)):
        raise ValueError("Importances must be finite.")
    total = v.sum()
    return v / total if total > 0 else v


def importance_ranks(values) -> np.ndarray:
    """Ranks as in the paper's tables: 1 is the most important; tied features share the best rank.

    Examples
    --------
    >>> importance_ranks([0.2, 0.5, 0.2, 0.1]).tolist()
    [2, 1, 2, 4]
    """
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1:
        raise ValueError(f"Expected a 1-D vector of importances. Got shape {v.shape} instead.")
    return np.array([1 + int(np.sum(v > x)) for x in v], dtype=np.int64)


def _average_ranks(v: np.ndarray) -> np.ndarray:
    order = np.argsort(v, kind="mergesort")
    ranks = np.empty(v.shape[0])
    sv = v[order]
    i = 0
    while i < v.shape[0]:
        j = i
        while j + 1 < v.shape[0] and sv[j + 1] == sv[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return ranks


def spearman(a, b) -> float:
    """Spearman rank correlation (ties get average ranks); NaN when either vector is constant.

    Examples
    --------
    >>> spearman([0.1, 0.5, 0.4], [1.0, 3.0, 2.0])
    1.0
    >>> spearman([0.1, 0.5, 0.4], [3.0, 1.0, 2.0])
    -1.0
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if a.ndim != 1 or a.shape != b.shape:
        raise ValueError(f"spearman expects two 1-D vectors of the same length. Got {a.shape} and {b.shape} instead.")
    ra = _average_ranks(a) - (a.shape[0] + 1) / 2.0
    rb = _average_ranks(b) - (a.shape[0] + 1) / 2.0
    den = np.sqrt((ra**2).sum() * (rb**2).sum())
    return float((ra * rb).sum() / den) if den > 0 else float("nan")


def _states(states, d: int) -> np.ndarray:
    X = np.asarray(states, dtype=np.float64)
    if X.ndim != 2 or X.shape[1] != d:
        raise ValueError(f"Expected states of shape (n, {d}). Got {X.shape} instead.")
    if X.shape[0] < 2:
        raise ValueError(f"Need at least 2 states. Got {X.shape[0]} instead.")
    if not np.all(np.isfinite(X)):
        raise ValueError("States must be finite. Got NaN or inf.")
    return X


# ---------------------------------------------------------------------------------------- the forest
def gini_importance(forest, *, trees: str = "all", normalize: bool = True) -> np.ndarray:
    """Impurity ("Gini") importance of each feature, for pairwise oblique cuts.

    A cut at node ``k`` reduces the tree's squared error on the training window by
    ``gain_k = sse[k] - sse[left] - sse[right]`` (``sse`` is a sum over the node's points, so the
    gain is already weighted by how many points the node splits, as scikit-learn's weighted impurity
    decrease is). Axis-aligned trees give each gain to the one split feature; a Q-BSP cut uses two.

    Sharing rule: the cut is ``cos θ · x'_f1 + sin θ · x'_f2 < u`` in the scaled units the forest
    learned in, so its gain is split in proportion to ``|cos θ|`` and ``|sin θ|``, i.e. to
    ``|w1 · scale[f1]|`` and ``|w2 · scale[f2]|``: a cut nearly parallel to an axis credits almost
    all of its gain to the one feature it really thresholds, a 45° cut credits both equally. The
    scaled (not raw) coefficients are used so that a feature's credit does not depend on its units.
    A cut on a derived feature (``QBSPForest(n_directions=...)``, a linear combination of raw features)
    credits the raw features: written over the raw state as ``W[k] · x < b[k]``
    (:meth:`~qbsp_rl.model.flat.FlatForest.cut_weights`), its coefficient on raw feature i in scaled units is
    ``W[k, i] · scale[i]``, and its gain is shared in proportion to ``|W[k, i] · scale[i]|``, so the
    importances stay per raw feature and still sum to the total gain.
    Gains are summed over all nodes of the selected trees (negative gains, possible only through
    rounding, count as 0).

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    trees : {"all", "policy"}, default "all"
        ``"policy"`` skips trees that add the same amount to every action's Q-value (value trees):
        they shape the Q-function but never change the greedy action.
    normalize : bool, default True
        Return relative importances (sum 1) instead of raw gains.

    Returns
    -------
    ndarray of shape (n_features,)

    Examples
    --------
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=3, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[2, 0, 0], w1=[3.0, 0, 0], w2=[1.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0], n_samples=[10, 5, 5],
    ...     sse=[10.0, 1.0, 1.0], lo=[0, 0, 0], scale=[1.0, 1.0, 1.0], tree_kind=("shared",), tree_action=[-1])
    >>> gini_importance(flat).tolist()
    [0.75, 0.0, 0.25]
    """
    flat = forest.flat()  # QBSPForest and FlatForest alike
    trees = check_option(trees, "trees", "gini_importance", ("all", "policy"))
    d = flat.n_features
    imp = np.zeros(d)
    derived = flat.derived_cuts()
    if flat.n_directions:  # cuts on derived features: their scaled coefficients on the raw features
        W, _ = flat.cut_weights()
        Ws = np.abs(W * flat.scale[:d])
    for t in range(flat.n_trees):
        sl = flat.tree_nodes(t)
        if trees == "policy":
            rows = flat.value[sl][flat.left[sl] < 0]
            if np.all(rows == rows[:, :1]):
                continue
        for k in range(sl.start, sl.stop):
            lft = flat.left[k]
            if lft < 0:
                continue
            gain = max(0.0, float(flat.sse[k] - flat.sse[lft] - flat.sse[lft + 1]))
            if derived[k]:
                c = Ws[k]
                if c.sum() == 0.0 or not np.isfinite(gain):
                    continue
                imp += gain * c / c.sum()
                continue
            c1 = abs(flat.w1[k] * flat.scale[flat.f1[k]])
            c2 = abs(flat.w2[k] * flat.scale[flat.f2[k]])
            if c1 + c2 == 0.0 or not np.isfinite(gain):
                continue
            imp[flat.f1[k]] += gain * c1 / (c1 + c2)
            imp[flat.f2[k]] += gain * c2 / (c1 + c2)
    return relative_importance(imp) if normalize else imp


def _teacher_q(teacher, X: np.ndarray, n_actions: int) -> np.ndarray:
    if isinstance(teacher, np.ndarray) or isinstance(teacher, (list, tuple)):
        Q = np.asarray(teacher, dtype=np.float64)
        if Q.shape != (X.shape[0], n_actions):
            raise ValueError(
                f"Teacher Q-values must have shape ({X.shape[0]}, {n_actions}) (one row per state). Got {Q.shape} instead."
            )
        return Q
    from ..online.teachers import as_teacher

    Q = np.asarray(as_teacher(teacher, n_actions=n_actions).q_values(X), dtype=np.float64)
    if Q.shape != (X.shape[0], n_actions):
        raise ValueError(f"The teacher returned Q-values of shape {Q.shape}; expected ({X.shape[0]}, {n_actions}).")
    return Q


@dataclass(frozen=True)
class PermutationImportance:
    """Result of :func:`permutation_importance` (per-feature means and standard deviations over repeats).

    Attributes
    ----------
    agreement_drop, agreement_drop_std : ndarray (d,)
        Decrease of the greedy-action agreement with the teacher when the feature is permuted (MDA).
    rmse_increase, rmse_increase_std : ndarray (d,)
        Increase of the Q-value RMSE against the teacher (the paper's eq. 4) when it is permuted.
    baseline_agreement, baseline_rmse : float
        The same two metrics on the unpermuted states.
    n_repeats : int
    """

    agreement_drop: np.ndarray
    agreement_drop_std: np.ndarray
    rmse_increase: np.ndarray
    rmse_increase_std: np.ndarray
    baseline_agreement: float
    baseline_rmse: float
    n_repeats: int


def permutation_importance(forest, states, teacher, *, n_repeats: int = 5, seed=None) -> PermutationImportance:
    """Mean decrease in accuracy (MDA) of the forest's policy when one feature is permuted.

    The reference labels are fixed: the teacher's greedy actions (argmax, ties to the lowest index)
    and Q-vectors on the *unpermuted* states. For each feature, its column is shuffled across the
    states ``n_repeats`` times; the forest acts and predicts on the shuffled states, and the drop in
    agreement (and the rise in Q RMSE) against the fixed labels is averaged.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    states : array (n, d)
    teacher : array (n, m) of teacher Q-values, or a teacher
        Anything :func:`qbsp_rl.online.teachers.as_teacher` accepts (SB3 DQN, torch module, callable...).
    n_repeats : int, default 5
    seed : int, optional

    Returns
    -------
    PermutationImportance

    Examples
    --------
    >>> import numpy as np
    >>> from qbsp_rl.model.flat import FlatForest
    >>> flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1],
    ...     f1=[0, 0, 0], f2=[1, 0, 0], w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0],
    ...     value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0], n_samples=[10, 5, 5],
    ...     sse=[10.0, 1.0, 1.0], lo=[-1, -1], scale=[2.0, 2.0], tree_kind=("shared",), tree_action=[-1])
    >>> X = np.random.default_rng(0).uniform(-1, 1, (200, 2))
    >>> Q = np.stack([-X[:, 0], X[:, 0]], axis=1)
    >>> pi = permutation_importance(flat, X, Q, seed=0)
    >>> pi.baseline_agreement, bool(pi.agreement_drop[0] > 0.3), float(pi.agreement_drop[1])
    (1.0, True, 0.0)
    """
    flat = forest.flat()  # QBSPForest and FlatForest alike
    X = _states(states, flat.n_features)
    n_repeats = check_int(n_repeats, "n_repeats", "permutation_importance", low=1)
    Q = _teacher_q(teacher, X, flat.n_actions)
    labels = np.argmax(Q, axis=1)

    def scores(Z):
        P = flat.predict(Z)
        return float(np.mean(np.argmax(P, axis=1) == labels)), float(np.sqrt(np.mean((P - Q) ** 2)))

    base_agree, base_rmse = scores(X)
    rng = np.random.default_rng(seed)
    d = flat.n_features
    drops = np.empty((d, n_repeats))
    rises = np.empty((d, n_repeats))
    for j in range(d):
        for r in range(n_repeats):
            Z = X.copy()
            Z[:, j] = X[rng.permutation(X.shape[0]), j]
            agree, err = scores(Z)
            drops[j, r] = base_agree - agree
            rises[j, r] = err - base_rmse
    return PermutationImportance(
        drops.mean(1), drops.std(1), rises.mean(1), rises.std(1), base_agree, base_rmse, int(n_repeats)
    )


# ---------------------------------------------------------------------------------------- the teacher
def _torch_q_function(teacher):
    """(fn, module-for-mode-switching, device): a differentiable map float tensor (n, d) -> Q (n, m)."""
    import torch

    from ..online.teachers import SB3Teacher, TorchTeacher, _is_sb3_q_model

    if _is_sb3_q_model(teacher) and not isinstance(teacher, SB3Teacher):
        teacher = SB3Teacher(teacher)
    if isinstance(teacher, SB3Teacher):
        if type(teacher.observation_space).__name__ != "Box":
            raise TypeError(f"Integrated Gradients needs a Box observation space. Got {teacher.observation_space}.")
        net = getattr(teacher.policy, teacher._net_name)
        quantiles = teacher._quantiles
        vn = teacher._vec_normalize()
        device = next(net.parameters()).device
        shape = tuple(teacher.observation_space.shape)
        norm = None
        if vn is not None and getattr(vn, "norm_obs", True):
            # VecNormalize's normalize_obs, in torch so gradients reach the raw state (a VecNormalize or the
            # ObsNormalization arrays of a reloaded teacher)
            rms = getattr(vn, "obs_rms", vn)
            mean = torch.as_tensor(np.asarray(rms.mean).ravel(), dtype=torch.float32, device=device)
            std = torch.as_tensor(np.sqrt(np.asarray(rms.var).ravel() + vn.epsilon), dtype=torch.float32, device=device)
            norm = (mean, std, float(vn.clip_obs))

        def fn(x):
            if norm is not None:
                x = torch.clamp((x - norm[0]) / norm[1], -norm[2], norm[2])
            out = net(x.reshape((x.shape[0],) + shape))
            return out.mean(dim=1) if quantiles else out

        return fn, net, device
    if isinstance(teacher, TorchTeacher):
        teacher = teacher.module
    if isinstance(teacher, torch.nn.Module):
        params = list(teacher.parameters())
        device = params[0].device if params else torch.device("cpu")
        return teacher, teacher, device
    raise TypeError(
        "Integrated Gradients needs a differentiable teacher: a torch.nn.Module mapping float states (n, d) to "
        f"Q-values (n, m), an SB3 DQN/QR-DQN (or its SB3Teacher) or a TorchTeacher. Got {type(teacher).__name__} instead."
    )


def integrated_gradients(teacher, states, *, baseline="mean", n_steps: int = 50, internal_batch_size=4096):
    """Integrated Gradients of the teacher's Q-value of its greedy action, per state and feature.

    For a state ``x`` with greedy action ``a = argmax_b Q(x, b)`` and a baseline ``x̄``, feature
    ``j``'s attribution is ``(x_j - x̄_j) ∫_0^1 ∂Q(x̄ + α (x - x̄), a) / ∂x_j dα`` (captum's
    ``IntegratedGradients``, Gauss-Legendre with ``n_steps`` points). The attributions of a state
    sum to ``Q(x, a) - Q(x̄, a)``.

    Baseline. ``"mean"`` (the default) is the mean of the given states: "an average situation",
    which is meaningful for any environment (a zero state is an equilibrium in CartPole but an
    arbitrary point in MountainCar, whose valley is at position -0.5). ``"zeros"`` is the all-zero
    state; an array (d,) is used as given.

    Parameters
    ----------
    teacher : torch.nn.Module, SB3 DQN / QR-DQN, SB3Teacher or TorchTeacher
        Called on raw float states; an SB3 model behind ``VecNormalize`` has its normalisation
        applied inside the differentiated function, so attributions refer to raw features.
    states : array (n, d)
    baseline : "mean", "zeros" or array (d,)
    n_steps : int, default 50
    internal_batch_size : int or None, default 4096
        Rows (states x integration points) per forward pass, passed to captum to bound memory;
        ``None`` evaluates everything at once.

    Returns
    -------
    attributions : ndarray (n, d)
    delta : ndarray (n,)
        captum's convergence delta: the completeness error of the integral approximation.

    Examples
    --------
    >>> import torch, numpy as np
    >>> net = torch.nn.Linear(2, 2, bias=False)
    >>> with torch.no_grad():
    ...     _ = net.weight.copy_(torch.tensor([[2.0, 0.0], [-2.0, 0.0]]))
    >>> attr, delta = integrated_gradients(net, np.array([[1.0, 5.0], [-1.0, 3.0]]), baseline="zeros")
    >>> np.round(attr, 4).tolist()
    [[2.0, 0.0], [2.0, 0.0]]
    """
    import torch
    from captum.attr import IntegratedGradients

    fn, module, device = _torch_q_function(teacher)
    X = np.asarray(states, dtype=np.float64)
    if X.ndim != 2 or X.shape[0] < 1 or not np.all(np.isfinite(X)):
        raise ValueError(f"Expected finite states of shape (n, d). Got {X.shape} instead.")
    n_steps = check_int(n_steps, "n_steps", "integrated_gradients", low=2)
    if isinstance(baseline, str):
        if baseline == "mean":
            base = X.mean(axis=0)
        elif baseline == "zeros":
            base = np.zeros(X.shape[1])
        else:
            raise ValueError(f"'baseline' must be 'mean', 'zeros' or an array. Got {baseline!r} instead.")
    else:
        base = np.asarray(baseline, dtype=np.float64)
        if base.shape != (X.shape[1],) or not np.all(np.isfinite(base)):
            raise ValueError(f"'baseline' must be a finite array of shape ({X.shape[1]},). Got {base.shape} instead.")
    was_training = getattr(module, "training", False)
    if hasattr(module, "train"):
        module.train(False)
    try:
        x = torch.as_tensor(X, dtype=torch.float32, device=device)
        b = torch.as_tensor(base, dtype=torch.float32, device=device).unsqueeze(0).expand_as(x).contiguous()
        with torch.no_grad():
            q = fn(x)
        if q.ndim != 2 or q.shape[0] != X.shape[0]:
            raise ValueError(f"The teacher must map (n, d) states to (n, m) Q-values. Got output shape {tuple(q.shape)}.")
        target = torch.argmax(q, dim=1)
        ig = IntegratedGradients(fn)
        attr, delta = ig.attribute(
            x, baselines=b, target=target, n_steps=int(n_steps), internal_batch_size=internal_batch_size,
            return_convergence_delta=True,
        )
    finally:
        if hasattr(module, "train"):
            module.train(was_training)
    return attr.detach().cpu().double().numpy(), delta.detach().cpu().double().numpy()


def ig_importance(teacher, states, *, baseline="mean", n_steps: int = 50, normalize: bool = True,
                  internal_batch_size=4096) -> np.ndarray:
    """Mean absolute Integrated-Gradients attribution per feature (relative if ``normalize``).

    See :func:`integrated_gradients` for the target (the greedy action) and the baseline.

    Examples
    --------
    >>> import torch, numpy as np
    >>> net = torch.nn.Linear(3, 2)
    >>> with torch.no_grad():
    ...     _ = net.weight.copy_(torch.tensor([[3.0, 0.0, 1.0], [-3.0, 0.0, -1.0]]))
    >>> X = np.random.default_rng(0).uniform(-1, 1, (100, 3))
    >>> importance_ranks(ig_importance(net, X)).tolist()
    [1, 3, 2]
    """
    attr, _ = integrated_gradients(teacher, states, baseline=baseline, n_steps=n_steps,
                                   internal_batch_size=internal_batch_size)
    imp = np.abs(attr).mean(axis=0)
    return relative_importance(imp) if normalize else imp


# ---------------------------------------------------------------------------------------- the table
@dataclass(frozen=True)
class FeatureInfluence:
    """Tree and teacher importances side by side (the paper's Tables IV and V).

    Attributes
    ----------
    feature_names : list of str
    gi, mda, mda_q, ig : ndarray (d,)
        Relative importances (each sums to 1 unless all zero): the forest's impurity importance,
        its permutation importance on greedy-action agreement, its permutation importance on Q RMSE,
        and the teacher's Integrated Gradients.
    ranks : dict of str -> ndarray (d,)
        Paper-style ranks per column (1 = most important).
    spearman : dict of str -> float
        Rank correlation of each tree column with IG.
    n_states : int
    permutation : PermutationImportance
    """

    feature_names: list
    gi: np.ndarray
    mda: np.ndarray
    mda_q: np.ndarray
    ig: np.ndarray
    ranks: dict = field(default_factory=dict)
    spearman: dict = field(default_factory=dict)
    n_states: int = 0
    permutation: PermutationImportance | None = None

    def columns(self) -> dict:
        return {"GI": self.gi, "MDA": self.mda, "MDA-Q": self.mda_q, "IG": self.ig}

    def to_table(self, title=None) -> str:
        """The table as plain text: ``rank (relative importance)`` per feature and column."""
        cols = self.columns()
        name_w = max([len("Spearman vs IG")] + [len(n) for n in self.feature_names])
        col_w = 11
        lines = []
        if title:
            lines.append(title)
        lines.append(f"{'Feature':<{name_w}}  " + "  ".join(f"{c:>{col_w}}" for c in cols))
        for j, name in enumerate(self.feature_names):
            cells = [f"{self.ranks[c][j]} ({v[j]:.3f})" for c, v in cols.items()]
            lines.append(f"{name:<{name_w}}  " + "  ".join(f"{c:>{col_w}}" for c in cells))
        rho = [f"{self.spearman[c]:.2f}" if c in self.spearman else "" for c in cols]
        lines.append(f"{'Spearman vs IG':<{name_w}}  " + "  ".join(f"{c:>{col_w}}" for c in rho))
        lines.append(
            f"({self.n_states} states; GI = impurity importance of the cuts, MDA = permutation drop in greedy-action "
            "agreement with the teacher, MDA-Q = permutation rise in Q RMSE, IG = teacher Integrated Gradients)"
        )
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.to_table()


def feature_influence(
    forest, teacher, states, *, feature_names=None, n_repeats: int = 5, baseline="mean", n_steps: int = 50,
    trees: str = "all", seed=None,
) -> FeatureInfluence:
    """The forest's GI and MDA next to the teacher's IG, with ranks and Spearman correlations.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
    teacher : torch.nn.Module, SB3 DQN / QR-DQN, SB3Teacher or TorchTeacher
        Gives both the reference labels of the permutation importance and the Integrated Gradients.
    states : array (n, d)
        Where permutation importance and IG are evaluated (e.g. states the teacher visits).
    feature_names : sequence of str, optional
        Default: the names the forest's ``env_info`` records, else ``x[j]``.
    n_repeats : int, default 5
        Permutations per feature.
    baseline : "mean", "zeros" or array, default "mean"
        IG baseline (see :func:`integrated_gradients`).
    n_steps : int, default 50
    trees : {"all", "policy"}, default "all"
        Which trees :func:`gini_importance` reads.
    seed : int, optional

    Returns
    -------
    FeatureInfluence
        ``print(result)`` shows the paper's table layout.
    """
    flat = forest.flat()  # QBSPForest and FlatForest alike
    X = _states(states, flat.n_features)
    if feature_names is None:
        from .export import env_info_of

        known = env_info_of(forest).feature_names
        feature_names = known if known is not None and len(known) == flat.n_features else None
    if feature_names is None:
        names = [f"x[{j}]" for j in range(flat.n_features)]
    else:
        names = [str(n) for n in feature_names]
        if len(names) != flat.n_features:
            raise ValueError(f"Expected {flat.n_features} feature names. Got {len(names)} instead.")
    fn, _, device = _torch_q_function(teacher)
    import torch

    with torch.no_grad():
        Q = fn(torch.as_tensor(X, dtype=torch.float32, device=device)).detach().cpu().double().numpy()
    gi = gini_importance(flat, trees=trees)
    perm = permutation_importance(flat, X, Q, n_repeats=n_repeats, seed=seed)
    ig = ig_importance(teacher, X, baseline=baseline, n_steps=n_steps)
    mda, mda_q = relative_importance(perm.agreement_drop), relative_importance(perm.rmse_increase)
    cols = {"GI": gi, "MDA": mda, "MDA-Q": mda_q, "IG": ig}
    ranks = {c: importance_ranks(v) for c, v in cols.items()}
    rho = {c: spearman(v, ig) for c, v in cols.items() if c != "IG"}
    return FeatureInfluence(names, gi, mda, mda_q, ig, ranks, rho, int(X.shape[0]), perm)
