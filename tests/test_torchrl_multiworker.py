"""Two-worker collection: the forest lives in the main process, workers play synchronised actor copies."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from torchrl.collectors import MultiSyncCollector  # noqa: E402
from torchrl.envs import GymEnv  # noqa: E402
from torchrl.modules import MLP, QValueActor  # noqa: E402
from torchrl.weight_update import SharedMemWeightSyncScheme  # noqa: E402

from qbsp_rl import QBSPForest  # noqa: E402
from qbsp_rl.wrappers import QBSPActor, QBSPRecorder  # noqa: E402


def make_env():  # module level: worker processes must be able to import it
    return GymEnv("CartPole-v1")


@pytest.mark.slow
def test_two_worker_dagger_collection():
    torch.manual_seed(0)
    env = make_env()
    env.set_seed(0)
    teacher = QValueActor(MLP(in_features=4, out_features=2, num_cells=[16]), in_keys=["observation"],
                          spec=env.action_spec)
    forest = QBSPForest(2, seed=0, max_leaves=8, n_particles=4, n_stages=3, window=600)
    rec = QBSPRecorder(forest, batch_size=100, teacher=teacher)
    with torch.no_grad():
        rec(env.rollout(100, teacher, break_when_any_done=False))
    actor = QBSPActor(forest, env.action_spec)
    sent = [forest.flat()]  # the trees each batch was collected with
    col = MultiSyncCollector(
        [make_env, make_env], actor, frames_per_batch=100, total_frames=300, postproc=rec,
        auto_register_policy_transforms=False,
        weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
    )
    try:
        for k, batch in enumerate(col):
            obs = batch["observation"].reshape(-1, 4).numpy()
            values = batch["action_value"].reshape(-1, 2).numpy()
            # the workers played the latest trees sent, not the ones they were started with
            np.testing.assert_allclose(values, sent[k].predict(obs), atol=1e-5)
            if k:
                assert np.abs(values - sent[0].predict(obs)).max() > 1e-3
            np.testing.assert_array_equal(batch["action"].reshape(-1, 2).argmax(-1).numpy(), sent[k].act(obs))
            assert rec.n_fits == k + 2  # the postproc recorder ran here, in the main process
            actor.refresh()
            col.update_policy_weights_(actor)
            sent.append(forest.flat())
    finally:
        col.shutdown()
    assert [h["step"] for h in rec.history] == [100, 200, 300, 400]
    assert rec.n_recorded == 400 and rec.n_skipped == 0
