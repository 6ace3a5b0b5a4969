"""qbsp-rl: online distillation of deep Q-networks into Q-BSP tree policies.

The public API is re-exported here; optional integrations (SB3, TorchRL, Z3) are imported lazily by
their own modules, so ``import qbsp_rl`` needs only NumPy and numba.
"""
from .buffer import TransitionBuffer
from .flat import FlatForest
from .forest import NotFittedError, QBSPForest

__version__ = "0.1.0"
__all__ = ["QBSPForest", "FlatForest", "TransitionBuffer", "NotFittedError", "__version__"]
