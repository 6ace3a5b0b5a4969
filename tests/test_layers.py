"""The layer contract (docs/layout.md): every import of the package, module-level or lazy, goes down the layers.

A new upward import fails here with a message that names the importing module, the imported one and both
layers. The old public module paths of 0.1 still resolve, with a DeprecationWarning.
"""
import importlib
import warnings

import pytest

from tests.test_architecture import _import_edges, _modules

# The layers, bottom to top, and what each may import besides itself. A module belongs to the first layer one of
# whose prefixes it matches (longest prefix first). ``qbsp_rl`` alone is the face's ``__init__``.
LAYERS = {
    "kernels": ("qbsp_rl.model._kernels",),
    "foundation": ("qbsp_rl._version", "qbsp_rl._validation", "qbsp_rl._io", "qbsp_rl._defaults", "qbsp_rl.env_info"),
    "model": ("qbsp_rl.model",),
    "deploy": ("qbsp_rl.deploy",),
    "online": ("qbsp_rl.online",),
    "explain": ("qbsp_rl.explain",),
    "verify": ("qbsp_rl.verify",),
    "callbacks": ("qbsp_rl.callbacks",),
    "wrappers": ("qbsp_rl.wrappers",),
    "zoo": ("qbsp_rl.zoo",),
    "face": ("qbsp_rl", "qbsp_rl.cli", "qbsp_rl._cli"),
}
MAY_IMPORT = {
    "kernels": set(),
    "foundation": set(),
    "model": {"kernels", "foundation"},
    "deploy": {"model", "foundation"},
    "online": {"model", "foundation"},
    "explain": {"deploy", "online", "model", "foundation"},
    "verify": {"explain", "model", "foundation"},
    "callbacks": {"online", "model", "foundation"},
    "wrappers": {"online", "model", "foundation"},
    "zoo": {"online", "foundation"},
    "face": set(LAYERS) - {"face"},
}


def layer_of(module: str) -> str:
    best, best_len = None, -1
    for layer, prefixes in LAYERS.items():
        for p in prefixes:
            exact_root = p == "qbsp_rl"
            if (module == p or (not exact_root and module.startswith(p + "."))) and len(p) > best_len:
                best, best_len = layer, len(p)
    if best is None:
        raise AssertionError(f"{module} belongs to no layer: add it to LAYERS in tests/test_layers.py and docs/layout.md")
    return best


def all_imports(modules: dict) -> dict:
    """module -> {(imported qbsp_rl module, line)}: module-level, lazy and TYPE_CHECKING imports alike, the root
    package included (``from .. import __version__`` inside a function is an import of ``qbsp_rl/__init__``)."""
    return _import_edges(modules, lazy_root=True, lines=True)


def violations(imports: dict) -> list:
    bad = []
    for src, targets in sorted(imports.items()):
        ls = layer_of(src)
        for target, line in sorted(targets):
            lt = layer_of(target)
            if target == "qbsp_rl" and ls != "face":
                bad.append(f"{src} line {line} imports qbsp_rl/__init__ (the face); import what it needs from its own "
                           "module (e.g. qbsp_rl._version for __version__)")
            elif lt != ls and lt not in MAY_IMPORT[ls]:
                bad.append(f"{src} (layer {ls!r}) line {line} imports {target} (layer {lt!r}); {ls!r} may import only "
                           f"{sorted(MAY_IMPORT[ls]) or 'nothing of the package'}")
    return bad


def test_every_module_has_a_layer_and_every_import_goes_down():
    modules = _modules()
    assert {"qbsp_rl.model.forest", "qbsp_rl.online.loop", "qbsp_rl.explain.export"} <= set(modules)
    for name in modules:
        layer_of(name)
    bad = violations(all_imports(modules))
    assert bad == [], "upward imports:\n" + "\n".join(bad)


def test_kernels_import_nothing_but_kernels():
    imports = all_imports(_modules())
    kernels = {m: t for m, t in imports.items() if layer_of(m) == "kernels"}
    assert len(kernels) >= 10
    for m, targets in kernels.items():
        assert all(t.startswith("qbsp_rl.model._kernels") for t, _ in targets), (m, targets)


@pytest.mark.parametrize("src, target, needle", [
    ("qbsp_rl.model.forest", "qbsp_rl.online.teachers", "qbsp_rl.model.forest (layer 'model') line 1 imports "
     "qbsp_rl.online.teachers (layer 'online')"),
    ("qbsp_rl.model._kernels.grow", "qbsp_rl._validation", "layer 'kernels'"),
    ("qbsp_rl.verify.certificate", "qbsp_rl", "imports qbsp_rl/__init__"),
    ("qbsp_rl.online.preflight", "qbsp_rl.explain.export", "(layer 'explain')"),
    ("qbsp_rl.zoo._checkpoint", "qbsp_rl.model.forest", "(layer 'model')"),
])
def test_the_contract_names_an_added_upward_import(src, target, needle):
    # the checker has teeth: one added upward edge is reported with both modules and both layers
    bad = violations({src: {(target, 1)}})
    assert len(bad) == 1 and needle in bad[0], bad


def test_a_downward_import_passes():
    assert violations({"qbsp_rl.explain.export": {("qbsp_rl.model.flat", 3)},
                       "qbsp_rl._cli.demo": {("qbsp_rl", 1)}}) == []


OLD_PATHS = {  # 0.1's public module paths -> a name each exported, and where it lives now
    "qbsp_rl.forest": ("QBSPForest", "qbsp_rl.model.forest"),
    "qbsp_rl.flat": ("FlatForest", "qbsp_rl.model.flat"),
    "qbsp_rl.process": ("sample_tree", "qbsp_rl.model.process"),
    "qbsp_rl.buffer": ("TransitionBuffer", "qbsp_rl.model.buffer"),
    "qbsp_rl.teachers": ("SB3Teacher", "qbsp_rl.online.teachers"),
    "qbsp_rl.rollout": ("collect_states", "qbsp_rl.online.rollout"),
    "qbsp_rl.metrics": ("fidelity", "qbsp_rl.online.metrics"),
    "qbsp_rl.preflight": ("preflight", "qbsp_rl.online.preflight"),
    "qbsp_rl.export": ("export_text", "qbsp_rl.explain.export"),
    "qbsp_rl.importance": ("feature_influence", "qbsp_rl.explain.importance"),
}


@pytest.mark.parametrize("old", sorted(OLD_PATHS))
def test_old_public_paths_resolve_with_a_deprecation_warning(old):
    attr, new = OLD_PATHS[old]
    module = importlib.import_module(old)
    with pytest.warns(DeprecationWarning, match=f"{old}.{attr} moved to {new}.{attr}"):
        value = getattr(module, attr)
    assert value is getattr(importlib.import_module(new), attr)
    with pytest.warns(DeprecationWarning):
        exec(f"from {old} import {attr} as _v", {})  # the from-import form users wrote
    with pytest.raises(AttributeError):
        module.no_such_name


def test_unmoved_paths_do_not_warn():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        import qbsp_rl
        from qbsp_rl.online import OnlineStep, distill  # noqa: F401  (0.1's qbsp_rl.online, now a package)
        from qbsp_rl.env_info import EnvInfo  # noqa: F401
        from qbsp_rl.verify import verify_cartpole  # noqa: F401
    assert qbsp_rl.distill is distill
