"""The one validation module (message form, TypeError vs ValueError) and qbsp_rl.load."""
import numpy as np
import pytest

import qbsp_rl
from qbsp_rl._validation import (InvalidParameterError, check_bool, check_callable, check_float, check_int,
                                 check_option, check_probability)


@pytest.mark.parametrize("value", ["3", 3.0, True, None, [3]])
def test_a_wrong_type_is_a_type_error(value):
    with pytest.raises(TypeError, match=r"^The 'n' parameter of f must be an int >= 1\. Got .* instead\.$") as exc:
        check_int(value, "n", "f", low=1)
    assert isinstance(exc.value, InvalidParameterError) and not isinstance(exc.value, ValueError)


@pytest.mark.parametrize("value", [0, -5, np.int64(0)])
def test_a_wrong_value_is_a_value_error(value):
    with pytest.raises(ValueError, match=r"^The 'n' parameter of f must be an int >= 1\. Got .* instead\.$") as exc:
        check_int(value, "n", "f", low=1)
    assert isinstance(exc.value, InvalidParameterError) and not isinstance(exc.value, TypeError)


def test_numpy_scalars_count_as_their_python_kinds_and_come_back_plain():
    assert type(check_int(np.int32(4), "n", "f", low=1)) is int
    assert type(check_float(np.float32(0.5), "x", "f", low=0, high=1)) is float
    assert check_bool(np.bool_(True), "b", "f") is True
    with pytest.raises(TypeError):
        check_float(True, "x", "f")  # a bool is never a number


def test_bounds_and_options():
    assert check_int(None, "n", "f", low=1, allow_none=True) is None
    with pytest.raises(ValueError, match=r"an int in \[1, 3\]\. Got 4"):
        check_int(4, "n", "f", low=1, high=3)
    with pytest.raises(ValueError, match="a finite float > 0. Got 0"):
        check_float(0, "t", "f", low=0, low_open=True)
    with pytest.raises(ValueError, match="finite"):
        check_float(float("inf"), "t", "f")
    with pytest.raises(ValueError, match=r"a float in \[0, 1\]\. Got 1.5"):
        check_probability(1.5, "p", "f")
    with pytest.raises(TypeError, match="one of \\('a', 'b'\\). Got 1"):
        check_option(1, "mode", "f", ("a", "b"))
    with pytest.raises(TypeError, match="a callable. Got 3"):
        check_callable(3, "cb", "f")


def test_every_entry_point_reports_the_same_mistake_the_same_way():
    from qbsp_rl.model.buffer import TransitionBuffer
    from qbsp_rl.online.teachers import CallableTeacher

    t = CallableTeacher(lambda s: s[:, :2], n_actions=2)
    for call, owner in ((lambda: qbsp_rl.distill(t, "CartPole-v1", batch_size=0), "distill"),
                        (lambda: qbsp_rl.evaluate(t, "CartPole-v1", n_episodes=0), "evaluate"),
                        (lambda: qbsp_rl.collect_states(t, "CartPole-v1", 0), "collect_states")):
        with pytest.raises(ValueError, match=f"parameter of {owner} must be an int >= 1. Got 0 instead."):
            call()
    with pytest.raises(ValueError, match="'capacity' parameter of TransitionBuffer must be an int >= 1. Got 0"):
        TransitionBuffer(0)


def test_load_opens_both_kinds_of_forest_file_and_says_what_is_wrong(tmp_path):
    export = pytest.importorskip("qbsp_rl.explain.export")
    rng = np.random.default_rng(0)
    X = rng.random((40, 3))
    forest = qbsp_rl.QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0)
    forest.partial_fit(X, np.stack([X[:, 0], 1 - X[:, 0]], 1))
    forest.save(tmp_path / "f.qbsp")
    export.to_json(forest, tmp_path / "f.json")
    for name in ("f.qbsp", "f.json"):
        loaded = qbsp_rl.load(tmp_path / name)
        np.testing.assert_array_equal(loaded.act(X), forest.act(X))
        np.testing.assert_array_equal(loaded.n_leaves, forest.n_leaves)
    assert isinstance(qbsp_rl.load(str(tmp_path / "f.json")), qbsp_rl.FlatForest)
    with pytest.raises(FileNotFoundError, match="which is not a file"):
        qbsp_rl.load(tmp_path / "missing.qbsp")
    (tmp_path / "junk.qbsp").write_bytes(b"not a forest")
    with pytest.raises(ValueError):
        qbsp_rl.load(tmp_path / "junk.qbsp")
    with pytest.raises(TypeError, match="'path' parameter of load"):
        qbsp_rl.load(3)
