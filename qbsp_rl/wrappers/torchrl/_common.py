"""Helpers shared by the TorchRL actor and recorder."""
from __future__ import annotations

import numpy as np
import torch
from torchrl.data import Categorical, Composite, OneHot

def _discrete_action_spec(spec, action_key):
    """(one_hot, n_actions, dtype, leaf spec) for an action spec; ``spec=None`` means categorical indices."""
    if spec is None:
        return False, None, torch.int64, None
    if isinstance(spec, Composite):
        if action_key not in spec.keys(True, True):
            raise KeyError(f"The action spec has no {action_key!r} entry. Found keys {list(spec.keys(True, True))}.")
        spec = spec[action_key]
    # exact types: MultiOneHot subclasses OneHot, MultiCategorical and Binary subclass Categorical
    if type(spec) is OneHot:
        return True, int(spec.space.n), spec.dtype, spec
    if type(spec) is Categorical:
        return False, int(spec.space.n), spec.dtype, spec
    raise TypeError(
        f"Expected a OneHot or Categorical action spec (one discrete action). Got {type(spec).__name__} instead."
    )


def _rows(t: "torch.Tensor") -> np.ndarray:
    """A tensor of shape (..., k) as a float64 array (n, k), detached from autograd and the device."""
    if t.ndim == 0:
        raise ValueError(f"Expected a tensor of shape (..., k). Got a scalar of shape {tuple(t.shape)} instead.")
    return t.detach().reshape(-1, t.shape[-1]).cpu().numpy().astype(np.float64, copy=False)
