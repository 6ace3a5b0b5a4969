"""Distil a DQN on Ray: N remote TorchRL collectors play, one learner feeds the recorder and the forest.

    python examples/ray_distill.py                               # 2 Ray collectors on a local Ray instance
    python examples/ray_distill.py --collectors 1                # 1 Ray collector
    python examples/ray_distill.py --backend local               # the same loop on one in-process Collector
    python examples/ray_distill.py --mode dagger                 # teacher warm-up, then the forest plays (DAgger)
    python examples/ray_distill.py --address auto                # join a running Ray cluster (see docs/scale.md)
    python examples/ray_distill.py --collect-only --json out.json    # frames/s of collection alone
    python examples/ray_distill.py --smoke                       # tiny budgets

What runs where (``docs/scale.md``):

* each Ray collector (``torchrl.collectors.distributed.RayCollector``, one actor per collector) builds its
  env and plays a copy of the policy: the teacher ``QValueActor`` (``--mode teacher``: it writes
  ``action_value``, so labelling happens on the workers too), or in DAgger mode the forest's
  ``QBSPActor`` behind a teacher module that writes ``teacher_action_value`` (the forest acts, the teacher
  labels, both on the workers);
* the batches travel to this process, where :func:`qbsp_rl.wrappers.torchrl.distill_collector` hands
  them to the ``QBSPRecorder`` (the forest never leaves this process) and, after each fit, sends the
  actor's fixed-size tree buffers back through the collector's weight-sync scheme
  (``RayWeightSyncScheme``, torch.distributed over gloo);
* a worker that dies is replaced by a new collector (``--max-restarts``), or the run stops cleanly; the
  forest is saved (``--save``) however the run ends, Ctrl-C included.

The teacher is the bundled zoo DQN (``qbsp_rl.zoo``) of ``--env`` (CartPole-v1 by default); its Q-network's
MLP is wrapped as a TorchRL ``QValueActor``.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import time
import warnings


def make_env(env_id: str):
    from torchrl.envs import GymEnv

    return GymEnv(env_id)


def teacher_module(env_id: str, spec, *, out_key: str = "action_value"):
    """The bundled zoo teacher's Q-network as a TorchRL module (any leading batch shape)."""
    from tensordict.nn import TensorDictModule
    from torchrl.modules import QValueActor

    from qbsp_rl import zoo

    mlp = zoo.load_teacher(env_id).policy.q_net.q_net  # Box observations: SB3's extractor only flattens
    mlp.eval()
    if out_key == "action_value":
        return QValueActor(mlp, in_keys=["observation"], spec=spec)
    return TensorDictModule(mlp, in_keys=["observation"], out_keys=[out_key])


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="CartPole-v1")
    p.add_argument("--backend", choices=["ray", "local"], default="ray",
                   help="ray: RayCollector with --collectors actors; local: one in-process Collector")
    p.add_argument("--collectors", type=int, default=2)
    p.add_argument("--mode", choices=["teacher", "dagger"], default="teacher")
    p.add_argument("--frames", type=int, default=20_000, help="frames to collect (after the warm-up)")
    p.add_argument("--warmup", type=int, default=2_000, help="teacher-played frames before DAgger")
    p.add_argument("--frames-per-batch", type=int, default=1_000, help="frames per collector batch (all collectors)")
    p.add_argument("--batch-size", type=int, default=1_000, help="rows per partial_fit")
    p.add_argument("--async", dest="sync", action="store_false",
                   help="hand out each collector's batch as it is ready (default: one synchronous round)")
    p.add_argument("--collect-only", action="store_true", help="record the rows but never fit (frames/s of collection)")
    p.add_argument("--max-restarts", type=int, default=1)
    p.add_argument("--address", default=None, help="Ray cluster address ('auto' joins a running cluster)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray instance (default: all)")
    p.add_argument("--cpus-per-collector", type=float, default=1.0)
    p.add_argument("--save", default="runs/ray_distill/forest.qbsp")
    p.add_argument("--json", help="write the run's summary here")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--smoke", action="store_true", help="tiny budgets")
    args = p.parse_args(argv)
    if args.smoke:
        args.frames, args.warmup, args.frames_per_batch, args.batch_size = 800, 400, 200, 400
    for name in ("collectors", "frames", "frames_per_batch", "batch_size"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.sync and args.backend == "ray" and args.frames_per_batch % args.collectors:
        p.error("--frames-per-batch must be a multiple of --collectors for a synchronous RayCollector")
    return args


def collector_factory(args, policy):
    """``make(frames) -> collector`` for :func:`distill_collector`."""
    env_fn = functools.partial(make_env, args.env)
    if args.backend == "local":
        from torchrl.collectors import Collector

        return lambda frames: Collector(env_fn(), policy, frames_per_batch=args.frames_per_batch,
                                        total_frames=frames, auto_register_policy_transforms=False)
    from torchrl.collectors.distributed import RayCollector

    return lambda frames: RayCollector(
        [env_fn] * args.collectors, policy, frames_per_batch=args.frames_per_batch, total_frames=frames,
        sync=args.sync, remote_configs={"num_cpus": args.cpus_per_collector, "memory": 1 << 30},
        collector_kwargs={"auto_register_policy_transforms": False})


class Timer:
    """Steady-state frames/s: from the first batch to the last (collector start-up left out)."""

    def __init__(self):
        self.first = self.last = None
        self.first_frames = self.frames = 0

    def __call__(self, info):
        now = time.perf_counter()
        if self.first is None:
            self.first, self.first_frames = now, info["frames"]
        self.last, self.frames = now, info["frames"]

    @property
    def frames_per_second(self) -> float:
        if self.first is None or self.last == self.first:
            return float("nan")
        return (self.frames - self.first_frames) / (self.last - self.first)


def main(argv=None) -> dict:
    args = parse(argv)
    import numpy as np
    import torch
    from tensordict.nn import TensorDictSequential

    from qbsp_rl import QBSPForest, evaluate
    from qbsp_rl.wrappers.torchrl import QBSPActor, QBSPRecorder, distill_collector

    torch.manual_seed(args.seed)
    torch.set_num_threads(1)
    started_ray = False
    if args.backend == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(address=args.address, num_cpus=None if args.address else args.num_cpus,
                     include_dashboard=False, log_to_driver=False)
            started_ray = True
    load = os.getloadavg()
    summary = {"env": args.env, "backend": args.backend, "collectors": args.collectors if args.backend == "ray" else 1,
               "mode": args.mode, "sync": args.sync, "frames_per_batch": args.frames_per_batch,
               "collect_only": args.collect_only, "load_avg_start": load}
    try:
        spec = make_env(args.env).action_spec
        n_actions = int(spec.space.n)
        forest = QBSPForest(n_actions, seed=args.seed, **({"max_leaves": 8, "n_particles": 2, "n_stages": 2,
                                                           "window": 2_000} if args.smoke else {}))
        batch_size = args.frames + args.warmup + 1 if args.collect_only else args.batch_size
        teacher = teacher_module(args.env, spec)
        os.makedirs(os.path.dirname(args.save) or ".", exist_ok=True)
        phases = []
        if args.mode == "dagger":
            # warm-up: the teacher plays and labels, so the forest has trees to act with
            rec = QBSPRecorder(forest, batch_size=min(args.batch_size, args.warmup), seed=args.seed)
            run = distill_collector(collector_factory(args, teacher), rec, total_frames=args.warmup, policy=teacher,
                                    max_restarts=args.max_restarts, save_path=args.save)
            phases.append(("warm-up (teacher plays)", run, None))
            actor = QBSPActor(forest, spec)
            policy = TensorDictSequential(teacher_module(args.env, spec, out_key="teacher_action_value"), actor)
            rec = QBSPRecorder(forest, batch_size=batch_size, action_value_key="teacher_action_value", seed=args.seed)
        else:
            actor, policy = None, teacher
            rec = QBSPRecorder(forest, batch_size=batch_size, seed=args.seed)
        timer = Timer()
        run = distill_collector(collector_factory(args, policy), rec, total_frames=args.frames, actor=actor,
                                policy=policy, max_restarts=args.max_restarts, save_path=args.save,
                                callback=timer, flush=not args.collect_only)
        phases.append((f"{args.mode} ({'forest' if actor is not None else 'teacher'} plays)", run, timer))
        for name, r, t in phases:
            fps = f", steady {t.frames_per_second:,.0f} frames/s" if t is not None else ""
            print(f"{name}: {r.frames} frames in {r.batches} batches, {r.seconds:.1f} s ({r.frames_per_second:,.0f} "
                  f"frames/s overall{fps}), stopped: {r.stopped}, restarts {r.restarts}, "
                  f"worker frames {r.worker_frames}")
        summary.update({"frames": run.frames, "batches": run.batches, "worker_frames": run.worker_frames,
                        "seconds": run.seconds, "frames_per_second": run.frames_per_second,
                        "steady_frames_per_second": timer.frames_per_second, "stopped": run.stopped,
                        "restarts": run.restarts, "faults": run.faults, "fits": rec.n_fits, "saved": run.saved,
                        "load_avg_end": os.getloadavg()})
        if getattr(forest, "n_features_in_", None) is not None and not args.collect_only:
            mean, std = evaluate(forest, args.env, n_episodes=3 if args.smoke else 20, seed=args.seed)
            summary.update({"forest_reward": mean, "forest_reward_std": std, "n_leaves": np.asarray(
                forest.n_leaves).tolist()})
            print(f"forest: reward {mean:.1f} ± {std:.1f}, leaves per action {summary['n_leaves']}, saved to {run.saved}")
    finally:
        if started_ray:
            import ray

            ray.shutdown()
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(summary, fh, indent=1, default=str)
    return summary


if __name__ == "__main__":
    with warnings.catch_warnings():
        # TorchRL 0.15 deprecates its own weight updaters on import (integration notes, 2.0)
        warnings.filterwarnings("ignore", message="Creating .*WeightUpdater", category=DeprecationWarning)
        main()
    sys.exit(0)
