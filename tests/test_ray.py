"""Ray collection on a local Ray cluster started here (2 CPUs, 2 collectors): the forest learns on the learner,
the frames counted match, the actor's trees reach the workers through TorchRL's weight sync, a killed
collector is replaced or the run stops with the forest intact and saved, and Ray is shut down.
"""
import time
import warnings

import numpy as np
import pytest

pytest.importorskip("torchrl")
ray = pytest.importorskip("ray")

from tensordict.nn import TensorDictModule, TensorDictSequential  # noqa: E402
from torchrl.collectors.distributed import RayCollector  # noqa: E402
from torchrl.envs import GymEnv  # noqa: E402

from qbsp_rl import QBSPForest, load  # noqa: E402
from qbsp_rl.online.teachers import CallableTeacher  # noqa: E402
from qbsp_rl.wrappers.torchrl import QBSPActor, QBSPRecorder, WorkerLostWarning, distill_collector  # noqa: E402

pytestmark = pytest.mark.slow

TINY = dict(max_leaves=6, n_particles=2, n_stages=2, window=1_000)
PROBE = np.random.default_rng(0).uniform([-1, -1, -0.2, -1], [1, 1, 0.2, 1], size=(500, 4))


def push_q(s):
    """A CartPole teacher that pushes the pole back up (torch or numpy, any leading shape)."""
    lean = s[..., 2] + 0.5 * s[..., 3]
    return np.stack([-lean, lean], -1) if isinstance(s, np.ndarray) else __import__("torch").stack([-lean, lean], -1)


TEACHER = CallableTeacher(push_q, n_actions=2)


def make_env():
    return GymEnv("CartPole-v1")


@pytest.fixture(scope="module")
def cluster():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False)
    try:
        yield
    finally:
        ray.shutdown()
    assert not ray.is_initialized()


def _factory(policy, made, *, frames_per_batch=200):
    def make(frames):
        c = RayCollector([make_env] * 2, policy, frames_per_batch=frames_per_batch, total_frames=frames, sync=True,
                         remote_configs={"num_cpus": 1}, collector_kwargs={"auto_register_policy_transforms": False})
        made.append(c)
        return c
    return make


def _cpus_back(total=2.0, wait=30.0):
    """Whether every CPU of the cluster is free again (actors release theirs asynchronously)."""
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        if ray.available_resources().get("CPU", 0.0) >= total:
            return True
        time.sleep(0.2)
    return False


def teacher_policy():
    """The same teacher as a TorchRL QValueActor over a linear layer (weights the collector can ship)."""
    import torch
    from torchrl.modules import QValueActor

    linear = torch.nn.Linear(4, 2, bias=False)
    with torch.no_grad():
        linear.weight.copy_(torch.tensor([[0.0, 0.0, -1.0, -0.5], [0.0, 0.0, 1.0, 0.5]]))
    return QValueActor(linear, in_keys=["observation"], spec=make_env().action_spec)


def test_two_ray_collectors_feed_one_forest_survive_a_killed_collector_and_release_the_cluster(cluster):
    forest = QBSPForest(2, seed=0, **TINY)
    rec = QBSPRecorder(forest, batch_size=400)
    made, at_kill = [], {}

    def kill_once(info):
        if info["batches"] == 2 and info["restarts"] == 0:
            at_kill["pred"], at_kill["frames"] = forest.predict(PROBE).copy(), info["frames"]
            ray.kill(info["collector"].remote_collectors[1])
        elif info["restarts"] == 1 and "after" not in at_kill:
            at_kill["after"], at_kill["after_pred"] = info["frames"], forest.predict(PROBE).copy()

    teacher = teacher_policy()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = distill_collector(_factory(teacher, made), rec, total_frames=1_400, max_restarts=1, policy=teacher,
                                callback=kill_once)
    assert any(issubclass(w.category, WorkerLostWarning) and "restart 1 of 1" in str(w.message) for w in caught)
    assert run.stopped == "total_frames" and run.restarts == 1 and len(made) == 2 and len(run.faults) == 1
    # every frame the workers delivered reached the learner once; the round in flight at the kill is dropped
    # whole, and the replacement collector's workers played exactly the rest
    assert at_kill["frames"] == 400 and run.frames == 1_400 == rec.frames_seen == rec.n_recorded
    assert run.worker_frames == 1_000 and run.batches == 7
    # the fault left the forest untouched: the replacement's first batch met the same forest (no fit between)
    assert at_kill["after"] == 600
    np.testing.assert_array_equal(at_kill["after_pred"], at_kill["pred"])
    # the forest learnt on the learner: 3 full batches and the flushed rest, and on the states the collectors
    # delivered (its window) it tracks the teacher far better than a constant does. (On fresh teacher episodes a
    # 6-leaf forest from 1,400 frames is a coverage lottery: over 20 offline streams like these its error against
    # a constant's was 0.05-0.97 on greedy episodes and 0.26-0.83 with epsilon 0.1, for this release and the one
    # before alike; on its window 0.02-0.07.)
    assert rec.n_fits == 4 and forest.n_batches_ == 4 and rec.n_pending == 0 and forest.n_leaves.min() > 1
    X = forest._window.states
    Q = push_q(X)
    assert X.shape[0] == 1_000 and np.abs(forest.predict(X) - Q).mean() < 0.3 * np.abs(Q - Q.mean(0)).mean()
    # both collectors' actors are gone and the cluster's CPUs are free again
    assert all(c.remote_collectors == [] for c in made) and _cpus_back()


class CheckingRecorder:
    """Delegates to a recorder and checks that each batch was played with the trees sent before it.

    distill_collector refreshes the actor and sends its buffers right after each fit, so when a batch
    arrives the actor holds exactly the trees the workers were sent last.
    """

    def __init__(self, rec, actor):
        self.rec, self.actor = rec, actor
        self.first = actor.flat()
        self.deviations, self.from_first = [], []

    def __getattr__(self, name):
        return getattr(self.rec, name)

    def __call__(self, batch):
        obs = batch["observation"].reshape(-1, 4).numpy()
        played = batch["action_value"].reshape(-1, 2).numpy()
        self.deviations.append(float(np.abs(played - self.actor.flat().predict(obs)).max()))
        self.from_first.append(float(np.abs(played - self.first.predict(obs)).max()))
        return self.rec(batch)


def test_dagger_on_ray_ships_the_trees_and_stops_cleanly_when_a_collector_is_killed(cluster, tmp_path):
    forest = QBSPForest(2, seed=1, **TINY)
    X0 = np.random.default_rng(1).uniform(-0.2, 0.2, size=(300, 4))
    forest.partial_fit(X0, TEACHER.q_values(X0))
    actor = QBSPActor(forest, make_env().action_spec)
    rec = CheckingRecorder(QBSPRecorder(forest, batch_size=200, teacher=TEACHER), actor)
    made, before = [], {}

    def kill_after_third(info):
        if info["batches"] == 3:
            before["pred"] = forest.predict(PROBE).copy()
            before["fits"], before["frames"] = rec.n_fits, info["frames"]
            ray.kill(info["collector"].remote_collectors[0])

    path = tmp_path / "forest.qbsp"
    with pytest.warns(WorkerLostWarning, match="no restart is left"):
        run = distill_collector(_factory(actor, made), rec, total_frames=10_000, actor=actor, max_restarts=0,
                                save_path=path, callback=kill_after_third)
    # the trees reached the workers: every batch was played with exactly the trees sent before it
    assert rec.n_fits >= 3 and max(rec.deviations) < 1e-5
    assert min(rec.from_first[1:]) > 1e-3  # ... and not the trees they started with
    # stopped cleanly at the fault: nothing learnt after it, the forest intact and saved
    assert run.stopped == "worker lost" and len(run.faults) == 1 and run.frames == before["frames"] == 600
    assert rec.n_fits == before["fits"]
    np.testing.assert_array_equal(forest.predict(PROBE), before["pred"])
    assert run.saved == str(path)
    np.testing.assert_array_equal(load(path).predict(PROBE), before["pred"])
    assert made[0].remote_collectors == [] and _cpus_back()
