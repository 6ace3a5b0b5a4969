"""Drop-in policies and transforms around a forest.

Names are resolved lazily so that importing one integration never imports the other's framework:
``QBSPPolicy`` and ``RecordTeacher`` live in :mod:`qbsp_rl.wrappers.sb3` (SB3 / gymnasium),
``QBSPRecorder`` and ``QBSPActor`` in :mod:`qbsp_rl.wrappers.torchrl` (TorchRL), which also re-exports
``TorchRLTeacher`` from :mod:`qbsp_rl.online.teachers`.
"""
import importlib

_LAZY = {
    "QBSPPolicy": "sb3",
    "RecordTeacher": "sb3",
    "QBSPRecorder": "torchrl",
    "QBSPActor": "torchrl",
    "TorchRLTeacher": "torchrl",
}
__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
