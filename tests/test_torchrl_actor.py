"""QBSPActor against TorchRL's own QValueModule, on real GymEnv specs, rollouts and collectors."""
import pickle

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("torchrl")

from tensordict import TensorDict  # noqa: E402
from tensordict.nn import TensorDictSequential  # noqa: E402
from torchrl.collectors import Collector  # noqa: E402
from torchrl.data import Categorical, MultiOneHot, OneHot  # noqa: E402
from torchrl.envs import GymEnv, SerialEnv  # noqa: E402
from torchrl.envs.utils import ExplorationType, set_exploration_type  # noqa: E402
from torchrl.modules import MLP, EGreedyModule, QValueActor, QValueModule  # noqa: E402

from qbsp_rl import NotFittedError, QBSPForest  # noqa: E402
from qbsp_rl.model.flat import FlatForest  # noqa: E402
from qbsp_rl.wrappers import QBSPActor  # noqa: E402

TINY = dict(max_leaves=8, n_particles=4, n_stages=3, window=600)


def stump(left_value, right_value, cut=0.0, d=4):
    """One shared tree on d features: ``left_value`` when x0 < cut, else ``right_value``."""
    z = np.zeros(3)
    return FlatForest(n_features=d, n_actions=len(left_value), tree_offset=[0, 3], left=[1, -1, -1],
                      f1=[0, 0, 0], f2=[1, 0, 0], w1=[1.0, 0, 0], w2=z, b=[cut, 0, 0],
                      value=[np.zeros(len(left_value)), left_value, right_value], bias=np.zeros(len(left_value)),
                      n_samples=z, sse=z, lo=np.zeros(d), scale=np.ones(d), tree_kind=("shared",), tree_action=[-1])


@pytest.fixture(scope="module")
def cartpole_forest():
    """A real forest fitted on CartPole states labelled by a (random-weight) QValueActor teacher."""
    torch.manual_seed(0)
    env = GymEnv("CartPole-v1")
    env.set_seed(0)
    teacher = QValueActor(MLP(in_features=4, out_features=2, num_cells=[16]), in_keys=["observation"],
                          spec=env.action_spec)
    with torch.no_grad():
        ro = env.rollout(400, teacher, break_when_any_done=False)
    X, Q = ro["observation"].numpy(), ro["action_value"].numpy()
    forest = QBSPForest(2, seed=0, **TINY).partial_fit(X[:200], Q[:200]).partial_fit(X[200:], Q[200:])
    return forest, X


@pytest.mark.parametrize("categorical", [False, True])
@pytest.mark.parametrize("batch", [(), (7,), (3, 5)])
def test_actor_writes_what_qvaluemodule_writes(cartpole_forest, categorical, batch):
    forest, X = cartpole_forest
    spec = GymEnv("CartPole-v1", categorical_action_encoding=categorical).action_spec
    n = int(np.prod(batch, dtype=int))
    obs = torch.as_tensor(X[:n], dtype=torch.float32).reshape(*batch, 4)
    actor = QBSPActor(forest, spec)
    out = actor(TensorDict(observation=obs, batch_size=batch))
    assert actor.out_keys == ["action", "action_value", "chosen_action_value"]
    q = out["action_value"]
    assert q.shape == (*batch, 2) and q.dtype == torch.float32
    np.testing.assert_allclose(q.reshape(-1, 2).numpy(), forest.predict(X[:n]), rtol=1e-6, atol=1e-6)
    ref = QValueModule(spec=spec)(TensorDict(action_value=q.clone(), batch_size=batch))
    if not (q[..., 0] == q[..., 1]).any():  # QValueModule's one-hot path differs only on ties
        assert torch.equal(out["action"], ref["action"])
        assert torch.equal(out["chosen_action_value"], ref["chosen_action_value"])
    assert out["action"].dtype == spec.dtype
    assert out["chosen_action_value"].shape == (*batch, 1)
    assert bool(spec.is_in(out["action"].reshape(-1, *spec.shape)[0]))
    idx = out["action"].argmax(-1) if not categorical else out["action"]
    np.testing.assert_array_equal(idx.reshape(-1).numpy(), forest.act(X[:n]))


def test_ties_give_one_hot_not_multi_hot():
    flat = stump([0.5, 0.5], [0.2, 0.7])
    obs = torch.tensor([[-1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    actor = QBSPActor(flat, OneHot(2, dtype=torch.int64))
    out = actor(TensorDict(observation=obs, batch_size=[2]))
    assert out["action"].tolist() == [[1, 0], [0, 1]]
    assert out["chosen_action_value"].flatten().tolist() == pytest.approx([0.5, 0.7])
    # the reason for writing our own argmax: QValueModule turns the tie into a multi-hot action
    ref = QValueModule(spec=OneHot(2, dtype=torch.int64))(TensorDict(action_value=out["action_value"], batch_size=[2]))
    assert ref["action"][0].tolist() == [1, 1]
    cat = QBSPActor(flat, Categorical(2))(TensorDict(observation=obs, batch_size=[2]))
    assert cat["action"].tolist() == [0, 1]
    # a hand-built OneHot is bool: the action keeps the spec's dtype and stays in the spec
    spec_bool = OneHot(2)
    a = QBSPActor(flat, spec_bool)(TensorDict(observation=obs, batch_size=[2]))["action"]
    assert a.dtype == torch.bool and bool(spec_bool.is_in(a[0]))


def test_action_mask_is_honoured():
    flat = stump([1.0, 0.0, 0.5], [0.0, 1.0, 0.5])
    td = TensorDict(observation=torch.tensor([[-1.0, 0, 0, 0]]), mask=torch.tensor([[False, True, True]]),
                    batch_size=[1])
    out = QBSPActor(flat, Categorical(3), action_mask_key="mask")(td)
    assert out["action"].tolist() == [2]  # the best allowed action, not the masked argmax 0
    assert out["chosen_action_value"].item() == pytest.approx(0.5)


@pytest.mark.parametrize("categorical", [False, True])
def test_rollout_collector_and_batched_env(cartpole_forest, categorical):
    forest, _ = cartpole_forest
    env = GymEnv("CartPole-v1", categorical_action_encoding=categorical)
    env.set_seed(1)
    actor = QBSPActor(forest, env.action_spec)
    ro = env.rollout(60, actor, break_when_any_done=False)
    acts = ro["action"] if categorical else ro["action"].argmax(-1)
    np.testing.assert_array_equal(acts.numpy(), forest.act(ro["observation"].numpy()))
    col = Collector(env, actor, frames_per_batch=40, total_frames=40, auto_register_policy_transforms=False)
    batch = next(iter(col))
    col.shutdown()
    acts = batch["action"] if categorical else batch["action"].argmax(-1)
    np.testing.assert_array_equal(acts.numpy(), forest.act(batch["observation"].numpy()))
    # a batched env: the batched spec (n_envs, ...) works as well as the unbatched one
    senv = SerialEnv(2, lambda: GymEnv("CartPole-v1", categorical_action_encoding=categorical))
    try:
        for spec in (senv.action_spec, senv.action_spec_unbatched):
            r = senv.rollout(5, QBSPActor(forest, spec), break_when_any_done=False)
            assert r["action_value"].shape == (2, 5, 2)
            assert r["action"].shape == ((2, 5) if categorical else (2, 5, 2))
    finally:
        senv.close(raise_if_closed=False)


def test_exploration_wrapper_composes(cartpole_forest):
    forest, _ = cartpole_forest
    env = GymEnv("CartPole-v1")
    env.set_seed(2)
    explore = TensorDictSequential(QBSPActor(forest, env.action_spec), EGreedyModule(env.action_spec, eps_init=1.0))
    with set_exploration_type(ExplorationType.RANDOM):
        ro = env.rollout(60, explore, break_when_any_done=False)
    greedy = forest.act(ro["observation"].numpy())
    assert (ro["action"].argmax(-1).numpy() != greedy).any()  # eps=1 explores...
    np.testing.assert_allclose(ro["action_value"].numpy(), forest.predict(ro["observation"].numpy()), atol=1e-6)


def test_refresh_copies_and_state_dict(cartpole_forest):
    _, X = cartpole_forest
    rng = np.random.default_rng(3)
    forest = QBSPForest(2, seed=3, **TINY).partial_fit(X[:200], rng.normal(size=(200, 2)))
    actor = QBSPActor(forest, Categorical(2))
    copy = pickle.loads(pickle.dumps(actor))  # what a collector worker receives
    assert copy.forest is None and actor.forest is forest
    before = forest.predict(X[200:260])
    forest.partial_fit(X[200:], rng.normal(size=(200, 2)) + 5.0)
    td = lambda: TensorDict(observation=torch.as_tensor(X[200:260]), batch_size=[60])  # noqa: E731
    np.testing.assert_allclose(actor(td())["action_value"].numpy(), before, atol=1e-5)  # a snapshot until refresh
    actor.refresh()
    after = forest.predict(X[200:260])
    assert np.abs(after - before).max() > 1.0
    np.testing.assert_allclose(actor(td())["action_value"].numpy(), after, atol=1e-5)
    np.testing.assert_allclose(copy(td())["action_value"].numpy(), before, atol=1e-5)
    # weight synchronisation is a state_dict copy: the worker copy now plays the new trees
    copy.load_state_dict(actor.state_dict())
    np.testing.assert_allclose(copy(td())["action_value"].numpy(), after, atol=1e-5)
    with pytest.raises(ValueError, match="copy made by pickling"):
        copy.refresh()
    assert actor.flat().n_trees == forest.flat().n_trees


def test_actor_plays_and_synchronises_forests_with_derived_features():
    """Trees that cut derived features (``n_directions``): the actor's buffers carry the directions, so its
    actions and Q-values are the forest's, a worker copy follows a refresh through ``load_state_dict``, and a
    forest with another number of derived features is refused."""
    rng = np.random.default_rng(5)
    X = rng.uniform(-1, 1, size=(600, 6))
    z = X @ np.array([1.0, -2.0, 0.5, 1.5, -1.0, 0.75])
    Q = np.stack([z, -z, 0.3 * X[:, 1]], axis=1)
    forest = QBSPForest(3, seed=0, n_directions=2, **TINY).partial_fit(X[:300], Q[:300])
    assert forest.flat().n_directions == 2
    actor = QBSPActor(forest, Categorical(3))
    copy = pickle.loads(pickle.dumps(actor))
    td = lambda: TensorDict(observation=torch.as_tensor(X[300:]), batch_size=[300])  # noqa: E731
    out = actor(td())
    np.testing.assert_array_equal(out["action"].numpy(), forest.act(X[300:]))
    np.testing.assert_allclose(out["action_value"].numpy(), forest.predict(X[300:]), atol=1e-5)
    np.testing.assert_array_equal(actor.flat().directions, forest.flat().directions)
    forest.partial_fit(X[300:], Q[300:] * -1.0)
    actor.refresh()
    copy.load_state_dict(actor.state_dict())
    np.testing.assert_array_equal(copy(td())["action"].numpy(), forest.act(X[300:]))
    other = QBSPForest(3, seed=0, n_directions=1, **TINY).partial_fit(X[:300], Q[:300])
    with pytest.raises(ValueError, match="reads 2 derived features|read 2 derived features"):
        actor.refresh(other)


def test_actor_rejects_bad_input(cartpole_forest):
    forest, X = cartpole_forest
    with pytest.raises(NotFittedError):
        QBSPActor(QBSPForest(2), OneHot(2))
    with pytest.raises(ValueError, match="3 actions but the forest predicts 2"):
        QBSPActor(forest, OneHot(3))
    with pytest.raises(TypeError, match="OneHot or Categorical.*Got MultiOneHot"):
        QBSPActor(forest, MultiOneHot([2, 2]))
    with pytest.raises(TypeError, match="QBSPForest or a FlatForest"):
        QBSPActor(np.zeros(3))
    n_nodes = forest.flat().left.shape[0]
    with pytest.raises(ValueError, match="node_capacity"):
        QBSPActor(forest, node_capacity=n_nodes - 1)
    actor = QBSPActor(forest, OneHot(2, dtype=torch.int64), node_capacity=n_nodes)
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 4\)"):
        actor(TensorDict(observation=torch.zeros(3, 5), batch_size=[3]))
    with pytest.raises(KeyError, match="observation"):
        actor(TensorDict(obs=torch.zeros(3, 4), batch_size=[3]))
    with pytest.raises(ValueError, match="holds 3 trees over 4 features"):
        actor.refresh(stump([0.0, 1.0], [1.0, 0.0]))
    bigger = QBSPForest(2, seed=5, max_leaves=16, n_particles=4, n_stages=3, window=600)
    bigger.partial_fit(X, np.c_[np.sin(7 * X[:, 0]) + X[:, 2], np.cos(5 * X[:, 2]) - X[:, 3]])
    assert bigger.flat().left.shape[0] > n_nodes
    with pytest.raises(ValueError, match="more than this actor's node_capacity"):
        actor.refresh(bigger)
    # a rejected refresh leaves the actor playing the trees it had
    out = actor(TensorDict(observation=torch.as_tensor(X[:9]), batch_size=[9]))
    np.testing.assert_allclose(out["action_value"].numpy(), forest.predict(X[:9]), atol=1e-6)
