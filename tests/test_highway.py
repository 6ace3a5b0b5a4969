"""highway-env end to end on a tiny budget: names, refusals, raw vs flattened observations, ids that resolve,
and highway properties decided on a real forest (docs/highway.md)."""
import subprocess
import sys

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("highway_env")
pytest.importorskip("z3")

import highway_env  # noqa: E402,F401  (registers the ids for the gym.make calls of the tests themselves)

import qbsp_rl  # noqa: E402
from qbsp_rl.env_info import HIGHWAY_ACTION_NAMES, kinematics_feature_names  # noqa: E402
from qbsp_rl.online.preflight import PreflightError, PreflightTypeError, preflight  # noqa: E402
from qbsp_rl.online.teachers import CallableTeacher  # noqa: E402
from qbsp_rl.verify.properties import (ActionProperty, Region, check_property, highway_properties,  # noqa: E402
                                       property_in_simulation)

NAMES = kinematics_feature_names(5)
TINY = dict(n_transitions=100, batch_size=50, eval_every=None, holdout=0, progress=False,
            forest_params={"max_leaves": 4, "n_particles": 2, "n_stages": 2, "window": 200})
FASTER, SLOWER, IDLE = 3, 4, 1


def _q_rule(X):
    """A hand-written Q-function over the flat Kinematics state: FASTER unless vehicle 1 is close ahead in the
    ego lane, then SLOWER. Smooth enough for a 4-leaf forest to pick up the switch."""
    X = np.asarray(X, dtype=np.float64).reshape(len(X), -1)
    near = X[:, 5] * np.clip(0.12 - X[:, 6], 0, None) * (np.abs(X[:, 7]) < 0.17)
    Q = np.zeros((len(X), 5))
    Q[:, IDLE] = 0.5
    Q[:, FASTER] = 1.0 - 40.0 * near
    Q[:, SLOWER] = 0.2 + 40.0 * near
    return Q


class _Counting:
    def __init__(self):
        self.calls = 0

    def __call__(self, X):
        self.calls += 1
        return _q_rule(X)


def _dqn(env):
    from stable_baselines3 import DQN

    return DQN("MlpPolicy", env, policy_kwargs={"net_arch": [16]}, seed=0, device="cpu", learning_starts=10**9)


# ---------------------------------------------------------------------------------------- names, shapes
def test_raw_and_flattened_teachers_both_distill_with_highway_names():
    raw_env = gym.make("highway-fast-v0")
    flat_env = gym.wrappers.FlattenObservation(gym.make("highway-fast-v0"))
    raw = qbsp_rl.distill(_dqn(raw_env), "highway-fast-v0", seed=0, **TINY)
    flat = qbsp_rl.distill(_dqn(flat_env), flat_env, seed=0, **TINY)
    for forest in (raw, flat):
        assert forest.env_info.feature_names == NAMES
        assert forest.env_info.feature_names[6] == "vehicle 1 x" and forest.env_info.feature_names[13] == "vehicle 2 vx"
        assert forest.env_info.action_names == ("LANE_LEFT", "IDLE", "LANE_RIGHT", "FASTER", "SLOWER")
        assert forest.n_features_in_ == 25
    assert raw.env_info.observation_shape == (5, 5) and flat.env_info.observation_shape == (25,)
    # the names come from the env's configuration, not from a table keyed by id
    env = gym.make("highway-fast-v0", config={"observation": {"type": "Kinematics", "vehicles_count": 3,
                                                               "features": ["presence", "x", "vx"]}})
    info = preflight(CallableTeacher(lambda X: np.zeros((len(X), 5)), 5), env)
    assert info.feature_names[:4] == ("vehicle 0 presence", "vehicle 0 x", "vehicle 0 vx", "vehicle 1 presence")
    assert len(info.feature_names) == 9


def test_flat_teacher_on_the_raw_env_names_the_wrapper():
    flat_env = gym.wrappers.FlattenObservation(gym.make("highway-fast-v0"))
    with pytest.raises(PreflightError, match=r"FlattenObservation\(gymnasium.make\('highway-fast-v0'\)\)"):
        qbsp_rl.distill(_dqn(flat_env), "highway-fast-v0", **TINY)


@pytest.mark.parametrize("config, match", [
    ({"observation": {"type": "OccupancyGrid"}}, r"observes 'OccupancyGrid'.*Kinematics.*DiscreteMetaAction"),
    ({"observation": {"type": "GrayscaleObservation", "observation_shape": (32, 16), "stack_size": 2,
                      "weights": [0.2989, 0.5870, 0.1140]}}, r"observes 'GrayscaleObservation'.*Kinematics"),
    ({"action": {"type": "ContinuousAction"}}, r"acts with 'ContinuousAction'.*discrete meta-actions.*Kinematics"),
])
def test_other_observations_and_continuous_actions_are_refused_before_any_work(config, match):
    teacher = _Counting()
    env = gym.make("highway-fast-v0", config=config)
    with pytest.raises(PreflightTypeError, match=match):
        qbsp_rl.distill(CallableTeacher(teacher, 5), env, **TINY)
    assert teacher.calls == 0


def test_highway_ids_resolve_without_importing_highway_env():
    code = ("import gymnasium as gym\n"
            "try:\n    gym.make('highway-fast-v0'); print('made')\nexcept gym.error.Error: print('unknown')\n"
            "from qbsp_rl.online.rollout import make_env\n"
            "env, _ = make_env('highway-fast-v0'); print(env.observation_space.shape)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["unknown", "(5,", "5)"]


# -------------------------------------------------------------------------------------------- properties
@pytest.fixture(scope="module")
def rule_forest():
    """A forest distilled from the hand-written rule (its own teacher plays): small, real, seeded."""
    return qbsp_rl.distill(CallableTeacher(_q_rule, 5, observation_space=gym.make("highway-fast-v0").observation_space),
                           "highway-fast-v0", seed=1, mode="teacher", **{**TINY, "n_transitions": 200,
                                                                          "batch_size": 100})


def _sample(region, domain, n, seed):
    """Uniform states of the domain box that lie in ``region`` (rejection, presences snapped to 0/1)."""
    rng = np.random.default_rng(seed)
    b, _, one = region.resolved(list(NAMES))
    lo, hi = domain[:, 0].copy(), domain[:, 1].copy()
    for j, (l, h) in b.items():
        lo[j], hi[j] = max(lo[j], l if l is not None else lo[j]), min(hi[j], h if h is not None else hi[j])
    X = rng.uniform(lo, hi, size=(n, len(NAMES)))
    for j, vals in one.items():
        X[:, j] = rng.choice(vals, size=n)
    return X[region.contains(X, NAMES)]


def test_properties_are_decided_and_counterexamples_really_violate(rule_forest):
    props, domain = highway_properties()
    decided = 0
    for prop in props:
        r = check_property(rule_forest, prop, domain=domain, timeout=60)
        assert r.status in ("proved", "refuted") and r.seconds <= 60
        decided += 1
        forbidden = prop.action_indices(HIGHWAY_ACTION_NAMES, 5)
        if r.status == "refuted":
            x = r.counterexample
            assert prop.contains(x, NAMES)[0]
            assert rule_forest.act(x) in forbidden and r.action == rule_forest.act(x)
            assert np.all(x >= domain[:, 0]) and np.all(x <= domain[:, 1])
        else:  # proved: no sampled state of any of its regions takes a forbidden action
            for k, region in enumerate(prop.region):
                X = _sample(region, domain, 4000, k)
                assert len(X) > 100
                assert not np.isin(rule_forest.act(X), forbidden).any()
    assert decided == 3


def test_one_property_proved_and_one_refuted_on_the_same_forest(rule_forest):
    """'never a, anywhere on the domain' for each action: the rule makes FASTER win somewhere and the lane
    changes nowhere, so both verdicts occur; each is checked against forest.act."""
    _, domain = highway_properties()
    everywhere = Region(one_of={f"vehicle {i} presence": (0.0, 1.0) for i in range(5)})
    X = _sample(everywhere, domain, 20000, 7)
    played = set(rule_forest.act(X).tolist())
    verdicts = {}
    for a, name in enumerate(HIGHWAY_ACTION_NAMES):
        r = check_property(rule_forest, ActionProperty(f"never {name}", everywhere, [name]), domain=domain)
        verdicts[name] = r.status
        if r.status == "refuted":
            assert rule_forest.act(r.counterexample) == a == r.action
        else:
            assert r.status == "proved" and a not in played  # no sampled state plays a proved-never action
    assert verdicts["FASTER"] == "refuted" and "proved" in verdicts.values()


def test_region_and_property_validation_name_what_was_expected():
    with pytest.raises(ValueError, match=r"unknown feature 'vehicle 9 x'.*'vehicle 0 presence'"):
        check_property(qbsp_rl.model.flat.FlatForest(
            n_features=25, n_actions=5, tree_offset=[0, 1], left=[-1], f1=[0], f2=[0], w1=[0.0], w2=[0.0], b=[0.0],
            value=[[0.0] * 5], bias=[0.0] * 5, n_samples=[1], sse=[0], lo=[0.0] * 25, scale=[1.0] * 25),
            ActionProperty("p", Region(bounds={"vehicle 9 x": (0, 1)}), [0]), feature_names=NAMES)
    with pytest.raises(ValueError, match=r"unknown action 'BRAKE'.*'LANE_LEFT'"):
        ActionProperty("p", Region(), ["BRAKE"]).action_indices(HIGHWAY_ACTION_NAMES, 5)
    with pytest.raises(ValueError, match=r"bounds\['x'\] has low 2 > high 1"):
        Region(bounds={"x": (2, 1)})
    with pytest.raises(TypeError, match="must be a Region or a non-empty sequence"):
        ActionProperty("p", [], [0])


def test_simulation_frequency_and_replay_of_the_nearest_visited_state(rule_forest):
    _, domain = highway_properties()
    prop = ActionProperty("never FASTER anywhere", Region(), ["FASTER"])
    r = check_property(rule_forest, prop, domain=domain)
    sim = property_in_simulation(rule_forest, "highway-fast-v0", prop, n_episodes=2, seed=3,
                                 counterexample=r.counterexample)
    assert sim["states"] >= 2 and sim["in_region"] == sim["states"]  # the region is everything
    acts_faster = sim["forbidden"]
    assert 0 <= acts_faster <= sim["in_region"] and sim["episodes_forbidden"] <= sim["episodes_in_region"] <= 2
    near = sim["nearest"]
    assert near["replay_matches"] is True  # highway-env and the forest are deterministic given the seed
    assert near["forced_action"] == FASTER and near["forced_steps_to_end"] >= 1
    assert near["distance"] == pytest.approx(np.linalg.norm(np.array(near["state"]) - r.counterexample))
