"""Bring your own DQN: an environment qbsp-rl has never seen, end to end (docs/own-dqn.md walks through it).

1. ``Hover``, an unregistered gymnasium env defined below: a vehicle holding its altitude. Two features in
   different units (altitude error in metres, vertical speed in m/s), three actions (thrust down, idle,
   thrust up), and dynamics that are exactly linear, so they can be verified as they are.
2. An SB3 DQN trained behind ``VecNormalize``, saved the SB3 way (``model.zip`` + ``vecnormalize.pkl``).
3. The teacher reloaded from disk *with* its statistics (``zoo.resolve_teacher(zip, vec_normalize=pkl)``).
4. Pre-flight checks, then distillation online (DAgger) into a forest that carries the env's names.
5. Teacher and forest evaluated on the same episodes; the forest's rules printed with names; the forest
   saved, reloaded, and checked to act identically.
6. A bounded safety property proved (or refuted) by ``verify_linear`` under the env's own linear model.

Run:  python examples/own_dqn.py [--steps 6000] [--n-transitions 6000] [--horizon 20] [--out own_dqn_out]

It takes one to three minutes on one core (the DQN's training is most of it); the test suite runs it smaller
(tests/test_own_dqn.py).
"""
from __future__ import annotations

import argparse
import json
import os
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

DT = 0.1  # seconds per step
THRUST = (-1.0, 0.0, 1.0)  # vertical acceleration (m/s^2) of actions 0, 1, 2
FEATURES = ("altitude error (m)", "vertical speed (m/s)")
ACTIONS = ("thrust down", "idle", "thrust up")


class Hover(gym.Env):
    """Hold an altitude: s = (altitude error z, vertical speed v); z' = z + DT v, v' = v + DT a.

    Reward 1 - |z| / 10 per step; the episode ends when |z| > 10 (a crash) or after 200 steps. Starts uniform
    in |z| <= 4 m, |v| <= 1 m/s. Observations are the float64 state itself, so the linear model below is the
    env's exact dynamics.
    """

    metadata = {"render_modes": []}

    def __init__(self, max_steps: int = 200):
        high = np.array([10.0, 5.0])
        self.observation_space = spaces.Box(-high, high, dtype=np.float64)
        self.action_space = spaces.Discrete(3)
        self.max_steps = max_steps
        self.state = np.zeros(2)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.state = self.np_random.uniform([-4.0, -1.0], [4.0, 1.0])
        self.t = 0
        return self.state.copy(), {}

    def step(self, action):
        z, v = self.state
        self.state = np.array([z + DT * v, v + DT * THRUST[int(action)]])
        self.t += 1
        crashed = bool(abs(self.state[0]) > 10.0)
        reward = 0.0 if crashed else 1.0 - abs(self.state[0]) / 10.0
        return self.state.copy(), reward, crashed, self.t >= self.max_steps, {}


def linear_model():
    """``s' = A s + B[:, a]``: Hover's dynamics, exactly."""
    A = [[1.0, DT], [0.0, 1.0]]
    B = [[0.0, 0.0, 0.0], [DT * u for u in THRUST]]
    return A, B


def train_teacher(steps: int, out: str, seed: int = 0):
    """A small DQN behind VecNormalize, saved as SB3 saves it: ``dqn.zip`` and ``vecnormalize.pkl``."""
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.manual_seed(seed)
    venv = VecNormalize(DummyVecEnv([Hover]), norm_reward=False)
    venv.seed(seed)
    model = DQN("MlpPolicy", venv, learning_rate=1e-3, buffer_size=max(steps, 1000), learning_starts=500,
                batch_size=64, train_freq=4, target_update_interval=250, exploration_fraction=0.3,
                exploration_final_eps=0.05, gamma=0.95, policy_kwargs={"net_arch": [32, 32]}, seed=seed, device="cpu")
    model.learn(steps)
    os.makedirs(out, exist_ok=True)
    model.save(os.path.join(out, "dqn.zip"))
    venv.save(os.path.join(out, "vecnormalize.pkl"))  # SB3's format: a pickle (open only files you trust)
    return os.path.join(out, "dqn.zip"), os.path.join(out, "vecnormalize.pkl")


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=6000, help="DQN training steps")
    ap.add_argument("--n-transitions", type=int, default=6000, help="transitions distilled")
    ap.add_argument("--max-leaves", type=int, default=16, help="leaf cap per tree")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes")
    ap.add_argument("--horizon", type=int, default=20, help="verification horizon (steps)")
    ap.add_argument("--timeout", type=float, default=120.0, help="verification budget (s)")
    ap.add_argument("--out", default="own_dqn_out", help="output directory")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    import torch

    import qbsp_rl
    from qbsp_rl import EnvInfo, QBSPForest, zoo
    from qbsp_rl.explain.export import export_text
    from qbsp_rl.online.preflight import preflight
    from qbsp_rl.verify import verify_linear

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    zip_path, stats_path = train_teacher(args.steps, args.out, seed=args.seed)
    print(f"trained a DQN for {args.steps} steps behind VecNormalize in {time.perf_counter() - t0:.1f} s")

    # Reloaded from disk: DQN.load alone would forget the statistics, so they are passed by path.
    teacher = zoo.resolve_teacher(zip_path, vec_normalize=stats_path)
    preflight(teacher, Hover())  # what distill checks first: spaces, actions, width

    forest = QBSPForest(teacher.n_actions, max_leaves=args.max_leaves, window=4000, seed=args.seed)
    forest.env_info = EnvInfo(env_id="Hover", feature_names=FEATURES, action_names=ACTIONS)
    t0 = time.perf_counter()
    forest = qbsp_rl.distill(teacher, Hover(), forest, eval_env=Hover(), n_transitions=args.n_transitions,
                             batch_size=500, eval_every=1000, eval_episodes=5, holdout=500, seed=args.seed,
                             progress=False)
    print(f"distilled {args.n_transitions} transitions in {time.perf_counter() - t0:.1f} s "
          "(DAgger, the best evaluated iterate kept)")

    seed = 10_000 + args.seed  # episodes neither training nor selection saw
    t_mean, t_std = qbsp_rl.evaluate(teacher, Hover(), n_episodes=args.episodes, seed=seed)
    f_mean, f_std = qbsp_rl.evaluate(forest, Hover(), n_episodes=args.episodes, seed=seed)
    X, Q = qbsp_rl.collect_states(teacher, Hover(), 10 * args.episodes + 1000, seed=seed)
    fid = qbsp_rl.fidelity(Q, forest.predict(X))
    leaves = [float(v) for v in forest.n_leaves]
    print(f"reward over {args.episodes} episodes: teacher {t_mean:.1f} ± {t_std:.1f}, forest {f_mean:.1f} ± {f_std:.1f}")
    print(f"held-out agreement {fid['agreement']:.3f}, RMSE {fid['rmse']:.3f}; leaves per action "
          + " / ".join(f"{v:g}" for v in leaves))

    rules = export_text(forest, precision=3)  # the names come from forest.env_info
    with open(os.path.join(args.out, "rules.txt"), "w", encoding="utf-8") as fh:
        fh.write(rules + "\n")
    print("\n".join(rules.splitlines()[:8]) + f"\n... ({len(rules.splitlines())} lines in {args.out}/rules.txt)")
    path = os.path.join(args.out, "hover.qbsp")
    forest.save(path)
    again = qbsp_rl.load(path)
    assert again.env_info == forest.env_info
    assert np.array_equal(again.act(X), forest.act(X))
    print(f"saved {path}; reloaded: same actions on {len(X)} states, env_info {again.env_info.env_id!r} "
          f"with features {list(again.env_info.feature_names)}")

    # The property: from |z| <= 1 m, |v| <= 0.5 m/s, the altitude error stays within 2.5 m for `horizon`
    # steps. Thrusting the wrong way from z = 1, v = 0.5 leaves the band at step 14, idling at step 31: up to
    # 30 steps it says the forest never pushes the wrong way for long, past 30 that it actually brakes.
    A, B = linear_model()
    res = verify_linear(again, A, B, init_low=[-1.0, -0.5], init_high=[1.0, 0.5], safe_C=[[1.0, 0.0], [-1.0, 0.0]],
                        safe_d=[2.5, 2.5], horizon=args.horizon, timeout=args.timeout)
    print(f"verification (|z| <= 2.5 m for {args.horizon} steps from |z| <= 1, |v| <= 0.5): {res}")
    result = {"teacher_reward": [t_mean, t_std], "forest_reward": [f_mean, f_std], "agreement": fid["agreement"],
              "rmse": fid["rmse"], "leaves_per_action": leaves, "verification": res.status,
              "verification_method": res.method, "horizon": args.horizon, "verification_seconds": res.seconds}
    with open(os.path.join(args.out, "result.json"), "w", encoding="utf-8") as fh:
        json.dump(result, fh, indent=1)
    return result


if __name__ == "__main__":
    main()
