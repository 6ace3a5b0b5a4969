"""What the per-seed benchmark commands (``play``, ``stream_fidelity``) share: the environment / seeds /
JSON-object arguments, the teacher (``--teacher``: the bundled zoo teacher unless told otherwise, see
``benchmarks.teachers.resolve``), the loop over seeds, and the JSON they write."""
from __future__ import annotations

import argparse
import json
import sys


def parser(doc: str) -> argparse.ArgumentParser:
    """An argument parser with ``--env``, ``--teacher``, ``--cache``, ``--seeds``, ``--forest`` and ``--json``; the
    module docstring's first paragraph is its description and its ``Examples::`` its epilog."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0], epilog=doc.split("Examples::")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default=None,
                   help="the environment (default: the --teacher's own, CartPole-v1 for the bundled teacher)")
    p.add_argument("--teacher", default=None,
                   help="a benchmark teacher name (python -m benchmarks.teachers list), an SB3 .zip or a qbsp-rl "
                        "checkpoint; default the bundled zoo teacher of --env")
    p.add_argument("--cache", default=None, help="benchmark-teacher cache (default $QBSP_BENCH_TEACHERS or "
                                                 "~/.cache/qbsp-rl/benchmark-teachers)")
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--forest", type=json.loads, default={}, help="QBSPForest parameters (JSON object)")
    p.add_argument("--json", default=None, help="write every row here")
    return p


def require_objects(p: argparse.ArgumentParser, args, *names: str) -> None:
    """Exit with a usage error unless every ``--name`` parsed to a JSON object."""
    for name in names:
        if not isinstance(getattr(args, name), dict):
            p.error(f"--{name} must be a JSON object, got {getattr(args, name)!r}")


def load_teacher(args):
    """Resolve ``--teacher`` / ``--env`` once: sets ``args.env`` to the teacher's environment (CartPole-v1 for
    the bundled teacher when neither is given) and returns ``(teacher, label)``, label ``"zoo"`` by default."""
    from benchmarks.teachers import resolve

    if args.teacher in (None, "zoo") and args.env is None:
        args.env = "CartPole-v1"
    teacher, args.env, label = resolve(args.teacher, args.env, args.cache)
    return teacher, label


def run_seeds(args, run_one, describe) -> list[dict]:
    """``run_one(teacher, env_id, seed, args)`` for every seed on ``--teacher``, printing ``describe(row)``.

    Rows and lines name the teacher only when it is not the bundled one, so the default output is unchanged."""
    import torch

    torch.set_num_threads(1)
    teacher, label = load_teacher(args)
    where = args.env if label == "zoo" else f"{args.env} teacher {label}"
    rows = []
    for seed in args.seeds:
        row = run_one(teacher, args.env, seed, args)
        if label != "zoo":
            row["teacher"] = label
        rows.append(row)
        print(f"{where} seed {seed}: {describe(row)}", flush=True)
    return rows


def finish(args, rows: list[dict], summary: dict, line: str) -> dict:
    """Print the summary line, write ``--json`` if asked, and return what was written."""
    print(line)
    out = {"rows": rows, "summary": summary, "command": " ".join(sys.argv)}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out
