"""Verification results as small JSON certificates that can be re-checked against a forest file.

A certificate names the forest by the SHA-256 of its arrays, and holds the dynamics and the property
as exact rationals (``"p/q"`` strings), the horizon, the verdict, the method, the trajectory of a
counterexample, the library and solver versions and the time it took. A proof by set propagation
(``method`` ``"reach"`` or ``"reach+smt"``) also carries its evidence: the split tree of the initial box
and, for every claim about a cell, LP-duality multipliers (:mod:`qbsp_rl.verify._evidence`).

:func:`check_certificate` refuses a forest whose hash differs; it replays a counterexample in float64
through ``forest.act`` (it must violate the property at the recorded step); it checks the evidence of a
``"reach"`` proof against the forest and the dynamics in exact rational arithmetic, independently of the
prover (:func:`_check_split_tree`: the tree covers the box, and on every cell and step the recorded
action is the greedy one and the safety rows hold); and it re-runs a proof that has no evidence (Z3's,
or a version-1 certificate; ``strategy="smt"`` makes that re-run independent of the set-propagation
code, at Z3's cost).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np

from .._version import __version__
from ..model._reading import _as_flat
from ._common import _exact, _exact_cut, _exact_directions, _first_violation, simulate_linear

__all__ = ["forest_hash", "make_certificate", "check_certificate", "CertificateCheck"]

FORMAT = "qbsp-rl-verification-certificate"
VERSION = 2  # 2: proofs by set propagation carry their evidence (a split tree)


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
    if result.status == "verified" and getattr(result, "evidence", None) is not None:
        from ._common import _System
        from ._evidence import build_evidence

        sy = _System(flat, A, B, init_low, init_high, safe_C, safe_d, result.horizon)
        ev = build_evidence(flat, sy, result.evidence)
        if ev is not None:
            cert["evidence"] = ev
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


def check_certificate(cert, forest, *, timeout=None, strategy: str = "auto", rerun: bool = False) -> CertificateCheck:
    """Re-check a certificate against a forest.

    A counterexample is replayed. A proof that carries evidence (a split tree of the initial box,
    from set propagation) is checked against the forest and the dynamics in exact rational
    arithmetic, without proving anything again: every cell's actions and safety at every step, by
    LP-duality bounds from the certificate's multipliers (sub-boxes the proof left to Z3 are given
    to Z3 again). A proof without evidence (Z3's, or a version-1 certificate) is re-run.

    Parameters
    ----------
    cert : dict, str or path
        The certificate, its JSON text or a file holding it.
    forest : QBSPForest or FlatForest
    timeout : float, optional
        Budget for re-running a proof.
    strategy : str, default "auto"
        Strategy of a re-run proof (see :func:`verify_linear`).
    rerun : bool, default False
        Re-run the proof even when the certificate carries evidence.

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
    if verdict == "verified" and "evidence" in cert and not rerun:
        import time

        t0 = time.perf_counter()
        try:
            ok, msg = _check_split_tree(cert["evidence"], flat, A, B, lo, hi, C, dd, T, timeout=timeout)
        except (_EvidenceError, KeyError, TypeError, ValueError, IndexError, AttributeError) as exc:
            return CertificateCheck(False, f"malformed evidence: {exc}")
        return CertificateCheck(ok, f"{msg} ({time.perf_counter() - t0:.2f} s)" if ok else msg)
    if verdict == "verified":
        strat = strategy
        res = verify_linear(flat, A, B, init_low=lo, init_high=hi, safe_C=C, safe_d=dd, horizon=T,
                            timeout=timeout, strategy=strat)
        if res.status == "verified":
            return CertificateCheck(True, f"proof re-run ({strat}, method {res.method}): verified for {T} steps "
                                          f"in {res.seconds:.2f} s")
        return CertificateCheck(False, f"proof re-run ({strat}) gave {res.status}, not verified: {res.reason or ''}".rstrip(": "))
    return CertificateCheck(False, f"the certificate's verdict is {verdict!r}; there is nothing to check")


# ---------------------------------------------------------------------------------------- evidence check
class _EvidenceError(Exception):
    pass


def _fr(v) -> Fraction:
    """A hint multiplier: a finite float >= 0, taken as the exact rational it denotes."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
        raise _EvidenceError(f"a multiplier must be a finite number >= 0, got {v!r}")
    return Fraction(v)


def _check_split_tree(ev, flat, A, B, lo, hi, C, dd, T, *, timeout=None):
    """Check the evidence of a ``"reach"`` proof in exact rational arithmetic; (ok, message).

    The split tree covers the box by construction (every split keeps both halves of a cut, ``<``
    and ``>=``); for every segment and step the checker walks the policy trees itself, accepting a
    cut as decided only when the hint's multipliers bound the cut over the segment (LP duality:
    for ``lam >= 0`` and path constraints ``N s <= h``, ``max g . s <= lam . h + max_box (g - lam N) . s``),
    requires the recorded action to win every combination of the reachable leaves (ties to the
    lowest index), bounds every safety row the same way, and steps ``v`` with the recorded action.
    """
    F = Fraction
    d, m = flat.n_features, flat.n_actions
    if ev.get("kind") != "split-tree" or int(ev.get("horizon", -1)) != T:
        raise _EvidenceError("the evidence is not a split tree of this horizon")
    segs = ev["segments"]
    if not isinstance(segs, list) or not segs:
        raise _EvidenceError("no segments")
    # The forest, exactly: every cut as a linear form of the raw state (a derived feature expanded in rationals).
    # Trees whose leaves add the same to every action never change the argmax.
    left = [int(x) for x in flat.left]
    dirs = _exact_directions(flat)
    coef = {}
    for k in range(len(left)):
        if left[k] >= 0:
            coef[k] = (_exact_cut(flat, k, dirs), F(float(flat.b[k])))
    val = [[F(float(x)) for x in row] for row in flat.value]
    bias = [F(float(x)) for x in flat.bias]
    roots = []
    for t in range(flat.n_trees):
        sl = flat.tree_nodes(t)
        rows = flat.value[sl][flat.left[sl] < 0]
        if not np.all(rows == rows[:, :1]):
            roots.append(int(flat.tree_offset[t]))
    Alist = [list(r) for r in A]
    Bcol = [[B[i][a] for i in range(d)] for a in range(m)]
    Mp = [[[F(int(i == j)) for j in range(d)] for i in range(d)]]
    for _ in range(T):
        P = Mp[-1]
        Mp.append([[sum((Alist[i][l] * P[l][j] for l in range(d)), F(0)) for j in range(d)] for i in range(d)])
    gcut, gsafe = {}, {}

    def g_cut(k, t):
        key = (k, t)
        if key not in gcut:
            c = coef[k][0]
            gcut[key] = [sum((w * Mp[t][f][j] for f, w in c.items()), F(0)) for j in range(d)]
        return gcut[key]

    def g_neg(k, t):
        key = (k, t, "-")
        if key not in gcut:
            gcut[key] = [-x for x in g_cut(k, t)]
        return gcut[key]

    def g_safe(r, t):
        key = (r, t)
        if key not in gsafe:
            gsafe[key] = [sum((C[r][i] * Mp[t][i][j] for i in range(d) if C[r][i]), F(0)) for j in range(d)]
        return gsafe[key]

    boxmax = {}

    def upper(g, const, lam, path):
        """An upper bound of g . s0 + const over the segment, and whether a strict constraint is used."""
        if not lam:  # the box alone: its maximum depends on g only (cached per cut and step)
            key = id(g)
            if key not in boxmax:
                boxmax[key] = (g, sum((x * (hi[j] if x > 0 else lo[j]) for j, x in enumerate(g) if x), F(0)))
            return const + boxmax[key][1], False
        r = list(g)
        tot = const
        strict = False
        for item in lam:
            idx, x = item
            if isinstance(idx, bool) or not isinstance(idx, int) or not 0 <= idx < len(path):
                raise _EvidenceError(f"a multiplier names path constraint {idx!r}, which does not exist")
            L = _fr(x)
            if L == 0:
                continue
            N, h, st = path[idx]
            for j in range(d):
                if N[j]:
                    r[j] -= L * N[j]
            tot += L * h
            strict = strict or st
        for j in range(d):
            if r[j] > 0:
                tot += r[j] * hi[j]
            elif r[j] < 0:
                tot += r[j] * lo[j]
        return tot, strict

    n_claims = n_cells = 0
    smt_boxes = []
    seen = set()
    stack = [(0, [F(0)] * d, [])]
    while stack:
        i, v, path = stack.pop()
        if isinstance(i, bool) or not isinstance(i, int) or not 0 <= i < len(segs) or i in seen:
            raise _EvidenceError(f"segment {i!r} is missing or reached twice")
        seen.add(i)
        sg = segs[i]
        t0, acts = int(sg["t0"]), [int(a) for a in sg["a"]]
        t1 = t0 + len(acts)
        if i == 0 and t0 != 0:
            raise _EvidenceError("the root segment must start at step 0")
        if t1 > T or any(not 0 <= a < m for a in acts):
            raise _EvidenceError(f"segment {i}: actions out of range or past the horizon")
        cut_hint = {}
        for t, k, side, lam in sg.get("cuts", []):
            cut_hint[(int(t), int(k))] = (side, lam)
        safe_hint = {}
        for t, r, lam in sg.get("safe", []):
            safe_hint[(int(t), int(r))] = lam
        for t in range(t0, t1 + 1):
            if t > t0 or i == 0:
                for r in range(len(dd)):
                    const = sum((C[r][j] * v[j] for j in range(d) if C[r][j]), F(0))
                    U, _ = upper(g_safe(r, t), const, safe_hint.get((t, r), []), path)
                    n_claims += 1
                    if U > dd[r]:
                        return False, (f"segment {i} (step {t}): safety row {r} is not bounded "
                                       f"(bound {float(U):.6g} > {float(dd[r]):.6g})")
            if t == t1:
                break
            # The policy trees' leaves this segment's states can reach at step t.
            lo_q = [[bias[a] - bias[b] for b in range(m)] for a in range(m)]
            for root in roots:
                reach, todo = [], [root]
                while todo:
                    k = todo.pop()
                    if left[k] < 0:
                        reach.append(k)
                        continue
                    hint = cut_hint.get((t, k))
                    side = None
                    if hint is not None:
                        c, b = coef[k]
                        wv = sum((w * v[f] for f, w in c.items()), F(0))
                        g = g_cut(k, t)
                        n_claims += 1
                        if hint[0] == "L":
                            U, strict = upper(g, wv, hint[1], path)
                            if U < b or (U == b and strict):
                                side = "L"
                        elif hint[0] == "R":
                            U, _ = upper(g_neg(k, t), -wv, hint[1], path)
                            if U <= -b:
                                side = "R"
                    if side == "L":
                        todo.append(left[k])
                    elif side == "R":
                        todo.append(left[k] + 1)
                    else:  # undecided (or a hint that does not hold): both sides
                        todo += [left[k], left[k] + 1]
                for a in range(m):
                    for b in range(m):
                        if a != b:
                            lo_q[a][b] += min(val[lf][a] - val[lf][b] for lf in reach)
            a = acts[t - t0]
            n_claims += 1
            if not all(lo_q[a][b] > 0 if b < a else lo_q[a][b] >= 0 for b in range(m) if b != a):
                return False, f"segment {i} (step {t}): action {a} is not the greedy action on every state"
            v = [sum((Alist[r][j] * v[j] for j in range(d)), F(0)) + Bcol[a][r] for r in range(d)]
        n_cells += 1
        if "kids" in sg:
            k = int(sg["split"])
            if k not in coef:
                raise _EvidenceError(f"segment {i}: split by {k}, which is not a cut of the forest")
            kids = sg["kids"]
            if sorted(int(s) for s, _ in kids) != [0, 1]:
                raise _EvidenceError(f"segment {i}: a split must keep both halves")
            c, b = coef[k]
            g = g_cut(k, t1)
            h = b - sum((w * v[f] for f, w in c.items()), F(0))
            for s, j in kids:
                if int(segs[j]["t0"]) != t1:
                    raise _EvidenceError(f"segment {j} does not start where its parent is split")
                con = (g, h, True) if int(s) == 1 else ([-x for x in g], -h, False)
                stack.append((j, v, path + [con]))
            n_cells -= 1
        elif "box" in sg:
            blo = [F(float.fromhex(x)) for x in sg["box"][0]]
            bhi = [F(float.fromhex(x)) for x in sg["box"][1]]
            hints = {(int(j), int(s)): lam for j, s, lam in sg.get("inside", [])}
            for j in range(d):
                e = [F(int(q == j)) for q in range(d)]
                n_claims += 2
                if upper(e, F(0), hints.get((j, 1), []), path)[0] > bhi[j] or \
                        upper([-x for x in e], F(0), hints.get((j, 0), []), path)[0] > -blo[j]:
                    return False, f"segment {i} is not inside the box it leaves to Z3"
            smt_boxes.append((blo, bhi))
        elif t1 != T:
            return False, f"segment {i} stops at step {t1}, before the horizon {T}, and is neither split nor boxed"
    if len(seen) != len(segs):
        raise _EvidenceError("the evidence has segments outside the tree")
    msg = (f"evidence checked in exact arithmetic: {n_cells} cells cover the initial box, {n_claims} bounds "
           f"hold for {T} steps")
    if smt_boxes:
        from ._common import _ExactForest, _System
        from ._smt import smt_decide

        sy = _System(flat, A, B, lo, hi, C, dd, T)
        ef = _ExactForest(flat)
        for blo, bhi in smt_boxes:
            sub = object.__new__(_System)
            sub.__dict__.update(sy.__dict__)
            sub.lo = np.array([max(x, y) for x, y in zip(blo, lo)], dtype=object)
            sub.hi = np.array([min(x, y) for x, y in zip(bhi, hi)], dtype=object)
            sub.lof, sub.hif = sub.lo.astype(np.float64), sub.hi.astype(np.float64)
            r = smt_decide(ef, sub, timeout)
            if r["status"] != "verified":
                return False, f"Z3 does not prove a sub-box the evidence leaves to it ({r['status']})"
        msg += f"; Z3 proved the {len(smt_boxes)} sub-boxes left to it"
    return True, msg
