"""Faults in a run lose nothing that was learnt: a teacher that raises or returns NaN mid-run, an interrupted save,
Ctrl-C in ``distill`` and in the SB3 callback. Each test asserts that the forest predicts exactly as it did
before the fault. (The killed Ray collector is in ``tests/test_ray.py``.)
"""
import os
import signal
import warnings

import numpy as np
import pytest

from qbsp_rl import QBSPForest, distill, load
from qbsp_rl.online import OnlineStep, TeacherFaultWarning
from qbsp_rl.online.teachers import CallableTeacher


@pytest.fixture(autouse=True)
def _ctrl_c_is_a_keyboard_interrupt():
    """A shell that starts the suite in the background sets SIGINT to "ignore" (POSIX), and these tests raise
    a real SIGINT: give every test Python's default handler, whatever the runner inherited."""
    previous = signal.getsignal(signal.SIGINT)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


TINY = dict(max_leaves=6, n_particles=2, n_stages=2, window=1_000)
PROBE = np.random.default_rng(0).uniform([-1, -1, -0.2, -1], [1, 1, 0.2, 1], size=(300, 4))
BATCH = 200


def push(s):
    lean = s[:, 2] + 0.5 * s[:, 3]
    return np.stack([-lean, lean], 1)


class Faulty:
    """A CartPole teacher that fails on chosen labelling calls (calls with a whole batch, not the acting ones).

    ``faults`` maps the index of a labelling call (0-based) to "raise", "nan" or "interrupt". Before each
    labelling call it records the forest's predictions, so a test can compare the forest before a fault with
    the forest that met the next batch.
    """

    def __init__(self, forest, faults):
        self.forest, self.faults = forest, dict(faults)
        self.calls = 0
        self.seen = []  # forest predictions on PROBE at each labelling call (None before the first fit)

    def __call__(self, s):
        if len(s) < BATCH // 2:  # acting: one state at a time
            return push(s)
        i = self.calls
        self.calls += 1
        fitted = getattr(self.forest, "n_features_in_", None) is not None
        self.seen.append(self.forest.predict(PROBE).copy() if fitted else None)
        fault = self.faults.get(i)
        if fault == "raise":
            raise RuntimeError("simulator connection lost")
        if fault == "interrupt":
            signal.raise_signal(signal.SIGINT)  # a real Ctrl-C, delivered while the teacher labels
        q = push(s)
        if fault == "nan":
            q[len(q) // 2, 1] = np.nan  # one bad row mid-batch
        return q


def _distill(teacher, forest, n_batches, **kw):
    return distill(CallableTeacher(teacher, n_actions=2), "CartPole-v1", forest, n_transitions=n_batches * BATCH,
                   batch_size=BATCH, mode="teacher", eval_every=None, progress=False, seed=0, **kw)


@pytest.mark.parametrize("fault", ["raise", "nan"])
def test_distill_rejects_a_faulty_teacher_batch_and_goes_on(fault):
    forest = QBSPForest(2, seed=0, **TINY)
    teacher = Faulty(forest, {2: fault})
    with pytest.warns(TeacherFaultWarning, match="rejected") as caught:
        out = _distill(teacher, forest, 5)
    reason = "RuntimeError: simulator connection lost" if fault == "raise" else "non-finite Q-values"
    assert any(reason in str(w.message) for w in caught)
    # the faulty batch (the 3rd) was not learnt; the 4 others were, and the run went to the end
    assert teacher.calls == 5 and forest.n_batches_ == 4 and out is forest
    # the forest that met the 4th batch is exactly the one that met the faulty 3rd
    np.testing.assert_array_equal(teacher.seen[3], teacher.seen[2])
    assert not np.array_equal(teacher.seen[2], teacher.seen[1])  # (learning does change it)


def test_a_teacher_that_keeps_failing_stops_the_run_with_the_forest_as_it_was():
    forest = QBSPForest(2, seed=0, **TINY)
    teacher = Faulty(forest, {1: "raise", 2: "nan", 3: "raise"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TeacherFaultWarning)
        with pytest.raises(RuntimeError, match="3 batches in a row were rejected"):
            _distill(teacher, forest, 6)
    assert forest.n_batches_ == 1
    np.testing.assert_array_equal(forest.predict(PROBE), teacher.seen[1])


def test_online_step_rejects_wrong_shapes_and_counts_rejections():
    step = OnlineStep(QBSPForest(2, seed=0, **TINY), max_rejects=2)
    X = np.random.default_rng(0).random((50, 4))
    step(X, push(X), step=50)
    before = step.forest.predict(PROBE)
    with pytest.warns(TeacherFaultWarning, match=r"Q-values of shape \(50, 3\), expected \(50, 2\)"):
        assert step.label_and_learn(lambda s: np.zeros((len(s), 3)), X, step=100) is None
    assert step.label_and_learn(push, X, step=150) is not None  # a good batch resets the count
    with pytest.warns(TeacherFaultWarning):
        step.label_and_learn(lambda s: 1 / 0, X, step=200)
    with pytest.raises(RuntimeError, match="2 batches in a row") as info:
        step.label_and_learn(lambda s: 1 / 0, X, step=250)
    assert isinstance(info.value.__cause__, ZeroDivisionError)
    assert [r["step"] for r in step.rejected] == [100, 200, 250] and step.n_fits == 2
    with pytest.raises(TypeError, match="'max_rejects' parameter of OnlineStep must be an int"):
        OnlineStep(max_rejects="3")
    assert before.shape == (300, 2)


def test_recorder_rejects_a_nan_batch_from_its_teacher_and_goes_on():
    torch = pytest.importorskip("torch")
    pytest.importorskip("torchrl")
    from tensordict import TensorDict

    from qbsp_rl.wrappers import QBSPRecorder

    rec = QBSPRecorder(QBSPForest(2, seed=0, **TINY), batch_size=100)
    rng = np.random.default_rng(0)

    def batch(nan=False):
        x = rng.uniform(-0.2, 0.2, size=(100, 4))
        q = push(x)
        if nan:
            q[37, 0] = np.nan
        return TensorDict(observation=torch.as_tensor(x, dtype=torch.float32),
                          action_value=torch.as_tensor(q, dtype=torch.float32), batch_size=[100])

    rec(batch())
    before = rec.forest.predict(PROBE)
    with pytest.warns(TeacherFaultWarning, match="non-finite Q-values"):
        rec(batch(nan=True))
    assert rec.n_fits == 1 and rec.n_rejected == 100 and rec.n_pending == 0
    np.testing.assert_array_equal(rec.forest.predict(PROBE), before)
    rec(batch())
    assert rec.n_fits == 2  # the run goes on


# ------------------------------------------------------------------------------------------- saving
class _CrashingFile:
    """A file object that fails after ``limit`` bytes: a crash (or Ctrl-C) in the middle of a save."""

    def __init__(self, fh, limit, exc):
        self._fh, self._left, self._exc = fh, limit, exc

    def write(self, b):
        if len(b) >= self._left:
            self._fh.write(bytes(b)[: self._left])
            raise self._exc
        self._left -= len(b)
        return self._fh.write(b)

    def __getattr__(self, name):
        return getattr(self._fh, name)


@pytest.mark.parametrize("exc", [OSError(28, "No space left on device"), KeyboardInterrupt()],
                         ids=["disk-full", "ctrl-c"])
def test_an_interrupted_save_leaves_the_previous_file_intact(tmp_path, monkeypatch, exc):
    import qbsp_rl._io as io_mod

    rng = np.random.default_rng(0)
    forest = QBSPForest(2, seed=0, **TINY)
    X = rng.uniform(-0.2, 0.2, size=(400, 4))
    forest.partial_fit(X[:200], push(X[:200]))
    path = tmp_path / "forest.qbsp"
    forest.save(path)
    saved_bytes, saved_pred = path.read_bytes(), forest.predict(PROBE)
    forest.partial_fit(X[200:], push(X[200:]))  # the forest moves on; the next save is interrupted

    real = io_mod.atomic_write

    def crashing(p, write):
        return real(p, lambda fh: write(_CrashingFile(fh, 2_000, exc)))

    monkeypatch.setattr("qbsp_rl.model._persist.atomic_write", crashing)
    with pytest.raises(type(exc)):
        forest.save(path)
    assert path.read_bytes() == saved_bytes  # the previous file, byte for byte
    np.testing.assert_array_equal(load(path).predict(PROBE), saved_pred)
    assert sorted(os.listdir(tmp_path)) == ["forest.qbsp"]  # no half-written temporary left behind


def _interrupt_fourth_fit(forest, monkeypatch):
    """A Ctrl-C inside the learner: the forest's 4th ``_fit_batch`` raises KeyboardInterrupt."""
    real, calls = forest._fit_batch, []

    def interrupted(*a, **k):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(forest, "_fit_batch", interrupted)


# ------------------------------------------------------------------------------------------- Ctrl-C
@pytest.mark.parametrize("where", ["labelling", "partial_fit"])
def test_ctrl_c_in_distill_returns_and_saves_the_last_good_forest(tmp_path, monkeypatch, where):
    forest = QBSPForest(2, seed=0, **TINY)
    teacher = Faulty(forest, {3: "interrupt"} if where == "labelling" else {})
    if where == "partial_fit":  # Ctrl-C in the middle of the 4th fit, inside the learner
        _interrupt_fourth_fit(forest, monkeypatch)
    path = tmp_path / "distilled.qbsp"
    with pytest.warns(RuntimeWarning, match="interrupted after 800 transitions; returning the last forest"):
        out = _distill(teacher, forest, 10, save_path=path)
    assert out is forest and forest.n_batches_ == 3
    # teacher.seen[3] is the forest after its 3rd fit, recorded when the 4th batch was labelled
    np.testing.assert_array_equal(out.predict(PROBE), teacher.seen[3])
    np.testing.assert_array_equal(load(path).predict(PROBE), teacher.seen[3])


def test_ctrl_c_before_the_first_fit_raises_and_saves_nothing(tmp_path):
    forest = QBSPForest(2, seed=0, **TINY)
    with pytest.raises(KeyboardInterrupt, match="before the first batch"):
        _distill(Faulty(forest, {0: "interrupt"}), forest, 3, save_path=tmp_path / "f.qbsp")
    assert not (tmp_path / "f.qbsp").exists()


@pytest.mark.slow
@pytest.mark.parametrize("where", ["env.step", "partial_fit"])
def test_ctrl_c_in_the_sb3_callback_stops_training_and_saves_the_last_good_forest(tmp_path, monkeypatch, where):
    gym = pytest.importorskip("gymnasium")
    sb3 = pytest.importorskip("stable_baselines3")
    from qbsp_rl.callbacks import QBSPDistillCallback

    class CtrlCAt(gym.Wrapper):
        """Delivers a real SIGINT from inside env.step at a chosen step (as a user's Ctrl-C would)."""

        def __init__(self, env, at):
            super().__init__(env)
            self.at, self.t = at, 0

        def step(self, action):
            self.t += 1
            if self.t == self.at:
                signal.raise_signal(signal.SIGINT)
            return self.env.step(action)

    at = 700 if where == "env.step" else None
    model = sb3.DQN("MlpPolicy", CtrlCAt(gym.make("CartPole-v1"), at or -1), learning_starts=100, train_freq=4,
                    policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    forest = QBSPForest(2, seed=0, **TINY)
    snapshots = []

    class Recording(QBSPDistillCallback):
        def _fit(self):
            super()._fit()
            snapshots.append(self.forest.predict(PROBE).copy())

    path = tmp_path / "cb.qbsp"
    cb = Recording(forest, batch_size=BATCH, save_path=path)
    if where == "partial_fit":  # Ctrl-C during the 4th fit, where no signal handler runs Python code
        _interrupt_fourth_fit(forest, monkeypatch)
    previous = signal.getsignal(signal.SIGINT)
    with pytest.warns(RuntimeWarning, match="QBSPDistillCallback interrupted"):
        model.learn(5_000, callback=cb)  # returns: training stopped cleanly, no KeyboardInterrupt
    assert cb.interrupted and model.num_timesteps < 5_000
    assert signal.getsignal(signal.SIGINT) is previous  # the user's own Ctrl-C handling is back
    assert cb.n_fits == 3 and forest.n_batches_ == 3
    if where == "env.step":
        assert model.num_timesteps == 700  # stopped at the step the Ctrl-C came in
    np.testing.assert_array_equal(cb.forest.predict(PROBE), snapshots[-1])
    np.testing.assert_array_equal(load(path).predict(PROBE), snapshots[-1])


def test_after_learn_fails_ctrl_c_is_a_keyboard_interrupt_again():
    gym = pytest.importorskip("gymnasium")
    sb3 = pytest.importorskip("stable_baselines3")
    from qbsp_rl.callbacks import QBSPDistillCallback

    class Broken(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            self.t = 0

        def step(self, action):
            self.t += 1
            if self.t == 50:
                raise RuntimeError("the simulator crashed")
            return self.env.step(action)

    model = sb3.DQN("MlpPolicy", Broken(gym.make("CartPole-v1")), learning_starts=100,
                    policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    with pytest.raises(RuntimeError, match="simulator crashed"):  # _on_training_end never runs
        model.learn(1_000, callback=QBSPDistillCallback(QBSPForest(2, seed=0, **TINY), batch_size=BATCH))
    with pytest.raises(KeyboardInterrupt):  # the callback's handler does not swallow a later Ctrl-C
        signal.raise_signal(signal.SIGINT)
