"""QBSPForest's interface: prediction shapes and the flat view, batch and parameter validation, the "auto"
settings resolved at the first batch, environment information, save/load and the older file formats. How the
forest fits is tested in test_forest.py; both use SMALL and toy from _support.py."""
import numpy as np
import pytest

from qbsp_rl import NotFittedError, QBSPForest
from tests._support import SMALL, toy


@pytest.fixture(scope="module")
def fitted():
    X, Q = toy(1200)
    f = QBSPForest(2, seed=1, **SMALL)
    f.partial_fit(X[:600], Q[:600]).partial_fit(X[600:], Q[600:])
    return f, X, Q


def _state(f):
    fl = f.flat()
    return (fl.left.copy(), fl.w1.copy(), fl.b.copy(), fl.value.copy(), f._window.states.copy(),
            f._n_batches, f.budget_)


def _same(a, b):
    return all(np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y for x, y in zip(a, b))


def test_shapes_single_state_and_ties(fitted):
    f, X, _ = fitted
    assert f.predict(X[0]).shape == (2,)
    assert isinstance(f.act(X[0]), int)
    assert f.act(X[:7]).shape == (7,)
    assert np.array_equal(f.act(X), np.argmax(f.predict(X), axis=1))
    assert f.n_leaves.shape == (2,) and f.n_leaves_total >= f.n_leaves.sum()


def test_flat_view_matches_stored_trees(fitted):
    """Prediction through the raw-unit flat view equals routing the scaled states through the trees."""
    f, X, _ = fitted
    Xs = (X - f._lo) / f._scale
    manual = np.zeros((len(X), 2))
    for s in f._slots:
        leaves = s.tree.leaves_of(np.ascontiguousarray(Xs), f._pairs)
        manual += s.weight * (s.tree.mu[leaves] @ s.amap)
    np.testing.assert_allclose(f.predict(X), manual, rtol=0, atol=1e-9)


def _with_nan_state(X, Q):
    X = X.copy()
    X[0, 0] = np.nan
    return X, Q


@pytest.mark.parametrize("bad,exc,match", [
    (_with_nan_state, ValueError, "states must be finite"),
    (lambda X, Q: (X, np.where(np.arange(Q.size).reshape(Q.shape) == 3, np.inf, Q)), ValueError,
     "q_values must be finite"),
    (lambda X, Q: (X[:, :2], Q), ValueError, "must have 3 features"),
    (lambda X, Q: (X[None], Q), ValueError, "2-D array"),
    (lambda X, Q: (X, Q[:, :1]), ValueError, "n_actions=2 columns"),
    (lambda X, Q: (X[:-1], Q), ValueError, "same number of rows"),
    (lambda X, Q: (X.astype(str), Q), TypeError, "numeric"),
])
def test_bad_batches_raise_and_change_nothing(fitted, bad, exc, match):
    f, X, Q = fitted
    before = _state(f)
    args = bad(X[:50].copy(), Q[:50].copy())
    with pytest.raises(exc, match=match):
        f.partial_fit(*args)
    assert _same(before, _state(f))


def test_empty_batch_is_a_noop(fitted):
    f, _, _ = fitted
    before = _state(f)
    f.partial_fit(np.empty((0, 3)), np.empty((0, 2)))
    assert _same(before, _state(f))


@pytest.mark.parametrize("kw,match", [
    ({"n_particles": 0}, r"The 'n_particles' parameter of QBSPForest must be an int >= 1. Got 0 instead."),
    ({"n_particles": "many"}, r"The 'n_particles' parameter of QBSPForest must be an int >= 1 or 'auto'. Got 'many'"),
    ({"target": "value"}, r"The 'target' parameter of QBSPForest must be one of"),
    ({"ranking_weight": 1.5}, r"The 'ranking_weight' parameter of QBSPForest must be a float in \[0, 1\]"),
    ({"max_leaves": None}, r"The 'max_leaves' parameter of QBSPForest must be an int >= 1 when 'budget' is None"),
    ({"budget": -1.0}, r"The 'budget' parameter of QBSPForest must be a finite float > 0"),
    ({"ranking_loss": "hinge"}, r"The 'ranking_loss' parameter of QBSPForest must be one of"),
    ({"leaf_values": "mean"}, r"The 'leaf_values' parameter of QBSPForest must be one of"),
])
def test_invalid_parameters_one_message_form(kw, match):
    X, Q = toy(50)
    with pytest.raises(ValueError, match=match):
        QBSPForest(2, **{**SMALL, **kw}).partial_fit(X, Q)


@pytest.mark.parametrize("kw,match", [
    ({"window": 2.5}, r"The 'window' parameter of QBSPForest must be an int >= 1. Got 2.5 instead."),
    ({"n_particles": True}, r"The 'n_particles' parameter of QBSPForest must be an int >= 1"),
    ({"ranking_weight": "0.5"}, r"The 'ranking_weight' parameter of QBSPForest must be a float in \[0, 1\]"),
    ({"target": 1}, r"The 'target' parameter of QBSPForest must be one of"),
])
def test_wrong_parameter_types_raise_type_error(kw, match):
    """The library-wide rule (qbsp_rl._validation): a wrong type is a TypeError, with the same message form."""
    from qbsp_rl._validation import InvalidParameterError

    X, Q = toy(50)
    with pytest.raises(TypeError, match=match) as info:
        QBSPForest(2, **{**SMALL, **kw}).partial_fit(X, Q)
    assert isinstance(info.value, InvalidParameterError)


def test_auto_particles_follow_the_proposal():
    """n_particles="auto": one free particle with the posterior proposal, the paper's 20 with the prior;
    the setting is kept as given (and saved as such)."""
    assert QBSPForest(2)._resolve_particles() == 1
    assert QBSPForest(2, proposal="prior")._resolve_particles() == 20
    assert QBSPForest(2, n_particles=3, proposal="prior")._resolve_particles() == 3
    assert QBSPForest(2).get_params()["n_particles"] == "auto"


def test_auto_candidates_spend_about_96_per_leaf(tmp_path):
    """n_candidates="auto" (the default) is floor(96 / P) angles per pair clipped to [4, 16], for
    P = c (c - 1) / 2 pairs of the c features the cuts read (raw and derived); the fit uses exactly that,
    and "auto" is what is saved."""
    resolved = {}
    for d in (2, 3, 4, 5, 6, 7, 8):
        X, Q = toy(300, d=d)
        resolved[d] = QBSPForest(2, seed=0, n_directions=0, **SMALL).partial_fit(X, Q).n_candidates_
    assert resolved == {2: 16, 3: 16, 4: 16, 5: 9, 6: 6, 7: 4, 8: 4}
    X, Q = toy(300, d=5)  # "auto" adds no derived feature below six features
    assert QBSPForest(2, seed=0, **SMALL).partial_fit(X, Q).n_candidates_ == 9
    X, Q = toy(300, d=6)  # two actions: one derived feature, so 7 features, 21 pairs
    f = QBSPForest(2, seed=0, **SMALL).partial_fit(X, Q)
    assert f.n_directions_ == 1 and f.n_candidates_ == 4
    X, Q = toy(400, d=2)
    auto = QBSPForest(2, seed=3, **SMALL).partial_fit(X, Q)
    same = QBSPForest(2, seed=3, n_candidates=16, **SMALL).partial_fit(X, Q)
    four = QBSPForest(2, seed=3, n_candidates=4, **SMALL).partial_fit(X, Q)
    assert np.array_equal(auto.predict(X), same.predict(X))
    assert not np.array_equal(auto.predict(X), four.predict(X))
    assert four.n_candidates_ == 4 and QBSPForest(2, n_candidates=7).get_params()["n_candidates"] == 7
    auto.save(tmp_path / "auto.qbsp")
    again = QBSPForest.load(tmp_path / "auto.qbsp")
    assert again.n_candidates == "auto" and again.n_candidates_ == 16
    assert np.array_equal(again.predict(X), auto.predict(X))
    with pytest.raises(ValueError, match=r"The 'n_candidates' parameter of QBSPForest must be an int >= 1 or 'auto'. Got 'many'"):
        QBSPForest(2, n_candidates="many").partial_fit(X, Q)
    with pytest.raises(ValueError, match=r"The 'n_candidates' parameter of QBSPForest must be an int >= 1. Got 0"):
        QBSPForest(2, n_candidates=0).partial_fit(X, Q)
    with pytest.raises(NotFittedError):
        QBSPForest(2).n_candidates_


def test_env_info_is_saved_checked_and_reloaded(tmp_path):
    from qbsp_rl.env_info import EnvInfo

    X, Q = toy(200)
    f = QBSPForest(2, **SMALL)
    assert f.env_info.is_empty
    info = EnvInfo(env_id="Toy-v0", feature_names=("a", "b", "c"), action_names=("left", "right"),
                   observation_shape=(3,), observation_low=(-1.0, -np.inf, 0.0),
                   observation_high=(1.0, np.inf, 2.0))
    f.env_info = info
    f.partial_fit(X, Q)
    f.save(tmp_path / "f.qbsp")
    g = QBSPForest.load(tmp_path / "f.qbsp")
    assert g.env_info == info
    assert g.env_info.bounds()[1][1] == np.inf
    with pytest.raises(ValueError, match="one name per action"):
        g.env_info = info.replace(action_names=("a", "b", "c"))
    with pytest.raises(ValueError, match="describes 2 features, but the forest has 3"):
        g.env_info = {"feature_names": ["u", "v"]}
    assert g.env_info == info  # a rejected assignment changes nothing
    h = QBSPForest(2, **SMALL)
    h.env_info = {"feature_names": ["u", "v"]}
    before = h.get_params()
    with pytest.raises(ValueError, match="describes 2 features"):
        h.partial_fit(X, Q)
    assert getattr(h, "flat_", None) is None and h.get_params() == before


@pytest.mark.parametrize("kw,match", [
    ({"feature_names": "abc"}, "sequence of str"),
    ({"feature_names": ("a", "a")}, "distinct"),
    ({"observation_low": (0.0, np.nan)}, "NaN"),
    ({"observation_shape": (3,), "feature_names": ("a", "b")}, r"one entry per feature \(3\)"),
    ({"observation_low": (1.0,), "observation_high": (0.0,)}, "<= observation_high"),
])
def test_env_info_rejects_inconsistent_fields(kw, match):
    from qbsp_rl.env_info import EnvInfo

    with pytest.raises((TypeError, ValueError), match=match):
        EnvInfo(**kw)


def test_structural_parameters_are_frozen_after_fit():
    X, Q = toy(200)
    f = QBSPForest(2, seed=0, **SMALL).partial_fit(X, Q)
    f.target = "q"
    with pytest.raises(ValueError, match="'target' parameter of QBSPForest cannot change"):
        f.partial_fit(X, Q)


def test_not_fitted():
    f = QBSPForest(2)
    with pytest.raises(NotFittedError, match="not fitted"):
        f.predict(np.zeros(3))
    with pytest.raises(NotFittedError):
        f.flat()


def test_save_load_roundtrip_and_identical_continuation(tmp_path, fitted):
    f, X, Q = fitted
    path = tmp_path / "forest.qbsp"
    f.save(path)
    g = QBSPForest.load(path)
    np.testing.assert_array_equal(f.predict(X), g.predict(X))
    assert g.get_params() == f.get_params()
    X2, Q2 = toy(300, seed=9)
    f2 = QBSPForest.load(path)  # a fresh copy of f, so the fixture stays untouched
    f2.partial_fit(X2, Q2)
    g.partial_fit(X2, Q2)
    np.testing.assert_array_equal(f2.predict(X), g.predict(X))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["forest.qbsp"]  # no temporary file left


def test_load_rejects_corrupted_truncated_newer(tmp_path, fitted):
    import json
    import zipfile

    f, _, _ = fitted
    good = tmp_path / "f.qbsp"
    f.save(good)
    raw = good.read_bytes()
    (tmp_path / "trunc.qbsp").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="not a readable qbsp-rl forest file"):
        QBSPForest.load(tmp_path / "trunc.qbsp")
    (tmp_path / "junk.qbsp").write_bytes(b"not a zip at all")
    with pytest.raises(ValueError, match="not a readable qbsp-rl forest file"):
        QBSPForest.load(tmp_path / "junk.qbsp")
    # a file from a newer format version
    with np.load(good, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["__meta__"]))
    meta["version"] = 99
    arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "newer.npz", **arrays)
    with pytest.raises(ValueError, match="newer qbsp-rl"):
        QBSPForest.load(tmp_path / "newer.npz")
    # a zip without our metadata
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as z:
        z.writestr("x.txt", "hello")
    with pytest.raises(ValueError, match="qbsp-rl forest file"):
        QBSPForest.load(tmp_path / "other.zip")


def test_format_2_files_load_and_predict_as_saved():
    """A forest saved by format 2 (no environment information) loads, predicts exactly what it predicted then,
    knows nothing of its environment, and goes on learning."""
    import pathlib

    data = pathlib.Path(__file__).parent / "data"
    f = QBSPForest.load(data / "forest_v2.qbsp")
    want = np.load(data / "forest_v2_expected.npz")
    np.testing.assert_array_equal(f.predict(want["X"]), want["P"])
    np.testing.assert_array_equal(f.act(want["X"]), want["A"])
    assert f.env_info.is_empty and f.proposal == "posterior"
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (100, 3))
    f.partial_fit(X, np.stack([X[:, 0], -X[:, 0]], 1))
    assert f.n_batches_ == 2


def test_format_1_files_load_and_predict_as_saved():
    """A forest saved by qbsp-rl 0.1 (format 1: one hull pool per tree) loads, predicts exactly what it
    predicted then, keeps the prior proposal it was trained with, and goes on learning."""
    import pathlib

    data = pathlib.Path(__file__).parent / "data"
    f = QBSPForest.load(data / "forest_v1.qbsp")
    want = np.load(data / "forest_v1_expected.npz")
    np.testing.assert_array_equal(f.predict(want["X"]), want["P"])
    np.testing.assert_array_equal(f.act(want["X"]), want["A"])
    assert f.proposal == "prior"
    rng = np.random.default_rng(1)
    X = rng.uniform(-1, 1, (100, 3))
    f.partial_fit(X, np.stack([X[:, 0], -X[:, 0]], 1))
    assert f.n_batches_ == 2


def test_auto_max_leaves_grows_with_the_features_and_caps_the_trees():
    """``max_leaves="auto"`` (the default) is max(32, 8 d), fixed at the first batch and saved with the forest."""
    X3, Q3 = toy(300, d=3)
    f3 = QBSPForest(2, n_particles=2, n_stages=2, window=600, seed=0).partial_fit(X3, Q3)
    assert f3.max_leaves == "auto" and f3.max_leaves_ == 32
    X6, Q6 = toy(300, d=6)
    f6 = QBSPForest(2, n_particles=2, n_stages=2, window=600, seed=0).partial_fit(X6, Q6)
    assert f6.max_leaves_ == 48 and np.all(f6.n_leaves <= 48)
    assert QBSPForest(2, max_leaves=5, **{k: v for k, v in SMALL.items() if k != "max_leaves"}).partial_fit(
        X6, Q6).max_leaves_ == 5
    with pytest.raises(ValueError, match=r"The 'max_leaves' parameter of QBSPForest must be an int >= 1, 'auto' or None"):
        QBSPForest(2, max_leaves="many").partial_fit(X3, Q3)
    with pytest.raises(NotFittedError):
        QBSPForest(2).max_leaves_


def test_format_3_files_without_derived_features_load_with_none(tmp_path):
    """A format-3 file (before derived features: no ``n_directions`` parameter, no ``directions`` array) loads
    as a forest on the raw features that predicts what it predicted and goes on learning without any."""
    import json

    X, Q = toy(900, seed=4)
    f = QBSPForest(2, seed=2, n_directions=0, **SMALL).partial_fit(X[:600], Q[:600])
    f.save(tmp_path / "now.qbsp")
    with np.load(tmp_path / "now.qbsp", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "directions"}
    meta = json.loads(str(arrays["__meta__"]))
    meta["version"] = 3
    del meta["params"]["n_directions"]
    arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "v3.npz", **arrays)
    old = QBSPForest.load(tmp_path / "v3.npz")
    assert old.n_directions == 0 and old.flat().n_directions == 0
    np.testing.assert_array_equal(old.predict(X), f.predict(X))
    old.partial_fit(X[600:], Q[600:])
    assert old._directions.shape == (0, 3) and old.n_batches_ == 2
