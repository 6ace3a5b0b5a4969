"""The ``qbsp-rl`` command.

Each sub-command lives in its own module under :mod:`qbsp_rl._cli` and exposes
``add_parser(subparsers)``, which registers the sub-command and sets ``func`` on its parser; the parts they
share (FOREST, ``--teacher``, the distill options, tables, atomic JSON) are in :mod:`qbsp_rl._cli._common`.
Heavy imports (torch, SB3, z3) happen inside the command functions, so ``--help`` is instant.

Errors: a user's mistake (a bad argument, a missing or unreadable file; see
:func:`qbsp_rl._cli._common.is_user_error`) is printed as one line ``qbsp-rl COMMAND: error: ...`` with exit
status 2, the status argparse uses for usage errors. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys

# Order shown by --help.
_COMMANDS = ("demo", "train_teacher", "distill", "evaluate", "export", "importance", "verify")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="qbsp-rl",
        description="Distill deep Q-networks into readable, verifiable Q-BSP tree policies.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in _COMMANDS:
        mod_name = f"qbsp_rl._cli.{name}"
        if importlib.util.find_spec(mod_name) is None:
            continue
        importlib.import_module(mod_name).add_parser(sub)
    return parser


def main(argv=None) -> int:
    from ._cli._common import is_user_error

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        rc = args.func(args)
    except Exception as exc:
        if not is_user_error(exc):
            raise
        print(f"qbsp-rl {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `qbsp-rl export FOREST | head`: the reader left, not an error of ours
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
