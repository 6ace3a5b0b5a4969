"""Memory of a distiller: the size of its own state, tracemalloc peaks, process peak RSS.

Three measures, because each misses something:

``state_bytes(obj)``
    The deep size of the learner's retained state: every NumPy buffer counted once (by its base) plus
    ``sys.getsizeof`` of every Python object reachable from it, not following into modules, classes or
    functions. Cython extension objects that pickle their state (scikit-learn's ``Tree``) are measured
    through ``__getstate__``. This is what the model holds between batches (for offline learners: the
    training set they must keep plus the fitted trees).
tracemalloc
    Bytes allocated through Python's allocators (NumPy buffers and numba's runtime included: numba
    allocates through ``PyMem_RawMalloc``, which tracemalloc traces). ``traced_peak`` is the peak during
    training, temporaries included. tracemalloc slows pure-Python learners (river) several-fold, so it is
    only switched on in the memory runs, never in the timing runs.
``ru_maxrss``
    Peak resident set size of the process (``resource.getrusage``), in a fresh process per run; the
    baseline after imports and data loading is subtracted to give the run's own growth.

``python -m benchmarks.memory`` runs the memory-against-stream-length measurement for one system on a
cached teacher stream (used by :mod:`benchmarks.paper`).
"""
from __future__ import annotations

import argparse
import collections
import json
import resource
import sys
import time
import types

import numpy as np

__all__ = ["state_bytes", "peak_rss_bytes", "stream_memory"]

_SKIP = (type, types.ModuleType, types.FunctionType, types.BuiltinFunctionType, types.MethodType,
         types.CodeType, types.FrameType)


def peak_rss_bytes() -> int:
    """Peak resident set size of this process so far (Linux reports KiB)."""
    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return int(r) * (1 if sys.platform == "darwin" else 1024)


def state_bytes(obj) -> int:
    """Deep size in bytes of everything reachable from ``obj`` (NumPy buffers counted once).

    Examples
    --------
    >>> a = np.zeros(1000)
    >>> state_bytes([a, a]) - state_bytes([a]) < 100      # the shared buffer is counted once
    True
    >>> state_bytes({"x": np.zeros(10_000)}) > 80_000
    True
    """
    seen: set[int] = set()
    buffers: set[int] = set()
    total = 0
    stack = [obj]
    while stack:
        o = stack.pop()
        if id(o) in seen or isinstance(o, _SKIP) or o is None:
            continue
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            base = o
            while isinstance(base.base, np.ndarray):
                base = base.base
            total += sys.getsizeof(o) - (o.nbytes if o.flags.owndata else 0)
            if id(base) not in buffers:
                buffers.add(id(base))
                total += base.nbytes
                if base.base is not None:  # a view of a non-NumPy buffer (bytes, mmap): count that too
                    stack.append(base.base)
            if o.dtype == object:
                stack.extend(o.ravel().tolist())
            continue
        total += sys.getsizeof(o)
        if isinstance(o, dict):
            stack.extend(o.keys())
            stack.extend(o.values())
        elif isinstance(o, (list, tuple, set, frozenset, collections.deque)):
            stack.extend(o)
        elif isinstance(o, (str, bytes, bytearray, int, float, complex, bool)):
            pass
        else:
            d = getattr(o, "__dict__", None)
            if d is not None:
                stack.append(d)
            for cls in type(o).__mro__:
                for name in getattr(cls, "__slots__", ()):
                    if hasattr(o, name):
                        stack.append(getattr(o, name))
            if d is None and not hasattr(type(o), "__slots__"):
                getstate = getattr(o, "__getstate__", None)
                if callable(getstate):
                    try:
                        stack.append(getstate())
                    except TypeError:
                        pass
    return int(total)


# -------------------------------------------------------------------------- memory vs stream length
def _make(system: str, n_actions: int, n_features: int, seed: int):
    from benchmarks import peers

    if system == "qbsp-tree":
        return peers.QBSPDistiller(n_actions, seed)
    if system == "hoeffding":
        return peers.RiverPerAction("hoeffding", n_actions, n_features, seed)
    if system == "amf":
        return peers.RiverPerAction("amf", n_actions, n_features, seed)
    raise ValueError(f"unknown online system {system!r}")


def stream_memory(system: str, X, Q, *, batch: int, checkpoints, max_leaf_nodes: int = 32, seed: int = 0,
                  trace: bool = True) -> list[dict]:
    """State size (and tracemalloc / RSS) of ``system`` after each stream length in ``checkpoints``.

    Online systems (``qbsp-tree``, ``hoeffding``, ``amf``) learn the stream once, in batches of
    ``batch``, and are measured as they pass each checkpoint. Offline systems (``cart``: per-action
    regressors; ``qgap-cart``: the Q-gap classifier VIPER refits on its aggregated data) are fitted
    afresh on the first ``L`` transitions for each checkpoint ``L``: they must hold all of them.
    """
    import tracemalloc

    from benchmarks import peers

    checkpoints = sorted(int(c) for c in checkpoints)
    n_actions, n_features = Q.shape[1], X.shape[1]
    rows = []
    if trace:
        tracemalloc.start()
    try:
        if system in ("cart", "qgap-cart"):
            for L in checkpoints:
                if trace:
                    tracemalloc.reset_peak()
                base = tracemalloc.get_traced_memory()[0] if trace else 0
                Xl, Ql = np.array(X[:L]), np.array(Q[:L])  # a copy: the learner's own dataset
                if system == "cart":
                    model = peers.CARTPerAction(n_actions, max_leaf_nodes, seed).fit(Xl, Ql)
                    held = model.state()
                else:
                    model = peers.QGapClassifier(max_leaf_nodes, seed).fit(Xl, Ql)
                    held = model.state()
                cur, peak = tracemalloc.get_traced_memory() if trace else (0, 0)
                rows.append({"n": L, "state_bytes": state_bytes(held), "traced_bytes": cur - base,
                             "traced_peak_bytes": peak - base, "rss_peak_bytes": peak_rss_bytes()})
                del model, held, Xl, Ql
        else:
            model = _make(system, n_actions, n_features, seed)
            base = tracemalloc.get_traced_memory()[0] if trace else 0
            n, k = 0, 0
            t0 = time.perf_counter()
            while n < checkpoints[-1]:
                step = min(batch, checkpoints[-1] - n)
                model.partial_fit(X[n:n + step], Q[n:n + step])
                n += step
                while k < len(checkpoints) and n >= checkpoints[k]:
                    cur, peak = tracemalloc.get_traced_memory() if trace else (0, 0)
                    rows.append({"n": n, "state_bytes": state_bytes(model.state()), "traced_bytes": cur - base,
                                 "traced_peak_bytes": peak - base, "rss_peak_bytes": peak_rss_bytes(),
                                 "seconds": time.perf_counter() - t0})
                    k += 1
    finally:
        if trace:
            tracemalloc.stop()
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="Memory of one distiller against stream length.")
    p.add_argument("system", choices=["qbsp-tree", "hoeffding", "amf", "cart", "qgap-cart"])
    p.add_argument("data", help="an .npz with arrays X (n, d) and Q (n, m): consecutive teacher transitions")
    p.add_argument("--checkpoints", type=int, nargs="+", default=[5000, 10_000, 20_000, 30_000])
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--max-leaf-nodes", type=int, default=32)
    p.add_argument("--no-trace", action="store_true")
    p.add_argument("--json", help="write the rows here")
    args = p.parse_args(argv)
    with np.load(args.data) as z:
        X, Q = z["X"], z["Q"]
    rows = stream_memory(args.system, X, Q, batch=args.batch, checkpoints=args.checkpoints,
                         max_leaf_nodes=args.max_leaf_nodes, trace=not args.no_trace)
    for r in rows:
        print(json.dumps(r))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
