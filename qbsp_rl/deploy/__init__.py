"""Exports that run outside this library: ONNX, C99 and pure Python (``docs/deploy.md``).

Each reads the frozen :class:`~qbsp_rl.model.flat.FlatForest` and writes out the float64 operations prediction
performs, in the order it performs them, so the exported policy acts as ``forest.act`` does, bit for bit.
``export_onnx`` needs the ``deploy`` extra (``onnx``; running the model needs ``onnxruntime``).
"""
from ._c import export_c
from ._onnx import export_onnx
from ._python import export_python

__all__ = ["export_onnx", "export_c", "export_python"]
