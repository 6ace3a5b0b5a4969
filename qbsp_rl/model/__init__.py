"""The model layer: the Q-BSP forest, its numba kernels, its files and its frozen flat view.

Nothing here knows about teachers, environments, explanation or verification: the layer takes arrays of states
and Q-vectors (``QBSPForest.partial_fit``) and answers with Q-values and actions. Its modules:

* :mod:`qbsp_rl.model.forest` -- :class:`QBSPForest`, the facade (parameters, ``partial_fit``, ``predict``,
  ``act``, ``save`` / ``load``);
* :mod:`qbsp_rl.model.flat` -- :class:`FlatForest`, the frozen read-only policy every reader uses;
* :mod:`qbsp_rl.model.process` -- the BSP generative process exposed for study;
* :mod:`qbsp_rl.model.buffer` -- :class:`TransitionBuffer`, the bounded FIFO window the forest learns from;
* private: ``_kernels/`` (numba), ``_smc`` (Ordered SMC), ``_fitting``, ``_ranking``, ``_directions``,
  ``_flatten``, ``_persist`` / ``_json`` / ``_load`` (the two file formats), ``_reading``.
"""
from ._load import load, load_forest
from .buffer import TransitionBuffer
from .flat import FlatForest
from .forest import NotFittedError, QBSPForest

__all__ = ["QBSPForest", "NotFittedError", "FlatForest", "TransitionBuffer", "load", "load_forest"]
