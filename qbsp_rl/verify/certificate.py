"""Verification results as small JSON certificates that can be re-checked against a forest file.

A certificate names the forest by the SHA-256 of its arrays, and holds the dynamics and the property
as exact rationals (``"p/q"`` strings), the horizon, the verdict, the method, the trajectory of a
counterexample, the library and solver versions and the time it took. :func:`check_certificate`
refuses a forest whose hash differs; it replays a counterexample in float64 through ``forest.act``
(it must violate the property at the recorded step) and re-runs the proof of a ``verified`` verdict
(``strategy="smt"`` makes that re-check independent of the set-propagation code, at Z3's cost).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from .. import __version__
from ..export import _as_flat
from ._common import _exact, _first_violation, simulate_linear

__all__ = ["forest_hash", "make_certificate", "check_certificate", "CertificateCheck"]

FORMAT = "qbsp-rl-verification-certificate"
VERSION = 1


def forest_hash(forest) -> str:
    """SHA-256 over the forest's metadata and arrays (names, dtypes, shapes, bytes), hex."""
    meta, arrays = _as_flat(forest).to_arrays()
    h = hashlib.sha256(json.dumps(meta, sort_keys=True).encode())
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _rat(x) -> str:
    f = x if isinstance(x, Fraction) else Fraction(float(x)) if not isinstance(x, int) else Fraction(x)
    return f"{f.numerator}/{f.denominator}"


def _rats(a):
    arr = np.asarray(a, dtype=object)
    return [[_rat(v) for v in row] for row in arr] if arr.ndim == 2 else [_rat(v) for v in arr]


def _parse(v):
    if isinstance(v, list):
        return [_parse(x) for x in v]
    if not isinstance(v, str) or "/" not in v:
        raise ValueError(f"A certificate number must be a 'p/q' string. Got {v!r} instead.")
    p, q = v.split("/")
    return Fraction(int(p), int(q))


def make_certificate(result, forest, A, B, *, init_low, init_high, safe_C, safe_d) -> dict:
    """The certificate of a :class:`VerificationResult` (a JSON-able dict).

    The problem arguments must be the ones the result was computed with; they are stored exactly.
    """
    flat = _as_flat(forest)
    d, m = flat.n_features, flat.n_actions
    C = np.asarray(safe_C, dtype=object)
    C = C[None, :] if C.ndim == 1 else C
    try:
        import z3

        z3v = z3.get_version_string()
    except ImportError:  # pragma: no cover - z3 is needed to produce most results
        z3v = None
    cert = {
        "format": FORMAT,
        "version": VERSION,
        "forest_sha256": forest_hash(flat),
        "n_features": d,
        "n_actions": m,
        "dynamics": {"A": _rats(_exact("A", A, (d, d))[0]), "B": _rats(_exact("B", B, (d, m))[0])},
        "property": {
            "init_low": _rats(_exact("init_low", init_low, (d,), broadcast=True)[0]),
            "init_high": _rats(_exact("init_high", init_high, (d,), broadcast=True)[0]),
            "safe_C": _rats(_exact("safe_C", C, (C.shape[0], d))[0]),
            "safe_d": _rats(_exact("safe_d", safe_d, (C.shape[0],), broadcast=True)[0]),
            "horizon": int(result.horizon),
        },
        "verdict": result.status,
        "method": result.method,
        "seconds": float(result.seconds),
        "tools": {"qbsp_rl": __version__, "z3": z3v, "numpy": np.__version__},
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
    }
    if result.status == "counterexample":
        cert["counterexample"] = {
            "states": [[float(v).hex() for v in row] for row in result.counterexample],
            "actions": [int(a) for a in result.actions],
            "violation_step": int(result.violation_step),
            "exact_only": not math.isfinite(result.margin),
        }
    return cert


@dataclass(frozen=True)
class CertificateCheck:
    """Outcome of :func:`check_certificate`: ``ok`` and a sentence saying why."""

    ok: bool
    message: str

    def __bool__(self) -> bool:
        return self.ok


def check_certificate(cert, forest, *, timeout=None, strategy: str = "auto") -> CertificateCheck:
    """Re-check a certificate against a forest.

    Parameters
    ----------
    cert : dict, str or path
        The certificate, its JSON text or a file holding it.
    forest : QBSPForest or FlatForest
    timeout : float, optional
        Budget for re-running a proof.
    strategy : str, default "auto"
        Strategy of the re-run proof (see :func:`verify_linear`).

    Returns
    -------
    CertificateCheck
    """
    from ._linear import verify_linear

    if not isinstance(cert, dict):
        text = str(cert)
        if not text.lstrip().startswith("{"):
            with open(text, encoding="utf-8") as fh:
                text = fh.read()
        try:
            cert = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"The certificate is not valid JSON: {exc}.") from None
    if cert.get("format") != FORMAT:
        raise ValueError(f"Expected a certificate with format {FORMAT!r}. Got {cert.get('format')!r} instead.")
    if not isinstance(cert.get("version"), int) or cert["version"] > VERSION:
        raise ValueError(f"Certificate version {cert.get('version')!r} is newer than this qbsp-rl reads ({VERSION}).")
    flat = _as_flat(forest)
    found = forest_hash(flat)
    if found != cert["forest_sha256"]:
        return CertificateCheck(False, f"forest hash mismatch: the certificate is for {cert['forest_sha256'][:16]}..., "
                                       f"the forest given is {found[:16]}...")
    A = np.array(_parse(cert["dynamics"]["A"]), dtype=object)
    B = np.array(_parse(cert["dynamics"]["B"]), dtype=object)
    pr = cert["property"]
    lo, hi = np.array(_parse(pr["init_low"]), dtype=object), np.array(_parse(pr["init_high"]), dtype=object)
    C, dd = np.array(_parse(pr["safe_C"]), dtype=object), np.array(_parse(pr["safe_d"]), dtype=object)
    T = int(pr["horizon"])
    verdict = cert["verdict"]
    if verdict == "counterexample":
        cx = cert["counterexample"]
        states = np.array([[float.fromhex(v) for v in row] for row in cx["states"]])
        if cx.get("exact_only"):
            return CertificateCheck(False, "the counterexample holds in exact arithmetic only; float64 cannot replay it")
        s0 = states[0]
        if np.any([Fraction(float(v)) < a or Fraction(float(v)) > b for v, a, b in zip(s0, lo, hi)]):
            return CertificateCheck(False, "the counterexample does not start in the initial box")
        replay, actions = simulate_linear(flat, A.astype(np.float64), B.astype(np.float64), s0, T)
        step = _first_violation(replay, C.astype(np.float64), dd.astype(np.float64))
        if step is None:
            return CertificateCheck(False, "the counterexample does not violate the property when replayed")
        if step != cx["violation_step"] or actions.tolist() != cx["actions"]:
            return CertificateCheck(False, f"the replay differs from the certificate (violation at step {step}, "
                                           f"recorded {cx['violation_step']})")
        return CertificateCheck(True, f"counterexample replayed: the property fails at step {step} of {T}")
    if verdict == "verified":
        strat = strategy
        res = verify_linear(flat, A, B, init_low=lo, init_high=hi, safe_C=C, safe_d=dd, horizon=T,
                            timeout=timeout, strategy=strat)
        if res.status == "verified":
            return CertificateCheck(True, f"proof re-run ({strat}, method {res.method}): verified for {T} steps "
                                          f"in {res.seconds:.2f} s")
        return CertificateCheck(False, f"proof re-run ({strat}) gave {res.status}, not verified: {res.reason or ''}".rstrip(": "))
    return CertificateCheck(False, f"the certificate's verdict is {verdict!r}; there is nothing to check")
