"""Horizon scans of |theta| <= 10 deg on the linearised CartPole (docs/verification.md Sec. 7.2).

Run:  python -m benchmarks.verify_horizons FOREST [FOREST ...] [--box 0.05] [--budget 600] [--json PATH]
      python -m benchmarks.verify_horizons --plot RESULTS.json [RESULTS.json ...] --out FIGURE.png

For each forest and start box [-box, box]^4: one ``verify_cartpole(..., horizon=20, timeout=60)``
call (T = 20 decided alone), then one ``verify_horizons`` call over the ladder T = 1..30, 35..100
(step 5), 120..200 (step 20) within ``--budget`` seconds (cumulative times: what it cost to decide
every horizon up to T). Every verdict is cross-checked against ``--sims`` uniform starts simulated
in float64 (how many violate within T steps). A proof at T = 20 is also written as a certificate and
checked from its evidence (size and check time reported). The load average is recorded beside each
measurement: on a shared machine the times are upper bounds.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import time
from fractions import Fraction

import numpy as np

LADDER = list(range(1, 31)) + list(range(35, 101, 5)) + list(range(120, 201, 20))


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              cwd=os.path.dirname(__file__)).stdout.strip()
    except OSError:  # pragma: no cover
        return ""


def sim_violations(flat, half, T, rad, n=20_000, seed=123):
    """(violating starts, first violating step) among n uniform starts of [-half, half]^4."""
    from qbsp_rl.verify import cartpole_linearization

    A, B = cartpole_linearization()
    X = np.random.default_rng(seed).uniform(-half, half, (n, 4))
    first = np.full(n, -1)
    for t in range(T + 1):
        first[(np.abs(X[:, 2]) > rad) & (first < 0)] = t
        if t < T:
            X = X @ A.T + B[:, flat.act(X)].T
    hit = first >= 0
    return int(hit.sum()), (int(first[hit].min()) if hit.any() else None)


def scan(path, half, budget, horizons, sims, t20_timeout=60.0):
    from qbsp_rl.explain.export import load_forest
    from qbsp_rl.verify import (cartpole_linearization, check_certificate, make_certificate, verify_cartpole,
                                verify_horizons)

    flat = load_forest(path).flat()
    rad = math.radians(10.0)
    lo, hi = Fraction(repr(-half)), Fraction(repr(half))
    Ae, Be = cartpole_linearization(exact=True)
    C = [[0, 0, 1, 0], [0, 0, -1, 0]]
    out = {"forest": str(path), "box": half, "budget": budget, "load_start": os.getloadavg()}
    r = verify_cartpole(flat, horizon=20, init_low=lo, init_high=hi, timeout=t20_timeout)
    nv, tv = sim_violations(flat, half, 20, rad, sims)
    out["T20"] = {"status": r.status, "method": r.method, "seconds": r.seconds, "nodes": r.stats.get("nodes"),
                  "violation_step": r.violation_step, "sim_violating_starts": nv, "sim_first_step": tv,
                  "load": os.getloadavg()}
    if r.status == "verified":
        t0 = time.perf_counter()
        cert = make_certificate(r, flat, Ae, Be, init_low=lo, init_high=hi, safe_C=C, safe_d=[rad, rad])
        text = json.dumps(cert)
        build_s = time.perf_counter() - t0
        chk = check_certificate(text, flat)
        out["T20"]["certificate"] = {"bytes": len(text), "build_seconds": build_s, "ok": chk.ok,
                                     "message": chk.message, "has_evidence": "evidence" in cert}
    elif r.status == "counterexample":
        cert = make_certificate(r, flat, Ae, Be, init_low=lo, init_high=hi, safe_C=C, safe_d=[rad, rad])
        out["T20"]["certificate"] = {"ok": check_certificate(cert, flat).ok}
    print(path, half, "T20", out["T20"], flush=True)
    res = verify_horizons(flat, Ae, Be, init_low=lo, init_high=hi, safe_C=C, safe_d=[rad, rad], horizons=horizons,
                          timeout=budget)
    rows = []
    for h, r in zip(sorted(set(horizons)), res):
        attempted = not (r.status == "unknown" and r.reason == "not attempted")
        nv, tv = sim_violations(flat, half, h, rad, sims) if attempted else (None, None)
        rows.append({"T": h, "status": r.status, "method": r.method, "seconds": r.seconds,
                     "nodes": r.stats.get("nodes"), "reason": r.reason, "violation_step": r.violation_step,
                     "sim_violating_starts": nv, "sim_first_step": tv})
        if attempted:
            print(path, half, h, r.status, r.method, round(r.seconds, 2), r.stats.get("nodes"), nv, flush=True)
    out["scan"] = rows
    proved = [x for x in rows if x["status"] == "verified"]
    out["largest_proved_60s"] = max([x["T"] for x in proved if x["seconds"] <= 60], default=None)
    out["largest_proved_budget"] = max([x["T"] for x in proved], default=None)
    out["first_refuted"] = next((x["T"] for x in rows if x["status"] == "counterexample"), None)
    out["disagreements"] = [x["T"] for x in rows if x["status"] == "verified" and x["sim_violating_starts"]]
    out["load_end"] = os.getloadavg()
    return out


def plot(paths, figure):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    runs = [run for p in paths for run in json.load(open(p))["runs"]]
    names = list(dict.fromkeys(d["forest"] for d in runs))
    for d in runs:
        color, ls = f"C{names.index(d['forest']) % 10}", "-" if d["box"] >= 0.05 else "--"
        label = f"{os.path.basename(d['forest'])}, box ±{d['box']:g}"
        rows = [r for r in d["scan"] if r["status"] == "verified"]
        ax.plot([r["T"] for r in rows], [r["seconds"] for r in rows], ls, marker="o", ms=3, color=color, label=label)
        ref = [r for r in d["scan"] if r["status"] == "counterexample"]
        if ref:
            ax.plot([ref[0]["T"]], [max(ref[0]["seconds"], 1e-2)], "x", ms=9, mew=2, color=color)
        unk = [r for r in d["scan"] if r["status"] == "unknown" and r["reason"] != "not attempted"]
        if unk:
            ax.plot([unk[0]["T"]], [unk[0]["seconds"]], "s", ms=7, mfc="none", color=color)
    ax.axhline(60, color="grey", lw=0.8, ls=":")
    ax.axhline(600, color="grey", lw=0.8, ls=":")
    ax.set_yscale("log")
    ax.set_xlabel("horizon T (steps)")
    ax.set_ylabel("seconds to decide T = 1..T (cumulative)")
    ax.set_title("|θ| ≤ 10° on linearised CartPole: o proved, x first refuted, □ out of time", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(figure, dpi=120)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("forests", nargs="*")
    p.add_argument("--box", type=float, action="append", help="half-width of the start box (repeatable)")
    p.add_argument("--budget", type=float, default=600.0)
    p.add_argument("--horizons", default=None, help="comma-separated horizons (default: the ladder)")
    p.add_argument("--sims", type=int, default=20_000)
    p.add_argument("--json", default=None)
    p.add_argument("--plot", nargs="*", default=None, help="plot these result files instead")
    p.add_argument("--out", default="docs/figures/verification_horizons.png")
    a = p.parse_args(argv)
    if a.plot:
        plot(a.plot, a.out)
        return 0
    hs = LADDER if a.horizons is None else [int(v) for v in a.horizons.split(",")]
    res = {"commit": _commit(), "runs": []}
    for path in a.forests:
        for half in a.box or [0.05]:
            res["runs"].append(scan(path, half, a.budget, hs, a.sims))
            if a.json:
                with open(a.json + ".tmp", "w") as fh:
                    json.dump(res, fh, indent=1, default=str)
                os.replace(a.json + ".tmp", a.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
