"""``qbsp-rl export FOREST``: the forest as text rules, JSON, Graphviz DOT or a partition plot, or as a policy that
runs elsewhere (ONNX, C99, pure Python)."""
from __future__ import annotations

import argparse
import sys


def _names(text):
    return None if text is None else [s.strip() for s in text.split(",")]


def _floats(text, what):
    try:
        return [float(s) for s in text.split(",")]
    except ValueError:
        raise ValueError(f"{what} must be comma-separated numbers. Got {text!r} instead.") from None


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "export",
        help="print or write a forest as rules, JSON, Graphviz DOT, a 2-D partition plot, ONNX, C or Python",
        description=(
            "Export a forest saved by QBSPForest.save (or a JSON file written by this command). "
            "text: nested if/else rules, each cut a linear inequality in raw units, each leaf what it adds to "
            "the Q-vector. json: the versioned flat forest (qbsp_rl.explain.export.from_json reads it back). dot: "
            "Graphviz source. png: a 2-D slice of the partition coloured by the greedy action (needs --out). "
            "policy: the regions of the training range where each action wins, as exact polytopes (value tree "
            "left out, redundant cuts dropped), with their number. onnx, c, python: the policy as an ONNX model "
            "(needs --out and the deploy extra), one C99 source file or a dependency-free Python module, each "
            "acting as the forest does bit for bit (docs/deploy.md)."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("forest", metavar="FOREST", help="a QBSPForest.save file or a FlatForest JSON file")
    p.add_argument("--format", choices=("text", "json", "dot", "png", "policy", "onnx", "c", "python"), default="text")
    p.add_argument("--out", metavar="PATH", default=None, help="write here instead of stdout (required for png "
                   "and onnx)")
    p.add_argument("--prefix", default="qbsp", help="c: the prefix of every name the source defines")
    p.add_argument("--env", default=None, help="environment id whose feature and action names to print "
                   "(CartPole-v1, MountainCar-v0, LunarLander-v3); by default the names the forest file records")
    p.add_argument("--feature-names", default=None, help="comma-separated feature names (overrides --env and the "
                   "file's)")
    p.add_argument("--action-names", default=None, help="comma-separated action names (overrides --env and the "
                   "file's)")
    p.add_argument("--precision", type=int, default=4,
                   help="significant digits; 0 prints every number exactly (shortest round-trip repr)")
    p.add_argument("--dims", default="0,1", help="png: the two features on the axes, e.g. 2,3")
    p.add_argument("--fixed", default=None, help="png: comma-separated values of all features (those on the axes "
                   "are ignored); default the centre of the range the forest learned in")
    p.add_argument("--resolution", type=int, default=300, help="png: grid points per axis")
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    try:
        return _run(args)
    except (ValueError, TypeError, FileNotFoundError) as exc:
        print(f"qbsp-rl export: error: {exc}", file=sys.stderr)
        return 2


def _run(args) -> int:
    from ..explain import export
    from ..model._reading import _default_names

    forest = export.load_forest(args.forest)
    fnames = _names(args.feature_names)
    anames = _names(args.action_names)
    if args.env is not None:
        if args.env not in export.KNOWN_FEATURE_NAMES:
            raise ValueError(
                f"--env must be one of {', '.join(export.KNOWN_FEATURE_NAMES)} (or give --feature-names). "
                f"Got {args.env!r} instead."
            )
        fnames = fnames or list(export.KNOWN_FEATURE_NAMES[args.env])
        anames = anames or list(export.KNOWN_ACTION_NAMES[args.env])
    fnames, anames = _default_names(forest, fnames, anames)  # else the names the file records
    if args.precision < 0:
        raise ValueError(f"--precision must be >= 0. Got {args.precision} instead.")
    precision = None if args.precision == 0 else args.precision
    if args.format == "png":
        if args.out is None:
            raise ValueError("--format png needs --out PATH.")
        dims = [int(v) for v in _floats(args.dims, "--dims")]
        fixed = None if args.fixed is None else _floats(args.fixed, "--fixed")
        export.plot_partition(forest, dims=dims, fixed=fixed, resolution=args.resolution, path=args.out,
                              feature_names=fnames, action_names=anames)
        print(f"wrote {args.out}")
        return 0
    if args.format in ("onnx", "c", "python"):
        return _deploy(forest, args)
    if args.format == "json":
        if args.out is not None:
            export.to_json(forest, args.out)
            print(f"wrote {args.out}")
            return 0
        text = export.to_json(forest)
    elif args.format == "dot":
        text = export.export_graphviz(forest, feature_names=fnames, action_names=anames, precision=precision)
    elif args.format == "policy":
        from ..verify.regions import export_policy_text

        text = export_policy_text(forest, feature_names=fnames, action_names=anames, precision=precision)
    else:
        text = export.export_text(forest, feature_names=fnames, action_names=anames, precision=precision)
    if args.out is None:
        print(text)
    else:
        from .._io import atomic_write

        atomic_write(args.out, lambda fh: fh.write((text + "\n").encode("utf-8")))
        print(f"wrote {args.out}")
    return 0


def _deploy(forest, args) -> int:
    from .. import deploy

    if args.format == "onnx":
        if args.out is None:
            raise ValueError("--format onnx needs --out PATH (the model is binary).")
        try:
            deploy.export_onnx(forest, args.out)
        except ImportError as exc:  # the deploy extra is missing: a setup problem, not a bug
            print(f"qbsp-rl export: error: {exc}", file=sys.stderr)
            return 2
    elif args.format == "c":
        text = deploy.export_c(forest, args.out, prefix=args.prefix)
    else:
        text = deploy.export_python(forest, args.out)
    if args.out is None:
        sys.stdout.write(text)
    else:
        print(f"wrote {args.out}")
    return 0
