"""The policy view: regions that cover the box, each with one action, equal to forest.act on 1e5 states."""
import numpy as np
import pytest

from qbsp_rl.model.flat import FlatForest
from qbsp_rl.verify import export_policy_text, policy_regions


def random_forest(seed, d=3, m=3, depth=3, n_dir=0):
    """One advantage tree per action plus a value tree, random oblique cuts; with ``n_dir`` derived features
    (random directions) the cuts range over the raw and the derived features."""
    rng = np.random.default_rng(seed)
    directions = rng.normal(0, 1, (n_dir, d)) if n_dir else None
    nf = d + n_dir
    parts = {k: [] for k in ("left", "f1", "f2", "w1", "w2", "b", "value")}
    off, kinds, tacts = [0], [], []
    for t in range(m + 1):
        n_int = 2**depth - 1
        n = 2 * n_int + 1
        left = np.full(n, -1)
        left[:n_int] = 2 * np.arange(n_int) + 1 + off[-1]
        f1 = rng.integers(0, nf, n)
        f2 = (f1 + rng.integers(1, nf, n)) % nf
        th = rng.uniform(0, np.pi, n)
        value = np.zeros((n, m))
        leaves = left < 0
        if t < m:
            value[leaves, t] = rng.normal(0, 1, leaves.sum())
        else:
            value[leaves] = rng.normal(0, 1, leaves.sum())[:, None]  # value tree: same for every action
        for k, v in zip(parts, (left, f1, f2, np.cos(th), np.sin(th), rng.normal(0, 0.3, n), value)):
            parts[k].append(v)
        off.append(off[-1] + n)
        kinds.append("advantage" if t < m else "value")
        tacts.append(t if t < m else -1)
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    N = off[-1]
    return FlatForest(n_features=d, n_actions=m, tree_offset=off, bias=np.zeros(m), n_samples=np.ones(N),
                      sse=np.zeros(N), lo=np.full(nf, -1.0), scale=np.full(nf, 2.0), tree_kind=tuple(kinds),
                      tree_action=tacts, directions=directions, **cat)


@pytest.mark.parametrize("seed,n_dir", [(0, 0), (1, 0), (2, 0), (3, 2), (4, 1)])
def test_regions_reproduce_act_on_1e5_states(seed, n_dir):
    forest = random_forest(seed, n_dir=n_dir)
    regions = policy_regions(forest)
    X = np.random.default_rng(seed).uniform(-1, 1, (100_000, 3))
    acts = forest.act(X)
    hits = np.zeros(len(X), dtype=int)
    for r in regions:
        inside = r.contains(X)
        hits += inside
        assert np.all(acts[inside] == r.action)
        assert np.all(forest.act(r.vertices.mean(axis=0)[None]) == r.action)
    assert np.all(hits >= 1)  # the regions cover the box
    assert len({r.action for r in regions}) >= 2
    if n_dir:  # facets of derived cuts are dense over the raw features, and some region has one
        assert all(0 <= f < 3 for r in regions for c, _, _ in r.constraints for f in c)
        assert any(len(c) == 3 for r in regions for c, _, _ in r.constraints)


def test_policy_text_of_a_derived_cut_is_its_dense_raw_form():
    """x0 - 0.5 x1 + 0.25 x2 < 0.1 read through z = that sum: one facet over the three raw features."""
    forest = FlatForest(
        n_features=3, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[3, 0, 0], f2=[3, 0, 0],
        w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.1, 0, 0], value=[[0, 0], [1.0, 0], [0, 1.0]], bias=[0.0, 0.0],
        n_samples=np.ones(3), sse=np.zeros(3), lo=np.full(4, -1.0), scale=np.full(4, 2.0), tree_kind=("shared",),
        tree_action=[-1], directions=[[1.0, -0.5, 0.25]],
    )
    text = export_policy_text(forest, feature_names=["a", "b", "c"], action_names=["L", "R"])
    assert text.splitlines()[1:] == ["L if a - 0.5*b + 0.25*c < 0.1", "R if a - 0.5*b + 0.25*c >= 0.1"]


def test_value_tree_and_redundant_cuts_are_left_out():
    """A shared tree whose inner cut (x < 0 under x < 0.5) does not change the action, plus a value tree:
    two regions, one facet each; the inner cut and the value tree do not appear."""
    forest = FlatForest(
        n_features=1, n_actions=2, tree_offset=[0, 5, 6], left=[1, 3, -1, -1, -1, -1], f1=[0] * 6, f2=[0] * 6,
        w1=[1.0, 1.0, 0, 0, 0, 0], w2=[0.0] * 6, b=[0.5, 0.0, 0, 0, 0, 0],
        value=[[0, 0], [0, 0], [0, 1.0], [1.0, 0], [1.0, 0], [3.0, 3.0]], bias=[0.0, 0.0], n_samples=np.ones(6),
        sse=np.zeros(6), lo=[-1.0], scale=[2.0], tree_kind=("shared", "value"), tree_action=[-1, -1],
    )
    text = export_policy_text(forest, feature_names=["x"], action_names=["L", "R"])
    assert text.splitlines()[0].endswith("2 regions (L: 1, R: 1)")
    assert text.splitlines()[1:] == ["L if x < 0.5", "R if x >= 0.5"]
    with pytest.raises(ValueError, match=r"'bounds' must have shape \(1, 2\)"):
        policy_regions(forest, bounds=[[1.0, 0.0]])


def test_cli_policy_format(tmp_path, capsys):
    from qbsp_rl.cli import main
    from qbsp_rl.explain.export import to_json

    path = tmp_path / "f.json"
    to_json(random_forest(0), path)
    assert main(["export", str(path), "--format", "policy"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("policy on the box ") and " regions (" in out and " if " in out


@pytest.mark.parametrize("n_dir", [0, 2])
def test_region_polygons_in_a_slice_match_act(n_dir):
    """The slice polygons tile the slice, and the action at each polygon's centroid is its region's."""
    from qbsp_rl.verify.regions import region_polygons

    forest = random_forest(1, n_dir=n_dir)
    x0 = np.array([0.0, 0.0, 0.3])
    polys = region_polygons(forest, (0, 1), x0, ((-1.0, 1.0), (-1.0, 1.0)))
    assert len({a for a, _ in polys}) >= 2
    area = 0.0
    for a, poly in polys:
        P = np.array(poly)
        x, y = P[:, 0], P[:, 1]
        area += 0.5 * abs(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1)))
        c = P.mean(axis=0)
        assert forest.act(np.array([c[0], c[1], x0[2]])) == a
    assert area == pytest.approx(4.0, rel=1e-6)


@pytest.mark.parametrize("n_dir", [0, 1])
def test_plot_policy_regions_outlines_each_region(tmp_path, n_dir):
    pytest.importorskip("matplotlib")
    from qbsp_rl.verify import plot_policy_regions
    from qbsp_rl.verify.regions import region_polygons

    forest = random_forest(0, n_dir=n_dir)
    fig = plot_policy_regions(forest, dims=(0, 1), fixed=[0.0, 0.0, 0.2], show_cells=False, path=tmp_path / "p.png")
    n = len(region_polygons(forest, (0, 1), np.array([0.0, 0.0, 0.2]), ((-1.0, 1.0), (-1.0, 1.0))))
    assert len(fig.axes[0].lines) == n >= 2 and (tmp_path / "p.png").stat().st_size > 0
