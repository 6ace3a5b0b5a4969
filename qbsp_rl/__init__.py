"""qbsp-rl: online distillation of deep Q-networks into Q-BSP tree policies.

The public API is re-exported here; optional integrations (SB3, TorchRL, Z3) are imported lazily by
their own modules, so ``import qbsp_rl`` needs only NumPy, numba and tqdm.

>>> import qbsp_rl
>>> callable(qbsp_rl.distill), callable(qbsp_rl.evaluate), callable(qbsp_rl.fidelity), callable(qbsp_rl.load)
(True, True, True, True)
"""
import sys as _sys
import types as _types
import warnings as _warnings
from importlib.machinery import ModuleSpec as _ModuleSpec

from ._load import load
from .env_info import EnvInfo
from .buffer import TransitionBuffer
from .flat import FlatForest
from .forest import NotFittedError, QBSPForest
from .metrics import fidelity
from .online import OnlineStep, distill
from .rollout import collect_states, evaluate

__version__ = "0.1.0"
__all__ = ["QBSPForest", "EnvInfo", "FlatForest", "TransitionBuffer", "NotFittedError", "OnlineStep", "distill", "evaluate",
           "fidelity", "collect_states", "load", "__version__"]


class _MovedModule(_types.ModuleType):
    """The module ``qbsp_rl.distill`` of 0.1, kept importable for one release: names resolve with a warning."""

    def __init__(self, name: str, moved: dict):
        super().__init__(name, f"Deprecated alias; see {sorted(set(moved.values()))}.")
        self.__spec__ = _ModuleSpec(name, None)
        self._moved = moved

    def __getattr__(self, attr):
        moved = self.__dict__["_moved"]
        if attr not in moved:
            raise AttributeError(f"module {self.__name__!r} has no attribute {attr!r}")
        _warnings.warn(f"{self.__name__}.{attr} moved to {moved[attr]}.{attr}; the old path will be removed in the "
                       "next release.", DeprecationWarning, stacklevel=2)
        return getattr(_sys.modules[moved[attr]], attr)

    def __dir__(self):
        return sorted(self.__dict__["_moved"])


# ``qbsp_rl.distill`` is the function; the old module path resolves through this alias instead of a file, so
# ``from qbsp_rl.distill import distill`` keeps working (with a DeprecationWarning) without shadowing it.
_sys.modules[__name__ + ".distill"] = _MovedModule(__name__ + ".distill", {
    "distill": __name__ + ".online", "hparams_text": __name__ + ".online",
    "collect_states": __name__ + ".rollout",
})
