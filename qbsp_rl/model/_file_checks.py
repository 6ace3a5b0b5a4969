"""What a forest file may hold, checked at load before anything is built from it (both formats).

A forest file is something people download and share, so opening one must not hang, crash or exhaust the
process, nor give a forest that answers NaN. Every reader of :mod:`._persist` (the ``.qbsp`` zip) and of
:mod:`._json` / :meth:`FlatForest.from_arrays <qbsp_rl.model.flat.FlatForest.from_arrays>` (the flat format)
goes through this module first:

* :func:`~qbsp_rl.model._safe_read.read_npz` reads the zip's arrays, checking each one's declared size against
  what the zip holds before a byte is allocated for it (:mod:`._safe_read` also parses the JSON text and checks
  a JSON array's encoding);
* :func:`check_forest_file` checks a ``.qbsp`` file's metadata (:data:`PARAMS`, :data:`FOREST_META`) and arrays
  (:data:`FOREST_ARRAYS`, :data:`TREE_ARRAYS`), then the structure of every stored tree;
* :func:`check_flat_file` checks a flat forest's metadata and arrays (:data:`FLAT_ARRAYS`) and the structure
  of its trees.

Each array is one row of a table: its name, dtype kind, shape (sizes named by symbols bound by the file: the
first array that uses a symbol fixes it, the others must agree) and a value rule (:data:`RULES`). A violation
raises ``ValueError`` naming the file, the field, what was expected and what was found. Adding an array is
adding a row.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral, Real

import numpy as np

from ._directions import auto_directions
from ._kernels.extend import HULL_MAX
from ._rates import thinned_rates

__all__ = ["check_forest_file", "check_flat_file", "WINDOW_RING_BYTES", "PARAMS", "FOREST_META", "FOREST_ARRAYS",
           "TREE_ARRAYS", "FLAT_ARRAYS", "RULES"]

#: The window's ring (``window * (n_features + n_actions) * 8`` bytes) is allocated at load; a file whose
#: window is not full may ask for at most this much (a full window's ring is what the file itself holds).
WINDOW_RING_BYTES = 256 * 2 ** 20
_MAX_ENTROPY_DIGITS = 100
KINDS = ("q", "advantage", "value", "shared")
_SCALED_MAX = 1e100
_BOUNDED = 1e100


def _fail(where: str, field: str, expected: str, found) -> None:
    raise ValueError(f"{where}: {field} must be {expected}. Got {found} instead.")


def _show(a: np.ndarray, bad: np.ndarray) -> str:
    """The first offending entry of ``a`` (``bad`` a boolean mask of a's shape) and its index."""
    idx = tuple(int(i) for i in np.argwhere(bad)[0])
    return f"{a[idx].item()!r} at index {idx[0] if len(idx) == 1 else idx}"


# ------------------------------------------------------------------------------------------------ value rules
def _within(lo, hi):
    return lambda a, n: (a >= lo) & (a < (n[hi] if isinstance(hi, str) else hi))


#: Value rules: name -> (what it means, test returning a boolean mask of the entries that pass; ``n`` holds the
#: sizes bound so far).
RULES = {
    "finite": ("finite", lambda a, n: np.isfinite(a)),
    # Q-values and leaf means: beyond this the next partial_fit's prior variances overflow (1e299 measured)
    "bounded": (f"finite and within +-{_BOUNDED:g}", lambda a, n: np.abs(a) <= _BOUNDED),
    "positive": ("finite and > 0", lambda a, n: np.isfinite(a) & (a > 0)),
    "nonneg": ("finite and >= 0", lambda a, n: np.isfinite(a) & (a >= 0)),
    "count": ("a finite whole number >= 0", lambda a, n: np.isfinite(a) & (a >= 0) & (a == np.round(a))),
    "time": ("a split time >= 0 (+inf allowed, not NaN)", lambda a, n: a >= 0),
    "node": ("-1 or a node index in [0, C)", lambda a, n: (a == -1) | _within(0, "C")(a, n)),
    "pair": ("-1 or a pair index in [0, P)", lambda a, n: (a == -1) | _within(0, "P")(a, n)),
    "hull_len": (f"a hull length in [0, {HULL_MAX}]", lambda a, n: (a >= 0) & (a <= HULL_MAX)),
    "feature": ("a cut-feature index in [0, c)", _within(0, "c")),
    "child": ("-1 or a node index in [1, N)", lambda a, n: (a == -1) | _within(1, "N")(a, n)),
    "action": ("-1 or an action in [0, m)", lambda a, n: (a == -1) | _within(0, "m")(a, n)),
    "nonneg_int": ("an int >= 0", lambda a, n: a >= 0),
    "any": ("anything", lambda a, n: np.ones(a.shape, bool)),
}


@dataclass(frozen=True)
class ArraySpec:
    """One array of a forest file: ``name`` (a tree's arrays get their ``slot{i}/`` prefix), ``kind``
    ("int": signed or unsigned integers, "float": floating point or integers), ``shape`` (ints, or symbols bound by the
    file), ``rule`` (a key of :data:`RULES`), ``optional`` (absent in some files), ``since`` / ``until`` (the
    format versions that hold it)."""

    name: str
    kind: str
    shape: tuple
    rule: str
    optional: bool = False
    since: int = 1
    until: int = 99


#: The ``.qbsp`` file's own arrays. d: raw features, k: derived ones, c = d + k, P: dimension pairs,
#: n: window rows, m: actions.
FOREST_ARRAYS = (
    ArraySpec("lo", "float", ("c",), "finite"),
    ArraySpec("scale", "float", ("c",), "positive"),
    ArraySpec("pairs", "int", ("P", 2), "feature"),
    ArraySpec("directions", "float", ("k", "d"), "finite", since=4),
    ArraySpec("window_states", "float", ("n", "d"), "finite"),
    ArraySpec("window_q", "float", ("n", "m"), "bounded"),
    ArraySpec("window_seen", "int", (1,), "nonneg_int"),
    ArraySpec("calibration", "float", ("R", "L"), "time", optional=True),
)

#: The arrays of slot i's stored tree and slot state (prefix ``slot{i}/``). C: nodes, mo: the tree's outputs,
#: H: hull slot size; format 1 kept hulls in one pool of V vertices per tree (offsets ``hoff``).
TREE_ARRAYS = (
    ArraySpec("amap", "float", ("mo", "m"), "finite"),
    ArraySpec("sigma2", "float", ("mo",), "positive"),
    ArraySpec("left", "int", ("C",), "node"),
    ArraySpec("right", "int", ("C",), "node"),
    ArraySpec("parent", "int", ("C",), "node"),
    ArraySpec("pair", "int", ("C",), "pair"),
    ArraySpec("cc", "float", ("C",), "any"),  # (internal nodes: checked with the structure)
    ArraySpec("ss", "float", ("C",), "any"),  # (internal nodes: checked with the structure)
    ArraySpec("uu", "float", ("C",), "any"),  # (internal nodes: checked with the structure)
    ArraySpec("tsplit", "float", ("C",), "time"),
    # Ph: the hull slots' pairs, P for a tree with exact rates, 0 for a thinned one (format 5: no hull at all)
    ArraySpec("hx", "float", ("C", "Ph", "H"), "any", since=2),
    ArraySpec("hy", "float", ("C", "Ph", "H"), "any", since=2),
    ArraySpec("hlen", "int", ("C", "Ph"), "hull_len", since=2),
    # a thinned tree's node boxes and its fit-time points' ranges in its permutation of the n window rows
    ArraySpec("blo", "float", ("C", "c"), "finite", optional=True, since=5),
    ArraySpec("bhi", "float", ("C", "c"), "finite", optional=True, since=5),
    ArraySpec("pstart", "int", ("C",), "nonneg_int", optional=True, since=5),
    ArraySpec("pend", "int", ("C",), "nonneg_int", optional=True, since=5),
    ArraySpec("pperm", "int", ("n",), "nonneg_int", optional=True, since=5),
    ArraySpec("hlen", "int", ("C", "P"), "nonneg_int", until=1),
    ArraySpec("hoff", "int", ("C", "P"), "nonneg_int", until=1),
    ArraySpec("poolx", "float", ("V",), "finite", until=1),
    ArraySpec("pooly", "float", ("V",), "finite", until=1),
    ArraySpec("mu", "float", ("C", "mo"), "bounded"),
    ArraySpec("cnt", "float", ("C",), "count"),
    ArraySpec("sse", "float", ("C",), "nonneg"),
    ArraySpec("tst", "int", (1,), "nonneg_int", since=2),
    ArraySpec("tst", "int", (2,), "nonneg_int", until=1),
)

#: The flat format's arrays (:class:`~qbsp_rl.model.flat.FlatForest`). T1 = trees + 1, N: nodes.
FLAT_ARRAYS = (
    ArraySpec("tree_offset", "int", ("T1",), "nonneg_int"),
    ArraySpec("left", "int", ("N",), "child"),
    ArraySpec("f1", "int", ("N",), "any"),
    ArraySpec("f2", "int", ("N",), "any"),
    ArraySpec("w1", "float", ("N",), "finite"),
    ArraySpec("w2", "float", ("N",), "finite"),
    ArraySpec("b", "float", ("N",), "finite"),
    ArraySpec("value", "float", ("N", "m"), "finite"),
    ArraySpec("bias", "float", ("m",), "finite"),
    ArraySpec("n_samples", "float", ("N",), "nonneg"),
    ArraySpec("sse", "float", ("N",), "nonneg"),
    ArraySpec("lo", "float", ("c",), "finite"),
    ArraySpec("scale", "float", ("c",), "positive"),
    ArraySpec("tree_action", "int", ("T",), "action"),
    ArraySpec("directions", "float", ("k", "d"), "finite", optional=True),
)


def _check_arrays(specs, arrays: dict, sizes: dict, version: int, where: str, prefix: str = "") -> dict:
    """Check every array of ``specs`` present in this ``version`` (dtype kind, shape, rule), binding the size
    symbols into ``sizes``; returns the arrays found, by unprefixed name."""
    found = {}
    for spec in specs:
        if not spec.since <= version <= spec.until:
            continue
        key = prefix + spec.name
        if key not in arrays:
            if spec.optional:
                continue
            raise ValueError(f"{where}: missing field {key!r} (an array of shape {spec.shape}).")
        a = np.asarray(arrays[key])
        # (a float field may come as integers, as a FlatForest built by hand from lists does: exact below 2**53)
        want = "iu" if spec.kind == "int" else "fiu"
        if a.dtype.kind not in want:
            _fail(where, f"the array {key!r}", f"of {'an integer' if spec.kind == 'int' else 'a numeric'} dtype",
                  f"dtype {a.dtype}")
        if a.ndim != len(spec.shape):
            _fail(where, f"the array {key!r}", f"{len(spec.shape)}-dimensional {spec.shape}", f"shape {a.shape}")
        for axis, (sym, got) in enumerate(zip(spec.shape, a.shape)):
            if isinstance(sym, str) and sym not in sizes:
                sizes[sym] = int(got)
            want_n = sizes[sym] if isinstance(sym, str) else sym
            if got != want_n:
                _fail(where, f"the array {key!r}", f"of shape {spec.shape} with {sym} = {want_n}",
                      f"shape {a.shape}")
        text, test = RULES[spec.rule]
        if a.size:
            with np.errstate(invalid="ignore", over="ignore"):
                ok = test(a, sizes)
            if not np.all(ok):
                _fail(where, f"every entry of {key!r}", text, _show(a, ~ok))
        found[spec.name] = a
    return found


# ------------------------------------------------------------------------------------------------ metadata
def _is_int(v) -> bool:
    return isinstance(v, Integral) and not isinstance(v, bool)


def _is_real(v) -> bool:
    return isinstance(v, Real) and not isinstance(v, bool)


@dataclass(frozen=True)
class Field:
    """A metadata value: ``kind`` "int", "real", "str", "option", "bounds" or "any"; ints and reals within
    ``[low, high]`` (``low_open`` excludes ``low``; reals must be finite); ``options`` the strings allowed
    (besides a number, for "int"); ``none`` whether null is allowed; ``since`` the first format version
    whose files must hold it (older ones take the constructor's default)."""

    kind: str
    low: float | None = None
    high: float | None = None
    options: tuple = ()
    none: bool = False
    low_open: bool = False
    since: int = 1
    exclude: tuple = ()

    def describe(self) -> str:
        parts = []
        if self.kind in ("int", "real"):
            rng = "" if self.low is None else (f" > {self.low}" if self.low_open else f" >= {self.low}")
            if self.high is not None:
                rng = f" in {'(' if self.low_open else '['}{self.low}, {self.high}]"
            parts.append(("an int" if self.kind == "int" else "a finite number") + rng
                         + "".join(f" other than {x}" for x in self.exclude))
        elif self.kind == "bounds":
            parts.append("a [low, high] pair of numbers or of lists of one number per feature")
        elif self.kind == "str":
            parts.append("a str")
        parts += [repr(o) for o in self.options]
        if self.none:
            parts.append("null")
        return " or ".join(parts)

    def ok(self, v, d: int) -> bool:
        if v is None:
            return self.none
        if self.kind == "any":
            return True
        if isinstance(v, str):
            return v in self.options or self.kind == "str"
        if self.kind == "int":
            return _is_int(v) and v not in self.exclude and (self.low is None or v >= self.low) and (self.high is None or v <= self.high)
        if self.kind == "real":
            return (_is_real(v) and math.isfinite(v) and (self.low is None or (v > self.low if self.low_open
                                                                                else v >= self.low))
                    and (self.high is None or v <= self.high))
        if self.kind == "bounds":
            return (isinstance(v, list) and len(v) == 2
                    and all(_is_real(b) or (isinstance(b, list) and len(b) == d and all(map(_is_real, b)))
                            for b in v))
        return self.kind == "any"


_U31 = 2 ** 31 - 1
#: The constructor parameters a ``.qbsp`` file records, and what each may be. The upper bounds keep the memory
#: of the next ``partial_fit`` within a few hundred MB (each is far above any setting the docs measure); a
#: forest you construct yourself is not limited by them.
PARAMS = {
    "n_actions": Field("int", 1, 2 ** 16),
    "target": Field("option", options=("advantage", "shared", "q")),
    "trees_per_action": Field("int", 1, 2 ** 10),
    "max_leaves": Field("int", 1, 2 ** 12, options=("auto",), none=True),  # calibration: 4 max_leaves P nodes
    "budget": Field("real", 0, None, none=True, low_open=True),
    "proposal": Field("option", options=("posterior", "prior"), since=2),
    "n_candidates": Field("int", 1, 2 ** 10, options=("auto",), since=2),
    "split_rate": Field("option", options=("auto", "exact", "thinned"), since=5),
    "candidate_pairs": Field("option", options=("screened", "prior"), since=5),
    "n_particles": Field("int", 1, 2 ** 8, options=("auto",)),  # R + 1 particles of 3 window-sized arrays
    "n_stages": Field("int", 1, 2 ** 10),
    "ranking_weight": Field("real", 0, 1),
    "ranking_temperature": Field("real", 0, 1e6, low_open=True),
    "ranking_loss": Field("option", options=("rank", "top1", "regret"), since=4),
    "leaf_values": Field("option", options=("posterior", "tilted"), since=4),
    "n_directions": Field("int", 0, 2 ** 16, options=("auto",), since=4),
    "window": Field("int", 1, None),
    "min_leaf_samples": Field("int", 1, _U31),
    "min_child_samples": Field("int", 1, _U31, since=2),
    "n_sweeps": Field("int", 1, 100),
    "feature_bounds": Field("bounds", none=True),
    "seed": Field("int", 0, 2 ** 128, none=True),
    "n_jobs": Field("int", -1, 2 ** 10, exclude=(0,)),
}

#: The ``.qbsp`` file's top-level metadata besides ``format``, ``version`` and ``params``.
FOREST_META = {
    "entropy": Field("str"),
    "n_batches": Field("int", 1, 2 ** 62),
    "n_features": Field("int", 1, 2 ** 20),
    "budget": Field("real", 0, None, low_open=True),
    "n_inserted": Field("int", 0, 2 ** 62, since=99),
    "slots": Field("any"),
    "env_info": Field("any", none=True, since=3),
}


def _check_fields(table: dict, values, version: int, where: str, what: str, d: int = 0) -> dict:
    if not isinstance(values, dict):
        _fail(where, what, "a JSON object", type(values).__name__)
    extra = sorted(set(values) - set(table))
    if extra:
        _fail(where, what, f"made of the known fields {sorted(table)}", f"unknown field(s) {extra}")
    for name, field in table.items():
        if name not in values:
            if version >= field.since:
                _fail(where, f"{what} {name!r}", "present", "no such field")
            continue
        v = values[name]
        if not field.ok(v, d):
            _fail(where, f"{what} {name!r}", field.describe(), f"{v!r} ({type(v).__name__})")
    return values


def _expected_slots(target: str, M: int, m: int):
    """(kind, action) of every slot a forest of these parameters has, in order (``QBSPForest._make_slots``)."""
    if target in ("advantage", "shared"):
        for _ in range(M):
            yield "value", -1
    for _ in range(M):
        if target == "shared":
            yield "shared", -1
        else:
            yield from ((target, a) for a in range(m))


# ------------------------------------------------------------------------------------------------ trees
def _check_stored_tree(t: dict, C: int, P: int, version: int, where: str, prefix: str) -> None:
    """Every node reached exactly once from the root (iteratively), leaves exactly where ``left`` says, parent
    pointers, node counter, unit cut directions, split times increasing down the tree, hull vertices finite."""
    left, right, parent, pair = (np.asarray(t[k], np.int64) for k in ("left", "right", "parent", "pair"))
    if C < 1 or int(t["tst"][0]) != C:
        _fail(where, f"{prefix}tst[0]", f"the node count {C} (>= 1)", int(t["tst"][0]) if t["tst"].size else None)
    leaf = left < 0
    for name, bad, text in (
            ("right", leaf != (right < 0), "-1 exactly where left is -1"),
            ("pair", leaf != (pair < 0), "-1 exactly at the leaves"),
            ("tsplit", leaf != np.isinf(t["tsplit"]), "+inf exactly at the leaves")):
        if np.any(bad):
            _fail(where, f"{prefix}{name}", text, _show(t[name], bad))
    if parent[0] != -1:
        _fail(where, f"{prefix}parent[0]", "-1 (the root has no parent)", int(parent[0]))
    seen = np.zeros(C, bool)
    seen[0] = True
    stack = [0]
    while stack:
        k = stack.pop()
        if leaf[k]:
            continue
        for c in (int(left[k]), int(right[k])):
            if seen[c]:
                _fail(where, f"{prefix}left/right", "a tree (every node reached once from the root)",
                      f"node {c} reached again from node {k}")
            if parent[c] != k:
                _fail(where, f"{prefix}parent[{c}]", f"{k} (its parent)", int(parent[c]))
            if not leaf[c] and t["tsplit"][c] < t["tsplit"][k]:
                _fail(where, f"{prefix}tsplit[{c}]", f">= its parent's split time {t['tsplit'][k]!r}",
                      repr(t["tsplit"][c]))
            seen[c] = True
            stack.append(c)
    if not seen.all():
        _fail(where, f"{prefix}left/right", "a tree whose every node the root reaches",
              f"node {int(np.flatnonzero(~seen)[0])} unreached")
    # a leaf's cut is never read (files of format 1 hold uninitialised memory there)
    cc, ss, uu = t["cc"][~leaf], t["ss"][~leaf], t["uu"][~leaf]
    with np.errstate(invalid="ignore", over="ignore"):
        bad = ~(np.abs(cc * cc + ss * ss - 1.0) <= 1e-9) | ~np.isfinite(uu)
    if np.any(bad):
        _fail(where, f"{prefix}cc, ss, uu", "a unit vector (cos, sin) and a finite offset at every internal node",
              f"({cc[bad][0]!r}, {ss[bad][0]!r}, {uu[bad][0]!r}) at internal node {np.flatnonzero(~leaf)[bad][0]}")
    if version >= 2:
        inside = np.arange(HULL_MAX)[None, None, :] < t["hlen"][:, :, None]
        for name in ("hx", "hy"):
            bad = inside & ~np.isfinite(t[name])
            if np.any(bad):
                _fail(where, f"{prefix}{name}", "finite within each hull's length", _show(t[name], bad))
    else:
        if np.any(t["hoff"] + t["hlen"] > t["poolx"].shape[0]):
            _fail(where, f"{prefix}hoff + hlen", f"within the vertex pool of {t['poolx'].shape[0]}",
                  _show(t["hoff"] + t["hlen"], t["hoff"] + t["hlen"] > t["poolx"].shape[0]))


def _thinned_rates(params: dict, c: int) -> bool:
    """Whether a forest of these parameters keeps thinned trees (``QBSPForest._resolve_thinned``)."""
    return thinned_rates(params.get("split_rate", "exact"), c)


def _check_thinned_tree(t: dict, thinned: bool, C: int, n: int, where: str, prefix: str, scaled) -> None:
    """A thinned tree has all of its boxes and ranges, and its permutation is one of the n window rows with every
    node's range inside it (online expansion reads pperm[pstart:pend] as rows of that window); every box lies
    within the scaled window's range (a wider one would set online expansion's clock of box lines running far
    faster than any tree's); a tree with exact rates has none of them."""
    names = ("blo", "bhi", "pstart", "pend", "pperm")
    have = [k for k in names if k in t]
    if not thinned:
        if have:
            _fail(where, f"{prefix}{have[0]}", "absent (the forest's split rate is exact: its trees keep hulls)",
                  "present")
        return
    missing = [k for k in names if k not in t]
    if missing:
        _fail(where, f"{prefix}{missing[0]}", "present (the forest's split rate is thinned)", "no such field")
    perm = np.asarray(t["pperm"], np.int64)
    if perm.shape[0] != n or np.any(np.bincount(np.clip(perm, 0, n), minlength=n + 1)[:n] != 1):
        _fail(where, f"{prefix}pperm", f"a permutation of the {n} window rows", "a repeated or missing row")
    ps, pe = np.asarray(t["pstart"], np.int64), np.asarray(t["pend"], np.int64)
    bad = (ps > pe) | (pe > n)
    if np.any(bad):
        _fail(where, f"{prefix}pstart, pend", f"ranges 0 <= pstart <= pend <= {n}", _show(pe, bad))
    bad = ~(t["blo"] <= t["bhi"]) & (pe > ps)[:, None]
    if np.any(bad):
        _fail(where, f"{prefix}blo, bhi", "a box (blo <= bhi) at every node that holds points", _show(t["blo"], bad))
    lo, hi = scaled.min(axis=0), scaled.max(axis=0)
    slack = 1e-9 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    for name, bad in (("blo", t["blo"] < lo - slack), ("bhi", t["bhi"] > hi + slack)):
        if np.any(bad):
            _fail(where, f"{prefix}{name}", "within the range of the scaled window the tree was fitted on",
                  _show(t[name], bad))


def check_forest_file(meta, arrays: dict, where: str, newest: int) -> None:
    """Check a ``.qbsp`` file's metadata and arrays, as :func:`~qbsp_rl.model._safe_read.read_npz` read them,
    for format versions 1..``newest``; a violation is a ``ValueError`` naming ``where`` and the field.

    Examples
    --------
    >>> import io, json, numpy as np
    >>> from qbsp_rl import QBSPForest
    >>> from qbsp_rl.model._safe_read import read_npz
    >>> X = np.random.default_rng(0).random((40, 2))
    >>> forest = QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0, n_jobs=1)
    >>> forest = forest.partial_fit(X, np.stack([X[:, 0], -X[:, 0]], 1))
    >>> forest.save(path := __import__("tempfile").mkdtemp() + "/f.qbsp")
    >>> arrays = read_npz(open(path, "rb").read(), path)
    >>> meta = json.loads(str(arrays.pop("__meta__")))
    >>> check_forest_file(meta, arrays, "f.qbsp", 5)
    >>> meta["params"]["window"] = 10 ** 12
    >>> check_forest_file(meta, arrays, "f.qbsp", 5)
    Traceback (most recent call last):
    ...
    ValueError: f.qbsp: the parameter 'window' must be at most 8388608 rows when the window is not full (its ring would need 32000000000000 bytes). Got 1000000000000 instead.
    """
    if not isinstance(meta, dict):
        _fail(where, "the metadata", "a JSON object", type(meta).__name__)
    version = meta.get("version")
    if not _is_int(version) or not 1 <= version <= newest:
        _fail(where, "the format version", f"an int in [1, {newest}]", repr(version))
    _check_fields({**FOREST_META, **{k: Field("any") for k in ("format", "version", "params")}}, meta, version,
                  where, "the metadata field")
    d = meta["n_features"]
    params = _check_fields(PARAMS, meta["params"], version, where, "the parameter", d)
    e = meta["entropy"]
    if not (0 < len(e) <= _MAX_ENTROPY_DIGITS and e.isascii() and e.isdigit()):
        _fail(where, "the metadata field 'entropy'", f"a decimal int of 1 to {_MAX_ENTROPY_DIGITS} digits",
              repr(e[:40]))
    m = params["n_actions"]
    if params.get("max_leaves", 1) is None and params.get("budget") is None:
        _fail(where, "the parameter 'max_leaves'", "an int or 'auto' when 'budget' is null", None)
    sizes = {"d": d, "m": m, "H": HULL_MAX}
    if version < 4:
        sizes["k"] = 0
    expected = {s.name for s in FOREST_ARRAYS if s.since <= version <= s.until}
    top = _check_arrays(FOREST_ARRAYS, arrays, sizes, version, where)
    c, k, n = sizes["c"], sizes["k"], sizes["n"]
    nd = params.get("n_directions", 0)
    # the first batch fits at most that many, and no more than the rank of its (d, m) linear fit
    most = min(auto_directions(d, m) if nd == "auto" else nd, d, m)
    if k > most:
        _fail(where, "the array 'directions'", f"at most {most} rows (n_directions={nd!r})", f"{k} rows")
    if c != d + k:
        _fail(where, "the arrays 'lo' and 'scale'", f"one entry per raw ({d}) and derived ({k}) feature", c)
    # (the pair count first: the pairs grow as c squared, and only the file's own may be allocated)
    n_pairs = c * (c - 1) // 2 if c >= 2 else 1
    want = None if sizes["P"] != n_pairs else (
        np.array([(i, j) for i in range(c) for j in range(i + 1, c)], np.int64).reshape(-1, 2)
        if c >= 2 else np.zeros((1, 2), np.int64))
    if want is None or np.any(top["pairs"] != want):
        _fail(where, "the array 'pairs'", f"the {n_pairs} pairs (i, j), i < j, of the {c} cut features",
              f"{top['pairs'].shape[0]} other pairs")
    window, seen = params["window"], int(top["window_seen"][0])
    if n < 1 or n != min(window, seen):
        _fail(where, "the window", f"min(window, rows seen) = min({window}, {seen}) rows", n)
    if window > n and window * (d + m) * 8 > WINDOW_RING_BYTES:
        _fail(where, "the parameter 'window'", f"at most {WINDOW_RING_BYTES // ((d + m) * 8)} rows when the "
              f"window is not full (its ring would need {window * (d + m) * 8} bytes)", window)
    X = top["window_states"].astype(np.float64)
    feats = np.hstack([X, X @ top["directions"].astype(np.float64).T]) if version >= 4 and k else X
    with np.errstate(over="ignore", invalid="ignore"):
        signed = (feats - top["lo"]) / top["scale"]
        scaled = np.abs(signed)
    # the scaling maps the first batch's 1 %-99 % quantiles to [0, 1]; far beyond, the next partial_fit's
    # least-squares fits overflow (a direction or a scale off by a bit flip)
    if not np.all(scaled <= _SCALED_MAX):
        _fail(where, "the window scaled by 'lo' and 'scale' (and the directions)", f"within +-{_SCALED_MAX:g}",
              f"{float(np.nanmax(np.where(np.isnan(scaled), np.inf, scaled))):g}")
    slots, target = meta["slots"], params["target"]
    M = params["trees_per_action"]
    n_slots = M * ({"q": m, "advantage": m + 1, "shared": 2}[target])  # (counted before any list is built)
    if not isinstance(slots, list) or len(slots) != n_slots:
        _fail(where, "the metadata field 'slots'", f"a list of {n_slots} slots (target {target!r}, {M} tree(s) "
              f"per role, {m} actions)", f"{type(slots).__name__} of {len(slots) if isinstance(slots, list) else '?'}")
    for i, (s, (kind, action)) in enumerate(zip(slots, _expected_slots(target, M, m))):
        if not (isinstance(s, dict) and set(s) == {"kind", "action", "weight"} and s["kind"] == kind
                and _is_int(s["action"]) and s["action"] == action and _is_real(s["weight"])
                and s["weight"] == 1.0 / M):
            _fail(where, f"slot {i}", f"{{'kind': {kind!r}, 'action': {action}, 'weight': {1.0 / M!r}}}", repr(s))
        thinned = version >= 5 and _thinned_rates(params, c)
        tsizes = {"m": m, "P": sizes["P"], "H": HULL_MAX, "Ph": 0 if thinned else sizes["P"], "c": c, "n": n}
        t = _check_arrays(TREE_ARRAYS, arrays, tsizes, version, where, f"slot{i}/")
        expected |= {f"slot{i}/{spec.name}" for spec in TREE_ARRAYS if spec.since <= version <= spec.until}
        _check_thinned_tree(t, thinned, tsizes["C"], n, where, f"slot{i}/", signed)
        mo = m if kind == "shared" else 1
        amap = None if t["amap"].shape != (mo, m) else (
            np.eye(m) if kind == "shared" else np.ones((1, m)) if kind == "value" else np.eye(m)[[action]])
        if amap is None or np.any(t["amap"] != amap):
            _fail(where, f"the array 'slot{i}/amap'", f"the action map of a {kind} tree"
                  f"{' for action ' + str(action) if action >= 0 else ''} (shape {(mo, m)})",
                  repr(t["amap"].tolist())[:80])
        _check_stored_tree(t, tsizes["C"], sizes["P"], version, where, f"slot{i}/")
    extra = sorted(set(arrays) - expected - {"calibration"})
    if extra:
        _fail(where, "the file's arrays", "the ones this format version holds", f"unexpected {extra[:5]}")
    if meta.get("env_info") is not None:
        from ..env_info import EnvInfo

        try:
            EnvInfo.from_dict(meta["env_info"]).check(n_features=d, n_actions=m)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"{where}: the metadata field 'env_info' is not valid: {exc}") from None


# ------------------------------------------------------------------------------------------------ flat format
def check_flat_file(meta, arrays: dict, where: str = "FlatForest file") -> None:
    """Check a flat forest's metadata and arrays (:meth:`FlatForest.to_arrays
    <qbsp_rl.model.flat.FlatForest.to_arrays>` form): every field of :data:`FLAT_ARRAYS`, every tree reached
    exactly once from its root with children side by side inside it, cut features in range, tree kinds and
    actions consistent, Q-estimates that cannot overflow.

    Examples
    --------
    >>> import numpy as np
    >>> meta = {"n_features": 1, "n_actions": 2, "tree_kind": ["shared"]}
    >>> arrays = dict(tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0], f2=[0, 0, 0], w1=[1.0, 0, 0],
    ...               w2=[0.0, 0, 0], b=[0.5, 0, 0], value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0],
    ...               n_samples=[4, 2, 2], sse=[1.0, 0, 0], lo=[0.0], scale=[1.0], tree_action=[-1])
    >>> check_flat_file(meta, {k: np.asarray(v) for k, v in arrays.items()})
    >>> arrays["left"] = [1, 1, -1]
    >>> check_flat_file(meta, {k: np.asarray(v) for k, v in arrays.items()})
    Traceback (most recent call last):
    ...
    ValueError: FlatForest file: the array 'left' must be trees (every node reached once from its root). Got node 1 reached again from node 1 instead.
    """
    if not isinstance(meta, dict):
        _fail(where, "the metadata", "a JSON object", type(meta).__name__)
    for name in ("n_features", "n_actions"):
        v = meta.get(name)
        if not (_is_int(v) and 1 <= v <= 2 ** 20):
            _fail(where, f"the metadata field {name!r}", "an int in [1, 1048576]", repr(v))
    if not isinstance(arrays, dict):
        _fail(where, "the arrays", "a JSON object", type(arrays).__name__)
    extra = sorted(set(arrays) - {s.name for s in FLAT_ARRAYS})
    if extra:
        _fail(where, "the arrays", f"some of {[s.name for s in FLAT_ARRAYS]}", f"unexpected {extra[:5]}")
    d, m = meta["n_features"], meta["n_actions"]
    sizes = {"d": d, "m": m}
    if "directions" not in arrays:
        sizes["k"] = 0
    a = _check_arrays(FLAT_ARRAYS, arrays, sizes, 1, where)
    c, T1, N = sizes["c"], sizes["T1"], sizes["N"]
    if c != d + sizes["k"]:
        _fail(where, "the arrays 'lo' and 'scale'", f"one entry per raw ({d}) and derived ({sizes['k']}) feature", c)
    off = np.asarray(a["tree_offset"], np.int64)
    if T1 < 2 or off[0] != 0 or off[-1] != N or np.any(np.diff(off) < 1):
        _fail(where, "the array 'tree_offset'", f"strictly increasing from 0 to the node count {N}", off.tolist()[:8])
    # a FlatForest built by hand may leave tree_kind and tree_action empty; otherwise one of each per tree
    kinds, T = meta.get("tree_kind"), sizes["T"]
    if T not in (0, T1 - 1) or not (isinstance(kinds, (list, tuple)) and len(kinds) == T
                                    and all(isinstance(s, str) and s in KINDS for s in kinds)):
        _fail(where, "the metadata field 'tree_kind' and the array 'tree_action'",
              f"one entry per tree ({T1 - 1}; kinds of {list(KINDS)}), or both empty",
              f"{repr(kinds)[:80]} and {T} action(s)")
    for t, kind in enumerate(kinds):
        act = int(a["tree_action"][t])
        if act >= 0 and kind in ("value", "shared"):
            _fail(where, f"tree_action[{t}]", f"-1 for a {kind!r} tree", act)
    left = np.asarray(a["left"], np.int64)
    internal = left >= 0
    for name in ("f1", "f2"):
        f = np.asarray(a[name], np.int64)
        bad = internal & ~((f >= 0) & (f < c))
        if np.any(bad):
            _fail(where, f"every internal node's {name}", f"a cut-feature index in [0, {c})", _show(a[name], bad))
    seen = np.zeros(N, bool)
    for t in range(T1 - 1):
        lo, hi = int(off[t]), int(off[t + 1])
        stack = [lo]
        seen[lo] = True
        while stack:
            k = stack.pop()
            if internal[k]:
                ch = int(left[k])
                if not (lo < ch and ch + 1 < hi):
                    _fail(where, f"left[{k}]", f"children {ch}, {ch + 1} inside tree {t} (rows {lo + 1}..{hi - 1})", ch)
                for c_ in (ch, ch + 1):
                    if seen[c_]:
                        _fail(where, "the array 'left'", "trees (every node reached once from its root)",
                              f"node {c_} reached again from node {k}")
                    seen[c_] = True
                    stack.append(c_)
        if not seen[lo:hi].all():
            _fail(where, "the array 'left'", f"tree {t} with every row reached from its root",
                  f"row {lo + int(np.flatnonzero(~seen[lo:hi])[0])} unreached")
    # Q-estimates are bias + one value per tree: bounded by these sums, so they cannot overflow
    value = np.abs(np.asarray(a["value"], np.float64))
    with np.errstate(over="ignore"):
        bound = float(np.max(np.abs(a["bias"]), initial=0.0)) + sum(
            float(value[int(off[t]):int(off[t + 1])].max(initial=0.0)) for t in range(T1 - 1))
    if not bound < 1e300:
        _fail(where, "the sum over trees of the largest |value| plus the largest |bias|", "below 1e300", bound)
