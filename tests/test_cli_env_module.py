"""`qbsp-rl distill MyEnv-v0 --env-module my_pkg --vec-normalize stats.pkl --teacher dqn.zip` on an env this test
defines, and the errors of --env-module / --env-kwargs / --vec-normalize."""
import json
import sys
import textwrap

import numpy as np
import pytest

import qbsp_rl.online
from qbsp_rl import cli
from qbsp_rl.online.teachers import ObsNormalization, SB3Teacher

MY_PKG = textwrap.dedent('''
    """A user's package that registers its env at import time, as gymnasium packages do."""
    import gymnasium as gym
    import numpy as np
    from gymnasium import spaces


    class Drift(gym.Env):
        """Three features on very different scales; push left / push right; episodes of `horizon` steps."""

        def __init__(self, horizon=60):
            self.observation_space = spaces.Box(np.array([-50.0, -1.0, -500.0]), np.array([50.0, 1.0, 500.0]),
                                                dtype=np.float64)
            self.action_space = spaces.Discrete(2)
            self.horizon = horizon

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self.s = self.np_random.uniform([-5, -0.1, -50], [5, 0.1, 50])
            self.t = 0
            return self.s.copy(), {}

        def step(self, a):
            self.s = self.s + np.array([2.0 * a - 1.0, 0.01, 10.0 * (2.0 * a - 1.0)])
            self.t += 1
            return self.s.copy(), -abs(float(self.s[0])), bool(abs(self.s[0]) > 40), self.t >= self.horizon, {}


    if "MyEnv-v0" not in gym.registry:  # importing the package twice registers once
        gym.register(id="MyEnv-v0", entry_point="my_pkg:Drift")
''')

SMALL = ["--n-transitions", "200", "--batch-size", "100", "--eval-every", "0", "--episodes", "2", "--holdout", "50",
         "--max-leaves", "4", "--n-particles", "2", "--n-stages", "2", "--no-progress"]


@pytest.fixture(scope="module")
def user_files(tmp_path_factory):
    """my_pkg on sys.path (not imported), and a DQN trained behind VecNormalize saved the SB3 way."""
    root = tmp_path_factory.mktemp("user")
    (root / "my_pkg").mkdir()
    (root / "my_pkg" / "__init__.py").write_text(MY_PKG)
    sys.path.insert(0, str(root))
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    sys.modules.pop("my_pkg", None)
    import my_pkg

    torch.manual_seed(0)
    venv = VecNormalize(DummyVecEnv([my_pkg.Drift]), norm_reward=False)
    model = DQN("MlpPolicy", venv, learning_starts=50, policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    model.learn(200)
    model.save(root / "dqn.zip")
    venv.save(str(root / "stats.pkl"))
    del sys.modules["my_pkg"]  # the CLI must import it itself (the registration stays, as in one process)
    yield root
    sys.path.remove(str(root))


def test_distill_a_users_env_with_statistics(user_files, tmp_path, monkeypatch, capsys):
    seen = {}
    real = qbsp_rl.online.distill

    def spy(teacher, env, *a, **kw):
        seen["teacher"], seen["env"] = teacher, env
        return real(teacher, env, *a, **kw)

    monkeypatch.setattr(qbsp_rl.online, "distill", spy)
    out, js = tmp_path / "my.qbsp", tmp_path / "res.json"
    rc = cli.main(["distill", "MyEnv-v0", "--env-module", "my_pkg", "--vec-normalize", str(user_files / "stats.pkl"),
                   "--teacher", str(user_files / "dqn.zip"), "--out", str(out), "--json", str(js), *SMALL])
    assert rc == 0, capsys.readouterr().err
    assert "my_pkg" in sys.modules
    # the teacher labels with the statistics it was trained with
    teacher = seen["teacher"]
    assert isinstance(teacher, SB3Teacher) and isinstance(teacher.vec_normalize, ObsNormalization)
    assert teacher.vec_normalize == ObsNormalization.load(user_files / "stats.pkl")
    assert seen["env"] == "MyEnv-v0"  # no --env-kwargs: the id itself, as qbsp_rl.distill(teacher, "MyEnv-v0")
    from qbsp_rl import load

    forest = load(out)
    info = forest.env_info
    assert info.env_id == "MyEnv-v0" and info.observation_shape == (3,)
    assert info.observation_high == (50.0, 1.0, 500.0)
    res = json.loads(js.read_text())
    assert res["env"] == "MyEnv-v0" and res["episodes"] == 2
    # evaluate finds the env in the forest file; the module still has to be named (it registers the id)
    rc = cli.main(["evaluate", str(out), "--episodes", "2", "--env-kwargs", '{"horizon": 7}', "--json",
                   str(tmp_path / "ev.json")])
    assert rc == 0
    ev = json.loads((tmp_path / "ev.json").read_text())
    assert ev["env"] == "MyEnv-v0" and ev["forest_reward"][0] > -7 * 50  # 7-step episodes


def test_env_kwargs_reach_gym_make(user_files, tmp_path, monkeypatch):
    seen = {}
    real = qbsp_rl.online.distill

    def spy(teacher, env, *a, **kw):
        seen["env"], seen["eval_env"] = env, kw.get("eval_env")
        return real(teacher, env, *a, **kw)

    monkeypatch.setattr(qbsp_rl.online, "distill", spy)
    rc = cli.main(["distill", "MyEnv-v0", "--env-module", "my_pkg", "--env-kwargs", '{"horizon": 25}',
                   "--vec-normalize", str(user_files / "stats.pkl"), "--teacher", str(user_files / "dqn.zip"),
                   "--out", str(tmp_path / "k.qbsp"), "--json", str(tmp_path / "k.json"), *SMALL])
    assert rc == 0
    assert seen["env"].unwrapped.horizon == 25 and seen["eval_env"].unwrapped.horizon == 25
    assert json.loads((tmp_path / "k.json").read_text())["env_kwargs"] == {"horizon": 25}


@pytest.mark.parametrize("argv, message", [
    (["NeverRegistered-v0"], r"ENV 'NeverRegistered-v0' is not a registered gymnasium environment: .* If it is your "
                             r"own environment, pass the module that registers it: --env-module MODULE\."),
    (["MyEnv-v0", "--env-module", "no_such_pkg_13"], r"--env-module 'no_such_pkg_13': cannot import it \(No module "
                                                     r"named 'no_such_pkg_13'\)\. Give an importable module name"),
    (["MyEnv-v0", "--env-module", "my_pkg", "--env-kwargs", "{horizon: 3}"],
     r"--env-kwargs must be a JSON object, e\.g\. '\{\"max_episode_steps\": 300\}'\. Got '\{horizon: 3\}'"),
    (["MyEnv-v0", "--env-module", "my_pkg", "--env-kwargs", "[3]"], r"--env-kwargs must be a JSON object\. Got list"),
    (["MyEnv-v0", "--env-module", "my_pkg", "--env-kwargs", '{"colour": 3}'],
     r"--env-kwargs '\{\"colour\": 3\}': gym\.make\('MyEnv-v0', \.\.\.\) refused them"),
])
def test_env_errors_are_one_line_usage_errors(user_files, argv, message, capsys):
    assert cli.main(["distill", *argv, "--teacher", str(user_files / "dqn.zip"), "--vec-normalize", "none", *SMALL]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("qbsp-rl distill: error: ") and len(err.splitlines()) == 1
    assert __import__("re").search(message, err), err


def test_statistics_beside_the_zip_must_be_named(user_files, tmp_path, capsys):
    import shutil

    shutil.copy(user_files / "dqn.zip", tmp_path / "dqn.zip")
    shutil.copy(user_files / "stats.pkl", tmp_path / "vecnormalize.pkl")
    rc = cli.main(["distill", "MyEnv-v0", "--env-module", "my_pkg", "--teacher", str(tmp_path / "dqn.zip"), *SMALL])
    assert rc == 2
    err = capsys.readouterr().err
    assert "has VecNormalize statistics next to it" in err and "--vec-normalize" in err
    rc = cli.main(["distill", "MyEnv-v0", "--env-module", "my_pkg", "--teacher", str(tmp_path / "dqn.zip"),
                   "--vec-normalize", str(tmp_path / "missing.pkl"), *SMALL])
    assert rc == 2
    assert "Expected a VecNormalize statistics file" in capsys.readouterr().err


def test_misspelled_bundled_teacher_and_importance_without_env(tmp_path, capsys):
    assert cli.main(["distill", "CartPole-v1", "--teacher", "Cartpole-v1", *SMALL]) == 2
    assert "Did you mean 'CartPole-v1'?" in capsys.readouterr().err
    from qbsp_rl import QBSPForest

    f = QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0)
    X = np.random.default_rng(0).normal(size=(50, 4))
    f.partial_fit(X, np.stack([X[:, 0], -X[:, 0]], 1))
    f.save(tmp_path / "f.qbsp")
    assert cli.main(["importance", str(tmp_path / "f.qbsp"), "--teacher", "Cartpole-v1"]) == 2
    err = capsys.readouterr().err
    assert "Did you mean 'CartPole-v1'?" in err and "--env is required" not in err
