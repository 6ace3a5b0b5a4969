"""Train a TorchRL DQN on CartPole-v1 and distil it online into a Q-BSP forest.

The whole pipeline uses TorchRL's own pieces: a ``QValueActor`` with ``EGreedyModule`` exploration, a
``Collector`` (or ``MultiSyncCollector`` with ``--workers 2``), a replay buffer, ``DQNLoss`` (rl-zoo's CartPole
hyper-parameters, with a hard target copy every 10 gradient steps) and ``TensorboardLogger``. The teacher kept
for DAgger and the final comparison is the DQN's best evaluated weights (``--last-teacher`` to opt out).
qbsp-rl adds two objects:

1. ``QBSPRecorder`` as the collector's ``postproc``: every collected batch passes through it in the main
   process, the teacher's ``action_value`` rows go into the distillation buffer (random warm-up frames are
   skipped) and the forest is fitted every ``--distill-batch`` rows, while the DQN trains. Fidelity
   (``distill/mae``, ``/rmse``, ``/agreement``, ``/n_leaves``) lands in TensorBoard.
2. ``QBSPActor``: the forest as a drop-in TorchRL actor, evaluated with ``env.rollout`` during training
   and, after training, used as the collector's policy for ``--dagger-frames`` frames while a second
   recorder labels every state the forest visits with the frozen teacher (DAgger). Its weights reach the
   collector workers through ``collector.update_policy_weights_``.

At the end it compares, on the same ``--final-episodes`` seeded episodes and the same held-out
teacher-played states, the teacher, the forest as distilled during training (``forest_online.qbsp``) and
the forest after DAgger (``forest_dagger.qbsp``): return, MAE, RMSE, agreement and leaves per action, also
written to ``summary.json``.

Run (from the repository root)::

    python examples/torchrl_dqn_distill.py                  # the full configuration
    python examples/torchrl_dqn_distill.py --workers 2      # the same with a 2-process collector
    python examples/torchrl_dqn_distill.py --workers 2 --distributed mp   # torch.distributed workers
    python examples/torchrl_dqn_distill.py --smoke          # tiny budgets, for a quick check
    tensorboard --logdir runs/torchrl_dqn_distill
"""
from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import time

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import LazyTensorStorage, ReplayBuffer
from torchrl.envs import GymEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate
from torchrl.record.loggers import TensorboardLogger
from torchrl.weight_update import SharedMemWeightSyncScheme

from qbsp_rl import QBSPForest
from qbsp_rl.online.metrics import fidelity
from qbsp_rl.wrappers import QBSPActor, QBSPRecorder

SMOKE = dict(total_frames=600, frames_per_batch=100, init_random_frames=100, utd=0.2, buffer_size=2000,
             eps_frames=300, hidden=[16], distill_batch=200, dagger_frames=200, eval_every=300, eval_episodes=1,
             final_episodes=2, heldout=200, max_leaves=8, n_particles=4, n_stages=3, window=600)


def make_env(env_id: str, categorical: bool = False) -> GymEnv:
    """Module level so that collector worker processes can rebuild it."""
    return GymEnv(env_id, categorical_action_encoding=categorical)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--categorical", action="store_true", help="categorical instead of one-hot actions")
    p.add_argument("--seed", type=int, default=0)
    g = p.add_argument_group("DQN (rl-zoo's CartPole recipe, in TorchRL terms)")
    g.add_argument("--total-frames", type=int, default=51_200)
    g.add_argument("--frames-per-batch", type=int, default=256)
    g.add_argument("--init-random-frames", type=int, default=1000)
    g.add_argument("--utd", type=float, default=0.5, help="gradient steps per collected frame")
    g.add_argument("--dqn-batch", type=int, default=64)
    g.add_argument("--buffer-size", type=int, default=100_000)
    g.add_argument("--lr", type=float, default=2.3e-3)
    g.add_argument("--gamma", type=float, default=0.99)
    g.add_argument("--target-update", type=int, default=10, help="gradient steps between target copies")
    g.add_argument("--loss", default="l2", choices=["l2", "smooth_l1"])
    g.add_argument("--max-grad-norm", type=float, default=None, help="clip gradients to this norm")
    g.add_argument("--last-teacher", action="store_true",
                   help="distil from the last DQN weights instead of the best evaluated ones")
    g.add_argument("--eps-frames", type=int, default=8000, help="frames to anneal epsilon from 1 to --eps-end")
    g.add_argument("--eps-end", type=float, default=0.04)
    g.add_argument("--hidden", type=int, nargs="+", default=[256, 256])
    g = p.add_argument_group("distillation")
    g.add_argument("--distill-batch", type=int, default=1000, help="rows per forest.partial_fit")
    g.add_argument("--dagger-frames", type=int, default=10_000,
                   help="frames collected by the forest after training, labelled by the teacher (0: none)")
    g.add_argument("--target", default="advantage", choices=["advantage", "shared", "q"])
    g.add_argument("--max-leaves", type=int, default=32)
    g.add_argument("--window", type=int, default=10_000)
    g.add_argument("--n-particles", type=int, default=20)
    g.add_argument("--n-stages", type=int, default=10)
    g = p.add_argument_group("evaluation and output")
    g.add_argument("--eval-every", type=int, default=10_000, help="frames between evaluations while training")
    g.add_argument("--eval-episodes", type=int, default=5)
    g.add_argument("--final-episodes", type=int, default=20)
    g.add_argument("--heldout", type=int, default=5000, help="held-out teacher-played states for fidelity")
    g.add_argument("--workers", type=int, default=1, help=">1 collects with MultiSyncCollector")
    g.add_argument("--distributed", choices=["mp", "submitit"], default=None,
                   help="collect with torchrl's DistributedCollector (--workers workers) using this launcher")
    g.add_argument("--log-dir", default="runs/torchrl_dqn_distill")
    g.add_argument("--smoke", action="store_true", help="tiny budgets (overrides the defaults above)")
    args = p.parse_args(argv)
    if args.smoke:
        defaults = vars(p.parse_args([]))
        for k, v in SMOKE.items():
            if getattr(args, k) == defaults[k]:  # explicit flags still win
                setattr(args, k, v)
    return args


def make_collector(args, policy, frames, postproc, init_random_frames=None):
    """(collector, remote): a remote collector's workers hold copies of ``policy`` kept in sync by
    ``update_policy_weights_``; ``postproc`` (the recorder) always runs here, in the main process."""
    env_fn = functools.partial(make_env, args.env, args.categorical)
    common = dict(frames_per_batch=args.frames_per_batch, total_frames=frames, postproc=postproc)
    if init_random_frames:
        common["init_random_frames"] = init_random_frames
    if args.distributed:
        # torch.distributed workers: launcher "mp" on this machine, "submitit" for a SLURM cluster
        from torchrl.collectors.distributed import DistributedCollector

        return DistributedCollector([env_fn] * args.workers, policy, launcher=args.distributed, sync=True,
                                    **common), True
    common["auto_register_policy_transforms"] = False
    if args.workers > 1:
        # atomic: workers only see new weights at update_policy_weights_, never a half-written forest
        return MultiSyncCollector([env_fn] * args.workers, policy, **common,
                                  weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)}), True
    env = env_fn()
    env.set_seed(args.seed)
    return Collector(env, policy, **common), False  # runs the very policy object given: nothing to sync


def play(env, policy, n_episodes: int, seed: int) -> list[float]:
    """Returns of ``n_episodes`` greedy episodes; episode k starts from ``env.set_seed(seed + k)``."""
    out = []
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for k in range(n_episodes):
            env.set_seed(seed + k)
            ro = env.rollout(10_000, policy, break_when_any_done=True)
            out.append(float(ro["next", "reward"].sum()))
    return out


def teacher_states(env, teacher, n: int, seed: int):
    """``n`` states visited by the greedy teacher, with its Q-vectors (the held-out fidelity set)."""
    X, Q = [], []
    k = 0
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        while sum(map(len, X)) < n:
            env.set_seed(seed + k)
            ro = env.rollout(n, teacher, break_when_any_done=True)
            X.append(ro["observation"].numpy())
            Q.append(ro["action_value"].numpy())
            k += 1
    return np.concatenate(X)[:n], np.concatenate(Q)[:n]


def run(args) -> dict:
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    t_start = time.perf_counter()
    os.makedirs(args.log_dir, exist_ok=True)
    logger = TensorboardLogger(exp_name="run", log_dir=args.log_dir)
    eval_env = make_env(args.env, args.categorical)
    spec = eval_env.action_spec
    n_obs = eval_env.observation_spec["observation"].shape[-1]
    n_actions = spec.space.n

    # ---- the teacher: TorchRL's DQN
    teacher = QValueActor(MLP(in_features=n_obs, out_features=n_actions, num_cells=args.hidden),
                          in_keys=["observation"], spec=spec)
    egreedy = EGreedyModule(spec, eps_init=1.0, eps_end=args.eps_end, annealing_num_steps=args.eps_frames)
    explore = TensorDictSequential(teacher, egreedy)
    loss = DQNLoss(teacher, action_space=spec, delay_value=True, loss_function=args.loss)
    loss.make_value_estimator(gamma=args.gamma)
    target_updater = HardUpdate(loss, value_network_update_interval=args.target_update)
    optim = torch.optim.Adam(loss.parameters(), lr=args.lr)
    rb = ReplayBuffer(storage=LazyTensorStorage(args.buffer_size), batch_size=args.dqn_batch)

    # ---- the student: a forest trained by the recorder as the DQN learns
    forest = QBSPForest(n_actions, target=args.target, max_leaves=args.max_leaves, window=args.window,
                        n_particles=args.n_particles, n_stages=args.n_stages, seed=args.seed)
    recorder = QBSPRecorder(forest, batch_size=args.distill_batch, logger=logger)
    actor = None

    def evaluate(step, n_episodes, seed):
        nonlocal actor
        row = {"teacher": float(np.mean(play(eval_env, teacher, n_episodes, seed)))}
        if recorder.n_fits:
            actor = QBSPActor(forest, spec) if actor is None else actor.refresh()
            row["forest"] = float(np.mean(play(eval_env, actor, n_episodes, seed)))
        for k, v in row.items():
            logger.log_scalar(f"eval/{k}_return", v, step=step)
        return row

    collector, remote = make_collector(args, explore, args.total_frames, postproc=recorder,
                                       init_random_frames=args.init_random_frames)
    frames, grad_steps, next_eval = 0, 0, args.eval_every
    best = (-np.inf, None, None)  # (return, frames, weights) of the best evaluated teacher
    try:
        for batch in collector:
            batch = batch.reshape(-1)
            frames += batch.numel()
            rb.extend(batch)
            egreedy.step(batch.numel())
            if frames >= args.init_random_frames:
                for _ in range(max(1, int(args.utd * batch.numel()))):
                    loss_td = loss(rb.sample())
                    optim.zero_grad()
                    loss_td["loss"].backward()
                    if args.max_grad_norm:
                        torch.nn.utils.clip_grad_norm_(loss.parameters(), args.max_grad_norm)
                    optim.step()
                    target_updater.step()
                    grad_steps += 1
                logger.log_scalar("dqn/loss", float(loss_td["loss"].detach()), step=frames)
            logger.log_scalar("dqn/epsilon", float(egreedy.eps), step=frames)
            if remote:
                collector.update_policy_weights_(explore)  # the DQN's new weights and epsilon
            if frames >= next_eval:
                next_eval += args.eval_every
                row = evaluate(frames, args.eval_episodes, seed=10_000)
                if row["teacher"] >= best[0]:
                    best = (row["teacher"], frames, copy.deepcopy(teacher.state_dict()))
                last = recorder.last_metrics
                print(f"[train] frames {frames:>7d}  teacher {row['teacher']:6.1f}  forest {row.get('forest', float('nan')):6.1f}"
                      f"  agreement {last.get('agreement', float('nan')):.3f}  leaves {last.get('n_leaves', 0):.1f}", flush=True)
    finally:
        collector.shutdown()
    recorder.flush()
    # DQN on CartPole is unstable (returns can collapse late in training); like SB3's EvalCallback with
    # best_model_save_path, keep the best evaluated weights as the teacher from here on
    teacher_frames = frames
    if best[2] is not None and not args.last_teacher:
        teacher.load_state_dict(best[2])
        teacher_frames = best[1]
        print(f"[teacher] using the weights evaluated at frame {teacher_frames} (return {best[0]:.1f})")
    # a frozen copy of the forest distilled during training, to compare with the DAgger-refined one
    forest.save(os.path.join(args.log_dir, "forest_online.qbsp"))
    forests = {"online": QBSPForest.load(os.path.join(args.log_dir, "forest_online.qbsp"))}

    # ---- DAgger: the forest acts, the frozen teacher labels every state it visits
    dagger = None
    if args.dagger_frames > 0:
        actor = QBSPActor(forest, spec) if actor is None else actor.refresh()
        dagger = QBSPRecorder(forest, batch_size=args.distill_batch, teacher=teacher, logger=logger,
                              log_prefix="dagger")
        collector, remote = make_collector(args, actor, args.dagger_frames, postproc=dagger)
        fits = dagger.n_fits
        try:
            for _ in collector:
                if dagger.n_fits != fits:  # new trees: play them from the next batch on, in every worker
                    fits = dagger.n_fits
                    actor.refresh()
                    if remote:
                        collector.update_policy_weights_(actor)
        finally:
            collector.shutdown()
        dagger.flush()
        forest.save(os.path.join(args.log_dir, "forest_dagger.qbsp"))
        forests["dagger"] = forest

    # ---- final evaluation: the same seeded episodes and held-out teacher-played states for everyone
    teacher_returns = play(eval_env, teacher, args.final_episodes, seed=20_000)
    X, Q = teacher_states(eval_env, teacher, args.heldout, seed=30_000)
    summary = {
        "frames": frames, "gradient_steps": grad_steps, "dagger_frames": args.dagger_frames,
        "teacher_frames": teacher_frames,
        "heldout_states": int(len(X)), "skipped_rows": recorder.n_skipped,
        "fits": recorder.n_fits + (dagger.n_fits if dagger else 0),
        "teacher": {"return_mean": float(np.mean(teacher_returns)), "return_std": float(np.std(teacher_returns))},
    }
    for name, f in forests.items():
        returns = play(eval_env, QBSPActor(f, spec), args.final_episodes, seed=20_000)
        summary[f"forest_{name}"] = {
            "return_mean": float(np.mean(returns)), "return_std": float(np.std(returns)),
            **{f"heldout_{k}": v for k, v in fidelity(Q, f.predict(X)).items()},
            "leaves_per_action": np.asarray(f.n_leaves).tolist(), "leaves_total": int(f.n_leaves_total),
        }
    step = frames + args.dagger_frames
    logger.log_scalar("final/teacher_return_mean", summary["teacher"]["return_mean"], step=step)
    for name in forests:
        for k in ("return_mean", "heldout_mae", "heldout_rmse", "heldout_agreement", "leaves_total"):
            logger.log_scalar(f"final/{name}_{k}", float(summary[f"forest_{name}"][k]), step=step)
    logger.experiment.flush()
    summary["wall_seconds"] = time.perf_counter() - t_start
    summary["args"] = vars(args)
    with open(os.path.join(args.log_dir, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=2)

    cols = [("teacher (DQN)", summary["teacher"])] + [
        ({"online": "forest (online)", "dagger": "forest (+DAgger)"}[n], summary[f"forest_{n}"]) for n in forests]
    w = 20
    print("\n" + " " * 28 + "".join(f"{c:>{w}s}" for c, _ in cols))
    print(f"{'return, ' + str(args.final_episodes) + ' seeded episodes':28s}"
          + "".join(f"{d['return_mean']:>{w - 8}.1f} ± {d['return_std']:<5.1f}" for _, d in cols))
    rows = [("held-out MAE", "heldout_mae", ".4f"), ("held-out RMSE", "heldout_rmse", ".4f"),
            ("held-out agreement", "heldout_agreement", ".3f")]
    for label, key, fmt in rows:
        print(f"{label:28s}" + "".join(f"{format(d[key], fmt) if key in d else '-':>{w}s}" for _, d in cols))
    def leaves(d):
        if "leaves_total" not in d:
            return "-"
        return " ".join(f"{v:g}" for v in d["leaves_per_action"]) + f" ({d['leaves_total']})"

    print(f"{'leaves per action (total)':28s}" + "".join(f"{leaves(d):>{w}s}" for _, d in cols))
    print(f"frames {frames} + DAgger {args.dagger_frames}, {summary['fits']} fits, {len(X)} held-out states, "
          f"{summary['wall_seconds']:.0f} s; logs in {logger.log_dir}")
    logger.close()
    return summary


def main(argv=None) -> int:
    run(parse_args(argv))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
