"""The data of a policy property (:mod:`qbsp_rl.verify.properties`): a region over named features, the actions
it must never take, and the verdict; in a module of their own so that the highway helpers
(:mod:`qbsp_rl.verify._highway`) and the checker both import them without importing each other."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

_OPS = ("<=", ">=", "<", ">", "==")


def _index(name, names, what):
    if isinstance(name, (int, np.integer)) and not isinstance(name, bool):
        if not 0 <= int(name) < len(names):
            raise ValueError(f"{what}: feature index {name} is out of range for {len(names)} features.")
        return int(name)
    if name not in names:
        raise ValueError(f"{what}: unknown feature {name!r}. Expected one of the forest's feature names: "
                         f"{list(names)!r}.")
    return names.index(name)


@dataclass(frozen=True)
class Region:
    """A polytope of states over named features (every part optional; an empty region is the whole domain).

    Parameters
    ----------
    bounds : dict, optional
        ``{feature: (low, high)}``; ``None`` for an open side. Inclusive.
    linear : sequence of (dict, str, float), optional
        ``({feature: coefficient}, op, bound)`` with op one of ``<=``, ``>=``, ``<``, ``>``, ``==``.
    one_of : dict, optional
        ``{feature: values}``: the feature takes one of these values only (e.g. a presence flag ``(0, 1)``).
        Everywhere, features are names (resolved against the forest's ``feature_names``) or column indices.

    Examples
    --------
    >>> r = Region(bounds={"x": (0, 1)}, linear=[({"x": 1.0, "v": -1.0}, "<", 0.0)])
    >>> r.contains([[0.5, 1.0], [0.5, 0.0]], ["x", "v"]).tolist()
    [True, False]
    """

    bounds: dict = field(default_factory=dict)
    linear: tuple = ()
    one_of: dict = field(default_factory=dict)

    def __post_init__(self):
        if not isinstance(self.bounds, dict) or not isinstance(self.one_of, dict):
            raise TypeError(f"Region bounds and one_of must be dicts. Got {type(self.bounds).__name__} and "
                            f"{type(self.one_of).__name__}.")
        for f, lh in self.bounds.items():
            if not (isinstance(lh, (tuple, list)) and len(lh) == 2):
                raise ValueError(f"Region bounds[{f!r}] must be (low, high). Got {lh!r} instead.")
            lo, hi = lh
            if lo is not None and hi is not None and float(lo) > float(hi):
                raise ValueError(f"Region bounds[{f!r}] has low {lo} > high {hi}.")
        lin = tuple(self.linear)
        for row in lin:
            if not (isinstance(row, (tuple, list)) and len(row) == 3 and isinstance(row[0], dict)
                    and row[1] in _OPS):
                raise ValueError(f"Region linear constraints must be ({{feature: coefficient}}, op, bound) with op "
                                 f"in {_OPS}. Got {row!r} instead.")
        object.__setattr__(self, "linear", lin)
        for f, vals in self.one_of.items():
            if len(tuple(vals)) == 0:
                raise ValueError(f"Region one_of[{f!r}] must list at least one value.")

    def resolved(self, names):
        """``(bounds, linear, one_of)`` with features as column indices of ``names``."""
        b = {_index(f, names, "Region"): lh for f, lh in self.bounds.items()}
        lin = [({_index(f, names, "Region"): float(c) for f, c in coef.items()}, op, float(bd))
               for coef, op, bd in self.linear]
        one = {_index(f, names, "Region"): tuple(float(v) for v in vals) for f, vals in self.one_of.items()}
        return b, lin, one

    def contains(self, X, names) -> np.ndarray:
        """Which rows of ``X`` (states, one column per name) lie in the region."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        b, lin, one = self.resolved(list(names))
        ok = np.ones(X.shape[0], dtype=bool)
        for j, (lo, hi) in b.items():
            if lo is not None:
                ok &= X[:, j] >= lo
            if hi is not None:
                ok &= X[:, j] <= hi
        for coef, op, bd in lin:
            e = sum(c * X[:, j] for j, c in coef.items())
            ok &= {"<=": e <= bd, ">=": e >= bd, "<": e < bd, ">": e > bd, "==": e == bd}[op]
        for j, vals in one.items():
            ok &= np.isin(X[:, j], vals)
        return ok


@dataclass(frozen=True)
class ActionProperty:
    """For every state in ``region`` (or in any of several regions), the greedy action is never in ``forbidden``.

    Parameters
    ----------
    name : str
    region : Region or sequence of Region
        Several regions mean their union (the property must hold on each).
    forbidden : sequence of int or str
        Action indices or action names.
    description : str, optional
    """

    name: str
    region: object
    forbidden: tuple
    description: str = ""

    def __post_init__(self):
        regions = (self.region,) if isinstance(self.region, Region) else tuple(self.region)
        if not regions or not all(isinstance(r, Region) for r in regions):
            raise TypeError(f"ActionProperty {self.name!r}: region must be a Region or a non-empty sequence of "
                            f"Regions. Got {self.region!r} instead.")
        object.__setattr__(self, "region", regions)
        forb = (self.forbidden,) if isinstance(self.forbidden, (str, int, np.integer)) else tuple(self.forbidden)
        if not forb:
            raise ValueError(f"ActionProperty {self.name!r}: forbidden must name at least one action.")
        object.__setattr__(self, "forbidden", forb)

    def action_indices(self, action_names, n_actions) -> list:
        out = []
        for a in self.forbidden:
            if isinstance(a, str):
                if action_names is None or a not in action_names:
                    raise ValueError(f"ActionProperty {self.name!r}: unknown action {a!r}. Expected one of "
                                     f"{list(action_names) if action_names else list(range(n_actions))}.")
                out.append(list(action_names).index(a))
            else:
                if not 0 <= int(a) < n_actions:
                    raise ValueError(f"ActionProperty {self.name!r}: action {a} is out of range for {n_actions} "
                                     "actions.")
                out.append(int(a))
        return sorted(set(out))

    def contains(self, X, names) -> np.ndarray:
        """Which states lie in the property's region (the union of its regions)."""
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        ok = np.zeros(X.shape[0], dtype=bool)
        for r in self.region:
            ok |= r.contains(X, names)
        return ok


@dataclass
class PropertyResult:
    """The verdict on one :class:`ActionProperty`.

    Attributes
    ----------
    name : str
    status : str
        ``"proved"``, ``"refuted"`` or ``"unknown"`` (Z3 timed out or gave up; ``reason`` says why).
    holds : bool
        True iff proved.
    counterexample : ndarray (d,) or None
        A state in the region whose float64 greedy action (``forest.act``) is forbidden.
    action : int or None
        ``forest.act(counterexample)``.
    region_index : int or None
        Which region of the property the counterexample lies in.
    margin : float
        0 if Z3's first model replayed in float64, else the relative margin that was needed.
    seconds : float
    reason : str
    """

    name: str
    status: str
    counterexample: np.ndarray | None = None
    action: int | None = None
    region_index: int | None = None
    margin: float = 0.0
    seconds: float = 0.0
    reason: str = ""

    @property
    def holds(self) -> bool:
        return self.status == "proved"

    def describe(self, feature_names=None, action_names=None, *, only=None) -> str:
        """One line (plus the counterexample's named features when refuted; ``only``: those features)."""
        if self.status == "proved":
            return f"{self.name}: proved ({self.seconds:.2f} s)"
        if self.status == "unknown":
            return f"{self.name}: unknown, {self.reason} ({self.seconds:.2f} s)"
        a = self.action if action_names is None else action_names[self.action]
        x = self.counterexample
        names = feature_names or [f"x[{j}]" for j in range(len(x))]
        show = [j for j in range(len(x)) if only is None or names[j] in only]
        state = ", ".join(f"{names[j]}={x[j]:.4g}" for j in show)
        return f"{self.name}: refuted ({self.seconds:.2f} s): the forest plays {a} at {state}"
