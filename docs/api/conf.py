"""Sphinx configuration of the qbsp-rl API reference (built from the docstrings).

Build: ``python -m sphinx -W --keep-going -b html docs/api docs/_build/html`` (needs ``pip install -e ".[docs]"``).
"""
import qbsp_rl

project = "qbsp-rl"
author = "qbsp-rl contributors"
release = version = qbsp_rl.__version__

extensions = ["sphinx.ext.autodoc", "numpydoc"]
autodoc_default_options = {"members": True, "undoc-members": False, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpydoc sections carry the types
# the wrapped frameworks' own base classes are not re-documented here
autodoc_inherit_docstrings = False
numpydoc_show_class_members = False
numpydoc_attributes_as_param_list = True
# A docstring that documents a parameter the signature does not have (it drifted) is an error (with -W).
numpydoc_validation_checks = {"PR02"}
numpydoc_validation_exclude = {r"\.__init__$", r"\._[a-z]"}

html_theme = "alabaster"
html_static_path = []
exclude_patterns = ["_build"]
nitpicky = False
