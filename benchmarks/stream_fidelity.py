"""Fidelity on a teacher's own stream: the Q-BSP tree against CART with the same leaves, seed by seed.

The regression half of the paper protocol (``benchmarks.paper``'s Tables I-II rows "Q-BSP tree" and
"sklearn CART regressor per action"), for one system and any forest settings, without the rest of the
reproduction: for every seed s the teacher (``--teacher``, default the bundled zoo teacher; see
``benchmarks.teachers`` for the benchmark teachers) plays greedily (``qbsp_rl.collect_states``, seed s),
its first ``--train`` transitions train ``QBSPForest(m, seed=s, **forest)`` in batches of ``--batch``, the
next ``--test`` are scored (RMSE as the paper's eq. (4), greedy agreement); one sklearn
``DecisionTreeRegressor(max_leaf_nodes=L)`` per action, L = the forest's mean leaves per action rounded, is
fit on the same training transitions. Prints a line per seed and the mean ratio; ``--json`` writes every row.
Figures do not depend on the machine's load; ``fit_s`` does.

Examples::

    python -m benchmarks.stream_fidelity --env MountainCar-v0 --seeds 0 1 2 3 4
    python -m benchmarks.stream_fidelity --env MountainCar-v0 --seeds 0 1 2 --forest '{"n_candidates": 4}'
    python -m benchmarks.stream_fidelity --teacher MountainCar-v0/b3 --seeds 0 1 2
"""
from __future__ import annotations

import time

import numpy as np

from benchmarks import _per_seed


def parse_args(argv=None):
    p = _per_seed.parser(__doc__)
    p.add_argument("--train", type=int, default=30_000)
    p.add_argument("--test", type=int, default=10_000)
    p.add_argument("--batch", type=int, default=1_000)
    args = p.parse_args(argv)
    _per_seed.require_objects(p, args, "forest")
    if min(args.train, args.test, args.batch) < 1:
        p.error(f"--train, --test and --batch must be >= 1, got {args.train}, {args.test}, {args.batch}")
    return args


def run_one(teacher, env_id: str, seed: int, args) -> dict:
    from sklearn.tree import DecisionTreeRegressor

    from qbsp_rl import QBSPForest, collect_states
    from qbsp_rl.online.metrics import fidelity

    X, Q = collect_states(teacher, env_id, args.train + args.test, seed=seed)
    Xtr, Qtr, Xte, Qte = X[:args.train], Q[:args.train], X[args.train:], Q[args.train:]
    t = time.perf_counter()
    forest = QBSPForest(Q.shape[1], seed=seed, **args.forest)
    for i in range(0, args.train, args.batch):
        forest.partial_fit(Xtr[i:i + args.batch], Qtr[i:i + args.batch])
    fit_s = time.perf_counter() - t
    ours = fidelity(Qte, forest.predict(Xte))
    leaves = int(round(float(np.mean(forest.n_leaves))))
    cart_q = np.stack([DecisionTreeRegressor(max_leaf_nodes=max(leaves, 2), random_state=0).fit(Xtr, Qtr[:, a])
                       .predict(Xte) for a in range(Q.shape[1])], axis=1)
    cart = fidelity(Qte, cart_q)
    return {"env": env_id, "seed": seed, "forest_params": args.forest, "rmse": ours["rmse"], "mae": ours["mae"],
            "agreement": ours["agreement"], "cart_rmse": cart["rmse"], "cart_agreement": cart["agreement"],
            "leaves_per_action": leaves, "fit_s": fit_s}


def main(argv=None) -> dict:
    args = parse_args(argv)
    rows = _per_seed.run_seeds(args, run_one, lambda r: (
        f"RMSE {r['rmse']:.3f} (CART {r['cart_rmse']:.3f}, {r['rmse'] / r['cart_rmse']:.2f}x), agreement "
        f"{r['agreement']:.3f} (CART {r['cart_agreement']:.3f}), {r['leaves_per_action']} leaves/action, "
        f"fit {r['fit_s']:.1f} s"))
    rmse = np.array([r["rmse"] for r in rows])
    cart = np.array([r["cart_rmse"] for r in rows])
    agree = np.array([r["agreement"] for r in rows])
    summary = {"mean_rmse": float(rmse.mean()), "mean_cart_rmse": float(cart.mean()),
               "ratio_of_means": float(rmse.mean() / cart.mean()), "mean_agreement": float(agree.mean())}
    line = (f"mean over {len(rows)} seeds: RMSE {summary['mean_rmse']:.3f} against CART {summary['mean_cart_rmse']:.3f} "
            f"({summary['ratio_of_means']:.3f}x), agreement {summary['mean_agreement']:.3f}")
    return _per_seed.finish(args, rows, summary, line)


if __name__ == "__main__":
    main()
