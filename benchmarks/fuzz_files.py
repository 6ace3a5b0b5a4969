"""Forest-file fuzzer: seeded mutations of saved forests, each loaded *and used* in a child process that has a
time limit and an address-space cap, so that a hang, a crash or a huge allocation is seen as such.

    python -m benchmarks.fuzz_files [--mutations N] [--seed S] [--workers W] [--show K] [--cost]

Two base forests are fitted on synthetic data: a CartPole-sized one (4 features, 2 actions) and a
LunarLander-sized one with derived features (8 features, 4 actions, ``n_directions=3``); each is saved as a
``.qbsp`` file and as a FlatForest JSON file. A mutation takes one field of one base (an array, a metadata
value, a JSON array's data, shape or dtype, or the raw bytes) and changes it: bit flips, boundary ints (-1, 0,
len, len + 1, 2**31 - 1, ...), NaN / inf / 0 / negative / huge floats, shape and dtype changes, swapped
entries, dropped or extra entries, metadata type swaps and huge numbers, truncation. ``--mutations 0`` (the
default) runs one mutation per field of every base (the pass ``tests/test_file_fuzz.py`` runs); ``N > 0``
draws N mutations at random fields.

Every mutated file is opened with :func:`qbsp_rl.load` and, if it loads, used: ``predict`` and ``act`` on a
batch and on one state, and for a ``QBSPForest`` one more ``partial_fit`` and ``predict``. Outcomes:

``refused``  a ``ValueError`` at load (allowed)
``ok``       loaded and every answer finite, every action in range (allowed)
``bad``      loaded, then an exception or a non-finite answer
``error``    an exception other than ``ValueError`` at load
``hang``     the child passed the time limit on this mutation and was killed
``crash``    the child died on this mutation (a signal or an exit)

The mutations run in batches per child process, so numba's import and cache loading are paid once per child.
The counts per outcome are printed, with the first ``--show`` mutations of each failing outcome; ``--cost``
first times the checks beside a whole load of each base file.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import resource
import selectors
import subprocess
import sys
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

#: Address space a child may map. A child running the suite's pass (397 mutations) peaked at 0.46 GiB of
#: virtual memory (VmPeak, printed by ``main``), one running 2,000 at 0.82 GiB (a file may make the loader
#: allocate a window ring of up to 256 MiB, ``qbsp_rl.model._file_checks.WINDOW_RING_BYTES``); 1.5 GiB is a
#: bit above that, and any allocation of a GiB or more fails.
AS_LIMIT = 3 * 2 ** 29
#: Seconds a mutation may take once the child is warm; the first one of each child gets FIRST_LIMIT (numba's
#: cache loading on first calls), and the child's imports STARTUP_LIMIT.
TIME_LIMIT = 30.0
FIRST_LIMIT = 120.0
STARTUP_LIMIT = 300.0
ALLOWED = ("refused", "ok")
OUTCOMES = ("refused", "ok", "bad", "error", "hang", "crash")


# ------------------------------------------------------------------------------------------------ the bases
def _cartpole(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 4)) * [2.4, 3.0, 0.2, 3.0]
    a = X[:, 2] + 0.3 * X[:, 3]
    return X, np.stack([10 - a, 10 + a], 1) + 0.01 * rng.standard_normal((n, 2))


def _lunar(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 8))
    X[:, 6:] = rng.integers(0, 2, (n, 2))
    W = np.random.default_rng(99).standard_normal((8, 4))
    return X, np.tanh(X @ W) + 0.01 * rng.standard_normal((n, 4))


BASES = {
    "cartpole": (_cartpole, dict(n_directions=0), "CartPole-v1"),
    "lunar": (_lunar, dict(n_directions=3), "LunarLander-v3"),
    # a thinned forest: its trees keep boxes, point ranges and a window permutation instead of hulls
    "thinned": (_lunar, dict(n_directions=3, split_rate="thinned"), "LunarLander-v3"),
}


def make_bases(directory) -> dict:
    """Fit the two base forests (two batches each, small settings) and save each as ``.qbsp`` and ``.json``;
    returns {name: path}. Fitting and predicting here compiles every kernel the children use into numba's cache
    (on a fresh checkout: in the parent, without the children's cap and time limit)."""
    from qbsp_rl import EnvInfo, QBSPForest
    from qbsp_rl.explain import from_json, to_json

    directory = Path(directory)
    out = {}
    for name, (gen, kw, env_id) in BASES.items():
        X, Q = gen(600, 0)
        d, m = X.shape[1], Q.shape[1]
        f = QBSPForest(m, max_leaves=8, n_particles=2, n_stages=2, window=400, seed=1, n_jobs=1, **kw)
        f.partial_fit(X[:300], Q[:300]).partial_fit(X[300:], Q[300:])
        f.env_info = EnvInfo(env_id=env_id, feature_names=[f"x{i}" for i in range(d)],
                             action_names=[f"a{i}" for i in range(m)])
        f.save(directory / f"{name}.qbsp")
        to_json(f, directory / f"{name}.json")
        # every kernel a child calls, compiled here into numba's cache: a child only loads them, under its cap
        for policy in (f, from_json(directory / f"{name}.json")):
            policy.predict(X[:48]), policy.act(X[:48]), policy.act(X[0])
        out[f"{name}.qbsp"] = str(directory / f"{name}.qbsp")
        out[f"{name}.json"] = str(directory / f"{name}.json")
    return out


# ------------------------------------------------------------------------------------------------ mutations
def _read_qbsp(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(str(arrays.pop("__meta__"))), arrays


def fields(path) -> list:
    """Every mutable field of a base file, as JSON-able paths: ["array", key], ["meta", key, ...], ["raw"]."""
    out = [["raw"]]
    if path.endswith(".qbsp"):
        meta, arrays = _read_qbsp(path)
        out += [["array", k] for k in sorted(arrays)]
        out.append(["extra-array"])
    else:
        with open(path) as fh:
            meta = json.load(fh)
        for name in sorted(meta["arrays"]):
            out += [["meta", "arrays", name, part] for part in ("data", "shape", "dtype")]
        meta = {k: v for k, v in meta.items() if k != "arrays"}
        out.append(["meta", "arrays", "__extra__"])

    def walk(obj, prefix):
        out.append(["meta", *prefix])
        if isinstance(obj, dict):
            for k in obj:
                walk(obj[k], prefix + [k])
            out.append(["meta", *prefix, "__extra__"])
        elif isinstance(obj, list) and obj and all(isinstance(v, dict) for v in obj):
            for i, v in enumerate(obj):
                walk(v, prefix + [i])
    for k in meta:
        walk(meta[k], [k])
    return out


_INTS = (-1, 0, 1, "len-1", "len", "len+1", 2 ** 31 - 1, -2 ** 31, 2 ** 62)
_FLOATS = (np.nan, np.inf, -np.inf, 0.0, -0.0, "neg", "big", 1e308, 5e-324, -1.0)
_SWAPS = ("7", 7.5, True, None, [], {}, 7, "garbage", [1, 2])
_HUGE = (10 ** 12, 2 ** 63, -1, 0, 1e308, float("nan"), float("-inf"), -10 ** 12, 2 ** 31 - 1)


def _value_op(a: np.ndarray, rng) -> tuple[np.ndarray, str]:
    a = a.copy()
    flat = a.reshape(-1)
    i = int(rng.integers(flat.size))
    if a.dtype.kind in "iu":
        v = _INTS[rng.integers(len(_INTS))]
        n = a.shape[0]
        v = {"len-1": n - 1, "len": n, "len+1": n + 1}.get(v, v) if isinstance(v, str) else v
        info = np.iinfo(a.dtype)
        flat[i] = min(max(int(v), info.min), info.max)
        return a, f"[{i}] = {int(flat[i])}"
    v = _FLOATS[rng.integers(len(_FLOATS))]
    v = {"neg": -flat[i], "big": flat[i] * 1e300}.get(v, v) if isinstance(v, str) else v
    with np.errstate(over="ignore"):
        flat[i] = v
    return a, f"[{i}] = {flat[i]!r}"


def _array_op(a: np.ndarray, rng):
    """(mutated array or None to drop it, description)."""
    op = ("value", "value", "bitflip", "swap", "shape", "dtype", "drop")[rng.integers(7)]
    if a.size == 0 and op in ("value", "bitflip", "swap"):
        op = "shape"
    if op == "value":
        b, what = _value_op(a, rng)
        return b, f"value {what}"
    if op == "bitflip":
        b = a.copy()
        raw = b.reshape(-1).view(np.uint8)
        i, bit = int(rng.integers(raw.size)), int(rng.integers(8))
        raw[i] ^= np.uint8(1 << bit)
        return b, f"bitflip byte {i} bit {bit}"
    if op == "swap":
        b = a.copy()
        flat = b.reshape(-1)
        i, j = (int(x) for x in rng.integers(flat.size, size=2))
        flat[i], flat[j] = flat[j], flat[i]
        return b, f"swap [{i}] and [{j}]"
    if op == "shape":
        kind = ("drop-row", "add-row", "ravel", "add-axis", "empty", "transpose")[rng.integers(6)]
        if a.ndim == 0:
            return a.reshape(1), "shape 0-d -> (1,)"
        b = {"drop-row": lambda: a[:-1], "add-row": lambda: np.concatenate([a, a[-1:]]), "ravel": a.ravel,
             "add-axis": lambda: a[None], "empty": lambda: a[:0],
             "transpose": lambda: a.T if a.ndim >= 2 else a[:, None]}[kind]()
        return np.ascontiguousarray(b), f"shape {a.shape} -> {b.shape} ({kind})"
    if op == "dtype":
        dt = ("float64", "float32", "int32", "int64", "bool", "uint8", "<U3", "complex128", "object")[
            rng.integers(9)]
        if dt == "object":
            return np.array([1, "a"], dtype=object), "dtype object (pickled)"
        with np.errstate(invalid="ignore", over="ignore"):
            return a.astype(dt), f"dtype {a.dtype} -> {dt}"
    return None, "dropped"


def _meta_op(container, key, rng) -> str:
    """Change ``container[key]`` in place; returns a description."""
    if key == "__extra__":
        if isinstance(container, dict):
            container["unknown_field"] = 1
            return "extra field"
        return "noop"
    op = ("swap", "huge", "drop")[rng.integers(3)]
    if op == "drop":
        if isinstance(container, dict):
            del container[key]
        else:
            container.pop(key)
        return "dropped"
    pool = _SWAPS if op == "swap" else _HUGE
    v = pool[rng.integers(len(pool))]
    container[key] = v
    return f"{op} -> {v!r}"


def _lying_header(raw: bytes, rng) -> tuple[bytes, str]:
    """The zip with one ``.npy`` entry's header declaring a huge shape over the same data."""
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(raw)) as src, zipfile.ZipFile(out, "w") as dst:
        infos = src.infolist()
        victim = infos[int(rng.integers(len(infos)))].filename
        shape = ((10 ** 12,), (2 ** 31, 2 ** 31), (7, 10 ** 9, 32))[rng.integers(3)]
        for info in infos:
            data = src.read(info)
            if info.filename == victim:
                fh = io.BytesIO(data)
                version = np.lib.format.read_magic(fh)
                read = (np.lib.format.read_array_header_1_0 if version == (1, 0)
                        else np.lib.format.read_array_header_2_0)
                _, fortran, dtype = read(fh)
                head = io.BytesIO()
                np.lib.format.write_array_header_2_0(head, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                            "fortran_order": fortran, "shape": shape})
                data = head.getvalue() + data[fh.tell():]
            dst.writestr(info.filename, data)
    return out.getvalue(), f"entry {victim!r} declares shape {shape}"


def _raw_op(raw: bytes, rng, is_json: bool) -> tuple[bytes, str]:
    op = ("truncate", "flip-bytes", "nest")[rng.integers(3)] if is_json else (
        ("truncate", "flip-bytes", "header")[rng.integers(3)])
    if op == "header":
        return _lying_header(raw, rng)
    if op == "truncate":
        n = int(rng.integers(len(raw)))
        return raw[:n], f"truncated to {n} bytes"
    if op == "nest":
        return b'{"a": ' + b"[" * 100000 + b"]" * 100000 + b"}", "100000 nested lists"
    b = bytearray(raw)
    pos = rng.integers(len(b), size=4)
    for p in pos:
        b[int(p)] ^= 1 << int(rng.integers(8))
    return bytes(b), f"flipped bytes at {sorted(int(p) for p in pos)}"


def mutate(path: str, field: list, seed: int) -> tuple[bytes, str]:
    """(bytes of the mutated file, description): one seeded change of ``field`` of the base at ``path``."""
    rng = np.random.default_rng(seed)
    is_json = path.endswith(".json")
    if field[0] == "raw":
        with open(path, "rb") as fh:
            return _raw_op(fh.read(), rng, is_json)
    if is_json:
        with open(path) as fh:
            doc = json.load(fh)
        *parents, key = field[1:]
        container = doc
        for p in parents:
            container = container[p]
        if len(field) == 5 and field[1] == "arrays" and field[4] == "data" and rng.random() < 0.7:
            # a value change of one entry of the array's data (as the JSON format writes it)
            a = np.asarray([float(v) for v in container["data"]] if container["dtype"].startswith("float")
                           else container["data"], dtype=container["dtype"]).reshape(container["shape"])
            b, what = _value_op(a, rng)
            container["data"] = [v if np.isfinite(v) else repr(v) for v in b.ravel().tolist()] \
                if b.dtype.kind == "f" else b.ravel().tolist()
            desc = f"data {what}"
        else:
            desc = _meta_op(container, key, rng)
        return json.dumps(doc).encode(), desc
    meta, arrays = _read_qbsp(path)
    if field[0] == "array":
        b, desc = _array_op(arrays[field[1]], rng)
        if b is None:
            del arrays[field[1]]
        else:
            arrays[field[1]] = b
    elif field[0] == "extra-array":
        name = ("junk", "slot99/left", "calibration")[rng.integers(3)]
        arrays[name] = np.zeros(3)
        desc = f"extra array {name!r}"
    else:
        *parents, key = field[1:]
        container = meta
        for p in parents:
            container = container[p]
        desc = _meta_op(container, key, rng)
    buf = io.BytesIO()
    np.savez(buf, __meta__=np.array(json.dumps(meta)), **arrays)
    return buf.getvalue(), desc


def plan(bases: dict, n: int = 0, seed: int = 0) -> list:
    """The jobs: one per field of every base (``n = 0``) or ``n`` at random fields; each job a JSON-able dict
    with its own seed, so any one can be re-run alone."""
    rng = np.random.default_rng(seed)
    every = [(name, f) for name, path in sorted(bases.items()) for f in fields(path)]
    picks = every if n <= 0 else [every[i] for i in rng.integers(len(every), size=n)]
    return [{"id": i, "base": name, "path": bases[name], "field": f, "seed": int(rng.integers(2 ** 32))}
            for i, (name, f) in enumerate(picks)]


# ------------------------------------------------------------------------------------------------ the child
def _use(obj, rng) -> None:
    """Predict and act on a batch and one state (and for a QBSPForest one more partial_fit); raises
    AssertionError on a non-finite answer or an action out of range."""
    d = obj.n_features_in_
    m = obj.predict(np.zeros((1, d))).shape[1]
    X = rng.uniform(-2, 2, (48, d))
    P = obj.predict(X)
    assert P.shape == (48, m) and np.all(np.isfinite(P)), "predict answered non-finite values"
    A = np.asarray(obj.act(X))
    assert A.shape == (48,) and np.all((A >= 0) & (A < m)), "act answered an action out of range"
    a1 = obj.act(X[0])
    assert 0 <= int(a1) < m and a1 == A[0], "one-state act disagrees with batch act"
    if hasattr(obj, "partial_fit"):
        obj.partial_fit(X, rng.standard_normal((48, m)))
        P2 = obj.predict(X)
        assert np.all(np.isfinite(P2)), "predict after partial_fit answered non-finite values"


def child_main(jobs_path: str) -> None:
    """Read jobs (one JSON per line) from ``jobs_path``; for each write {"id", "outcome", "detail"} on stdout."""
    import qbsp_rl

    tmp = Path(jobs_path).parent  # (the parent's directory: removed by it whatever becomes of this process)
    with open(jobs_path) as fh:
        lines = fh.readlines()
    for line in lines:
        job = json.loads(line)
        print(json.dumps({"id": job["id"], "start": True}), flush=True)
        selftest = job["field"][0] == "selftest"  # what the harness must catch (tests/test_file_fuzz.py)
        data, desc = (b"", f"selftest {job['field'][1]}") if selftest else mutate(job["path"], job["field"],
                                                                                   job["seed"])
        target = tmp / ("m.json" if job["path"].endswith(".json") else "m.qbsp")
        target.write_bytes(data)
        try:
            if selftest:
                _selftest(job["field"][1])
            obj = qbsp_rl.load(target)
        except ValueError as exc:
            outcome, detail = "refused", str(exc)
        except Exception as exc:  # noqa: BLE001 - every other kind is what the fuzzer reports
            outcome, detail = "error", f"{type(exc).__name__}: {exc}"
        else:
            try:
                _use(obj, np.random.default_rng(job["seed"]))
                outcome, detail = "ok", ""
            except Exception as exc:  # noqa: BLE001
                outcome, detail = "bad", f"{type(exc).__name__}: {exc}"
        print(json.dumps({"id": job["id"], "outcome": outcome, "what": desc, "detail": detail[:300]}), flush=True)
    peak = [ln for ln in open("/proc/self/status") if ln.startswith("VmPeak")]
    print(json.dumps({"peak": peak[0].split()[1] if peak else None}), flush=True)


def _selftest(what: str) -> None:
    import signal

    if what == "crash":
        os.kill(os.getpid(), signal.SIGSEGV)
    elif what == "hang":
        time.sleep(3600)
    elif what == "alloc":
        np.ones(2 ** 31)  # 16 GiB: past the address-space cap


def _limit(as_limit):
    def apply():
        resource.setrlimit(resource.RLIMIT_AS, (as_limit, as_limit))
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
        os.setsid()
    return apply


def _spawn(jobs_path, as_limit):
    env = dict(os.environ, OMP_NUM_THREADS="1", NUMBA_NUM_THREADS="1", PYTHONFAULTHANDLER="")
    root = str(Path(__file__).resolve().parent.parent)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    # (the jobs go in a file: through stdin, a long batch would fill both pipes and deadlock)
    return subprocess.Popen([sys.executable, "-m", "benchmarks.fuzz_files", "--child", jobs_path],
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                            env=env, preexec_fn=_limit(as_limit), cwd=root)


def run_batch(jobs: list, as_limit: int = AS_LIMIT, time_limit: float = TIME_LIMIT,
              first_limit: float = FIRST_LIMIT) -> tuple[dict, list]:
    """Run ``jobs`` in child processes (a new one after a hang or a crash); returns ({id: result}, the
    children's VmPeak in kB)."""
    results, peaks = {}, []
    todo = list(jobs)
    while todo:
        tmp = tempfile.TemporaryDirectory(prefix="qbsp-fuzz-")
        jobs_path = os.path.join(tmp.name, "jobs.jsonl")
        with open(jobs_path, "w") as fh:
            fh.writelines(json.dumps(job) + "\n" for job in todo)
        proc = _spawn(jobs_path, as_limit)
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        current, limit, started = None, STARTUP_LIMIT, time.monotonic()
        first = True
        while True:
            left = limit - (time.monotonic() - started)
            line = proc.stdout.readline() if left > 0 and sel.select(timeout=left) else None
            if line is None or not line:
                if line is None:  # the time limit passed
                    os.killpg(proc.pid, 9)
                rc = proc.wait()
                # the job under way (or, if the child never started one, the next) is charged with it
                job = current or next((j for j in todo if j["id"] not in results), None)
                if job is None:  # every job answered: the child ended normally
                    break
                results[job["id"]] = {**job, "outcome": "hang" if line is None else "crash", "what": "",
                                      "detail": f"killed after {limit:.0f} s" if line is None else
                                      f"exit status {rc}"}
                break
            msg = json.loads(line)
            if "peak" in msg:
                peaks.append(int(msg["peak"]) if msg["peak"] else None)
                continue
            job = next(j for j in todo if j["id"] == msg["id"])
            if msg.get("start"):
                current, started, limit, first = job, time.monotonic(), first_limit if first else time_limit, False
            else:
                results[job["id"]] = {**job, **msg}
                current, limit, started = None, STARTUP_LIMIT, time.monotonic()
        sel.close()
        proc.stdout.close()
        proc.wait()
        tmp.cleanup()
        todo = [j for j in todo if j["id"] not in results]
    return results, peaks


def run(jobs: list, workers: int = 1, **kw) -> tuple[dict, list]:
    """:func:`run_batch` over ``workers`` children side by side (jobs dealt round robin)."""
    if workers <= 1:
        return run_batch(jobs, **kw)
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(workers) as pool:
        parts = list(pool.map(lambda i: run_batch(jobs[i::workers], **kw), range(workers)))
    return {k: v for r, _ in parts for k, v in r.items()}, [p for _, ps in parts for p in ps]


def check_cost(bases: dict, repeat: int = 30) -> None:
    """Print what the checks cost beside a whole load of each base ``.qbsp`` (best of ``repeat``, one process)."""
    from qbsp_rl import QBSPForest
    from qbsp_rl.model import _file_checks, _persist, _safe_read

    def best(f):
        times = []
        for _ in range(repeat):
            t = time.perf_counter()
            f()
            times.append(time.perf_counter() - t)
        return min(times)

    for name in sorted(b for b in bases if b.endswith(".qbsp")):
        path = bases[name]
        forest = QBSPForest.load(path)
        arrays = _safe_read.read_npz(Path(path).read_bytes(), path)
        meta = json.loads(str(arrays.pop("__meta__")))
        t_load = best(lambda: QBSPForest.load(path))
        t_file = best(lambda: _file_checks.check_forest_file(meta, arrays, path, _persist.FORMAT_VERSION))
        t_flat = best(lambda: _file_checks.check_flat_file(*forest.flat_.to_arrays()))
        print(f"  {name}: load {t_load * 1e3:.1f} ms, of which the file's checks {t_file * 1e3:.1f} ms "
              f"({t_file / t_load:.2f}) and the frozen view's {t_flat * 1e3:.1f} ms ({t_flat / t_load:.2f})")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--mutations", type=int, default=0, help="0: one per field of every base")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--show", type=int, default=5)
    ap.add_argument("--cost", action="store_true", help="also time the checks beside a whole load")
    ap.add_argument("--child", metavar="JOBS", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child_main(args.child)
        return {}
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        bases = make_bases(tmp)
        if args.cost:
            print(f"cost of the checks at load (load average {os.getloadavg()[0]:.2f}):")
            check_cost(bases)
        t1 = time.monotonic()
        jobs = plan(bases, args.mutations, args.seed)
        results, peaks = run(jobs, args.workers)
    t2 = time.monotonic()
    counts = {o: sum(r["outcome"] == o for r in results.values()) for o in OUTCOMES}
    print(f"{len(jobs)} mutations (seed {args.seed}) of {len(bases)} base files; bases fitted in {t1 - t0:.1f} s, "
          f"mutations run in {t2 - t1:.1f} s; load average {os.getloadavg()[0]:.2f}; child VmPeak "
          f"{max(p for p in peaks if p) / 2 ** 20:.2f} GiB (cap {AS_LIMIT / 2 ** 30:.1f} GiB)")
    for o in OUTCOMES:
        print(f"  {o:8s} {counts[o]}")
    for o in OUTCOMES:
        if o in ALLOWED:
            continue
        for r in [r for r in results.values() if r["outcome"] == o][:args.show]:
            print(f"  {o}: {r['base']} {r['field']} seed {r['seed']}: {r['what']} -> {r['detail']}")
    return {"counts": counts, "results": results, "peaks": peaks}


if __name__ == "__main__":
    main()
