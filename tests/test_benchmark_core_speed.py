"""Smoke test: the core speed benchmark runs end to end and reports every system it names."""
import json

from benchmarks import core_speed


def test_core_speed_quick(tmp_path, capsys):
    out = tmp_path / "speed.json"
    assert core_speed.main(["--quick", "--json", str(out), "--forest", '{"window": 1000}']) == 0
    text = capsys.readouterr().out
    for system in ("Q-BSP (defaults)", "sklearn CART (offline)", "river HoeffdingTree"):
        assert system in text
    (row,) = json.loads(out.read_text())
    assert row["qbsp_act_us"] > 0 and row["qbsp_predict_Mps"] > 0 and row["river_stream_s"] > 0
    assert row["qbsp_leaves_per_action"] <= 32  # the default max_leaves caps every tree
    (alt,) = row["qbsp_alternatives"]
    assert alt["params"] == {"window": 1000} and alt["stream_s"] > 0
    assert "stream time / river's: defaults" in text and '{"window": 1000}' in text
