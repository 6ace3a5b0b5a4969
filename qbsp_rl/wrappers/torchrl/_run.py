"""The learner's loop over any TorchRL collector (local, multi-process, Ray): :func:`distill_collector`."""
from __future__ import annotations

import os
import time
import warnings
from dataclasses import dataclass, field

from ..._validation import ParameterTypeError, ParameterValueError, check_callable, check_int, param_message

__all__ = ["CollectorRun", "WorkerLostWarning", "distill_collector"]


class WorkerLostWarning(RuntimeWarning):
    """A collector worker died during :func:`distill_collector` (the run restarted or stopped cleanly)."""


@dataclass
class CollectorRun:
    """What :func:`distill_collector` did.

    Attributes
    ----------
    forest : QBSPForest
        The recorder's forest (the last one whose fit completed).
    frames : int
        Frames the loop received from the collectors and handed to the recorder (equal to
        ``recorder.frames_seen`` gained during the run).
    batches : int
        Collector batches received.
    worker_frames : int or None
        Frames the collector's workers reported for the last collector (``collector.stats()["worker_frames"]``,
        when the collector has ``stats``), read before it was shut down.
    restarts : int
        Collectors rebuilt after a worker was lost.
    faults : list of str
        One line per lost worker.
    stopped : str
        ``"total_frames"`` (done), ``"exhausted"`` (the collector ended first), ``"callback"``,
        ``"worker lost"`` (no restart left) or ``"interrupted"`` (Ctrl-C).
    saved : str or None
        Where the forest was saved.
    seconds : float
        Wall time of the loop, collector construction and shutdown included.
    """

    forest: object
    frames: int = 0
    batches: int = 0
    worker_frames: int | None = None
    restarts: int = 0
    faults: list = field(default_factory=list)
    stopped: str = "total_frames"
    saved: str | None = None
    seconds: float = 0.0

    @property
    def frames_per_second(self) -> float:
        """Frames per second of wall time over the whole run."""
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


def _worker_lost(exc: BaseException) -> bool:
    """Whether ``exc`` says a remote collector died (Ray's actor errors), as opposed to a bug to raise."""
    try:
        from ray.exceptions import RayActorError
    except ImportError:  # without Ray no collector can raise it
        return False
    return isinstance(exc, RayActorError)


def _weights(collector, policy):
    """What ``collector.update_policy_weights_`` is given: the module itself (the weight-sync schemes of
    multi-process and Ray collectors extract its parameters and buffers), except for the in-process
    ``Collector``, whose fallback update in TorchRL 0.15 only takes a TensorDict of weights."""
    import torch
    from tensordict import TensorDict
    from torchrl.collectors import Collector

    if isinstance(collector, Collector) and isinstance(policy, torch.nn.Module):
        return TensorDict.from_module(policy).data
    return policy


def _shutdown(collector) -> None:
    shutdown = getattr(collector, "shutdown", None)
    if callable(shutdown):
        try:
            shutdown()
        except Exception as exc:  # a collector whose worker died may fail to shut down cleanly: say so, go on
            warnings.warn(f"collector.shutdown() raised {type(exc).__name__}: {exc}", WorkerLostWarning, stacklevel=3)


def distill_collector(make_collector, recorder, *, total_frames: int, actor=None, policy=None,
                      max_restarts: int = 0, save_path=None, callback=None, flush: bool = True) -> CollectorRun:
    """Feed a recorder from a TorchRL collector, one learner for any number of workers, surviving lost workers.

    The loop a TorchRL user writes around a collector, with what a long distributed run needs: the
    batches go to ``recorder`` in this process (the forest never leaves it), the actor's trees are
    re-sent to the workers after every fit (DAgger), a Ray collector whose worker dies is rebuilt
    (``max_restarts``) or the run stops cleanly, Ctrl-C stops it cleanly, and the forest is saved at the
    end either way.

    Parameters
    ----------
    make_collector : callable
        ``make_collector(frames) -> collector``: builds a collector that yields ``frames`` more frames
        (pass it as the collector's ``total_frames``). Called once, and again after each restart with the
        frames still missing. Any TorchRL collector works: ``Collector``, ``MultiSyncCollector``,
        ``RayCollector`` (``torchrl.collectors.distributed``). It must not have ``recorder`` as
        ``postproc``: the loop feeds the recorder itself.
    recorder : QBSPRecorder
        Fed every batch (``recorder(batch)``).
    total_frames : int
        Frames to collect over the whole run.
    actor : QBSPActor, optional
        The forest acting on the workers (DAgger). Refreshed from the forest after every fit.
    policy : torch.nn.Module, optional
        The module whose weights the collector's weight-sync scheme ships
        (``collector.update_policy_weights_(policy)``): once when each collector is built, and after every
        fit when ``actor`` is given. Default: ``actor``. Pass the collector's policy when the actor is part
        of a larger module (e.g. ``TensorDictSequential(actor, EGreedyModule(...))``), or the teacher
        ``QValueActor`` to send its weights once.
    max_restarts : int, default=0
        Collectors to rebuild after a worker dies (a Ray ``RayActorError``: ``ray.kill``, a crashed node).
        Past that the run stops cleanly: ``stopped="worker lost"``, the forest intact and saved.
    save_path : str or os.PathLike, optional
        Save the forest here (atomically) when the run ends, however it ends, once it has been fitted.
    callback : callable, optional
        ``callback(info) -> bool | None`` after every batch; ``info`` has ``"frames"``, ``"batches"``,
        ``"collector"``, ``"recorder"``, ``"restarts"``. Returning ``False`` stops the run.
    flush : bool, default=True
        When the run reaches ``total_frames``, fit the rows still pending in the recorder.

    Returns
    -------
    CollectorRun

    Notes
    -----
    A lost worker is noticed when the collector next hands out a batch: with ``RayCollector(sync=True)``
    the batch of that round is dropped whole (no partial round reaches the forest), with ``sync=False``
    the batches other workers finished are kept. Rows the recorder holds but has not fitted yet survive a
    restart.

    Examples
    --------
    >>> import torch
    >>> from torchrl.collectors import Collector
    >>> from torchrl.envs import GymEnv
    >>> from qbsp_rl import QBSPForest
    >>> from qbsp_rl.wrappers import QBSPRecorder
    >>> from qbsp_rl.online.teachers import CallableTeacher
    >>> import numpy as np
    >>> push = CallableTeacher(lambda s: np.stack([-s[:, 2] - s[:, 3], s[:, 2] + s[:, 3]], 1), n_actions=2)
    >>> rec = QBSPRecorder(QBSPForest(2, max_leaves=4, n_particles=2, n_stages=2, seed=0), batch_size=100,
    ...                    teacher=push)
    >>> run = distill_collector(lambda n: Collector(GymEnv("CartPole-v1"), None, frames_per_batch=50,
    ...                                             total_frames=n), rec, total_frames=200)
    >>> run.frames, run.batches, run.stopped, rec.n_fits
    (200, 4, 'total_frames', 2)
    """
    owner = "distill_collector"
    check_callable(make_collector, "make_collector", owner)
    if not callable(recorder) or not hasattr(recorder, "n_fits"):
        raise ParameterTypeError(param_message("recorder", owner, "a QBSPRecorder", recorder))
    total_frames = check_int(total_frames, "total_frames", owner, low=1)
    max_restarts = check_int(max_restarts, "max_restarts", owner, low=0)
    check_callable(callback, "callback", owner, allow_none=True)
    if save_path is not None and not isinstance(save_path, (str, os.PathLike)):
        raise ParameterTypeError(param_message("save_path", owner, "a path (str or os.PathLike) or None", save_path))
    if actor is not None and not callable(getattr(actor, "refresh", None)):
        raise ParameterTypeError(param_message("actor", owner, "a QBSPActor or None", actor))
    policy = actor if policy is None else policy

    run = CollectorRun(forest=recorder.forest)
    t0 = time.perf_counter()
    try:
        while run.frames < total_frames:
            collector = make_collector(total_frames - run.frames)
            if getattr(collector, "postproc", None) is recorder:
                _shutdown(collector)
                raise ParameterValueError(
                    "distill_collector feeds the recorder itself: build the collector without postproc=recorder "
                    "(it would learn every batch twice).")
            lost = None
            try:
                if policy is not None:
                    collector.update_policy_weights_(_weights(collector, policy))  # current trees, also after a restart
                fits = recorder.n_fits
                batches = iter(collector)
                while run.frames < total_frames:
                    try:
                        batch = next(batches)
                    except StopIteration:
                        run.stopped = "exhausted"
                        break
                    except Exception as exc:
                        if not _worker_lost(exc):
                            raise
                        lost = exc
                        break
                    run.frames += int(batch.numel())
                    run.batches += 1
                    recorder(batch)
                    if actor is not None and recorder.n_fits != fits:
                        fits = recorder.n_fits
                        actor.refresh(recorder.forest)
                        collector.update_policy_weights_(_weights(collector, policy))  # next batch: new trees
                    if callback is not None and callback({"frames": run.frames, "batches": run.batches,
                                                          "collector": collector, "recorder": recorder,
                                                          "restarts": run.restarts}) is False:
                        run.stopped = "callback"
                        break
                if lost is None and callable(getattr(collector, "stats", None)):
                    try:
                        run.worker_frames = collector.stats().get("worker_frames")
                    except Exception:  # stats are informative only
                        run.worker_frames = None
            finally:
                _shutdown(collector)
            if lost is None:
                break
            run.faults.append(f"after {run.frames} frames: {type(lost).__name__}: {str(lost).splitlines()[0]}")
            if run.restarts >= max_restarts:
                run.stopped = "worker lost"
                warnings.warn(f"{owner}: a collector worker was lost after {run.frames} frames and no restart is left "
                              f"(max_restarts={max_restarts}); stopping with the forest as it was "
                              f"({recorder.n_fits} fits).", WorkerLostWarning, stacklevel=2)
                break
            run.restarts += 1
            warnings.warn(f"{owner}: a collector worker was lost after {run.frames} frames; building a new "
                          f"collector (restart {run.restarts} of {max_restarts}).", WorkerLostWarning, stacklevel=2)
        if run.stopped == "total_frames" and flush:
            recorder.flush()
    except KeyboardInterrupt:
        run.stopped = "interrupted"
        warnings.warn(f"{owner} interrupted after {run.frames} frames; the forest is the last one whose fit "
                      f"completed ({recorder.n_fits} fits).", RuntimeWarning, stacklevel=2)
    finally:
        run.seconds = time.perf_counter() - t0
        run.forest = recorder.forest
        if save_path is not None and getattr(run.forest, "n_features_in_", None) is not None:
            run.forest.save(save_path)
            run.saved = os.fspath(save_path)
    return run
