"""The package's shape: imports go one way, the online step is defined once, the top-level API is functions."""
import ast
import importlib
import pkgutil
import warnings
from pathlib import Path

import pytest

import qbsp_rl

ROOT = Path(qbsp_rl.__file__).parent


def _modules() -> dict:
    """Every module of the package: dotted name -> source path."""
    out = {"qbsp_rl": ROOT / "__init__.py"}
    for info in pkgutil.walk_packages([str(ROOT)], prefix="qbsp_rl."):
        spec = importlib.util.find_spec(info.name)
        if spec is not None and spec.origin and spec.origin.endswith(".py"):
            out[info.name] = Path(spec.origin)
    return out


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


def _import_edges(modules: dict, *, lazy_root: bool = False, lines: bool = False) -> dict:
    """module -> set of qbsp_rl modules it imports, at module level *or* inside functions (lazy imports count);
    with ``lines``, (module, line) pairs.

    One kind of edge is left out unless ``lazy_root``: a lazy (function-level) import of the root package
    ``qbsp_rl`` itself, e.g. ``from . import __version__`` inside a function. The root package is always initialised
    before any function of one of its submodules can run, so such an import can never take part in an import cycle
    (the layer contract, tests/test_layers.py, counts it all the same: nothing below the face may import it).
    """
    edges = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        package = name if _is_package(path) else name.rsplit(".", 1)[0]
        targets = set()
        module_level = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found = [(a.name, None) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - node.level + 1]
                    mod = ".".join(base + ([node.module] if node.module else []))
                else:
                    mod = node.module or ""
                found = [(mod, a.name) for a in node.names]
            else:
                continue
            for mod, attr in found:
                if not (mod == "qbsp_rl" or mod.startswith("qbsp_rl.")):
                    continue
                sub = f"{mod}.{attr}" if attr else None
                target = sub if sub in modules else mod
                if target == "qbsp_rl" and id(node) not in module_level and not lazy_root:
                    continue  # a lazy import of the root package (see the docstring)
                if target in modules and target != name:
                    targets.add((target, node.lineno) if lines else target)
        edges[name] = targets
    return edges


def _cycles(edges: dict) -> list:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return out


def test_no_import_cycle_anywhere_in_the_package():
    modules = _modules()
    assert {"qbsp_rl.online", "qbsp_rl.online.teachers", "qbsp_rl.wrappers.torchrl"} <= set(modules)
    edges = _import_edges(modules)
    assert _cycles(edges) == []


def test_the_cycle_finder_finds_a_cycle():
    # the checker has teeth: the layering the package used to have (Data importing a Plugin) is a cycle
    edges = {"qbsp_rl.online.teachers": {"qbsp_rl.wrappers.torchrl"}, "qbsp_rl.wrappers.torchrl": {"qbsp_rl.online.metrics"},
             "qbsp_rl.online.metrics": {"qbsp_rl.online.teachers"}, "qbsp_rl.online": {"qbsp_rl.online.teachers"}}
    assert _cycles(edges) == [["qbsp_rl.online.metrics", "qbsp_rl.online.teachers", "qbsp_rl.wrappers.torchrl"]]


def test_data_and_metrics_never_import_plugins_or_the_loop():
    edges = _import_edges(_modules())
    lower = ("qbsp_rl.online.teachers", "qbsp_rl.model.buffer", "qbsp_rl.online.metrics", "qbsp_rl.online.rollout", "qbsp_rl._validation")
    upper = ("qbsp_rl.online.loop", "qbsp_rl.wrappers", "qbsp_rl.callbacks", "qbsp_rl.cli", "qbsp_rl._cli")
    for low in lower:
        bad = sorted(t for t in edges[low] if t.startswith(upper))
        # metrics' deprecated names resolve to rollout only (same layer), never upwards
        assert bad == [], f"{low} imports {bad}"


def _partial_fit_calls(path: Path) -> int:
    """Calls ``<something>.partial_fit(...)`` in the code of a module (docstrings and doctests do not count)."""
    tree = ast.parse(path.read_text())
    return sum(isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr == "partial_fit"
               for n in ast.walk(tree))


def test_the_online_step_is_defined_once_and_every_entry_point_calls_it():
    callers = {name for name, path in _modules().items() if _partial_fit_calls(path)}
    # the forest defines partial_fit; outside it, exactly one place feeds a forest: the online step
    assert callers - {"qbsp_rl.model.forest"} == {"qbsp_rl.online.loop"}
    for entry in ("callbacks/sb3.py", "wrappers/sb3.py", "wrappers/torchrl/_recorder.py", "online/loop.py"):
        assert "OnlineStep(" in (ROOT / entry).read_text(), entry


def test_top_level_api_is_functions_and_old_paths_warn():
    import types

    for name in ("distill", "evaluate", "fidelity", "load", "collect_states"):
        assert isinstance(getattr(qbsp_rl, name), types.FunctionType), name
    with pytest.warns(DeprecationWarning, match="qbsp_rl.distill.distill moved to qbsp_rl.online.distill"):
        from qbsp_rl.distill import distill
    assert distill is qbsp_rl.distill
    with pytest.warns(DeprecationWarning, match="qbsp_rl.metrics.evaluate moved to qbsp_rl.online.rollout.evaluate"):
        from qbsp_rl.metrics import evaluate
    assert evaluate is qbsp_rl.evaluate
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        from qbsp_rl.wrappers.torchrl import TorchRLTeacher  # a re-export, not a deprecation
        from qbsp_rl.online.teachers import TorchRLTeacher as same
    assert TorchRLTeacher is same
    with pytest.raises(AttributeError):
        importlib.import_module("qbsp_rl.distill").no_such_name
