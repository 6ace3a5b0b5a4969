"""QBSPRecorder at its four attachment points, TorchRLTeacher, and TensorBoard read-back of the logger."""
import multiprocessing as mp

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from tensordict import TensorDict  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import LazyTensorStorage, ReplayBuffer  # noqa: E402
from torchrl.envs import Compose, GymEnv, SerialEnv, StepCounter, TransformedEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402
from torchrl.modules import MLP, QValueActor  # noqa: E402

from qbsp_rl import QBSPForest  # noqa: E402
from qbsp_rl.online import TeacherFaultWarning  # noqa: E402
from qbsp_rl.online.teachers import Teacher, as_teacher  # noqa: E402
from qbsp_rl.wrappers import QBSPActor, QBSPRecorder  # noqa: E402
from qbsp_rl.wrappers.torchrl import TorchRLTeacher  # noqa: E402

TINY = dict(max_leaves=8, n_particles=4, n_stages=3, window=600)


class SpyForest(QBSPForest):
    """The real forest, also keeping a copy of every batch it was fitted on."""

    def partial_fit(self, states, q_values):
        self.seen = getattr(self, "seen", []) + [(np.array(states), np.array(q_values))]
        return super().partial_fit(states, q_values)


def make_teacher(spec, seed=0):
    torch.manual_seed(seed)
    return QValueActor(MLP(in_features=4, out_features=2, num_cells=[16]), in_keys=["observation"], spec=spec)


@pytest.mark.parametrize("categorical", [False, True])
def test_env_transform_records_the_rollout_rows_and_declares_its_key(categorical):
    rec = QBSPRecorder(SpyForest(2, seed=0, **TINY), batch_size=50, prediction_key="qbsp_action_value")
    env = TransformedEnv(GymEnv("CartPole-v1", categorical_action_encoding=categorical), Compose(StepCounter(), rec))
    env.set_seed(0)
    check_env_specs(env)  # the rollout inside has no action_value: nothing is recorded
    assert rec.n_recorded == 0 and rec.frames_seen > 0
    assert "qbsp_action_value" in env.observation_spec.keys()
    teacher = make_teacher(env.action_spec)
    ro = env.rollout(120, teacher, break_when_any_done=False)  # autograd on: the recorder must detach
    assert rec.n_fits == 2 and rec.n_pending == 20 and rec.n_recorded == 120
    X = np.concatenate([x for x, _ in rec.forest.seen])
    Q = np.concatenate([q for _, q in rec.forest.seen])
    np.testing.assert_allclose(X, ro["observation"][:100].numpy(), atol=1e-6)
    np.testing.assert_allclose(Q, ro["action_value"][:100].detach().numpy(), atol=1e-6)
    # the written estimate is NaN before the first fit, then the forest's current prediction
    pred = ro["next", "qbsp_action_value"]
    assert torch.isnan(ro["qbsp_action_value"][0]).all()
    np.testing.assert_allclose(pred[-1].numpy(), rec.forest.predict(ro["next", "observation"][-1].numpy()), atol=1e-5)
    assert [h["step"] for h in rec.history][1] - [h["step"] for h in rec.history][0] == 50
    assert "mae" not in rec.history[0] and 0.0 <= rec.history[1]["agreement"] <= 1.0
    rec.flush()
    assert rec.n_fits == 3 and rec.n_pending == 0 and rec.history[-1]["rows"] == 20


def test_postproc_skips_random_warmup_frames():
    base = GymEnv("CartPole-v1")
    base.set_seed(1)
    rec = QBSPRecorder(SpyForest(2, seed=0, **TINY), batch_size=60)
    col = Collector(base, make_teacher(base.action_spec), frames_per_batch=40, total_frames=160,
                    init_random_frames=40, postproc=rec, auto_register_policy_transforms=False)
    batches = [b.clone() for b in col]
    col.shutdown()
    assert (batches[0]["action_value"] == 0).all()  # what a collector hands over during warm-up
    assert rec.frames_seen == 160 and rec.n_skipped == 40 and rec.n_recorded == 120 and rec.n_fits == 2
    Q = np.concatenate([q for _, q in rec.forest.seen])
    assert np.all(np.any(Q != 0, axis=1))
    np.testing.assert_allclose(Q, torch.cat([b["action_value"] for b in batches[1:]]).numpy(), atol=1e-6)


def test_replay_buffer_write_and_read_paths():
    base = GymEnv("CartPole-v1")
    base.set_seed(2)
    rb = ReplayBuffer(storage=LazyTensorStorage(500), batch_size=32)
    on_extend = QBSPRecorder(SpyForest(2, seed=0, **TINY), batch_size=50)
    rb.append_transform(on_extend, invert=True)
    col = Collector(base, make_teacher(base.action_spec), frames_per_batch=50, total_frames=100, replay_buffer=rb,
                    auto_register_policy_transforms=False)
    for _ in col:
        pass
    col.shutdown()
    assert len(rb) == 100 and on_extend.n_recorded == 100 and on_extend.n_fits == 2
    on_sample = QBSPRecorder(SpyForest(2, seed=0, **TINY), batch_size=32)
    rb.append_transform(on_sample)
    sample = rb.sample()
    assert on_sample.n_fits == 1 and on_extend.n_recorded == 100  # sampling does not re-record on extend's side
    np.testing.assert_allclose(on_sample.forest.seen[0][1], sample["action_value"].numpy(), atol=1e-6)


def test_teacher_mode_labels_student_rollouts():
    """DAgger in TorchRL terms: the forest acts, the recorder asks the teacher about every visited state."""
    env = GymEnv("CartPole-v1")
    env.set_seed(3)
    teacher = make_teacher(env.action_spec)
    forest = SpyForest(2, seed=0, **TINY)
    with torch.no_grad():
        warm = env.rollout(100, teacher, break_when_any_done=False)
    rec = QBSPRecorder(forest, batch_size=100, teacher=teacher)
    rec(warm)
    actor = QBSPActor(forest, env.action_spec)
    rec.on_fit = lambda r: actor.refresh()
    col = Collector(env, actor, frames_per_batch=100, total_frames=200, postproc=rec,
                    auto_register_policy_transforms=False)
    batches = [b.clone() for b in col]
    col.shutdown()
    assert rec.n_fits == 3 and rec.n_skipped == 0
    for (X, Q), b in zip(forest.seen[1:], batches):
        np.testing.assert_allclose(X, b["observation"].numpy(), atol=1e-6)
        with torch.no_grad():
            expected = teacher(TensorDict(observation=b["observation"], batch_size=b.batch_size))["action_value"]
        np.testing.assert_allclose(Q, expected.numpy(), atol=1e-5)  # teacher labels, not the actor's own values
        assert not np.allclose(Q, b["action_value"].numpy(), atol=1e-3)
    # on_fit refreshed the actor that the collector used: it now plays the latest trees
    np.testing.assert_allclose(actor.flat().predict(X), forest.predict(X))


def test_torchrl_teacher_adapter():
    env = GymEnv("CartPole-v1")
    actor = make_teacher(env.action_spec)
    teacher = TorchRLTeacher(actor)
    assert teacher.n_actions == 2 and isinstance(teacher, Teacher)
    assert isinstance(as_teacher(actor), TorchRLTeacher)
    X = np.random.default_rng(0).normal(size=(6, 4))
    with torch.no_grad():
        ref = actor(TensorDict(observation=torch.as_tensor(X, dtype=torch.float32), batch_size=[6]))["action_value"]
    q = teacher.q_values(X)
    assert q.dtype == np.float64 and q.shape == (6, 2)
    np.testing.assert_allclose(q, ref.numpy(), atol=1e-6)
    # one state against the batch's first row: the network runs in float32, and with more than one torch
    # thread a batch of 6 and a single row may take different matmul kernels (1 ulp apart, seen: 1.3e-7)
    np.testing.assert_allclose(teacher.q_values(X[0]), q[0], rtol=1e-6)
    from tensordict.nn import TensorDictModule

    bare = TensorDictModule(lambda o: o[..., :3], in_keys=["observation"], out_keys=["action_value"])
    with pytest.raises(TypeError, match="pass n_actions="):
        TorchRLTeacher(bare)
    with pytest.raises(ValueError, match=r"shape \(6, 2\). Got \(6, 3\)"):
        TorchRLTeacher(bare, n_actions=2).q_values(X)
    with pytest.raises(TypeError, match=r"needs a Q-value module that writes 'q' .* Got QValueActor writing "
                                        r"\['action', 'action_value', 'chosen_action_value'\]"):
        TorchRLTeacher(actor, action_value_key="q")  # pre-flight: refused when built, not at the first label
    with pytest.raises(ValueError, match="n_actions=3 but the module's action spec has 2"):
        TorchRLTeacher(actor, n_actions=3)


def test_tensorboard_logger_read_back(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from torchrl.record.loggers import TensorboardLogger

    logger = TensorboardLogger(exp_name="distill_test", log_dir=str(tmp_path))
    base = GymEnv("CartPole-v1")
    base.set_seed(4)
    rec = QBSPRecorder(QBSPForest(2, seed=0, **TINY), batch_size=50, logger=logger)
    col = Collector(base, make_teacher(base.action_spec), frames_per_batch=50, total_frames=150, postproc=rec,
                    auto_register_policy_transforms=False)
    for _ in col:
        pass
    col.shutdown()
    logger.experiment.flush()
    acc = EventAccumulator(logger.log_dir)
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    assert {"distill/mae", "distill/rmse", "distill/agreement", "distill/n_leaves", "distill/fit_seconds"} <= tags
    mae = acc.Scalars("distill/mae")
    assert [e.step for e in mae] == [h["step"] for h in rec.history[1:]] == [100, 150]
    np.testing.assert_allclose([e.value for e in mae], [h["mae"] for h in rec.history[1:]], rtol=1e-6)
    leaves = acc.Scalars("distill/n_leaves")
    assert [e.value for e in leaves] == pytest.approx([h["n_leaves"] for h in rec.history], rel=1e-6)


def _call_in_child(rec, td, queue):
    try:
        rec(td)
        queue.put("no error")
    except RuntimeError as exc:
        queue.put(str(exc))


def test_recorder_rejects_bad_input_and_misplacement():
    with pytest.raises(ValueError, match="'batch_size' parameter of QBSPRecorder must be an int >= 1. Got 0"):
        QBSPRecorder(batch_size=0)
    with pytest.raises(ValueError, match="Conflicting numbers of actions"):
        QBSPRecorder(QBSPForest(2), n_actions=3)
    with pytest.raises(ValueError, match="prediction_key needs the number of actions"):
        QBSPRecorder(prediction_key="q")
    with pytest.raises(TypeError, match="'logger' parameter of QBSPRecorder must be a log directory"):
        QBSPRecorder(n_actions=2, logger=object())
    rec = QBSPRecorder(QBSPForest(2, seed=0, **TINY), batch_size=10)
    bad = TensorDict(observation=torch.ones(4, 3), action_value=torch.tensor([[1.0, float("nan")]] * 4),
                     batch_size=[4])
    with pytest.warns(TeacherFaultWarning, match="non-finite Q-values"):  # a teacher fault: rejected, run goes on
        rec(bad)
    assert rec.n_pending == 0 and rec.n_rejected == 4
    with pytest.raises(ValueError, match="Expected Q-vectors of 2 actions. Got 3"):
        rec(TensorDict(observation=torch.ones(4, 3), action_value=torch.ones(4, 3), batch_size=[4]))
    assert rec.n_pending == 0 and rec.forest.n_actions == 2
    # inside batched-env workers the recorder refuses to run (it would never see action_value there)
    with pytest.raises(RuntimeError, match="cannot live inside a SerialEnv/ParallelEnv worker"):
        SerialEnv(2, lambda: TransformedEnv(GymEnv("CartPole-v1"), QBSPRecorder(n_actions=2))).reset()
    # a copy in another process (e.g. a collector worker) refuses to learn where nobody sees it
    ctx = mp.get_context("fork")
    queue = ctx.Queue()
    td = TensorDict(observation=torch.ones(2, 3), action_value=torch.ones(2, 2), batch_size=[2])
    child = ctx.Process(target=_call_in_child, args=(rec, td, queue))
    child.start()
    msg = queue.get(timeout=60)
    child.join(timeout=60)
    assert "was created in process" in msg


@pytest.mark.parametrize("prediction_key", [None, "qbsp_action_value"])
def test_check_env_specs_passes_in_every_configuration(prediction_key):
    # TorchRL's own checker, with the recorder labelling by itself (so its rollout is recorded and fitted on)
    env = TransformedEnv(GymEnv("CartPole-v1"), Compose(StepCounter()))
    teacher = make_teacher(env.action_spec)
    rec = QBSPRecorder(QBSPForest(2, seed=0, **TINY), batch_size=2, teacher=teacher, prediction_key=prediction_key)
    env = TransformedEnv(GymEnv("CartPole-v1"), Compose(StepCounter(), rec))
    env.set_seed(0)
    check_env_specs(env)
    assert rec.n_recorded > 0 and rec.n_fits >= 1
    check_env_specs(env)  # again with a fitted forest: the written predictions are real numbers now
    if prediction_key is not None:
        td = env.reset()
        assert torch.isfinite(td[prediction_key]).all()
