"""The periodic evaluation of :func:`qbsp_rl.distill`: reward on fixed seeds, held-out fidelity and the
best-iterate selection (finalists replayed on fresh episodes; docs/distillation.md)."""
from __future__ import annotations

import copy

import numpy as np

from .. import _defaults
from .metrics import fidelity
from .rollout import evaluate


class _Evaluation:
    """The periodic evaluation of :func:`distill`: reward on fixed seeds, held-out fidelity, best iterate.

    With ``select_best``, the ``_defaults.SELECT_FINALISTS`` iterates with the highest evaluation rewards
    are kept (deep copies), and the last evaluated iterate joins them; :meth:`select` plays each of them on
    ``SELECT_EPISODES_FACTOR`` times as many fresh episodes (seeds after the evaluation's own) and returns
    the best there. The iterate that topped a 10-episode evaluation is partly the luckiest one (measured on
    LunarLander-v3: the top evaluation, 219.2, belonged to an iterate worth 142.9 over 50 other episodes, the
    last iterate 177.3); fresh episodes do not share that luck, and the last iterate, which has learnt from
    the most data, is always among the candidates.
    """

    def __init__(self, env, *, every, episodes, seed, holdout, select_best):
        self.env, self.every, self.episodes, self.seed = env, every, episodes, seed
        self.holdout, self.select_best = holdout, select_best
        self.hold = None
        self.last = 0
        self.finalists = []  # (reward, -transitions, forest copy), best first
        self.latest = None  # the last evaluated iterate, same form
        self.choice = None

    @property
    def best(self):
        """The selected forest: after :meth:`select`, its choice; before, the top of the evaluations."""
        if self.choice is not None:
            return self.choice[1]
        return self.finalists[0][2] if self.finalists else None

    @property
    def best_reward(self) -> float:
        if self.choice is not None:
            return self.choice[0]
        return self.finalists[0][0] if self.finalists else -np.inf

    def due(self, collected: int, total: int) -> bool:
        return self.every is not None and (collected // self.every > self.last // self.every or collected >= total)

    def __call__(self, forest, collected: int) -> dict:
        self.last = collected
        mean, std = evaluate(forest.flat(), self.env, n_episodes=self.episodes, seed=self.seed)
        m = {"reward": mean, "reward_std": std}
        if self.hold is not None:
            m.update({f"holdout_{k}": v for k, v in fidelity(self.hold[1], forest.predict(self.hold[0])).items()})
        k = _defaults.SELECT_FINALISTS
        if self.select_best:
            entry = (mean, -collected, copy.deepcopy(forest))
            self.latest = entry
            if len(self.finalists) < k or mean > self.finalists[-1][0]:
                # ties keep the earlier, smaller-data iterate (it sorts first: -transitions is larger)
                self.finalists.append(entry)
                self.finalists.sort(key=lambda e: (e[0], e[1]), reverse=True)
                del self.finalists[k:]
        return m

    def candidates(self) -> list:
        """The finalists, then the last evaluated iterate when it is not one of them."""
        out = list(self.finalists)
        if self.latest is not None and all(e[1] != self.latest[1] for e in out):
            out.append(self.latest)
        return out

    def select(self) -> dict | None:
        """Play the finalists on fresh episodes and keep the best (ties: the earlier iterate); returns what
        was measured (None when there was nothing to choose from)."""
        cands = self.candidates()
        if len(cands) < 2 or self.choice is not None:
            return None
        n = _defaults.SELECT_EPISODES_FACTOR * self.episodes
        scores = [evaluate(f.flat(), self.env, n_episodes=n, seed=self.seed + self.episodes)[0]
                  for _, _, f in cands]
        i = max(range(len(scores)), key=lambda i: (scores[i], cands[i][1]))
        self.choice = (scores[i], cands[i][2])
        return {"selection_rewards": scores, "selection_transitions": [-e[1] for e in cands],
                "selection_evaluation_rewards": [e[0] for e in cands], "selected": i}
