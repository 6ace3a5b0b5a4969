"""The explanation layer: reading a forest as rules, JSON, DOT and partition plots, and feature influence.

* :mod:`qbsp_rl.explain.export` -- text rules, Graphviz DOT, partition plots (and the JSON format's
  ``to_json`` / ``from_json``, which live in the model's files);
* :mod:`qbsp_rl.explain.importance` -- the forest's importances against the DQN's Integrated Gradients.

Everything here reads the frozen :class:`~qbsp_rl.model.flat.FlatForest`; matplotlib, torch and captum are
imported only by the functions that need them.
"""
from .export import export_graphviz, export_text, from_json, load_forest, plot_partition, to_json
from .export import export_c, export_onnx, export_python

__all__ = ["export_text", "export_graphviz", "to_json", "from_json", "plot_partition", "load_forest",
           "export_onnx", "export_c", "export_python"]
