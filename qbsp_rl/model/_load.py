"""``qbsp_rl.load``: open any forest file qbsp-rl writes."""
from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .flat import FlatForest
    from .forest import QBSPForest

__all__ = ["load", "load_forest"]


def load(path):
    """Open a forest file: a :meth:`QBSPForest.save` file or a FlatForest JSON file (``export.to_json``).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    QBSPForest or FlatForest
        Whichever the file holds. Both are policies (``act``, ``predict``, ``n_leaves``, ``flat()``), so
        every consumer in qbsp-rl accepts either.

    Raises
    ------
    FileNotFoundError
        ``path`` is not a file.
    ValueError
        The file is neither kind, is corrupted, or was written by a newer format version.

    Examples
    --------
    >>> import numpy as np, qbsp_rl, tempfile, os
    >>> forest = qbsp_rl.QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0)
    >>> X = np.random.default_rng(0).random((30, 2))
    >>> _ = forest.partial_fit(X, np.stack([X[:, 0], -X[:, 0]], 1))
    >>> path = os.path.join(tempfile.mkdtemp(), "f.qbsp")
    >>> forest.save(path)
    >>> bool(np.all(qbsp_rl.load(path).predict(X) == forest.predict(X)))
    True
    """
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"The 'path' parameter of load must be a str or os.PathLike. Got {path!r} instead.")
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Expected a forest file. Got {str(path)!r}, which is not a file.")
    with open(path, "rb") as fh:
        head = fh.read(64).lstrip()
    if head.startswith(b"{"):
        from ._json import from_json

        return from_json(path)
    from .forest import QBSPForest

    return QBSPForest.load(path)


def load_forest(path) -> "QBSPForest | FlatForest":
    """Open a forest file: a :meth:`QBSPForest.save` file, or a JSON file written by :func:`to_json`.

    Returns
    -------
    QBSPForest or FlatForest
        Whichever the file holds; both work with every function in this module.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"Expected a forest file. Got {str(path)!r}, which is not a file.")
    with open(path, "rb") as fh:
        head = fh.read(64).lstrip()
    if head.startswith(b"{"):
        from ._json import from_json

        return from_json(path)
    try:
        from .forest import QBSPForest
    except ImportError as exc:  # pragma: no cover - forest.py is part of the package
        raise ValueError(f"{str(path)!r} is not a FlatForest JSON file and QBSPForest is unavailable: {exc}") from None
    return QBSPForest.load(path)
