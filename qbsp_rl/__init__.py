"""qbsp-rl: online distillation of deep Q-networks into Q-BSP tree policies.

The public API is re-exported here; optional integrations (SB3, TorchRL, Z3) are imported lazily by
their own modules, so ``import qbsp_rl`` needs only NumPy and numba.
"""
from .flat import FlatForest

__version__ = "0.1.0"
__all__ = ["FlatForest", "__version__"]
