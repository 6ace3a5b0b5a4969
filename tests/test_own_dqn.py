"""examples/own_dqn.py runs end to end at a small size: a user's env, VecNormalize, names, save/load, verify."""
import importlib.util
import json
from pathlib import Path

import pytest

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "own_dqn.py"


def _load():
    spec = importlib.util.spec_from_file_location("own_dqn", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_hover_dynamics_are_the_stated_linear_model():
    import numpy as np

    mod = _load()
    env = mod.Hover()
    s, _ = env.reset(seed=3)
    A, B = np.array(mod.linear_model()[0]), np.array(mod.linear_model()[1])
    for a in (0, 1, 2, 2, 0):
        nxt, *_ = env.step(a)
        np.testing.assert_array_equal(nxt, A @ s + B[:, a])  # exact: the verified model is the env
        s = nxt


@pytest.mark.slow
def test_own_dqn_example_small(tmp_path, capsys):
    import torch

    torch.set_num_threads(1)
    res = _load().main(["--steps", "2000", "--n-transitions", "1000", "--max-leaves", "8", "--episodes", "5",
                        "--horizon", "8", "--timeout", "60", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "reward over 5 episodes: teacher" in out and "verification (" in out
    assert (tmp_path / "dqn.zip").is_file() and (tmp_path / "vecnormalize.pkl").is_file()
    rules = (tmp_path / "rules.txt").read_text()
    assert "altitude error (m)" in rules and "Q[thrust up]" in rules  # exported with the env's names
    assert res["verification"] in ("verified", "counterexample", "unknown")
    # seeded (the DQN, the episodes, the forest): idling scores ~99 on these starts, so the forest steers
    assert res["forest_reward"][0] > 100
    assert json.loads((tmp_path / "result.json").read_text())["leaves_per_action"] == res["leaves_per_action"]
