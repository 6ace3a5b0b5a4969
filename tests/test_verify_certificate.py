"""Certificates: round trips through JSON and the CLI, replayed counterexamples, tampered forests fail."""
import json

import numpy as np
import pytest

pytest.importorskip("z3")

from qbsp_rl.export import to_json  # noqa: E402
from qbsp_rl.flat import FlatForest  # noqa: E402
from qbsp_rl.verify import (  # noqa: E402
    cartpole_linearization,
    check_certificate,
    forest_hash,
    make_certificate,
    verify_cartpole,
)


def balancer(w=(1.0, 0.3)):
    return FlatForest(
        n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[2, 0, 0], f2=[3, 0, 0],
        w1=[w[0], 0, 0], w2=[w[1], 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1.0, 0.0], [0.0, 1.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.full(4, -0.2), scale=np.full(4, 0.4), tree_kind=("shared",),
        tree_action=[-1],
    )


def cert_for(forest, horizon, deg=10.0):
    import math
    from fractions import Fraction

    res = verify_cartpole(forest, horizon=horizon, max_angle_deg=deg)
    A, B = cartpole_linearization(exact=True)
    rad = math.radians(deg)
    cert = make_certificate(res, forest, A, B, init_low=Fraction(-1, 20), init_high=Fraction(1, 20),
                            safe_C=[[0, 0, 1, 0], [0, 0, -1, 0]], safe_d=[rad, rad])
    return res, json.loads(json.dumps(cert))  # through JSON text


def test_verified_certificate_round_trips_and_rechecks():
    forest = balancer()
    res, cert = cert_for(forest, 8)
    assert res.verified and cert["verdict"] == "verified" and cert["property"]["horizon"] == 8
    assert cert["dynamics"]["A"][0][1] == "1/50" and cert["forest_sha256"] == forest_hash(forest)
    assert check_certificate(cert, forest).ok
    assert check_certificate(json.dumps(cert), forest, strategy="smt").ok


def test_counterexample_certificate_replays_and_a_forged_one_does_not():
    forest = balancer(w=(1.0, -0.05))
    res, cert = cert_for(forest, 30)
    assert cert["verdict"] == "counterexample"
    chk = check_certificate(cert, forest)
    assert chk.ok and "replayed" in chk.message
    forged = json.loads(json.dumps(cert))
    forged["counterexample"]["states"][0] = [float(0.0).hex()] * 4  # the upright rest state never falls
    assert not check_certificate(forged, forest).ok


def test_tampered_forest_fails_the_check():
    forest = balancer()
    _, cert = cert_for(forest, 8)
    tampered = balancer(w=(1.0, 0.3000001))
    chk = check_certificate(cert, tampered)
    assert not chk.ok and "forest hash mismatch" in chk.message
    # A certificate whose verdict is wrong for the forest it names fails the re-run too.
    wrong = dict(cert, forest_sha256=forest_hash(balancer(w=(1.0, -0.05))))
    wrong["property"] = dict(cert["property"], horizon=30)
    assert not check_certificate(wrong, balancer(w=(1.0, -0.05))).ok


def test_bad_certificates_raise():
    with pytest.raises(ValueError, match="Expected a certificate with format"):
        check_certificate({"format": "something"}, balancer())
    with pytest.raises(ValueError, match="newer than this qbsp-rl reads"):
        check_certificate({"format": "qbsp-rl-verification-certificate", "version": 99}, balancer())


def test_cli_certificate_and_check(tmp_path, capsys):
    from qbsp_rl.cli import main

    path, cpath = tmp_path / "balancer.json", tmp_path / "cert.json"
    to_json(balancer(), path)
    assert main(["verify", str(path), "--horizon", "10", "--certificate", str(cpath)]) == 0
    assert json.loads(cpath.read_text())["verdict"] == "verified"
    assert main(["verify", str(path), "--check", str(cpath)]) == 0
    assert "certificate holds" in capsys.readouterr().out
    other = tmp_path / "other.json"
    to_json(balancer(w=(1.0, 0.31)), other)
    assert main(["verify", str(other), "--check", str(cpath)]) == 1
    assert "forest hash mismatch" in capsys.readouterr().out
