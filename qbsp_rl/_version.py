"""The package version, in a module of its own so that no layer below the face imports ``qbsp_rl/__init__``."""
__version__ = "0.1.0"
