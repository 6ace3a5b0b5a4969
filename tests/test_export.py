"""Export: JSON round trips, text rules checked by an independent parser, DOT, partition plots, CLI."""
import json
import re
import subprocess
import sys

import numpy as np
import pytest

from qbsp_rl.explain._partition import _leaf_polygons
from qbsp_rl.explain.export import (
    export_graphviz,
    export_text,
    from_json,
    load_forest,
    plot_partition,
    to_json,
)
from qbsp_rl.model.flat import FlatForest


# ------------------------------------------------------------------------------------------ fixtures
def hand_forest():
    """Three trees of the three kinds (per-action, value, shared) with awkward numbers: negative and
    zero coefficients, a repeated feature, values that need all 17 digits."""
    left = [1, 3, -1, -1, -1, 1, -1, -1, 1, -1, -1]
    f1 = [0, 2, 0, 0, 0, 1, 0, 0, 2, 0, 0]
    f2 = [1, 2, 0, 0, 0, 3, 0, 0, 0, 0, 0]
    w1 = [0.1, -2.5, 0, 0, 0, 1 / 3, 0, 0, 0.0, 0, 0]
    w2 = [-0.7, 0.25, 0, 0, 0, 1e-5, 0, 0, -1.5, 0, 0]
    b = [0.05, -0.3, 0, 0, 0, 0.2, 0, 0, 1 / 7, 0, 0]
    value = np.zeros((11, 2))
    value[[2, 3, 4], 0] = [0.1, -0.2, 1 / 3]  # tree 0 regresses action 0
    value[[6, 7]] = [[2.0, 2.0], [-1.25, -1.25]]  # tree 1: value tree (same for both actions)
    value[[9, 10]] = [[0.5, -0.5], [-np.pi, 0.0]]  # tree 2: shared
    # Re-base the children indices onto the concatenation: tree 0 rows 0-4, tree 1 rows 5-7, tree 2 rows 8-10.
    left = [1, 3, -1, -1, -1, 6, -1, -1, 9, -1, -1]
    return FlatForest(
        n_features=4, n_actions=2, tree_offset=[0, 5, 8, 11], left=left, f1=f1, f2=f2, w1=w1, w2=w2, b=b,
        value=value, bias=[0.01, -0.02], n_samples=np.arange(11) + 1.0, sse=np.arange(11, 0, -1.0),
        lo=[-1.0] * 4, scale=[2.0] * 4, tree_kind=("advantage", "value", "shared"), tree_action=[0, -1, -1],
    )


def derived_forest():
    """Cuts that read derived features: z0 = x0 - 0.5 x1 + 0.25 x2 and z1 = 2 x1 - x2 (a zero coefficient), a
    root on (z0, x0), a second level on raw features, a tree on (z0, z1) and one on z1 twice."""
    left = [1, 3, -1, -1, -1, 6, -1, -1, 9, -1, -1]
    f1 = [3, 1, 0, 0, 0, 3, 0, 0, 4, 0, 0]
    f2 = [0, 2, 0, 0, 0, 4, 0, 0, 4, 0, 0]
    w1 = [0.8, 1.0, 0, 0, 0, 0.5, 0, 0, 0.3, 0, 0]
    w2 = [-0.3, 0.5, 0, 0, 0, -1 / 3, 0, 0, -0.1, 0, 0]
    b = [0.1, -0.2, 0, 0, 0, 0.05, 0, 0, 1 / 7, 0, 0]
    value = np.zeros((11, 2))
    value[[2, 3, 4], 0] = [0.1, -0.2, 1 / 3]
    value[[6, 7]] = [[0.5, -0.25], [-1.0, 0.75]]
    value[[9, 10]] = [[2.0, 2.0], [-1.25, -1.25]]
    return FlatForest(
        n_features=3, n_actions=2, tree_offset=[0, 5, 8, 11], left=left, f1=f1, f2=f2, w1=w1, w2=w2, b=b,
        value=value, bias=[0.01, -0.02], n_samples=np.arange(11) + 1.0, sse=np.arange(11, 0, -1.0),
        lo=[-1.0] * 5, scale=[2.0] * 5, tree_kind=("advantage", "shared", "value"), tree_action=[0, -1, -1],
        directions=[[1.0, -0.5, 0.25], [0.0, 2.0, -1.0]],
    )


@pytest.fixture(scope="module")
def real_forests():
    from qbsp_rl.model.forest import QBSPForest

    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (500, 3))
    Q = np.stack([X[:, 0] + 0.5 * X[:, 1], -X[:, 0] + X[:, 2], 0.3 * X[:, 1] * X[:, 2]], axis=1)
    out = {}
    for target in ("advantage", "shared", "q"):
        out[target] = QBSPForest(3, target=target, max_leaves=8, n_particles=4, n_stages=3, window=500,
                                 seed=1).partial_fit(X, Q)
    return out


def states(n, d, seed=0, spread=1.5):
    return np.random.default_rng(seed).uniform(-spread, spread, (n, d))


# ------------------------------------------------------------------------------------------ JSON
def test_json_round_trip_is_bit_exact():
    flat = hand_forest()
    back = from_json(to_json(flat))
    meta, arrays = flat.to_arrays()
    meta2, arrays2 = back.to_arrays()
    assert meta == meta2
    for name, a in arrays.items():
        assert arrays2[name].dtype == a.dtype
        np.testing.assert_array_equal(arrays2[name], a)
    X = states(2000, 4)
    np.testing.assert_array_equal(back.predict(X), flat.predict(X))
    np.testing.assert_array_equal(back.act(X), flat.act(X))


def test_json_round_trip_of_real_forests(real_forests, tmp_path):
    X = states(3000, 3, seed=1)
    for target, forest in real_forests.items():
        path = tmp_path / f"{target}.json"
        text = to_json(forest, path)
        assert path.read_text() == text
        back = from_json(path)
        assert isinstance(back, FlatForest)
        np.testing.assert_array_equal(back.act(X), forest.act(X))
        np.testing.assert_array_equal(back.predict(X), forest.predict(X))
        assert type(load_forest(path)) is FlatForest


def test_json_is_versioned_plain_json():
    doc = json.loads(to_json(hand_forest()))
    assert doc["format"] == "qbsp-rl.FlatForest" and doc["version"] == 1
    assert set(doc["arrays"]) >= {"left", "w1", "w2", "b", "value", "bias", "tree_offset"}
    assert "directions" not in doc["arrays"]  # a forest without derived features: readable by version-1 readers


def test_json_round_trip_carries_derived_features():
    """Version 2 (an old reader refuses it instead of misreading the cuts); directions, predictions, actions
    and leaves come back bit for bit."""
    flat = derived_forest()
    doc = json.loads(to_json(flat))
    assert doc["version"] == 2 and doc["arrays"]["directions"]["shape"] == [2, 3]
    back = from_json(json.dumps(doc))
    assert back.n_directions == 2
    np.testing.assert_array_equal(back.directions, flat.directions)
    np.testing.assert_array_equal(back.lo, flat.lo)
    X = states(3000, 3, seed=5)
    np.testing.assert_array_equal(back.predict(X), flat.predict(X))
    np.testing.assert_array_equal(back.act(X), flat.act(X))
    np.testing.assert_array_equal(back.apply(X), flat.apply(X))
    assert len(set(map(tuple, flat.apply(X)))) > 4  # the states reach many leaf combinations
    # a version-1 document that carries directions (written by hand) is read all the same
    np.testing.assert_array_equal(from_json(json.dumps({**doc, "version": 1})).predict(X), flat.predict(X))


def test_json_rejects_newer_wrong_and_corrupted_documents():
    doc = json.loads(to_json(hand_forest()))
    with pytest.raises(ValueError, match="format version 3, newer than the supported 2"):
        from_json(json.dumps({**doc, "version": 3}))
    with pytest.raises(ValueError, match="Expected a JSON document with format"):
        from_json(json.dumps({**doc, "format": "something-else"}))
    broken = json.loads(json.dumps(doc))
    del broken["arrays"]["w1"]
    with pytest.raises(ValueError, match="missing field"):
        from_json(json.dumps(broken))
    broken = json.loads(json.dumps(doc))
    broken["arrays"]["b"]["shape"] = [3]
    with pytest.raises(ValueError, match="does not match its shape"):
        from_json(json.dumps(broken))
    with pytest.raises(ValueError, match="Corrupted FlatForest JSON"):
        from_json(to_json(hand_forest())[:-10])
    with pytest.raises(TypeError, match="JSON string or a path"):
        from_json(42)


def test_non_finite_statistics_are_written_as_standard_json_and_refused_on_reading():
    """A FlatForest built by hand may hold NaN or inf statistics; to_json still writes standard JSON, and
    reading it back refuses the field by name (an impurity mass must be finite and >= 0)."""
    flat = hand_forest()
    meta, arrays = flat.to_arrays()
    arrays = dict(arrays)
    arrays["sse"] = arrays["sse"].copy()
    arrays["sse"][3] = np.nan
    arrays["sse"][4] = np.inf
    odd = FlatForest(**meta, **arrays)
    text = to_json(odd)
    doc = json.loads(text)  # still standard JSON
    assert doc["arrays"]["sse"]["data"][3:5] == ["nan", "inf"]
    with pytest.raises(ValueError, match=r"every entry of 'sse' must be finite and >= 0\. Got nan at index 3"):
        from_json(text)


# ------------------------------------------------------------------------------------------ text rules
_TERM = re.compile(r"\s*([+-]?)\s*(inf|\d+(?:\.\d*)?(?:[eE][+-]?\d+)?)\*(.+?)(?=\s+[+-]\s+\S+\*|$)")


def parse_lhs(text, names):
    """'0.1*a - 0.7*b' -> [(0.1, ia), (-0.7, ib)] using only the printed text."""
    if text == "0":
        return []
    terms, pos = [], 0
    while pos < len(text):
        m = _TERM.match(text, pos)
        assert m, f"cannot parse {text[pos:]!r}"
        sign, mag, name = m.groups()
        terms.append((-float(mag) if sign == "-" else float(mag), names.index(name.strip())))
        pos = m.end()
    return terms


def parse_rules(text, names, anames):
    """An independent reading of export_text's output: bias and one nested tree per 'tree' header.

    ``names`` are the raw features'; the derived features defined after the bias line are appended to them
    (their definitions in ``parse_rules.derived``, raw-feature terms)."""
    lines = text.splitlines()
    bias = [float(v) for v in re.match(r"bias: Q = \[(.*)\]", lines[1]).group(1).split(", ")]
    trees, cur = [], None
    derived = []
    raw = list(names)
    for line in lines[2:]:
        m = re.match(r"derived feature (\S+) = (.*)$", line)
        if m and cur is None:
            derived.append(parse_lhs(m.group(2), raw))
            names = names + [m.group(1)]
            continue
        if line.startswith("tree "):
            cur = []
            trees.append(cur)
            continue
        depth = line.count("|   ")
        body = line.split("|--- ", 1)[1]
        cur.append((depth, body))

    def build(items, i, depth):
        """Parse the node whose lines start at items[i] at this depth; return (node, next index)."""
        d, body = items[i]
        assert d == depth
        if body.startswith("Q"):
            return ("leaf", parse_leaf(body, anames)), i + 1
        m = re.match(r"(.*) < (\S+)$", body)
        lhs, b = m.group(1), float(m.group(2))
        true_node, i = build(items, i + 1, depth + 1)
        d2, body2 = items[i]
        assert d2 == depth and body2 == f"{lhs} >= {m.group(2)}", (body, body2)
        false_node, i = build(items, i + 1, depth + 1)
        return ("cut", parse_lhs(lhs, names), b, true_node, false_node), i

    parsed = []
    for items in trees:
        node, end = build(items, 0, 0)
        assert end == len(items)
        parsed.append(node)
    parse_rules.derived = derived
    return np.array(bias), parsed


def linear_value(terms, x):
    """Left to right, as the printed text reads: the first term, then + each next one."""
    v = 0.0
    for i, (w, f) in enumerate(terms):
        v = w * x[f] if i == 0 else v + w * x[f]
    return v


def parse_leaf(body, anames):
    body = body.split("  (n=")[0]
    m = len(anames)
    row = np.zeros(m)
    if body == "Q += 0":
        return row
    if body.startswith("Q += ["):
        return np.array([float(v) for v in body[len("Q += ["):-1].split(", ")])
    if body.startswith("Q[:] += "):
        return np.full(m, float(body[len("Q[:] += "):]))
    mm = re.match(r"Q\[(.+)\] \+= (\S+)$", body)
    row[anames.index(mm.group(1))] = float(mm.group(2))
    return row


def evaluate_rules(bias, trees, x, derived=()):
    x = list(x) + [linear_value(terms, x) for terms in derived]
    q = bias.copy()
    for node in trees:
        while node[0] == "cut":
            _, terms, b, t_node, f_node = node
            node = t_node if linear_value(terms, x) < b else f_node
        q = q + node[1]
    return q


@pytest.mark.parametrize("which", ["hand", "derived", "advantage", "shared", "q"])
def test_text_rules_evaluated_by_hand_reproduce_the_forest(which, real_forests):
    forest = {"hand": hand_forest, "derived": derived_forest}[which]() if which in ("hand", "derived") \
        else real_forests[which]
    flat = forest.flat()
    names = [f"feat_{j}" for j in range(flat.n_features)]
    anames = ["left", "stay", "right"][: flat.n_actions] if flat.n_actions == 3 else ["L", "R"]
    text = export_text(forest, feature_names=names, action_names=anames, precision=None)
    bias, trees = parse_rules(text, names, anames)
    assert len(trees) == flat.n_trees and len(parse_rules.derived) == flat.n_directions
    X = states(1500, flat.n_features, seed=3)
    Q = np.array([evaluate_rules(bias, trees, x, parse_rules.derived) for x in X])
    np.testing.assert_array_equal(Q, flat.predict(X))  # the same float operations in the same order
    np.testing.assert_array_equal(np.argmax(Q, axis=1), flat.act(X))


def test_text_rules_show_every_node_once_and_the_tree_kinds():
    flat = hand_forest()
    text = export_text(flat)
    n_internal = int(np.sum(flat.left >= 0))
    n_leaves = int(np.sum(flat.left < 0))
    assert len(re.findall(r" < ", text)) == n_internal and len(re.findall(r" >= ", text)) == n_internal
    assert len(re.findall(r"\(n=", text)) == n_leaves
    assert "tree 0 (advantage of action 0, 3 leaves)" in text
    assert "tree 1 (value, 2 leaves)" in text and "Q[:] += 2" in text
    assert "Q += [0.5, -0.5]" in text and "Q[0] += -3.142" in text  # a shared tree's rows, 4 significant digits
    assert "-2.5*x[2] + 0.25*x[2] < -0.3" in text  # a repeated feature keeps both terms (exact float order)
    assert "0.1*x[0] - 0.7*x[1] < 0.05" in text  # a negative coefficient printed as an operator
    assert "\n|--- -1.5*x[0] < 0.1429" in text  # the zero coefficient on x[2] is dropped
    with pytest.raises(ValueError, match="Expected 4 feature names. Got 2"):
        export_text(flat, feature_names=["a", "b"])
    with pytest.raises(ValueError, match="'precision' must be None or an int >= 1"):
        export_text(flat, precision=0)
    with pytest.raises(TypeError, match="Expected a QBSPForest or a FlatForest"):
        export_text(np.zeros(3))


def test_text_rules_define_derived_features_once():
    flat = derived_forest()
    text = export_text(flat, feature_names=["p", "v", "z[0]"])  # a raw name that clashes with the default
    lines = text.splitlines()
    assert lines[2:4] == ["derived feature z'[0] = 1*p - 0.5*v + 0.25*z[0]",
                          "derived feature z'[1] = 2*v - 1*z[0]"]  # the zero coefficient on p is dropped
    assert lines[4].startswith("tree 0 ")
    assert "|--- 0.8*z'[0] - 0.3*p < 0.1" in text and "|--- 0.3*z'[1] - 0.1*z'[1] < 0.1429" in text
    assert "0.5*z'[0] - 0.3333*z'[1] >= 0.05" in text
    plain = export_text(flat)
    assert "derived feature z[0] = 1*x[0] - 0.5*x[1] + 0.25*x[2]" in plain and text.count("derived feature") == 2
    assert "derived" not in export_text(hand_forest())
    dot = export_graphviz(flat)
    assert "\\nz[0] = 1*x[0] - 0.5*x[1] + 0.25*x[2]\\nz[1] = 2*x[1] - 1*x[2]\";" in dot
    assert "0.8*z[0] - 0.3*x[0] < 0.1" in dot


# ------------------------------------------------------------------------------------------ DOT
def test_graphviz_has_every_node_and_edge():
    flat = hand_forest()
    dot = export_graphviz(flat, feature_names=['pos "x"', "v", "th", "om"])
    n = flat.left.shape[0]
    assert dot.startswith("digraph QBSPForest {") and dot.rstrip().endswith("}")
    assert len(re.findall(r"^\s+n\d+ \[label=", dot, flags=re.M)) == n
    assert dot.count('[label="true"]') == dot.count('[label="false"]') == int(np.sum(flat.left >= 0))
    assert dot.count("subgraph cluster_") == flat.n_trees
    assert 'pos \\"x\\"' in dot  # quotes escaped
    assert dot.count("subgraph cluster_") == 3
    assert export_graphviz(flat, trees=[2]).count("subgraph cluster_") == 1
    with pytest.raises(ValueError, match="'trees' must index 0..2"):
        export_graphviz(flat, trees=[3])


# ------------------------------------------------------------------------------------------ plots
def polygon_area(poly):
    xs, ys = np.array([p[0] for p in poly]), np.array([p[1] for p in poly])
    return 0.5 * abs(np.dot(xs, np.roll(ys, -1)) - np.dot(ys, np.roll(xs, -1)))


@pytest.mark.parametrize("which,dims", [("hand", (0, 1)), ("advantage", (0, 1)), ("derived", (0, 1)),
                                        ("derived", (2, 0)), ("derived", (1, 2))])
def test_leaf_polygons_tile_the_slice_and_match_routing(which, dims, real_forests):
    flat = {"hand": hand_forest, "derived": derived_forest}[which]() if which != "advantage" \
        else real_forests["advantage"].flat()
    d = flat.n_features
    i, j = dims
    x0 = np.full(d, 0.2)
    box = ((-1.5, 1.5), (-1.0, 1.2))
    area = 3.0 * 2.2
    n_pieces = 0
    for t in range(flat.n_trees):
        pieces = _leaf_polygons(flat, t, i, j, x0, box)
        assert abs(sum(polygon_area(p) for _, p in pieces) - area) < 1e-9
        for leaf, poly in pieces:
            if polygon_area(poly) < 1e-6:
                continue
            n_pieces += 1
            c = np.mean(poly, axis=0)  # a convex polygon's vertex mean is inside it
            x = x0.copy()
            x[i], x[j] = c
            assert flat.apply(x[None, :])[0, t] + flat.tree_offset[t] == leaf
    assert n_pieces > flat.n_trees  # some cut crosses the slice


def test_plot_partition_of_derived_features(tmp_path):
    pytest.importorskip("matplotlib")
    flat = derived_forest()
    fig = plot_partition(flat, dims=(1, 2), resolution=30, path=tmp_path / "d.png")
    ax = fig.axes[0]
    assert ax.get_title() == "greedy action at x[0]=0"  # the default slice: the raw features' centre
    assert (tmp_path / "d.png").read_bytes()[:4] == b"\x89PNG" and len(ax.lines) > flat.n_trees


def test_plot_partition_writes_a_png(tmp_path):
    pytest.importorskip("matplotlib")
    flat = hand_forest()
    path = tmp_path / "cells.png"
    fig = plot_partition(flat, dims=(0, 2), fixed={1: 0.1, 3: -0.2}, resolution=40, path=path,
                         feature_names=["a", "b", "c", "e"], action_names=["L", "R"])
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    ax = fig.axes[0]
    assert ax.get_xlabel() == "a" and ax.get_ylabel() == "c"
    assert "b=0.1" in ax.get_title() and "e=-0.2" in ax.get_title()
    assert len(ax.lines) > 0  # cell outlines
    with pytest.raises(ValueError, match="'dims' must be two different features"):
        plot_partition(flat, dims=(1, 1))
    with pytest.raises(ValueError, match=r"'fixed' must have shape \(4,\)"):
        plot_partition(flat, fixed=[0.0, 1.0])
    with pytest.raises(ValueError, match="min < max"):
        plot_partition(flat, bounds=((1, 0), (0, 1)))


def test_light_imports():
    """export, importance and verify import without pulling in matplotlib, torch, captum or z3."""
    code = (
        "import sys, qbsp_rl.explain.export, qbsp_rl.explain.importance, qbsp_rl.verify\n"
        "heavy = [m for m in ('matplotlib', 'torch', 'captum', 'z3') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------------------------------ CLI
def test_cli_export_formats(real_forests, tmp_path, capsys):
    from qbsp_rl.cli import main

    forest = real_forests["advantage"]
    saved = tmp_path / "forest.qbsp"
    forest.save(saved)
    assert main(["export", str(saved)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Q-BSP forest: ") and "|--- " in out
    js = tmp_path / "f.json"
    assert main(["export", str(saved), "--format", "json", "--out", str(js)]) == 0
    X = states(500, 3)
    np.testing.assert_array_equal(from_json(js).act(X), forest.act(X))
    assert main(["export", str(js), "--format", "text", "--precision", "0", "--feature-names", "a,b,c"]) == 0
    assert "*a" in capsys.readouterr().out
    assert main(["export", str(saved), "--format", "dot"]) == 0
    assert capsys.readouterr().out.startswith("digraph")
    png = tmp_path / "p.png"
    assert main(["export", str(saved), "--format", "png", "--out", str(png), "--dims", "0,2", "--resolution",
                 "30"]) == 0
    assert png.read_bytes()[:4] == b"\x89PNG"
    assert main(["export", str(saved), "--format", "png"]) == 2
    assert "--format png needs --out" in capsys.readouterr().err
    assert main(["export", str(tmp_path / "missing.qbsp")]) == 2
    assert "not a file" in capsys.readouterr().err


def test_cli_export_env_names(tmp_path, capsys):
    from qbsp_rl.cli import main

    flat = hand_forest()
    js = tmp_path / "h.json"
    to_json(flat, js)
    assert main(["export", str(js), "--env", "CartPole-v1"]) == 0
    out = capsys.readouterr().out
    assert "Pole Angle" in out and "Q[push left] += " in out
    assert main(["export", str(js), "--env", "Pong-v5"]) == 2
    assert "--env must be one of" in capsys.readouterr().err
