"""qbsp-rl: online distillation of deep Q-networks into Q-BSP tree policies.

The public API is re-exported here; optional integrations (SB3, TorchRL, Z3) are imported lazily by
their own modules, so ``import qbsp_rl`` needs only NumPy, numba and tqdm. The code is laid out by layer
(``docs/layout.md``): :mod:`qbsp_rl.model` (the forest), :mod:`qbsp_rl.online` (teachers, environments, the
loop), :mod:`qbsp_rl.explain` (rules, plots, importances), :mod:`qbsp_rl.verify`, the integrations
(``callbacks``, ``wrappers``, ``zoo``) and this face.

>>> import qbsp_rl
>>> callable(qbsp_rl.distill), callable(qbsp_rl.evaluate), callable(qbsp_rl.fidelity), callable(qbsp_rl.load)
(True, True, True, True)
"""
import importlib as _importlib
import sys as _sys
import types as _types
import warnings as _warnings
from importlib.machinery import ModuleSpec as _ModuleSpec

from ._version import __version__
from .env_info import EnvInfo
from .model import FlatForest, NotFittedError, QBSPForest, TransitionBuffer, load
from .online import OnlineStep, distill
from .online.metrics import fidelity
from .online.rollout import collect_states, evaluate

__all__ = ["QBSPForest", "EnvInfo", "FlatForest", "TransitionBuffer", "NotFittedError", "OnlineStep", "distill", "evaluate",
           "fidelity", "collect_states", "load", "__version__"]


class _MovedModule(_types.ModuleType):
    """A module path of 0.1 kept importable for one release: its names resolve, with a DeprecationWarning, from
    the modules they moved to (imported on first use, so an alias costs nothing until it is read)."""

    def __init__(self, name: str, moved: dict):
        super().__init__(name, f"Deprecated alias; see {sorted(set(moved.values()))}.")
        self.__spec__ = _ModuleSpec(name, None)
        self._moved = moved

    def __getattr__(self, attr):
        moved = self.__dict__["_moved"]
        target = moved.get(attr, moved.get("*"))
        if target is None or attr.startswith("__"):
            raise AttributeError(f"module {self.__name__!r} has no attribute {attr!r}")
        module = _importlib.import_module(target)
        if not hasattr(module, attr):
            raise AttributeError(f"module {self.__name__!r} has no attribute {attr!r}")
        _warnings.warn(f"{self.__name__}.{attr} moved to {target}.{attr}; the old path will be removed in the "
                       "next release.", DeprecationWarning, stacklevel=2)
        return getattr(module, attr)

    def __dir__(self):
        moved = self.__dict__["_moved"]
        if "*" in moved:
            return sorted(getattr(_importlib.import_module(moved["*"]), "__all__", ()))
        return sorted(moved)


# ``qbsp_rl.distill`` is the function; the old module path resolves through this alias instead of a file, so
# ``from qbsp_rl.distill import distill`` keeps working (with a DeprecationWarning) without shadowing it.
_sys.modules[__name__ + ".distill"] = _MovedModule(__name__ + ".distill", {
    "distill": __name__ + ".online", "hparams_text": __name__ + ".online",
    "collect_states": __name__ + ".online.rollout",
})

#: The public module paths of 0.1 that moved into the layer packages (old -> new). Each old path stays importable
#: for one release: ``from qbsp_rl.model.forest import QBSPForest`` works and warns.
_MOVED_MODULES = {
    "forest": "model.forest", "flat": "model.flat", "process": "model.process", "buffer": "model.buffer",
    "teachers": "online.teachers", "rollout": "online.rollout", "metrics": "online.metrics",
    "preflight": "online.preflight", "export": "explain.export", "importance": "explain.importance",
}
for _old, _new in _MOVED_MODULES.items():
    _sys.modules[f"{__name__}.{_old}"] = _MovedModule(f"{__name__}.{_old}", {"*": f"{__name__}.{_new}"})
del _old, _new
# 0.1's qbsp_rl.metrics still answered for the env-running names that had moved to rollout before it
_sys.modules[__name__ + ".metrics"]._moved.update(
    {name: __name__ + ".online.rollout" for name in ("evaluate", "as_actor", "make_env", "raw_vec_view")})


def __getattr__(name):
    # ``import qbsp_rl; qbsp_rl.model.forest.QBSPForest`` worked in 0.1 (every module was imported by the package)
    if name in _MOVED_MODULES:
        return _sys.modules[f"{__name__}.{name}"]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
