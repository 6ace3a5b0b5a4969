"""Certificates: round trips through JSON and the CLI, replayed counterexamples, tampered forests fail."""
import json

import numpy as np
import pytest

pytest.importorskip("z3")

from qbsp_rl.explain.export import to_json  # noqa: E402
from qbsp_rl.model.flat import FlatForest  # noqa: E402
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


def derived_balancer(D=(0.05, 0.1, 1.0, 0.3)):
    """Push right iff z >= 0 for the derived feature z = D . s (every raw feature in it)."""
    return FlatForest(
        n_features=4, n_actions=2, tree_offset=[0, 3], left=[1, -1, -1], f1=[4, 0, 0], f2=[4, 0, 0],
        w1=[1.0, 0, 0], w2=[0.0, 0, 0], b=[0.0, 0, 0], value=[[0, 0], [1.0, 0.0], [0.0, 1.0]], bias=[0.0, 0.0],
        n_samples=[2, 1, 1], sse=[0, 0, 0], lo=np.full(5, -0.2), scale=np.full(5, 0.4), tree_kind=("shared",),
        tree_action=[-1], directions=[list(D)],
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


# ---------------------------------------------------------------------------------------- evidence
def test_reach_proof_carries_evidence_checked_without_proving_again(monkeypatch):
    """A proof by set propagation is checked from its split tree, in exact arithmetic, with no prover call."""
    forest = balancer()
    res, cert = cert_for(forest, 12)
    assert res.method == "reach" and cert["version"] == 2
    ev = cert["evidence"]
    assert ev["kind"] == "split-tree" and ev["horizon"] == 12 and len(ev["segments"]) > 1
    import qbsp_rl.verify._linear as lin
    import qbsp_rl.verify._reach as reach

    def boom(*a, **k):
        raise AssertionError("the check must not prove again")

    monkeypatch.setattr(lin, "verify_linear", boom)
    monkeypatch.setattr(reach.Reach, "advance", boom)
    chk = check_certificate(json.dumps(cert), forest)
    assert chk.ok and "evidence checked in exact arithmetic" in chk.message, chk.message


def _flip_first_action(cert):
    bad = json.loads(json.dumps(cert))
    seg = next(s for s in bad["evidence"]["segments"] if s["a"])
    seg["a"][0] = 1 - seg["a"][0]
    return bad


def test_tampered_evidence_fails_the_check():
    forest = balancer()
    _, cert = cert_for(forest, 12)
    assert check_certificate(cert, forest).ok
    # A wrong action somewhere in the tree.
    chk = check_certificate(_flip_first_action(cert), forest)
    assert not chk.ok and "greedy action" in chk.message, chk.message
    # A tighter bound than the one proved (|theta| <= 2 deg): some cell's safety bound no longer holds.
    import math

    tight = json.loads(json.dumps(cert))
    r = math.radians(2.0)
    from fractions import Fraction

    f = Fraction(r)
    tight["property"]["safe_d"] = [f"{f.numerator}/{f.denominator}"] * 2
    chk = check_certificate(tight, forest)
    assert not chk.ok and "safety row" in chk.message, chk.message
    # A half of a split dropped: the tree no longer covers the box.
    cut = json.loads(json.dumps(cert))
    seg = next(s for s in cut["evidence"]["segments"] if "kids" in s)
    seg["kids"] = seg["kids"][:1]
    chk = check_certificate(cut, forest)
    assert not chk.ok and "both halves" in chk.message, chk.message
    # A multiplier that is not >= 0 is refused, and a longer horizon than the tree's is not proved by it.
    neg = json.loads(json.dumps(cert))
    seg = next(s for s in neg["evidence"]["segments"] if any(h[3] for h in s["cuts"]))
    hint = next(h for h in seg["cuts"] if h[3])
    hint[3][0][1] = -1.0
    assert not check_certificate(neg, forest).ok
    longer = json.loads(json.dumps(cert))
    longer["property"]["horizon"] = 13
    assert not check_certificate(longer, forest).ok
    late = json.loads(json.dumps(cert))
    late["evidence"]["segments"][0]["t0"] = 1
    chk = check_certificate(late, forest)
    assert not chk.ok and "malformed evidence" in chk.message, chk.message


def test_tampered_forest_fails_the_evidence_check_even_with_its_hash():
    """A forest whose cut moved, named by its own hash: the evidence of the other forest does not hold for it."""
    forest = balancer()
    _, cert = cert_for(forest, 12)
    for other in (balancer(w=(1.0, -0.05)), balancer(w=(0.3, 1.0))):
        forged = dict(cert, forest_sha256=forest_hash(other))
        chk = check_certificate(forged, other)
        assert not chk.ok, chk.message
    # Leaf values swapped: the same cuts, the opposite policy.
    swapped = balancer()
    swapped.value[1:] = swapped.value[1:, ::-1].copy()
    chk = check_certificate(dict(cert, forest_sha256=forest_hash(swapped)), swapped)
    assert not chk.ok and "greedy action" in chk.message, chk.message


def test_cli_check_uses_the_evidence(tmp_path, capsys):
    from qbsp_rl.cli import main

    path, cpath = tmp_path / "balancer.json", tmp_path / "cert.json"
    to_json(balancer(), path)
    assert main(["verify", str(path), "--horizon", "12", "--certificate", str(cpath)]) == 0
    assert "evidence" in json.loads(cpath.read_text())
    capsys.readouterr()
    assert main(["verify", str(path), "--check", str(cpath)]) == 0
    assert "evidence checked" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(_flip_first_action(json.loads(cpath.read_text()))))
    assert main(["verify", str(path), "--check", str(bad)]) == 1
    assert "FAILS" in capsys.readouterr().out


def test_reach_smt_evidence_leaves_only_its_sub_boxes_to_z3():
    """Exact ties (left leaf [1, 1]: the lowest action, push left) leave cells to Z3; the evidence says which."""
    forest = balancer()
    forest.value[1] = [1.0, 1.0]
    res, cert = cert_for(forest, 4)
    assert res.method == "reach+smt"
    boxed = [s for s in cert["evidence"]["segments"] if "box" in s]
    assert boxed
    chk = check_certificate(cert, forest)
    assert chk.ok and "Z3 proved the" in chk.message, chk.message
    # A box that does not contain its cell fails.
    bad = json.loads(json.dumps(cert))
    seg = next(s for s in bad["evidence"]["segments"] if "box" in s)
    seg["box"][1] = [float(0.0).hex()] * 4
    chk = check_certificate(bad, forest)
    assert not chk.ok and "not inside the box" in chk.message, chk.message


def test_evidence_of_a_derived_feature_proof_is_checked_exactly(monkeypatch):
    """A reach proof for a cut on a derived feature: its evidence is checked in exact arithmetic (the derived
    feature expanded over the raw state), and it does not hold for a forest whose direction moved."""
    forest = derived_balancer()
    res, cert = cert_for(forest, 12)
    assert res.verified and res.method == "reach" and "evidence" in cert
    import qbsp_rl.verify._linear as lin
    import qbsp_rl.verify._reach as reach

    def boom(*a, **k):
        raise AssertionError("the check must not prove again")

    with monkeypatch.context() as mp:
        mp.setattr(lin, "verify_linear", boom)
        mp.setattr(reach.Reach, "advance", boom)
        chk = check_certificate(cert, forest)
    assert chk.ok and "evidence checked in exact arithmetic" in chk.message, chk.message
    assert forest_hash(derived_balancer((0.05, 0.1, 1.0, 0.31))) != cert["forest_sha256"]
    # the same cut through another direction (it leans on the cart's velocity against the pole), named by its own
    # hash: the evidence is for the other forest and fails
    other = derived_balancer((0.0, 0.0, 1.0, -0.05))
    chk = check_certificate(dict(cert, forest_sha256=forest_hash(other)), other)
    assert not chk.ok, chk.message
    _, cert8 = cert_for(forest, 8)
    assert check_certificate(cert8, forest, rerun=True, strategy="smt").ok  # Z3 alone agrees (a shorter horizon)
