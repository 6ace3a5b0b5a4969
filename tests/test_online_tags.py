"""One online step under every entry point: the same data gives the same TensorBoard tags with the same values.

distill, the SB3 callback, the TorchRL recorder and RecordTeacher are each fed the *same* sequence of states
(an env that replays them whatever the action) labelled by the *same* frozen DQN, into forests with the same
seed. Their TensorBoard logs are read back and compared tag by tag, value by value.
"""
import gymnasium as gym
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("stable_baselines3")
ea = pytest.importorskip("tensorboard.backend.event_processing.event_accumulator")
from stable_baselines3 import DQN  # noqa: E402

from qbsp_rl import QBSPForest, collect_states, distill  # noqa: E402
from qbsp_rl.online.teachers import CallableTeacher, SB3Teacher  # noqa: E402

pytestmark = pytest.mark.slow  # four end-to-end runs (about 15 s on 2 cores)
torch.set_num_threads(1)
TINY = dict(max_leaves=8, n_particles=4, n_stages=3, window=1000)
N, BATCH = 600, 200
SHARED = ("rows", "mae", "rmse", "agreement", "n_leaves", "n_leaves_max", "n_leaves_total")


class ReplayEnv(gym.Env):
    """Emits a fixed sequence of observations whatever the action; never ends."""

    def __init__(self, states):
        self.states = np.asarray(states, dtype=np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (self.states.shape[1],), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.states[0], {}

    def step(self, action):
        self.t += 1
        return self.states[self.t % len(self.states)], 0.0, False, False, {}


@pytest.fixture(scope="module")
def data():
    pd = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), 2)
    X, _ = collect_states(pd, "CartPole-v1", N + 50, seed=0)
    X = X.astype(np.float32).astype(np.float64)  # exact in SB3's float32 buffers too
    model = DQN("MlpPolicy", ReplayEnv(X), seed=0, device="cpu", policy_kwargs={"net_arch": [16]})
    return X, model


def _scalars(logdir):
    acc = ea.EventAccumulator(str(logdir), size_guidance={ea.SCALARS: 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]
            if tag.startswith("distill/")}


def _via_distill(X, model, logdir):
    distill(model, ReplayEnv(X), QBSPForest(2, seed=0, **TINY), n_transitions=N, batch_size=BATCH, mode="teacher",
            eval_every=None, logger=str(logdir), progress=False)


def _via_callback(X, model, logdir):
    from stable_baselines3.common.logger import configure

    from qbsp_rl.callbacks import QBSPDistillCallback

    model.set_logger(configure(str(logdir), ["tensorboard"]))
    cb = QBSPDistillCallback(QBSPForest(2, seed=0, **TINY), batch_size=BATCH, freeze_teacher=True, epsilon=0.0)
    model.learn(N, callback=cb, reset_num_timesteps=True)
    model.logger.close()


def _via_recorder(X, model, logdir):
    pytest.importorskip("torchrl")
    from tensordict import TensorDict
    from torchrl.record.loggers import TensorboardLogger

    from qbsp_rl.wrappers import QBSPRecorder

    logger = TensorboardLogger(exp_name="rec", log_dir=str(logdir))
    rec = QBSPRecorder(QBSPForest(2, seed=0, **TINY), batch_size=BATCH, logger=logger)
    Q = SB3Teacher(model).q_values(X[:N])
    for i in range(0, N, 100):
        rec(TensorDict(observation=torch.as_tensor(X[i:i + 100]), action_value=torch.as_tensor(Q[i:i + 100]),
                       batch_size=[100]))
    logger.experiment.flush()
    return logger.log_dir


def _via_record_teacher(X, model, logdir):
    from qbsp_rl.wrappers import RecordTeacher

    env = RecordTeacher(ReplayEnv(X), model, QBSPForest(2, seed=0, **TINY), batch_size=BATCH, logger=str(logdir))
    env.reset(seed=0)
    for _ in range(N - 1):
        env.step(0)
    env.close()


@pytest.fixture(scope="module")
def logs(data, tmp_path_factory):
    X, model = data
    out = {}
    for name, run in (("distill", _via_distill), ("callback", _via_callback), ("recorder", _via_recorder),
                      ("record_teacher", _via_record_teacher)):
        logdir = tmp_path_factory.mktemp(name)
        out[name] = _scalars(run(X, model, logdir) or logdir)
    return out


@pytest.mark.parametrize("entry", ["distill", "callback", "recorder", "record_teacher"])
def test_each_entry_point_logs_the_shared_tags(logs, entry):
    tags = logs[entry]
    assert {f"distill/{m}" for m in SHARED} <= set(tags)
    assert [s for s, _ in tags["distill/n_leaves"]] == [200, 400, 600]  # one point per fit, x = states seen
    assert [s for s, _ in tags["distill/mae"]] == [400, 600]  # prequential: from the second fit on
    assert [v for _, v in tags["distill/rows"]] == [BATCH] * 3


@pytest.mark.parametrize("entry", ["callback", "recorder", "record_teacher"])
def test_same_data_same_values_as_distill(logs, entry):
    for m in SHARED:
        tag = f"distill/{m}"
        got, want = logs[entry][tag], logs["distill"][tag]
        assert [s for s, _ in got] == [s for s, _ in want], (entry, tag)
        assert [v for _, v in got] == pytest.approx([v for _, v in want], rel=1e-6), (entry, tag)


def test_n_leaves_means_leaves_per_action(data, tmp_path):
    X, model = data
    forest = QBSPForest(2, seed=0, **TINY)
    distill(model, ReplayEnv(X), forest, n_transitions=N, batch_size=BATCH, mode="teacher", eval_every=None,
            logger=str(tmp_path), progress=False)
    tags = _scalars(tmp_path)
    assert tags["distill/n_leaves"][-1][1] == pytest.approx(float(np.mean(forest.n_leaves)))
    assert tags["distill/n_leaves_max"][-1][1] == pytest.approx(float(np.max(forest.n_leaves)))
    assert tags["distill/n_leaves_total"][-1][1] == forest.n_leaves_total
