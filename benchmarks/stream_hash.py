"""Bit-for-bit check of the learner: fit the bundled teachers' own streams with the defaults and print a hash of
every array the saved forests hold.

A change that should not move the exact learner (a refactor, or work on the thinned rates, which the paper's
environments do not use) must leave these hashes as they were; compare them before and after. Each forest is
fitted in batches of 1,000 with ``QBSPForest(m, seed=0)`` on the first ``n`` transitions of the teacher's greedy
stream (``benchmarks.core_speed``'s stream, seed 0), saved, and every array of the file but its metadata is
hashed (SHA-256, first 16 hex digits), together with the flat forest's arrays.

Run:  python -m benchmarks.stream_hash [--envs CartPole-v1 LunarLander-v3]

Recorded (sessions 18 and 19, learner v3 with exact rates on these environments): CartPole-v1 (10,000
transitions) 56cf81ca8e31ee43, LunarLander-v3 (6,000) 31348beab15f456d.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
import time
import zipfile

import numpy as np

#: env id -> transitions fitted
STREAMS = {"CartPole-v1": 10_000, "LunarLander-v3": 6_000}


def stream_hash(env_id: str, n: int) -> tuple[str, list[float], float]:
    """(hash, leaves per action, seconds) of the default forest fitted on ``env_id``'s first ``n`` transitions."""
    import qbsp_rl
    from benchmarks.core_speed import _stream

    S, Q, _ = _stream(env_id, n, seed=0)
    t0 = time.perf_counter()
    f = qbsp_rl.QBSPForest(Q.shape[1], seed=0)
    for i in range(0, n, 1000):
        f.partial_fit(S[i:i + 1000], Q[i:i + 1000])
    h = hashlib.sha256()
    _, arrays = f.flat().to_arrays()
    for k in sorted(arrays):
        h.update(k.encode())
        h.update(np.ascontiguousarray(arrays[k]).tobytes())
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "f.qbsp")
        f.save(path)
        with zipfile.ZipFile(path) as z:
            for name in sorted(z.namelist()):
                if name.endswith((".npy", ".npz")) and not name.startswith("__meta__"):
                    h.update(name.encode())
                    h.update(z.read(name))
    return h.hexdigest()[:16], [float(v) for v in f.n_leaves], time.perf_counter() - t0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--envs", nargs="+", default=list(STREAMS), choices=list(STREAMS))
    args = ap.parse_args(argv)
    out = {}
    for env_id in args.envs:
        digest, leaves, secs = stream_hash(env_id, STREAMS[env_id])
        out[env_id] = digest
        print(f"{env_id:16s} {STREAMS[env_id]:6d} transitions  hash {digest}  leaves/action {leaves}  "
              f"{secs:.1f} s", flush=True)
    return out


if __name__ == "__main__":
    main()
