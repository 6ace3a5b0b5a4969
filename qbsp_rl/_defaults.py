"""The one source of defaults for the online loop: the library, the CLI, the SB3 callback and the recorder.

Only the loop's own settings live here (who acts, budgets, evaluation, iterate selection, seeds, the
held-out protocol). The forest's hyper-parameters are *not* repeated anywhere outside ``QBSPForest``: every
entry point builds its default forest as ``QBSPForest(n_actions, seed=...)`` and passes user overrides
through unchanged.

Why these values: DAgger with best-iterate selection on 10-episode evaluations every 2,000 transitions is
what measured best on the bundled CartPole teacher (``docs/distillation.md``: the last forest of a fixed
budget scored 233, 262, 424 on seeds 0-2, the selected one 477, 500, 491).
"""
from __future__ import annotations

#: ``distill()``'s defaults; ``qbsp-rl distill`` and ``qbsp-rl demo`` expose exactly these.
DISTILL = {
    "mode": "dagger",
    "n_transitions": 30_000,
    "batch_size": 1_000,
    "epsilon": 0.0,
    "eval_every": 2_000,
    "eval_episodes": 10,
    "holdout": 2_000,
    "select_best": True,
}

#: ``distill()``'s default ``n_transitions`` per environment, where it is not ``DISTILL["n_transitions"]``: env id ->
#: transitions. highway-env's simulator steps about 35 times a second on one core (gymnasium's classic control
#: tens of thousands), so 30,000 labelled transitions plus the evaluations take about 20 minutes there; 20,000
#: (highway-env's own DQN recipe trains for 20,000 steps) fit a quarter hour (docs/highway.md §4).
ENV_N_TRANSITIONS = {env_id: 20_000 for env_id in ("highway-fast-v0", "highway-v0")}


def n_transitions_for(env_id: str | None) -> int:
    """``distill()``'s default ``n_transitions`` for ``env_id`` (``None`` or an unlisted id: 30,000).

    Examples
    --------
    >>> n_transitions_for("CartPole-v1"), n_transitions_for("highway-fast-v0"), n_transitions_for(None)
    (30000, 20000, 30000)
    """
    return ENV_N_TRANSITIONS.get(env_id, DISTILL["n_transitions"]) if isinstance(env_id, str) else \
        DISTILL["n_transitions"]


#: Best-iterate selection: the iterates with the top evaluation rewards kept as finalists, and how many times
#: ``eval_episodes`` fresh episodes each finalist plays before the best of them is returned (a single
#: 10-episode evaluation rewards luck: docs/distillation.md).
SELECT_FINALISTS = 3
SELECT_EPISODES_FACTOR = 3

#: The seed every entry point uses when none is given (so the default forest is always seeded).
SEED = 0

#: Rows per ``partial_fit`` for the callback, the recorder and ``RecordTeacher``.
BATCH_SIZE = DISTILL["batch_size"]

#: The final teacher-vs-forest comparison (``qbsp-rl distill``, ``demo``, ``evaluate --teacher``).
FINAL_EPISODES = 100
FINAL_HOLDOUT = 10_000
_EPISODE_SEED_OFFSET = 100_000
_HOLDOUT_SEED_OFFSET = 200_000


def final_seeds(seed: int) -> tuple[int, int]:
    """``(first episode seed, holdout seed)`` of the final comparison for a run seeded with ``seed``.

    They differ from the seeds the periodic evaluations use (those derive from ``seed`` through a
    ``SeedSequence``), so the final score is not measured on the episodes a forest was selected on; and
    ``qbsp-rl evaluate --seed S`` uses the same pair as ``qbsp-rl distill --seed S``, so re-evaluating a
    saved forest reports the same numbers.

    Examples
    --------
    >>> final_seeds(0)
    (100000, 200000)
    """
    return _EPISODE_SEED_OFFSET + int(seed), _HOLDOUT_SEED_OFFSET + int(seed)
