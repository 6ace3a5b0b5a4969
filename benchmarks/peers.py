"""The distillers compared in the paper benchmark, behind one small interface.

Every system learns from the same teacher data, ``states (n, d)`` with the teacher's full Q-vectors
``q_values (n, m)``, and answers ``predict(states) -> (n, m)`` (``None`` for classifiers, which have
no Q-values), ``act(states) -> (n,)`` and ``leaves() -> dict``. Online systems learn in batches with
``partial_fit``; offline ones ``fit`` once on everything.

Systems
-------
``QBSPDistiller``
    :class:`qbsp_rl.QBSPForest`, any constructor settings (the library defaults unless told).
``RiverPerAction``
    One river regressor per action, learned one sample at a time (``learn_one``): the FIMT-DD stand-in
    ``HoeffdingTreeRegressor(leaf_prediction="model")`` (linear model leaves, as FIMT-DD has) and the
    online Mondrian forest ``AMFRegressor``.
``CARTPerAction``
    One scikit-learn ``DecisionTreeRegressor`` per action, offline, ``max_leaf_nodes`` set by the caller
    (the benchmark matches it to Q-BSP's leaves per action).
``QGapClassifier``
    A scikit-learn ``DecisionTreeClassifier`` on the teacher's greedy action, each state weighted by its
    Q-gap ``max_a Q(s, a) - min_a Q(s, a)`` (VIPER's loss ``V(s) - min_a Q(s, a)``).
:func:`viper`
    VIPER-style training (Bastani et al., 2018): the Q-gap classifier refitted on an aggregated dataset
    over DAgger iterations (the student plays, the teacher labels), the best iterate kept by reward.
    Our own short implementation, not the authors' code.
"""
from __future__ import annotations

import numpy as np

__all__ = ["QBSPDistiller", "RiverPerAction", "CARTPerAction", "QGapClassifier", "viper", "q_gap"]


def _argmax(Q: np.ndarray) -> np.ndarray:
    # ties to the lowest index, as QBSPForest.act and qbsp_rl.online.metrics do
    return np.argmax(Q, axis=1).astype(np.int64)


def q_gap(Q: np.ndarray) -> np.ndarray:
    """VIPER's per-state loss weight ``V(s) - min_a Q(s, a)`` for a greedy teacher."""
    Q = np.asarray(Q, dtype=np.float64)
    return Q.max(axis=1) - Q.min(axis=1)


# ------------------------------------------------------------------------------------------- Q-BSP
class QBSPDistiller:
    """:class:`qbsp_rl.QBSPForest` behind the benchmark interface."""

    online = True

    def __init__(self, n_actions: int, seed: int, **forest_kwargs):
        from qbsp_rl import QBSPForest

        self.model = QBSPForest(n_actions, seed=seed, **forest_kwargs)

    def partial_fit(self, X, Q):
        self.model.partial_fit(X, Q)
        return self

    def predict(self, X):
        return self.model.predict(X)

    def act(self, X):
        return np.asarray(self.model.act(np.asarray(X, dtype=np.float64)), dtype=np.int64)

    def leaves(self) -> dict:
        per_action = np.asarray(self.model.n_leaves, dtype=float)
        return {"per_action": per_action.tolist(), "mean_per_action": float(per_action.mean()),
                "total": int(self.model.n_leaves_total)}

    def state(self):
        return self.model


# ------------------------------------------------------------------------------------------- river
class RiverPerAction:
    """One river regressor per action, trained online one sample at a time.

    Parameters
    ----------
    kind : {"hoeffding", "amf"}
        ``"hoeffding"``: ``HoeffdingTreeRegressor(leaf_prediction="model")`` (a linear regression in each
        leaf, the FIMT-DD design); ``"amf"``: ``AMFRegressor`` (aggregated Mondrian forest, river's
        defaults: 10 trees).
    n_actions, n_features : int
    seed : int
    """

    online = True

    def __init__(self, kind: str, n_actions: int, n_features: int, seed: int):
        from river import forest, tree

        if kind == "hoeffding":
            self.models = [tree.HoeffdingTreeRegressor(leaf_prediction="model") for _ in range(n_actions)]
        elif kind == "amf":
            self.models = [forest.AMFRegressor(seed=seed + 1000 * a) for a in range(n_actions)]
        else:
            raise ValueError(f"kind must be 'hoeffding' or 'amf'. Got {kind!r} instead.")
        self.kind = kind
        self.keys = [f"x{i}" for i in range(n_features)]

    def partial_fit(self, X, Q):
        keys, models = self.keys, self.models
        for s, q in zip(np.asarray(X, dtype=float).tolist(), np.asarray(Q, dtype=float).tolist()):
            x = dict(zip(keys, s))
            for model, y in zip(models, q):
                model.learn_one(x, y)
        return self

    def predict(self, X):
        keys, models = self.keys, self.models
        out = np.empty((len(X), len(models)))
        for i, s in enumerate(np.asarray(X, dtype=float).tolist()):
            x = dict(zip(keys, s))
            for a, model in enumerate(models):
                out[i, a] = model.predict_one(x)
        return out

    def act(self, X):
        return _argmax(self.predict(X))

    def leaves(self) -> dict:
        if self.kind == "hoeffding":
            per_action = [float(m.n_leaves) for m in self.models]
            total = int(sum(per_action))
        else:
            # a Mondrian tree is binary: leaves = (nodes + 1) / 2; per action: mean leaves per tree
            per_tree = [[(t._n_nodes + 1) // 2 for t in m] for m in self.models]
            per_action = [float(np.mean(p)) for p in per_tree]
            total = int(sum(sum(p) for p in per_tree))
        return {"per_action": per_action, "mean_per_action": float(np.mean(per_action)), "total": total}

    def state(self):
        return self.models


# --------------------------------------------------------------------------------------- sklearn CART
class CARTPerAction:
    """One ``DecisionTreeRegressor(max_leaf_nodes=L)`` per action, fitted offline on all the data."""

    online = False

    def __init__(self, n_actions: int, max_leaf_nodes, seed: int):
        from sklearn.tree import DecisionTreeRegressor

        if np.isscalar(max_leaf_nodes):
            max_leaf_nodes = [max_leaf_nodes] * n_actions
        self.models = [DecisionTreeRegressor(max_leaf_nodes=max(2, int(L)), random_state=seed)
                       for L in max_leaf_nodes]

    def fit(self, X, Q):
        self.X_, self.Q_ = np.asarray(X), np.asarray(Q)  # offline: the whole training set is held
        for a, model in enumerate(self.models):
            model.fit(self.X_, self.Q_[:, a])
        return self

    def predict(self, X):
        return np.stack([m.predict(np.asarray(X)) for m in self.models], axis=1)

    def act(self, X):
        return _argmax(self.predict(X))

    def leaves(self) -> dict:
        per_action = [float(m.get_n_leaves()) for m in self.models]
        return {"per_action": per_action, "mean_per_action": float(np.mean(per_action)),
                "total": int(sum(per_action))}

    def state(self):
        return {"data": (self.X_, self.Q_), "trees": [m.tree_.__getstate__() for m in self.models]}


class QGapClassifier:
    """A CART classifier on the teacher's greedy action, each state weighted by its Q-gap."""

    online = False

    def __init__(self, max_leaf_nodes: int, seed: int):
        from sklearn.tree import DecisionTreeClassifier

        self.model = DecisionTreeClassifier(max_leaf_nodes=max(2, int(max_leaf_nodes)), random_state=seed)

    def fit(self, X, Q):
        Q = np.asarray(Q, dtype=np.float64)
        y = _argmax(Q)
        w = q_gap(Q)
        if not np.any(w > 0):  # a teacher indifferent everywhere: fall back to uniform weights
            w = np.ones_like(w)
        self.X_, self.y_, self.w_ = np.asarray(X), y, w  # offline: the whole training set is held
        self.model.fit(self.X_, y, sample_weight=w)
        return self

    def predict(self, X):
        return None

    def act(self, X):
        return np.asarray(self.model.predict(np.asarray(X)), dtype=np.int64)

    def leaves(self) -> dict:
        n = float(self.model.get_n_leaves())
        return {"per_action": [n], "mean_per_action": n, "total": int(n)}

    def state(self):
        return {"data": (self.X_, self.y_, self.w_), "tree": self.model.tree_.__getstate__()}


# ---------------------------------------------------------------------------------------------- VIPER
def viper(teacher, env_id: str, X0, Q0, *, max_leaf_nodes: int, n_iterations: int = 10,
          states_per_iteration: int | None = None, eval_episodes: int = 10, eval_seed: int = 500_000,
          seed: int = 0, on_iteration=None):
    """VIPER-style distillation: Q-gap-weighted CART classifier + DAgger + best-iterate selection.

    Iteration 0 fits :class:`QGapClassifier` on the teacher-played states ``X0`` (labelled ``Q0``).
    Each later iteration lets the current classifier play ``states_per_iteration`` steps of ``env_id``
    (fresh seeded episodes), labels every visited state with the teacher's Q-vector, aggregates them
    into the dataset and refits. Every iterate is scored by its mean reward over ``eval_episodes``
    episodes (seeds ``eval_seed + k``, kept apart from the benchmark's test seeds); the best is returned
    (ties keep the earlier, smaller-data iterate), as VIPER does.

    Parameters
    ----------
    teacher : qbsp_rl.online.teachers.Teacher
    env_id : str
    X0, Q0 : arrays (n0, d), (n0, m)
    max_leaf_nodes : int
    n_iterations : int, default 10
        Fits, the first on ``X0``.
    states_per_iteration : int, optional
        Student-visited states added per iteration; default ``len(X0)``.
    eval_episodes, eval_seed, seed : int
    on_iteration : callable, optional
        ``on_iteration(i, classifier, X_all, Q_all)`` after each fit (used for memory checkpoints).

    Returns
    -------
    best : QGapClassifier
    info : dict
        ``{"rewards": [per iterate], "best_iteration": int, "n_labelled": int}``.
    """
    import gymnasium as gym

    from qbsp_rl import evaluate

    states_per_iteration = len(X0) if states_per_iteration is None else int(states_per_iteration)
    rng = np.random.default_rng(seed)
    Xs, Qs = [np.asarray(X0, dtype=np.float64)], [np.asarray(Q0, dtype=np.float64)]
    best, best_reward, rewards = None, -np.inf, []
    env = gym.make(env_id)
    try:
        for i in range(n_iterations):
            X_all, Q_all = np.concatenate(Xs), np.concatenate(Qs)
            clf = QGapClassifier(max_leaf_nodes, seed).fit(X_all, Q_all)
            if on_iteration is not None:
                on_iteration(i, clf, X_all, Q_all)
            reward, _ = evaluate(clf.act, env_id, n_episodes=eval_episodes, seed=eval_seed)
            rewards.append(float(reward))
            if reward > best_reward:
                best, best_reward, best_i = clf, reward, i
            if i == n_iterations - 1:
                break
            visited = np.empty((states_per_iteration, Xs[0].shape[1]))
            obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
            for k in range(states_per_iteration):
                visited[k] = obs
                obs, _, term, trunc, _ = env.step(int(clf.act(np.asarray(obs, dtype=np.float64)[None])[0]))
                if term or trunc:
                    obs, _ = env.reset(seed=int(rng.integers(2**31 - 1)))
            Xs.append(visited)
            Qs.append(np.asarray(teacher.q_values(visited), dtype=np.float64))
    finally:
        env.close()
    return best, {"rewards": rewards, "best_iteration": int(best_i),
                  "n_labelled": int(sum(len(x) for x in Xs))}
