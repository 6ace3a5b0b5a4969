"""Verification of forest policies: bounded safety of the closed loop under linear dynamics
(falsification, cell-exact reachable sets, Z3), certificates that re-check, exact robustness
certificates (and a PGD attack for the teacher), the policy as exact regions, and linearisation of
gymnasium environments.

A Q-BSP cut is a linear inequality in two features (raw ones, or derived ones that are linear in the raw
state), so the forest's greedy policy is piecewise constant over polyhedra; with linear dynamics
``s' = A s + B[:, a]`` the closed loop is a formula of linear real arithmetic (paper Sec. V-D). See
``docs/verification.md``.

z3, torch and gymnasium are imported only inside the functions that need them
(``pip install "qbsp-rl[verify]"``).
"""
from ._common import VerificationResult, simulate_linear
from ._linear import cartpole_linearization, verify_cartpole, verify_horizons, verify_linear
from .certificate import CertificateCheck, check_certificate, forest_hash, make_certificate
from .linearize import LinearizationError, env_step, linearization_error, linearize_env
from .properties import (ActionProperty, PropertyResult, Region, check_property, highway_properties,
                         property_in_simulation)
from .regions import PolicyRegion, export_policy_text, plot_policy_regions, policy_regions
from .robustness import AttackResult, RobustnessResult, certify_ball, pgd_attack, robustness

__all__ = [
    "VerificationResult",
    "verify_linear",
    "verify_horizons",
    "verify_cartpole",
    "cartpole_linearization",
    "simulate_linear",
    "robustness",
    "certify_ball",
    "RobustnessResult",
    "pgd_attack",
    "AttackResult",
    "linearize_env",
    "linearization_error",
    "LinearizationError",
    "env_step",
    "make_certificate",
    "check_certificate",
    "CertificateCheck",
    "forest_hash",
    "policy_regions",
    "export_policy_text",
    "PolicyRegion",
    "plot_policy_regions",
    "ActionProperty",
    "Region",
    "PropertyResult",
    "check_property",
    "highway_properties",
    "property_in_simulation",
]
