"""The README's Python blocks run, in order, in one namespace.

Only the training budgets are shrunk, each by an exact text substitution that must match (so a README edit
that changes a budget breaks this test instead of silently running the full budget).
"""
import re
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torchrl")
pytest.importorskip("z3")

README = Path(__file__).resolve().parents[1] / "README.md"

# text in the README -> what the test runs instead; every key must occur in the README
BUDGETS = {
    'n_transitions=30_000, seed=0)': 'n_transitions=1_000, seed=0, batch_size=500, eval_every=500, eval_episodes=2)',
    'n_episodes=100, seed=0))': 'n_episodes=5, seed=0))',
    "model.learn(50_000, callback=callback)": "model.learn(1_000, callback=callback)",
    "n_eval_episodes=100)": "n_eval_episodes=2)",
    "QBSPDistillCallback(batch_size=1000)": "QBSPDistillCallback(batch_size=500)",
    "env.rollout(500, policy=actor)": "env.rollout(50, policy=actor)",
    "horizon=8, max_angle_deg=10)": "horizon=2, max_angle_deg=10)",
}


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


def test_the_budget_substitutions_all_match():
    text = README.read_text()
    missing = [k for k in BUDGETS if k not in text]
    assert missing == [], f"README no longer contains {missing}: update BUDGETS"
    assert len(_python_blocks(text)) >= 4


@pytest.mark.slow
def test_readme_python_blocks_run(tmp_path, monkeypatch, capsys):
    import torch

    torch.set_num_threads(1)
    monkeypatch.chdir(tmp_path)
    text = README.read_text()
    for old, new in BUDGETS.items():
        text = text.replace(old, new)
    namespace = {"__name__": "__readme__"}
    for i, block in enumerate(_python_blocks(text)):
        exec(compile(block, f"README.md block {i}", "exec"), namespace)  # noqa: S102 - our own README
    forest = namespace["forest"]
    assert (tmp_path / "cartpole.qbsp").is_file()
    assert namespace["action"] in (0, 1)
    assert "rollout" in namespace and namespace["rollout"]["action_value"].shape[-1] == 2
    assert hasattr(namespace["result"], "verified")
    out = capsys.readouterr().out
    assert "tree 0" in out  # export_text printed the rules
    assert forest.n_actions == 2
