"""Finite-difference linearisation of gymnasium environments, against closed forms and the real step."""
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from qbsp_rl.verify import cartpole_linearization, env_step, linearization_error, linearize_env  # noqa: E402


def test_cartpole_matches_the_closed_form():
    A, B = linearize_env("CartPole-v1", np.zeros(4))
    A0, B0 = cartpole_linearization()
    np.testing.assert_allclose(A, A0, atol=1e-8)
    np.testing.assert_allclose(B, B0, atol=1e-12)


def test_mountaincar_jacobian_and_exactness_at_the_operating_point():
    """v' = v + (a - 1) 0.001 - 0.0025 cos(3 p), p' = p + v': dv'/dp = 0.0075 sin(3 p)."""
    x0 = np.array([-0.3, 0.01])
    A, B = linearize_env("MountainCar-v0", x0)
    dv_dp = 0.0075 * np.sin(3 * x0[0])
    np.testing.assert_allclose(A, [[1 + dv_dp, 1.0], [dv_dp, 1.0]], atol=1e-8)
    env = gym.make("MountainCar-v0")
    for a in range(3):
        np.testing.assert_allclose(A @ x0 + B[:, a], env_step(env, x0, a), atol=1e-15)


def test_error_is_small_near_the_point_and_large_far_from_it():
    """Along trajectories near the operating point the model is good; across MountainCar's valley it is not."""
    env = gym.make("MountainCar-v0")
    x0 = np.array([-np.pi / 6, 0.0])
    A, B = linearize_env(env, x0)
    rng = np.random.default_rng(0)

    def rollout(s, n):
        S, acts = [np.array(s)], []
        for _ in range(n):
            a = int(rng.integers(3))
            acts.append(a)
            S.append(env_step(env, S[-1], a))
        return np.array(S), np.array(acts)

    near = linearization_error(env, A, B, [rollout(x0 + [0.01, 0.0], 40)], x0=x0, horizons=(10,))
    far = linearization_error(env, A, B, [rollout([-1.1, 0.0], 40), rollout([0.3, 0.0], 40)], x0=x0, horizons=(10,))
    assert near.relative_per_feature[1] < 0.02
    assert far.relative_per_feature[1] > 0.3
    assert far.horizon_drift[10][0] > 10 * near.horizon_drift[10][0]
    with pytest.raises(ValueError, match="n \\+ 1 states for n actions"):
        linearization_error(env, A, B, [(np.zeros((3, 2)), np.zeros(3, dtype=int))])


def test_environment_without_settable_state_is_rejected():
    with pytest.raises(TypeError, match="'unwrapped.state' can be set"):
        linearize_env("FrozenLake-v1", [0.0])
