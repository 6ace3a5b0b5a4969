"""Forest files are checked at load (qbsp_rl/model/_file_checks.py): the crafted files of issue 33 each give a
ValueError naming the field, files of every earlier format still load and predict as they did, and the checks'
tables cover what the forest and its files hold."""
import io
import json
import pathlib
import time
import zipfile

import numpy as np
import pytest

import qbsp_rl
from qbsp_rl import EnvInfo, QBSPForest
from qbsp_rl.explain import from_json, to_json
from qbsp_rl.model import _file_checks
from qbsp_rl.model._kernels.extend import HULL_MAX
from qbsp_rl.model.flat import FlatForest
from tests._support import SMALL, toy

DATA = pathlib.Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A fitted forest (window not full: 500 rows of 600) with environment information, its file and its
    (meta, arrays)."""
    X, Q = toy(500, seed=3)
    f = QBSPForest(2, seed=0, n_jobs=1, **SMALL).partial_fit(X[:250], Q[:250]).partial_fit(X[250:], Q[250:])
    f.env_info = EnvInfo(env_id="Toy-v0", feature_names=("a", "b", "c"))
    path = tmp_path_factory.mktemp("saved") / "f.qbsp"
    f.save(path)
    return f, path, X


def _parts(path):
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    return json.loads(str(arrays.pop("__meta__"))), arrays


def _write(path, meta, arrays):
    np.savez(path, __meta__=np.array(json.dumps(meta)), **arrays)
    return path


def _internal(arrays, slot):
    """An internal node of ``slot``'s tree other than the root, and a leaf."""
    left = arrays[f"{slot}/left"]
    internal = np.flatnonzero(left >= 0)
    return int(internal[internal > 0][0]) if np.any(internal > 0) else 0, int(np.flatnonzero(left < 0)[0])


# ----------------------------------------------------------------------------------- the crafted files
def test_a_child_pointing_back_at_the_root_is_refused_not_a_hang(saved, tmp_path):
    _, path, _ = saved
    meta, arrays = _parts(path)
    k, _ = _internal(arrays, "slot1")
    arrays["slot1/left"] = arrays["slot1/left"].copy()
    arrays["slot1/left"][k] = 0
    t0 = time.monotonic()
    with pytest.raises(ValueError, match=rf"slot1/left/right must be a tree .*node 0 reached again from node {k}"):
        qbsp_rl.load(_write(tmp_path / "cycle.npz", meta, arrays))
    assert time.monotonic() - t0 < 30  # (it used to never return)


def test_a_hull_length_past_its_slot_is_refused_not_a_segfault(saved, tmp_path):
    _, path, _ = saved
    meta, arrays = _parts(path)
    arrays["slot2/hlen"] = arrays["slot2/hlen"].copy()
    arrays["slot2/hlen"][0, 0] = HULL_MAX + 1
    with pytest.raises(ValueError, match=rf"'slot2/hlen' must be a hull length in \[0, {HULL_MAX}\]. "
                                         rf"Got {HULL_MAX + 1} at index \(0, 0\)"):
        qbsp_rl.load(_write(tmp_path / "hull.npz", meta, arrays))


def test_a_nan_leaf_value_is_refused_in_both_formats(saved, tmp_path):
    f, path, _ = saved
    meta, arrays = _parts(path)
    _, leaf = _internal(arrays, "slot1")
    arrays["slot1/mu"] = arrays["slot1/mu"].copy()
    arrays["slot1/mu"][leaf, 0] = np.nan
    with pytest.raises(ValueError, match=rf"every entry of 'slot1/mu' must be finite and within \+-1e\+100. "
                                         rf"Got nan at index \({leaf}, 0\)"):
        qbsp_rl.load(_write(tmp_path / "nan.npz", meta, arrays))
    doc = json.loads(to_json(f))
    doc["arrays"]["value"]["data"][3] = "nan"
    with pytest.raises(ValueError, match=r"Corrupted FlatForest JSON: every entry of 'value' must be finite"):
        from_json(json.dumps(doc))


@pytest.mark.parametrize("window", [10 ** 12, 2 ** 31 - 1, 10 ** 7])
def test_a_huge_window_is_refused_before_anything_allocates(saved, tmp_path, window):
    """The window is not full (500 rows of 600): its ring would be allocated from the number alone."""
    _, path, _ = saved
    meta, arrays = _parts(path)
    meta["params"]["window"] = window
    with pytest.raises(ValueError, match=rf"the parameter 'window' must be at most \d+ rows when the window is not "
                                         rf"full \(its ring would need {window * 5 * 8} bytes\). Got {window}"):
        qbsp_rl.load(_write(tmp_path / "window.npz", meta, arrays))


def test_a_full_window_must_hold_window_rows(saved, tmp_path):
    """A window that is full holds exactly ``window`` rows: a larger number than the file holds is refused."""
    _, path, _ = saved
    meta, arrays = _parts(path)
    arrays["window_seen"] = np.array([10 ** 6])  # seen more than it holds: the window must be full
    meta["params"]["window"] = 10 ** 12
    with pytest.raises(ValueError, match=r"the window must be min\(window, rows seen\) = min\(1000000000000, "
                                         r"1000000\) rows. Got 500"):
        qbsp_rl.load(_write(tmp_path / "full.npz", meta, arrays))


def test_a_zero_feature_scale_is_refused_in_both_formats(saved, tmp_path):
    f, path, _ = saved
    meta, arrays = _parts(path)
    arrays["scale"] = arrays["scale"].copy()
    arrays["scale"][1] = 0.0
    with pytest.raises(ValueError, match=r"every entry of 'scale' must be finite and > 0. Got 0.0 at index 1"):
        qbsp_rl.load(_write(tmp_path / "scale.npz", meta, arrays))
    doc = json.loads(to_json(f))
    doc["arrays"]["scale"]["data"][0] = 0.0
    with pytest.raises(ValueError, match=r"'scale' must be finite and > 0. Got 0.0 at index 0"):
        from_json(json.dumps(doc))


# ----------------------------------------------------------------------------------- more of what is checked
@pytest.mark.parametrize("change, match", [
    (lambda m, a: m["params"].update(n_particles=True), r"parameter 'n_particles' must be an int in \[1, 256\] or "
                                                        r"'auto'. Got True \(bool\)"),
    (lambda m, a: m["params"].update(max_leaves=10 ** 12), r"parameter 'max_leaves' must be an int in \[1, 4096\]"),
    (lambda m, a: m["params"].update(target="q"), r"'slots' must be a list of 2 slots \(target 'q'"),
    (lambda m, a: m.update(n_batches="1"), r"metadata field 'n_batches' must be an int in \[1, "),
    (lambda m, a: m.update(entropy="-5"), r"'entropy' must be a decimal int of 1 to 100 digits. Got '-5'"),
    (lambda m, a: m.update(surprise=1), r"the metadata field must be made of the known fields .* unknown field\(s\) "
                                        r"\['surprise'\]"),
    (lambda m, a: m["slots"][1].update(weight=1e300), r"slot 1 must be \{'kind': 'advantage', 'action': 0, "),
    (lambda m, a: m["env_info"].update(action_names=["x"]), r"'env_info' is not valid: action_names must have one"),
    (lambda m, a: a.update(junk=np.zeros(2)), r"the file's arrays must be the ones .* unexpected \['junk'\]"),
    (lambda m, a: a.pop("slot0/sse"), r"missing field 'slot0/sse'"),
    (lambda m, a: a.update({"slot1/parent": a["slot1/parent"] * 0}), r"slot1/parent\[0\] must be -1"),
    (lambda m, a: a.update({"slot1/tsplit": -a["slot1/tsplit"]}), r"'slot1/tsplit' must be a split time >= 0"),
    (lambda m, a: a.update({"slot1/cc": 2 * a["slot1/cc"]}), r"slot1/cc, ss, uu must be a unit vector"),
    (lambda m, a: a.update(pairs=a["pairs"][::-1].copy()),
     r"'pairs' must be the 3 pairs \(i, j\), i < j, of the 3 cut features. Got 3 other pairs"),
    (lambda m, a: a.update(lo=a["lo"].astype(str)), r"the array 'lo' must be of a numeric dtype. Got dtype <U"),
    (lambda m, a: a.update(pairs=a["pairs"].astype(float)), r"'pairs' must be of an integer dtype. Got dtype float64"),
    (lambda m, a: a.update(window_q=a["window_q"][:, :1].copy()), r"'window_q' must be of shape \('n', 'm'\) with "
                                                                   r"m = 2. Got shape \(500, 1\)"),
    (lambda m, a: a.update({"slot1/hx": np.where(np.arange(HULL_MAX) == 0, np.inf, a["slot1/hx"])}),
     r"slot1/hx must be finite within each hull's length"),
    (lambda m, a: a.update(scale=a["scale"] * 1e-310),
     r"the window scaled by 'lo' and 'scale' \(and the directions\) must be within \+-1e\+100. Got inf"),
    (lambda m, a: a.update(lo=a["lo"] + 1e120), r"must be within \+-1e\+100. Got 5.2\d*e\+119"),
    (lambda m, a: a.update(window_q=a["window_q"] * 1e299),  # (the next partial_fit divided by zero)
     r"every entry of 'window_q' must be finite and within \+-1e\+100"),
    (lambda m, a: m["params"].update(n_jobs=0), r"parameter 'n_jobs' must be an int in \[-1, 1024\] other than 0"),
    (lambda m, a: a.update(directions=np.ones((1, 3))),
     r"the array 'directions' must be at most 0 rows \(n_directions='auto'\)"),
])
def test_each_kind_of_defect_is_named(saved, tmp_path, change, match):
    _, path, _ = saved
    meta, arrays = _parts(path)
    change(meta, arrays)
    with pytest.raises(ValueError, match=match):
        QBSPForest.load(_write(tmp_path / "bad.npz", meta, arrays))


def test_a_header_that_claims_more_than_its_entry_holds_is_refused_before_reading(saved, tmp_path):
    """An .npy entry whose header declares 10^12 floats (8 TB) over a few bytes of data: refused from the
    header, before numpy would allocate the array."""
    _, path, _ = saved
    buf = io.BytesIO()
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(buf, "w") as dst:
        for info in src.infolist():
            if info.filename == "lo.npy":
                head = io.BytesIO()
                np.lib.format.write_array_header_1_0(head, {"descr": "<f8", "fortran_order": False,
                                                            "shape": (10 ** 12,)})
                dst.writestr("lo.npy", np.lib.format.MAGIC_PREFIX + b"\x01\x00" + head.getvalue()[8:] + b"\0" * 24)
            else:
                dst.writestr(info, src.read(info))
    (tmp_path / "liar.qbsp").write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match=r"entry 'lo': ValueError: its header declares 8000000000000 bytes of data"):
        qbsp_rl.load(tmp_path / "liar.qbsp")


def test_what_grows_faster_than_the_file_is_counted_before_it_is_built(saved, tmp_path):
    """200,000 features take 1.6 MB per array in the file, but their pairs would be 2 * 10^10: the pair count
    is compared with the file's pairs before any list of pairs is made."""
    _, path, _ = saved
    meta, arrays = _parts(path)
    c = 200_000
    meta["n_features"] = c
    arrays.update(lo=np.zeros(c), scale=np.ones(c), window_states=np.zeros((1, c)), window_q=np.zeros((1, 2)),
                  directions=np.zeros((0, c)))
    t0 = time.monotonic()
    with pytest.raises(ValueError, match=r"'pairs' must be the 19999900000 pairs \(i, j\), i < j, of the 200000"):
        QBSPForest.load(_write(tmp_path / "wide.npz", meta, arrays))
    assert time.monotonic() - t0 < 20


@pytest.mark.parametrize("offset, value, match", [
    (10, 97, r"NotImplementedError: That compression method is not supported"),  # compression method 97
    (8, 1, r"RuntimeError: File .* is encrypted"),                                 # the "encrypted" flag
])
def test_zip_entries_the_reader_cannot_open_are_value_errors(saved, tmp_path, offset, value, match):
    _, path, _ = saved
    raw = bytearray(path.read_bytes())
    at = raw.index(b"PK\x01\x02")  # the first entry's central directory record
    raw[at + offset] = value
    (tmp_path / "odd.qbsp").write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=match):
        qbsp_rl.load(tmp_path / "odd.qbsp")


def test_object_arrays_are_refused_without_unpickling(saved, tmp_path):
    _, path, _ = saved
    meta, arrays = _parts(path)
    arrays["lo"] = np.array([1, "a", None], dtype=object)
    np.savez(tmp_path / "pickle.npz", __meta__=np.array(json.dumps(meta)), **arrays)  # (savez pickles it)
    with pytest.raises(ValueError, match=r"entry 'lo': ValueError: object arrays are refused"):
        qbsp_rl.load(tmp_path / "pickle.npz")


def test_json_syntax_nesting_encoding_and_entries_are_value_errors(saved):
    f, _, _ = saved
    with pytest.raises(ValueError, match="Corrupted FlatForest JSON: RecursionError"):
        from_json('{"a": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(ValueError, match="Corrupted FlatForest JSON: not UTF-8"):
        from_json(b'{"format": "\xff"}')
    doc = json.loads(to_json(f))
    doc["arrays"]["left"]["data"][0] = 2 ** 40
    with pytest.raises(ValueError, match=r"every entry of array 'left' must be a number of dtype int32. "
                                         r"Got 1099511627776"):
        from_json(json.dumps(doc))
    doc = json.loads(to_json(f))
    doc["arrays"]["left"]["dtype"] = "V8"
    with pytest.raises(ValueError, match=r"array 'left''s dtype must be one of"):
        from_json(json.dumps(doc))
    doc = json.loads(to_json(f))
    doc["arrays"]["left"]["data"][0] = 0  # the root's child is the root
    with pytest.raises(ValueError, match=r"every entry of 'left' must be -1 or a node index in \[1, N\). Got 0"):
        from_json(json.dumps(doc))
    doc = json.loads(to_json(f))
    off = doc["arrays"]["tree_offset"]["data"]
    doc["arrays"]["left"]["data"][off[-2]] = 1  # the last tree's root points into the first tree
    with pytest.raises(ValueError, match=rf"left\[{off[-2]}\] must be children 1, 2 inside tree {len(off) - 2}"):
        from_json(json.dumps(doc))
    doc = json.loads(to_json(f))
    doc["env_info"] = 5
    with pytest.raises(ValueError, match="its 'env_info' is not valid"):
        from_json(json.dumps(doc))


def test_from_arrays_leaves_the_callers_arrays_as_they_were():
    flat = FlatForest(n_features=2, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[0, 0, 0],
                      f2=[1, 0, 0], w1=[1.0, 0, 0], w2=[0.5, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1, 0], [0, 1]],
                      bias=[0, 0], n_samples=[2, 1, 1], sse=[0, 0, 0], lo=[0, 0], scale=[1, 1],
                      tree_kind=("shared",), tree_action=[-1])
    meta, arrays = flat.to_arrays()
    arrays = {k: np.array(v) for k, v in arrays.items()}
    arrays["left"][0] = 5
    before = {k: v.copy() for k, v in arrays.items()}
    with pytest.raises(ValueError, match=r"every entry of 'left' must be -1 or a node index in \[1, N\). Got 5"):
        FlatForest.from_arrays(meta, arrays)
    assert all(np.array_equal(before[k], arrays[k]) for k in arrays) and meta["tree_kind"] == ["shared"]


# ----------------------------------------------------------------------------------- every format still loads
@pytest.mark.parametrize("version", [1, 2])
def test_fixture_files_of_formats_1_and_2_load_and_predict_as_saved(version):
    f = qbsp_rl.load(DATA / f"forest_v{version}.qbsp")
    want = np.load(DATA / f"forest_v{version}_expected.npz")
    np.testing.assert_array_equal(f.predict(want["X"]), want["P"])
    np.testing.assert_array_equal(f.act(want["X"]), want["A"])


def test_a_format_1_hull_past_its_pool_is_refused(tmp_path):
    meta, arrays = _parts(DATA / "forest_v1.qbsp")
    arrays["slot0/hoff"] = arrays["slot0/hoff"].copy()
    arrays["slot0/hoff"][0, 0] = arrays["slot0/poolx"].shape[0]
    with pytest.raises(ValueError, match=r"slot0/hoff \+ hlen must be within the vertex pool of 251"):
        qbsp_rl.load(_write(tmp_path / "v1.npz", meta, arrays))


def test_formats_3_and_4_from_the_current_writer_load_and_predict_as_saved(tmp_path):
    """Format 4 is the writer's (here with derived features); format 3 is it without them (no ``n_directions``,
    no ``directions``, nor the parameters that came with format 4), with its environment information."""
    X = np.random.default_rng(5).uniform(-1, 1, (400, 6))
    Q = np.stack([X[:, 0] + X[:, 1], X[:, 2] - X[:, 3], -X[:, 0] * X[:, 4]], 1)
    f4 = QBSPForest(3, seed=1, n_jobs=1, n_directions=2, **SMALL).partial_fit(X, Q)
    f4.save(tmp_path / "v4.qbsp")
    g4 = qbsp_rl.load(tmp_path / "v4.qbsp")
    assert g4.n_directions_ == 2
    np.testing.assert_array_equal(g4.predict(X), f4.predict(X))
    np.testing.assert_array_equal(g4.act(X), f4.act(X))

    f3 = QBSPForest(3, seed=1, n_jobs=1, n_directions=0, **SMALL).partial_fit(X, Q)
    f3.env_info = EnvInfo(env_id="Six-v0")
    f3.save(tmp_path / "now.qbsp")
    meta, arrays = _parts(tmp_path / "now.qbsp")
    del arrays["directions"]
    meta["version"] = 3
    for name in ("n_directions", "ranking_loss", "leaf_values"):
        del meta["params"][name]
    g3 = qbsp_rl.load(_write(tmp_path / "v3.npz", meta, arrays))
    assert g3.env_info.env_id == "Six-v0" and g3.n_directions == 0
    np.testing.assert_array_equal(g3.predict(X), f3.predict(X))
    # a format-4 file must hold what format 4 introduced
    meta["version"] = 4
    with pytest.raises(ValueError, match=r"the parameter 'ranking_loss' must be present"):
        qbsp_rl.load(_write(tmp_path / "v4bad.npz", meta, arrays))


def test_the_parameter_table_covers_every_forest_parameter():
    """A new QBSPForest parameter needs a row in _file_checks.PARAMS (what a file may hold for it)."""
    assert set(_file_checks.PARAMS) == set(QBSPForest(2).get_params())


def test_the_array_tables_cover_what_the_writers_write(saved):
    f, path, _ = saved
    _, arrays = _parts(path)
    names = {s.name for s in _file_checks.FOREST_ARRAYS} | {
        f"slot{i}/{s.name}" for i in range(len(f._slots)) for s in _file_checks.TREE_ARRAYS}
    assert set(arrays) <= names
    _, flat_arrays = f.flat().to_arrays()
    assert set(flat_arrays) <= {s.name for s in _file_checks.FLAT_ARRAYS}
