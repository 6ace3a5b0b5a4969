"""The online layer: teachers, environments and the loop that feeds a forest (the paper's Fig. 1, and DAgger).

* :mod:`qbsp_rl.online.teachers` -- the Teacher protocol and its adapters (SB3, torch, TorchRL, callables);
* :mod:`qbsp_rl.online.rollout` -- environments, ``evaluate``, ``collect_states``, the DAgger runner;
* :mod:`qbsp_rl.online.preflight` -- checks of a teacher and an environment before any work;
* :mod:`qbsp_rl.online.metrics` -- MAE, RMSE, agreement, leaf counts (pure functions);
* :mod:`qbsp_rl.online.loop` -- :class:`OnlineStep` (the one online step every entry point calls) and
  :func:`distill`.

``qbsp_rl.online`` re-exports the loop's names, as the module of that name did in 0.1.
"""
from .loop import (MetricLogger, OnlineStep, TeacherFaultWarning, default_forest, distill, forest_hparams,
                   hparams_text, teacher_fault)

__all__ = ["OnlineStep", "MetricLogger", "TeacherFaultWarning", "distill", "hparams_text", "default_forest",
           "forest_hparams", "teacher_fault"]
