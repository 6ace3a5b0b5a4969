"""TorchRL integration: distil a teacher's rollouts online and deploy the forest as a TorchRL actor.

Three pieces, each following TorchRL's own contracts (TorchRL 0.15, tensordict 0.15):

* :class:`QBSPRecorder` - a :class:`torchrl.envs.Transform` that takes ``(observation, action_value)``
  rows from a teacher's rollouts (a ``QValueActor`` writes ``action_value``) and feeds the forest every
  ``batch_size`` rows through the shared :class:`~qbsp_rl.online.OnlineStep`. It works on a
  ``TransformedEnv``, as a collector ``postproc`` and as a replay-buffer transform.
* :class:`QBSPActor` - the forest as a ``TensorDictModuleBase`` writing ``action``, ``action_value`` and
  ``chosen_action_value`` the way ``QValueModule`` does, for one-hot and categorical action specs. Its
  trees live in fixed-size torch buffers, so TorchRL's weight synchronisation
  (``collector.update_policy_weights_(actor)``) ships them to collector workers, local or remote.
* :func:`distill_collector` - the learner's loop over any collector (local, multi-process, Ray): feeds the
  recorder, re-sends the actor's trees after each fit, rebuilds a Ray collector whose worker died or stops
  cleanly, and saves the forest however the run ends (:class:`CollectorRun` says what happened).
* :class:`~qbsp_rl.online.teachers.TorchRLTeacher` - the teacher adapter for tensordict modules that write
  ``action_value``; it lives with the other teachers in :mod:`qbsp_rl.online.teachers` and is re-exported here.

See ``docs/torchrl.md`` for where each piece runs with multi-process and distributed collectors, and
``docs/scale.md`` for Ray.
"""
try:
    import torch  # noqa: F401
    import tensordict  # noqa: F401
    import torchrl  # noqa: F401
except ImportError as exc:  # pragma: no cover - exercised only without the extra installed
    raise ImportError(
        'qbsp_rl.wrappers.torchrl needs TorchRL and tensordict: pip install "qbsp-rl[torchrl]"'
    ) from exc

from ...online.teachers import TorchRLTeacher
from ._actor import QBSPActor
from ._recorder import QBSPRecorder
from ._run import CollectorRun, WorkerLostWarning, distill_collector

__all__ = ["CollectorRun", "QBSPActor", "QBSPRecorder", "TorchRLTeacher", "WorkerLostWarning", "distill_collector"]
