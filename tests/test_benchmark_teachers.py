"""The benchmark-teacher registry (benchmarks/teachers.py) and the ``--teacher`` plumbing of the per-seed and
per-teacher benchmarks, on a tiny teacher trained for a few hundred steps into a temporary cache."""
import json

import pytest

from benchmarks import per_teacher, stream_fidelity, teachers

TINY = {"CartPole-v1/t1": {"env": "CartPole-v1", "seed": 5, "steps": 300,
                           "overrides": {"learning_starts": 50, "policy_kwargs": {"net_arch": [16]}},
                           "why": "a test teacher"}}
SMALL_FIDELITY = ["--seeds", "2", "--train", "600", "--test", "300", "--batch", "300",
                  "--forest", json.dumps({"max_leaves": 8, "n_stages": 3})]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    cache = tmp_path_factory.mktemp("teachers")
    teachers.train("CartPole-v1/t1", cache, registry=TINY, eval_episodes=3)
    return cache


@pytest.fixture
def tiny(monkeypatch, cache):
    """The registry is the tiny one, so the benchmarks' ``--teacher CartPole-v1/t1`` finds it."""
    monkeypatch.setattr(teachers, "REGISTRY", TINY)
    return cache


def test_registry_differs_from_the_zoo_and_covers_each_environment():
    from qbsp_rl import zoo

    assert len(teachers.names("CartPole-v1")) >= 3
    assert len(teachers.names("MountainCar-v0")) >= 2 and len(teachers.names("LunarLander-v3")) >= 2
    for name, entry in teachers.REGISTRY.items():
        rec = zoo.recipe(entry["env"])
        assert name.startswith(entry["env"] + "/") and entry["seed"] != rec["seed"], name
        changed = {k for k, v in entry["overrides"].items() if rec["hyperparams"][k] != v}
        assert changed, f"{name} uses the zoo's hyper-parameters"
    assert not set(teachers.DROPPED) & set(teachers.REGISTRY)
    assert set(teachers.TRAIN_ORDER) == set(teachers.REGISTRY)


def test_trained_teacher_records_its_recipe_and_evaluation(cache):
    meta = teachers.metadata("CartPole-v1/t1", cache, TINY)
    assert (cache / "CartPole-v1" / "t1.npz").is_file()
    assert meta["recipe"]["seed"] == 5 and meta["recipe"]["steps"] == 300
    assert meta["recipe"]["hyperparams"]["policy_kwargs"] == {"net_arch": [16]}
    assert meta["evaluation"]["n_episodes"] == 3
    # 300 steps do not balance a pole: the registry must not count it as solving CartPole
    assert meta["evaluation"]["mean_reward"] < 100 and not teachers.solves(meta)
    (row,) = teachers.rows(cache, TINY)
    assert row["trained"] and row["mean_reward"] == meta["evaluation"]["mean_reward"] and row["solves"] is False
    # training again reuses the cache instead of overwriting it
    before = (cache / "CartPole-v1" / "t1.npz").stat().st_mtime_ns
    teachers.train("CartPole-v1/t1", cache, registry=TINY)
    assert (cache / "CartPole-v1" / "t1.npz").stat().st_mtime_ns == before


def test_solves_rules():
    def meta(env, rewards):
        return {"env_id": env, "evaluation": {"mean_reward": sum(rewards) / len(rewards), "episode_rewards": rewards}}

    assert teachers.solves(meta("CartPole-v1", [480.0, 470.0]))
    assert not teachers.solves(meta("CartPole-v1", [470.0, 470.0]))
    assert teachers.solves(meta("MountainCar-v0", [-120.0] * 8 + [-200.0] * 2))  # like the zoo's teacher
    # a mean above -150 that hides many episodes stuck at the time limit does not solve MountainCar
    assert not teachers.solves(meta("MountainCar-v0", [-90.0] * 7 + [-200.0] * 3))
    assert not teachers.solves(meta("MountainCar-v0", [-160.0] * 10))
    assert not teachers.solves({"env_id": "LunarLander-v3", "evaluation": None})


def test_stale_cache_and_unknown_names_are_refused(cache):
    other = {"CartPole-v1/t1": dict(TINY["CartPole-v1/t1"], seed=6)}
    with pytest.raises(ValueError, match=r"does not match the registry's 'CartPole-v1/t1' \(seed 5 != 6\)"):
        teachers.metadata("CartPole-v1/t1", cache, other)
    with pytest.raises(ValueError, match=r"No benchmark teacher 'CartPole-v1/t9': expected one of"):
        teachers.stem("CartPole-v1/t9", cache, TINY)
    with pytest.raises(ValueError, match="No benchmark teacher for env 'Pong-v5'"):
        teachers.names("Pong-v5")
    with pytest.raises(FileNotFoundError, match="is not in the cache"):
        teachers.load("CartPole-v1/t1", cache / "empty", TINY)


def test_cache_directory_precedence(monkeypatch, tmp_path):
    monkeypatch.setenv(teachers.CACHE_ENV, str(tmp_path / "env"))
    assert teachers.cache_dir() == tmp_path / "env"
    assert teachers.cache_dir(tmp_path / "arg") == tmp_path / "arg"
    monkeypatch.delenv(teachers.CACHE_ENV)
    assert teachers.cache_dir() == teachers.DEFAULT_CACHE.expanduser()


def test_resolve_by_name_by_path_and_env_mismatch(tiny):
    teacher, env_id, label = teachers.resolve("CartPole-v1/t1", None, tiny)
    assert (env_id, label) == ("CartPole-v1", "CartPole-v1/t1")
    assert teacher.policy.q_net.q_net[0].out_features == 16  # the tiny teacher, not the zoo's 256-wide one
    by_path, env_id, label = teachers.resolve(str(tiny / "CartPole-v1" / "t1"), None)
    assert env_id == "CartPole-v1" and by_path.policy.q_net.q_net[0].out_features == 16
    with pytest.raises(ValueError, match="--teacher 'CartPole-v1/t1' plays CartPole-v1, but --env is 'Acrobot-v1'"):
        teachers.resolve("CartPole-v1/t1", "Acrobot-v1", tiny)
    _, env_id, label = teachers.resolve(None, "CartPole-v1")
    assert label == "zoo"


def test_stream_fidelity_runs_on_the_named_teacher(tiny, capsys):
    ours = stream_fidelity.main(SMALL_FIDELITY + ["--teacher", "CartPole-v1/t1", "--cache", str(tiny)])
    assert "CartPole-v1 teacher CartPole-v1/t1 seed 2:" in capsys.readouterr().out
    zoo = stream_fidelity.main(SMALL_FIDELITY)
    assert "CartPole-v1 seed 2:" in capsys.readouterr().out
    assert ours["rows"][0]["teacher"] == "CartPole-v1/t1" and "teacher" not in zoo["rows"][0]
    # another teacher labels other states with other Q-values: the fit cannot be the zoo teacher's
    assert ours["rows"][0]["rmse"] != zoo["rows"][0]["rmse"]
    with pytest.raises(ValueError, match="plays CartPole-v1, but --env is 'MountainCar-v0'"):
        stream_fidelity.main(SMALL_FIDELITY + ["--teacher", "CartPole-v1/t1", "--cache", str(tiny),
                                               "--env", "MountainCar-v0"])


def test_teachers_cli_lists_the_cache(tiny, capsys):
    assert teachers.main(["list", "--cache", str(tiny)]) == 0
    out = capsys.readouterr().out
    assert "CartPole-v1/t1" in out and "seed 5, learning_starts=50, policy_kwargs=[16]" in out and " NO " in out
    with pytest.raises(SystemExit):
        teachers.main(["list", "--only", "CartPole-v1/zz"])


def test_per_teacher_writes_targets_per_teacher(tiny, tmp_path):
    out = tmp_path / "pt.json"
    doc = per_teacher.main(["--teachers", "CartPole-v1/t1", "--cache", str(tiny), "--fidelity-seeds", "0",
                            "--play-seeds", "0", "--episodes", "2", "--train", "600", "--test", "300",
                            "--batch", "300", "--forest", json.dumps({"max_leaves": 8, "n_stages": 3}),
                            "--distill", json.dumps({"n_transitions": 600, "batch_size": 300, "eval_every": None}),
                            "--json", str(out)])
    (row,) = doc["teachers"]
    assert json.loads(out.read_text())["teachers"][0]["fidelity"]["ratio"] == row["fidelity"]["ratio"]
    assert row["fidelity"]["met"] == (row["fidelity"]["ratio"] <= 0.9)
    play = row["play"]
    assert play["floor"] == 475.0 and play["met"] == (play["first_set"][0] >= 475.0)
    assert play["n_at_floor"] == int(play["rows"][0]["first_set"][0] >= 475.0)
    # a teacher that drops the pole within a few dozen steps scores below CartPole's floor on its own episodes
    assert play["teacher_first_set"][0] < 475.0
    table = out.with_suffix(".md").read_text()
    assert "| CartPole-v1/t1 |" in table and "a smoke run, not the report" in table


def test_per_teacher_skips_untrained_teachers_unless_named(tiny, tmp_path, capsys):
    args = per_teacher.parse_args(["--env", "CartPole-v1", "--cache", str(tmp_path)])
    assert args.teachers == ["CartPole-v1/zoo"] and "skipping teachers not trained yet: CartPole-v1/t1" in \
        capsys.readouterr().out
    assert per_teacher.parse_args(["--env", "CartPole-v1", "--cache", str(tiny)]).teachers == \
        ["CartPole-v1/zoo", "CartPole-v1/t1"]
    with pytest.raises(SystemExit):
        per_teacher.parse_args(["--teachers", "CartPole-v1/t1", "--cache", str(tmp_path)])
    assert "not trained yet" in capsys.readouterr().err


def test_per_teacher_refuses_bad_names():
    with pytest.raises(SystemExit):
        per_teacher.parse_args(["--teachers", "CartPole-v1"])
    with pytest.raises(SystemExit):
        per_teacher.parse_args(["--teachers", "CartPole-v1/b99"])
    with pytest.raises(SystemExit):
        per_teacher.parse_args(["--forest", "[1]"])


def test_per_teacher_merge_keeps_the_section_a_run_does_not_measure(tiny, tmp_path):
    out = tmp_path / "pt.json"
    common = ["--teachers", "CartPole-v1/t1", "--cache", str(tiny), "--episodes", "2", "--train", "600",
              "--test", "300", "--batch", "300", "--forest", json.dumps({"max_leaves": 8, "n_stages": 3}),
              "--distill", json.dumps({"n_transitions": 600, "batch_size": 300, "eval_every": None}),
              "--json", str(out)]
    first = per_teacher.main(common + ["--fidelity-seeds", "0", "--play-seeds"])
    assert "play" not in first["teachers"][0]
    second = per_teacher.main(common + ["--fidelity-seeds", "--play-seeds", "1", "--merge"])
    (row,) = second["teachers"]
    assert row["fidelity"] == first["teachers"][0]["fidelity"] and row["play"]["seeds"] == [1]
    # without --merge the file holds this run only
    third = per_teacher.main(common + ["--fidelity-seeds", "--play-seeds", "1"])
    assert "fidelity" not in third["teachers"][0]


def test_docstring_examples_match_the_registry():
    import doctest

    for module in (teachers, per_teacher):
        result = doctest.testmod(module, optionflags=doctest.ELLIPSIS)
        assert result.attempted > 0 and result.failed == 0, module.__name__
