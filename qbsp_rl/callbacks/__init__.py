"""Stable-Baselines3 callbacks (imported lazily: ``stable_baselines3`` is an optional dependency)."""
import importlib

_LAZY = {"QBSPDistillCallback": "sb3"}
__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
