"""The forest as a TorchRL actor: :class:`QBSPActor`, a drop-in for a ``QValueActor``."""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase

from ..._validation import check_int, check_key
from ...model.flat import FlatForest
from ._common import _discrete_action_spec, _rows

__all__ = ["QBSPActor"]


def _frozen(forest) -> FlatForest:
    """The frozen view of a policy: QBSPForest and FlatForest alike answer ``flat()``."""
    flat = getattr(forest, "flat", None)
    if not callable(flat):
        raise TypeError(f"Expected a QBSPForest or a FlatForest (with flat()). Got {type(forest).__name__} instead.")
    return flat()

# FlatForest fields and the dtypes the prediction kernels were compiled for.
_NODE_INT = ("left", "f1", "f2")
_NODE_FLOAT = ("w1", "w2", "b", "n_samples", "sse")


class QBSPActor(TensorDictModuleBase):
    """The forest as a TorchRL actor: drop-in for a ``QValueActor``.

    Reads ``observation_key`` and writes ``action`` (in the spec's encoding), ``action_value`` (the forest's
    Q-estimates, float32) and ``chosen_action_value`` (shape ``(..., 1)``), exactly the layout of
    ``QValueModule``, for any leading batch shape, including none. Unlike ``QValueModule``'s one-hot path,
    tied Q-values (common with piecewise-constant trees) give a single hot entry, the lowest index, and the
    action has the spec's dtype.

    The trees are copied into torch buffers of a fixed size (``node_capacity`` nodes), so the actor pickles
    cheaply and TorchRL's weight synchronisation updates the copies held by collector workers in place
    (``collector.update_policy_weights_(actor)``). Call :meth:`refresh` after the live forest learned.

    Parameters
    ----------
    forest : QBSPForest or FlatForest
        A fitted forest (its current trees are copied) or a frozen :class:`~qbsp_rl.model.flat.FlatForest`.
    spec : OneHot, Categorical or Composite, optional
        The env's action spec (``env.action_spec``; batched or unbatched). ``None`` writes categorical
        indices (int64).
    observation_key, action_key, action_value_key, chosen_action_value_key : str or tuple of str
        As in ``QValueActor``.
    action_mask_key : str or tuple of str, optional
        A boolean mask of allowed actions; masked actions are never chosen (as ``QValueModule``).
    node_capacity : int, optional
        Nodes the buffers hold, fixed for the actor's lifetime because synchronised weights must keep
        their shapes. Default: ``max(2 * current nodes, 4 * max_leaves * n_trees)``, with 1024 nodes per
        tree when the forest has no ``max_leaves`` cap.

    Examples
    --------
    A one-cut forest on 4 features: action 0 when ``x0 < 0``, else action 1.

    >>> import numpy as np, torch
    >>> from tensordict import TensorDict
    >>> from torchrl.data import OneHot
    >>> from qbsp_rl.model.flat import FlatForest
    >>> z = np.zeros(3)
    >>> flat = FlatForest(n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0],
    ...                   f2=[1, 0, 0], w1=[1.0, 0, 0], w2=z, b=z, value=[[0.5, 0.5], [1, 0], [0, 1]],
    ...                   bias=[0.0, 0.0], n_samples=z, sse=z, lo=np.zeros(4), scale=np.ones(4),
    ...                   tree_kind=("shared",), tree_action=[-1])
    >>> actor = QBSPActor(flat, OneHot(2, dtype=torch.int64))
    >>> td = actor(TensorDict(observation=torch.tensor([[-1.0, 0, 0, 0], [2.0, 0, 0, 0]]), batch_size=[2]))
    >>> td["action"].tolist(), td["chosen_action_value"].tolist()
    ([[1, 0], [0, 1]], [[1.0], [1.0]])
    """

    def __init__(self, forest, spec=None, *, observation_key="observation", action_key="action",
                 action_value_key="action_value", chosen_action_value_key="chosen_action_value",
                 action_mask_key=None, node_capacity: int | None = None):
        super().__init__()
        owner = "QBSPActor"
        self.observation_key = check_key(observation_key, "observation_key", owner)
        action_key = check_key(action_key, "action_key", owner)
        action_value_key = check_key(action_value_key, "action_value_key", owner)
        chosen_action_value_key = check_key(chosen_action_value_key, "chosen_action_value_key", owner)
        self.action_mask_key = None if action_mask_key is None else check_key(action_mask_key, "action_mask_key", owner)
        flat = _frozen(forest)
        self.one_hot, n, self._action_dtype, self.action_spec = _discrete_action_spec(spec, action_key)
        if n is not None and n != flat.n_actions:
            raise ValueError(f"The action spec has {n} actions but the forest predicts {flat.n_actions}.")
        self.in_keys = [self.observation_key] + ([self.action_mask_key] if self.action_mask_key is not None else [])
        self.out_keys = [action_key, action_value_key, chosen_action_value_key]
        self.n_features = int(flat.n_features)
        self.n_directions = int(flat.n_directions)  # derived features (fixed at the forest's first fit)
        self.n_actions = int(flat.n_actions)
        self.n_trees = int(flat.n_trees)
        self.tree_kind = flat.tree_kind
        n_nodes = int(flat.left.shape[0])
        if node_capacity is None:
            # a FlatForest has no cap (it does not grow); "auto" resolves once the forest is fitted
            max_leaves = getattr(forest, "max_leaves_", None) if hasattr(forest, "n_features_in_") else None
            if max_leaves is None and isinstance(getattr(forest, "max_leaves", None), int):
                max_leaves = forest.max_leaves
            # a QBSPForest never grows a tree past max_leaves leaves (2 * max_leaves - 1 nodes); keep 2x room
            per_tree = 4 * int(max_leaves) if max_leaves else 1024
            node_capacity = max(2 * n_nodes, per_tree * self.n_trees)
        # the bound is the forest's node count: a smaller buffer could not hold its trees
        self.node_capacity = check_int(node_capacity, "node_capacity", owner, low=n_nodes)
        cap, d, m, t = self.node_capacity, self.n_features, self.n_actions, self.n_trees
        for name in _NODE_INT:
            self.register_buffer(f"flat_{name}", torch.full((cap,), -1 if name == "left" else 0, dtype=torch.int32))
        for name in _NODE_FLOAT:
            self.register_buffer(f"flat_{name}", torch.zeros(cap, dtype=torch.float64))
        self.register_buffer("flat_value", torch.zeros(cap, m, dtype=torch.float64))
        self.register_buffer("flat_tree_offset", torch.zeros(t + 1, dtype=torch.int32))
        self.register_buffer("flat_tree_action", torch.zeros(t, dtype=torch.int32))
        self.register_buffer("flat_bias", torch.zeros(m, dtype=torch.float64))
        k = self.n_directions
        self.register_buffer("flat_lo", torch.zeros(d + k, dtype=torch.float64))
        self.register_buffer("flat_scale", torch.ones(d + k, dtype=torch.float64))
        self.register_buffer("flat_directions", torch.zeros(k, d, dtype=torch.float64))
        # bumped on every load; part of the synchronised weights, so a worker notices new trees
        self.register_buffer("flat_version", torch.zeros((), dtype=torch.int64))
        self.forest = forest
        self._flat_cache = (None, None)
        self._load(flat)

    # ------------------------------------------------------------------ weights
    def _load(self, flat: FlatForest) -> None:
        if (flat.n_features, flat.n_actions, flat.n_trees) != (self.n_features, self.n_actions, self.n_trees):
            raise ValueError(
                f"This QBSPActor holds {self.n_trees} trees over {self.n_features} features and {self.n_actions} "
                f"actions. Got a forest with {flat.n_trees}, {flat.n_features} and {flat.n_actions} instead."
            )
        if flat.n_directions != self.n_directions:
            raise ValueError(
                f"This QBSPActor holds trees that read {self.n_directions} derived features. Got a forest with "
                f"{flat.n_directions} instead."
            )
        n = int(flat.left.shape[0])
        if n > self.node_capacity:
            raise ValueError(
                f"The forest has {n} nodes, more than this actor's node_capacity={self.node_capacity}. Build a new "
                "QBSPActor with a larger node_capacity (synchronised weights keep a fixed size)."
            )
        with torch.no_grad():
            for name in _NODE_INT + _NODE_FLOAT + ("value",):
                buf = getattr(self, f"flat_{name}")
                buf[:n].copy_(torch.from_numpy(getattr(flat, name)))
                buf[n:] = -1 if name == "left" else 0  # stale rows become unreachable leaves
            for name in ("tree_offset", "tree_action", "bias", "lo", "scale", "directions"):
                getattr(self, f"flat_{name}").copy_(torch.from_numpy(getattr(flat, name)))
            self.flat_version += 1
        self.tree_kind = flat.tree_kind

    def refresh(self, forest=None) -> "QBSPActor":
        """Copy the current trees of ``forest`` (default: the live forest this actor was built from).

        Returns ``self``. Copies sent to collector workers follow through
        ``collector.update_policy_weights_(actor)``.
        """
        src = self.forest if forest is None else forest
        if src is None:
            raise ValueError(
                "This QBSPActor is a copy made by pickling (a collector worker's): it holds no forest to refresh "
                "from. Pass the forest to refresh(forest)."
            )
        self._load(_frozen(src))
        return self

    def flat(self) -> FlatForest:
        """The trees this actor currently plays, as a :class:`~qbsp_rl.model.flat.FlatForest` (a view)."""
        key = (int(self.flat_version), self.flat_left.data_ptr())
        if self._flat_cache[0] != key:
            n = int(self.flat_tree_offset[-1])
            arr = {name: getattr(self, f"flat_{name}").detach().cpu().numpy() for name in
                   _NODE_INT + _NODE_FLOAT + ("value", "tree_offset", "tree_action", "bias", "lo", "scale",
                                              "directions")}
            for name in _NODE_INT + _NODE_FLOAT + ("value",):
                arr[name] = arr[name][:n]
            flat = FlatForest(n_features=self.n_features, n_actions=self.n_actions, tree_kind=self.tree_kind, **arr)
            self._flat_cache = (key, flat)
        return self._flat_cache[1]

    def __getstate__(self):
        # worker copies carry the buffers only: the live forest (window, hulls) stays in the main process
        state = self.__dict__.copy()
        state["forest"] = None
        state["_flat_cache"] = (None, None)
        return state

    # ------------------------------------------------------------------ acting
    def forward(self, tensordict):
        obs = tensordict.get(self.observation_key, None)
        if obs is None:
            raise KeyError(f"QBSPActor: {self.observation_key!r} not found in the tensordict.")
        if obs.ndim == 0 or obs.shape[-1] != self.n_features:
            raise ValueError(
                f"QBSPActor expects {self.observation_key!r} of shape (..., {self.n_features}). "
                f"Got {tuple(obs.shape)} instead."
            )
        q = self.flat().predict(_rows(obs))
        values = torch.as_tensor(q, dtype=torch.float32).reshape(*obs.shape[:-1], self.n_actions).to(obs.device)
        if self.action_mask_key is not None:
            mask = tensordict.get(self.action_mask_key, None)
            if mask is None:
                raise KeyError(f"QBSPActor: action mask {self.action_mask_key!r} not found in the tensordict.")
            values = torch.where(mask.to(torch.bool), values, torch.finfo(values.dtype).min)
        idx = values.argmax(-1)  # first maximum: ties go to the lowest index, as forest.act
        if self.one_hot:
            action = torch.nn.functional.one_hot(idx, self.n_actions).to(self._action_dtype)
        else:
            action = idx.to(self._action_dtype)
        chosen = values.gather(-1, idx.unsqueeze(-1))
        for key, val in zip(self.out_keys, (action, values, chosen)):
            tensordict.set(key, val)
        return tensordict
