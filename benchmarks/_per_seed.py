"""What the per-seed benchmark commands (``play``, ``stream_fidelity``) share: the environment / seeds /
JSON-object arguments, the loop over seeds on the bundled teacher, and the JSON they write."""
from __future__ import annotations

import argparse
import json
import sys


def parser(doc: str) -> argparse.ArgumentParser:
    """An argument parser with ``--env``, ``--seeds``, ``--forest`` and ``--json``; the module docstring's first
    paragraph is its description and its ``Examples::`` its epilog."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0], epilog=doc.split("Examples::")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="CartPole-v1", help="a bundled zoo environment")
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--forest", type=json.loads, default={}, help="QBSPForest parameters (JSON object)")
    p.add_argument("--json", default=None, help="write every row here")
    return p


def require_objects(p: argparse.ArgumentParser, args, *names: str) -> None:
    """Exit with a usage error unless every ``--name`` parsed to a JSON object."""
    for name in names:
        if not isinstance(getattr(args, name), dict):
            p.error(f"--{name} must be a JSON object, got {getattr(args, name)!r}")


def run_seeds(args, run_one, describe) -> list[dict]:
    """``run_one(teacher, env_id, seed, args)`` for every seed on the bundled teacher, printing ``describe(row)``."""
    import torch

    torch.set_num_threads(1)
    from qbsp_rl.zoo import resolve_teacher

    teacher = resolve_teacher(None, args.env)
    rows = []
    for seed in args.seeds:
        row = run_one(teacher, args.env, seed, args)
        rows.append(row)
        print(f"{args.env} seed {seed}: {describe(row)}", flush=True)
    return rows


def finish(args, rows: list[dict], summary: dict, line: str) -> dict:
    """Print the summary line, write ``--json`` if asked, and return what was written."""
    print(line)
    out = {"rows": rows, "summary": summary, "command": " ".join(sys.argv)}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out
