"""The paper benchmark's report (private to :mod:`benchmarks.paper`, which re-exports every name).

Holds the published numbers and the notes printed under the tables, :func:`summarise` (per-job results to
per-system values), :func:`make_figures` (the PNGs), :func:`render` (the Markdown of results.md) and
:func:`closing_note`, with their formatting helpers (:func:`_ms`, :func:`_table`, :func:`_mib`).
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from benchmarks._paper_jobs import FEATURES, n_seeds

#: Numbers printed in the paper (Tables I-V). Other teachers, other code: NOT comparable with ours.
PUBLISHED = {
    "fidelity": {
        "CartPole-v1": [("FIMT [27]", 32.744, 62.862, 2195), ("LMUT [17]", 14.230, 43.847, 416),
                        ("Q-BSP-Tree (paper)", 2.222, 3.700, 45)],
        "MountainCar-v0": [("FIMT [27]", 3.735, 5.002, 1021), ("LMUT [17]", 0.475, 1.015, 453),
                           ("Q-BSP-Tree (paper)", 0.461, 0.984, 68)],
    },
    "reward": [("DQN (paper's)", 194.85, -130.32, 200.0), ("FIMT [27]", 40.54, -189.29, None),
               ("LMUT [17]", 147.91, -149.91, None), ("Q-BSP-Tree (paper)", 200.00, -141.65, 200.00)],
    "influence": {
        "CartPole-v1": {"features": ["cart position", "cart velocity", "pole angle", "pole angular velocity"],
                        "gi": [0.231, 0.209, 0.106, 0.455], "mda": [0.339, 0.244, 0.123, 0.295],
                        "ig": [0.49, 0.17, 0.06, 0.28]},
        "MountainCar-v0": {"features": ["position", "velocity"], "gi": [0.784, 0.216], "mda": [0.521, 0.479],
                           "ig": [0.53, 0.47]},
    },
}


def _library_default(name):
    import inspect

    from qbsp_rl import QBSPForest

    return inspect.signature(QBSPForest).parameters[name].default


_DEFAULT_WINDOW = _library_default("window")


#: Why a system has fewer runs than the others (printed under the tables).
NOTES = {
    "seeds": "Fewer seeds where the cost demanded it: the 3-tree forest costs 3x a tree (3 seeds); LunarLander-v3 "
             "(8 features and 3 derived ones, so 55 cut planes per node, and 4 actions + a value tree) costs about "
             "7x CartPole per Q-BSP fit, so it runs 3 seeds (1 for the 3-tree forest and for target=\"q\"); the peers "
             "whose leaf count is matched to the Q-BSP tree's (CART, the classifiers, VIPER) follow the Q-BSP tree's seeds.",
    "amf": "AMF trains on the first {amf_train:,} transitions of each stream only and runs on 2 seeds, "
           "none on LunarLander-v3: its Mondrian trees grow a leaf per sample (≈ 1.3 GB and ~10 min for 30,000 "
           "CartPole transitions, 2 actions x 10 trees, measured on this machine) and its prediction cost grows "
           "with them (≈ 11 ms per state at 30,000), so 100 test episodes alone would take longer than the budget.",
}



# ------------------------------------------------------------------------------------------ summarise
def _ms(values, fmt="{:.3f}"):
    v = [x for x in values if x is not None]
    if not v:
        return "—"
    if len(v) == 1:
        return fmt.format(v[0])
    return f"{fmt.format(np.mean(v))} ± {fmt.format(np.std(v))}"


def summarise(cfg, results: dict) -> dict:
    """Per environment and system: per-seed values and their mean ± std (JSON-able)."""
    from benchmarks.fidelity import SYSTEMS

    out = {"teacher": {}, "systems": {}, "errors": {}}
    for jid, r in results.items():
        if not r.get("ok"):
            out["errors"][jid] = r.get("error", "?")
    for env in cfg["envs"]:
        t = results.get(f"teacher_{env}")
        if t and t.get("ok"):
            out["teacher"][env] = {"reward_mean": t["reward_mean"], "reward_std": t["reward_std"],
                                   "episode_rewards": t["episode_rewards"]}
        out["systems"][env] = {}
        for system in SYSTEMS:
            runs = [results.get(f"{system}_{env}_s{s}") for s in range(n_seeds(cfg, system, env))]
            runs = [r for r in runs if r and r.get("ok")]
            if not runs:
                continue
            col = lambda k: [r[k] for r in runs]
            out["systems"][env][system] = {
                "label": SYSTEMS[system][0], "online": SYSTEMS[system][1], "n_seeds": len(runs),
                "mae": col("mae"), "rmse": col("rmse"), "agreement": col("agreement"),
                "leaves_per_action": [r["leaves"]["mean_per_action"] for r in runs],
                "leaves_total": [r["leaves"]["total"] for r in runs],
                "reward": col("reward_mean"), "reward_std_over_episodes": col("reward_std"),
                "episode_rewards_seed0": runs[0]["episode_rewards"],
                "wall_s": col("wall_s"), "cpu_s": col("cpu_s"),
                # the largest state held at any point of training (VIPER's aggregated data, not just its tree)
                "state_bytes": [max([r["state_bytes"]] + [c["state_bytes"] for c in r["checkpoints"]]) for r in runs],
                "rss_growth_bytes": col("rss_growth_bytes"), "rss_peak_bytes": col("rss_peak_bytes"),
                "checkpoints_seed0": runs[0]["checkpoints"],
                "max_leaf_nodes": runs[0]["spec"]["params"].get("max_leaf_nodes"),
                "n_train": runs[0]["spec"].get("train_limit") or runs[0]["spec"]["n_train"],
                **({"viper": [r["viper"] for r in runs]} if system == "viper" else {}),
            }
    curve = {}
    for system in cfg["curve"]["systems"]:
        runs = [results.get(f"curve_{system}_s{s}") for s in range(cfg["curve"]["runs"])]
        runs = [r for r in runs if r and r.get("ok")]
        if runs:
            curve[system] = {"split_rmse": [r["split_rmse"] for r in runs], "test_rmse": [r["test_rmse"] for r in runs],
                             "fit_seconds": [float(np.sum(r["fit_seconds"])) for r in runs]}
    out["curve"] = curve
    out["memory"] = {s: results[f"memory_{s}"]["rows"] for s in cfg["memory"]["systems"]
                     if results.get(f"memory_{s}", {}).get("ok")}
    out["speed"] = [results[f"speed_{e}"] for e in cfg["speed"]["envs"] if results.get(f"speed_{e}", {}).get("ok")]
    out["verify"] = {s: results[f"verify_{s}"] for s in ("qbsp-tree", "qbsp-dagger")
                     if results.get(f"verify_{s}", {}).get("ok")}
    out["importance"] = {e: results[f"importance_{e}"] for e in ("CartPole-v1", "MountainCar-v0")
                         if results.get(f"importance_{e}", {}).get("ok")}
    out["partition"] = {s: results[f"partition_{s}"]["png"] for s in ("qbsp-tree", "qbsp-dagger")
                        if results.get(f"partition_{s}", {}).get("ok")}
    for key, r in results.items():  # keep specs out of the summary, but strip big arrays from errors
        r.get("spec", {}).pop("traceback", None)
    return out


# --------------------------------------------------------------------------------------------- figures
def make_figures(cfg, summary, fig_dir: Path) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig_dir.mkdir(parents=True, exist_ok=True)
    made = {}
    names = {"qbsp-tree": "Q-BSP tree (defaults)", "hoeffding": "river HoeffdingTree (model leaves)",
             "qbsp-tree-q": 'Q-BSP tree, target="q"'}
    if summary["curve"]:
        fig, ax = plt.subplots(figsize=(7, 4))
        for system, c in summary["curve"].items():
            a = np.asarray(c["split_rmse"])
            x = np.arange(1, a.shape[1] + 1)
            line, = ax.plot(x, a.mean(axis=0), label=f"{names.get(system, system)}: 20 % split of each batch")
            # min-max band over runs (a ± std band is meaningless on a log axis)
            ax.fill_between(x, a.min(axis=0), a.max(axis=0), alpha=0.2, color=line.get_color())
            t = np.asarray(c["test_rmse"]).mean(axis=0)
            ax.plot(x, t, ls="--", color=line.get_color(), label=f"{names.get(system, system)}: {cfg['n_test']:,} test transitions")
        ax.set_yscale("log")
        ax.set_xlabel(f"iteration ({cfg['curve']['per_iteration']} teacher transitions each, 80:20 split)")
        ax.set_ylabel("RMSE of Q (log scale)")
        ax.set_title(f"Fig. 5: RMSE over {cfg['curve']['iterations']} iterations, CartPole-v1, "
                     f"mean and range over {len(next(iter(summary['curve'].values()))['split_rmse'])} runs")
        ax.legend(fontsize=7)
        fig.tight_layout()
        made["fig5"] = fig_dir / "fig5_rmse_curve.png"
        fig.savefig(made["fig5"], dpi=110)
        plt.close(fig)
    env = "CartPole-v1"
    if env in summary["teacher"] and env in summary["systems"]:
        fig, ax = plt.subplots(figsize=(8, 4.8))
        games = np.arange(1, len(summary["teacher"][env]["episode_rewards"]) + 1)
        ax.plot(games, summary["teacher"][env]["episode_rewards"], lw=2.5, label="teacher DQN", color="k", alpha=0.6)
        for system, style in (("qbsp-tree", "-"), ("qbsp-dagger", "-"), ("qbsp-dagger-best", "-"), ("viper", ":")):
            s = summary["systems"][env].get(system)
            if s:
                ax.plot(games, s["episode_rewards_seed0"], ls=style, marker=".", ms=3,
                        label=f"{s['label']} (seed 0)")
        ax.set_xlabel("game (episode seed 100000 + k)")
        ax.set_ylabel("reward")
        ax.set_title("Fig. 6: reward per game, CartPole-v1")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=2)
        fig.tight_layout()
        made["fig6"] = fig_dir / "fig6_reward_per_game.png"
        fig.savefig(made["fig6"], dpi=110)
        plt.close(fig)
    if summary["memory"]:
        fig, ax = plt.subplots(figsize=(7, 4))
        labels = {"qbsp-tree": f"Q-BSP tree (window {cfg['forest'].get('window', 10_000):,})", "hoeffding": "river HoeffdingTree (model leaves)",
                  "amf": "river AMF (10 trees / action)", "cart": "CART per action (holds its data)",
                  "qgap-cart": "Q-gap CART classifier / VIPER (holds its data)"}
        markers = {"qbsp-tree": "o", "hoeffding": "s", "amf": "^", "cart": "x", "qgap-cart": "+"}
        for system, rows in summary["memory"].items():
            ax.plot([r["n"] for r in rows], [r["state_bytes"] / 2**20 for r in rows], marker=markers.get(system, "o"),
                    ms=7, ls="--" if system in ("cart", "qgap-cart") else "-", label=labels.get(system, system))
        ax.set_xlabel("stream length (teacher transitions)")
        ax.set_ylabel("state size (MiB, log scale)")
        ax.set_yscale("log")
        ax.set_title(f"Memory against stream length, {cfg['memory']['env']}")
        ax.legend(fontsize=7)
        fig.tight_layout()
        made["memory"] = fig_dir / "memory_vs_stream.png"
        fig.savefig(made["memory"], dpi=110)
        plt.close(fig)
    return made


# ------------------------------------------------------------------------------------------- markdown
def _table(head, rows) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _mib(b):
    return b / 2**20


ORDER = ("qbsp-tree", "qbsp-tree-q", "qbsp-forest", "qbsp-prior", "qbsp-dagger", "qbsp-dagger-best", "hoeffding", "amf", "cart", "qgap-cart", "viper")


def render(cfg, summary, figs, meta, md_path: Path) -> str:
    rel = lambda p: os.path.relpath(p, md_path.parent)
    L = []
    w = L.append
    w("# Results: the paper's Section V, side by side with peers\n")
    inv = meta["invocations"]
    total = sum(i["wall_s"] for i in inv)
    how = f"{meta['workers']} worker processes" if meta["workers"] > 0 else "every job in one process"
    w(f"Generated by `{meta['command']}` ({cfg['mode']} mode) on {meta['date']} with {how} on {meta['cpus']} CPUs (`{meta['platform']}`, Python {meta['python']}). Raw per-run values: "
      f"`{meta['json_rel']}`.\n")
    if len(inv) > 1:
        w(f"The results were computed over {len(inv)} invocations sharing one cache (`--resume`): "
          + "; ".join(f"`{' '.join(i['argv'])}` started {i['started']}, {i['wall_s'] / 60:.1f} min, "
                      f"{i['jobs_run']} jobs" for i in inv)
          + f". Total wall time **{total / 60:.1f} min**.\n")
    else:
        w(f"Wall time **{total / 60:.1f} min**.\n")
    w(f"1-minute load average {meta['loadavg'][0]:.1f}–{meta['loadavg'][1]:.1f}, median "
      f"{meta['loadavg'][2]:.1f}, sampled at the end of each job, on {meta['cpus']} CPUs (the workers' forests "
      "each use every core, `n_jobs=-1`, and anything else running on the machine counts too), so wall times "
      f"are noisy and pessimistic. The jobs used {meta['job_cpu_s'] / 60:.1f} CPU-minutes in total "
      f"({meta['job_wall_s'] / 60:.1f} job-minutes of wall time): on an idle 2-core machine with 2 workers the "
      f"run needs about {meta['job_cpu_s'] / 120:.0f} minutes plus process start-up.\n")
    w("**Protocol** (the paper's, Sec. V-A): per environment and seed the bundled zoo DQN plays greedily; its first "
      f"{cfg['n_train']:,} consecutive transitions (states + full Q-vectors) train every system, the next "
      f"{cfg['n_test']:,} test it. Seed *s* means teacher stream *s* and learner seed *s*. Online systems see the "
      f"training stream in batches of {cfg['batch']:,}; offline ones get it all at once. MAE and RMSE are the "
      "paper's eqs. (3)-(4) over all actions; *agree* is the fraction of test states where the greedy actions "
      f"match. Reward: {cfg['episodes']} episodes, episode *k* reset with seed {cfg['episode_seed']} + *k*, the same "
      "for every system; cells are mean ± std over seeds of the per-seed mean reward. The DAgger systems "
      "(qbsp-rl DAgger, VIPER) do not train on the shared stream alone: they query the teacher on states the "
      f"student visits (same budget, {cfg['n_train']:,} labelled states), and are tested on the same test transitions.\n")
    window = cfg["forest"].get("window", _DEFAULT_WINDOW)
    n_train, batch = cfg["n_train"], cfg["batch"]
    over = f" overridden by {cfg['forest']}" if cfg["forest"] else ""
    w(f"Systems: **Q-BSP tree** = `QBSPForest(m)` with the library defaults{over} (advantage targets, one tree per "
      f"action plus a value tree, leaf control at 32, window {window:,}); **target=\"q\"** = the paper's literal "
      "reading (one tree per action on Q); **forest** = 3 trees per action; **DAgger** = `qbsp_rl.distill(mode="
      f"\"dagger\")`, {n_train // batch} batches of {batch:,}, the last forest; **DAgger + best-iterate** = the same with "
      f"`eval_every={cfg['dagger_best']['eval_every']}, eval_episodes={cfg['dagger_best']['eval_episodes']}, "
      "select_best=True` (VIPER's selection budget); river **HoeffdingTreeRegressor** "
      "(`leaf_prediction=\"model\"`, linear leaves: the FIMT-DD design) and **AMFRegressor** (aggregated Mondrian "
      "forest, 10 trees), one per action, `learn_one` over the stream; sklearn **CART** regressor per action with "
      "`max_leaf_nodes` = the Q-BSP tree's mean leaves per action on the same seed; **Q-gap CART classifier** on the "
      "teacher's argmax weighted by max Q − min Q, same leaf count, no DAgger; **VIPER-style** (our implementation): "
      f"that classifier refit on an aggregated dataset over {cfg['viper']['iterations']} DAgger iterations "
      f"({cfg['viper']['initial_states']:,} teacher states, then {cfg['viper']['states_per_iteration']:,} "
      f"student-visited states per iteration), best iterate by reward on {cfg['viper']['eval_episodes']} "
      "separate episodes.\n")
    plan = ", ".join(f"{s}: " + "/".join(str(n_seeds(cfg, s, e)) for e in cfg["envs"]) for s in ORDER)
    w(f"Seeds per system ({' / '.join(cfg['envs'])}): {plan}. Expensive systems get fewer seeds to fit the time "
      "budget; a cell over one seed shows no ± .\n")
    for note in NOTES.values():
        w(note.format(**cfg) + "\n")

    # ---- Tables I-II
    w(f"## Tables I–II: regression fidelity on the {cfg['n_test']:,} test transitions\n")
    for env in cfg["envs"]:
        S = summary["systems"].get(env, {})
        if not S:
            w(f"### {env}\n\nNo results (see the errors at the end).\n")
            continue
        w(f"### {env}\n")
        rows = [["teacher DQN", "—", "0", "0", "1", "—", "—"]]
        for sys_ in ORDER:
            s = S.get(sys_)
            if s:
                rows.append([s["label"], s["n_seeds"], _ms(s["mae"]), _ms(s["rmse"]), _ms(s["agreement"]),
                             _ms(s["leaves_per_action"], "{:.1f}"), _ms(s["leaves_total"], "{:.0f}")])
        w(_table(["system", "seeds", "MAE", "RMSE", "agree", "leaves / action", "leaves (all trees)"], rows))
        pub = PUBLISHED["fidelity"].get(env)
        if pub:
            w(f"\n*Published in the paper (Table {'I' if env.startswith('Cart') else 'II'}); other teachers "
              "(CartPole-v0 / older gym), other data: **not comparable** with the rows above.*\n")
            w(_table(["published system", "MAE", "RMSE", "leaves"], [[n, a, b, c] for n, a, b, c in pub]))
        w("")
    # ---- Table III
    w(f"## Table III: reward over {cfg['episodes']} episodes\n")
    head = ["system"] + list(cfg["envs"])
    rows = [["teacher DQN"] + [
        (f"{summary['teacher'][e]['reward_mean']:.1f} (± {summary['teacher'][e]['reward_std']:.1f} over episodes)"
         if e in summary["teacher"] else "—") for e in cfg["envs"]]]
    for sys_ in ORDER:
        cells, label = [], None
        for e in cfg["envs"]:
            s = summary["systems"].get(e, {}).get(sys_)
            label = label or (s and s["label"])
            cells.append(f"{_ms(s['reward'], '{:.1f}')} ({s['n_seeds']})" if s else "—")
        if label:
            rows.append([label] + cells)
    w(_table(head, rows))
    w("\nCells: mean ± std over seeds of the mean episode reward (number of seeds in brackets). CartPole-v1 caps "
      "at 500, MountainCar-v0 is −200 when the car never reaches the flag, LunarLander-v3 counts ≥ 200 as solved.\n")
    w("*Published in the paper (Table III, CartPole capped at 200 there); not comparable:*\n")
    w(_table(["published system", "Cart Pole", "Mountain Car", "Lunar Lander"],
             [[n] + ["—" if v is None else v for v in vals] for n, *vals in PUBLISHED["reward"]]))
    if "fig6" in figs:
        w(f"\n![Fig. 6]({rel(figs['fig6'])})\n")
        w("Fig. 6: reward per game of the teacher and of the seed-0 students on CartPole-v1 (the paper plots "
          "the teacher and its one-tree-per-action forest).\n")
    # ---- Fig 5
    if "fig5" in figs:
        c = cfg["curve"]
        w("## Fig. 5: RMSE over iterations\n")
        w(f"![Fig. 5]({rel(figs['fig5'])})\n")
        w(f"{c['iterations']} iterations of {c['per_iteration']} fresh consecutive teacher transitions (CartPole-v1); "
          "each iteration's batch is split 80:20 at random, the system learns the 80 % and is scored on the 20 % "
          f"(solid: mean, band: range over {c['runs']} runs) and on the fixed {cfg['n_test']:,} test transitions "
          "(dashed). The 20 % split is drawn from the same few consecutive seconds of play as the 80 % the system "
          "just learned, so it flatters every learner: compare the dashed lines, which hold out later play. The "
          "spikes recur every 5 iterations, the length of one teacher episode (500 steps): they coincide with the "
          "batches that hold an episode's first steps.\n")
        rows = []
        for system, cv in summary["curve"].items():
            a = np.asarray(cv["split_rmse"])
            t = np.asarray(cv["test_rmse"])
            rows.append([system, f"{a[:, 0].mean():.3f}", f"{a[:, -1].mean():.3f} ± {a[:, -1].std():.3f}",
                         f"{t[:, -1].mean():.3f} ± {t[:, -1].std():.3f}", _ms(cv["fit_seconds"], "{:.0f}")])
        w(_table(["system", "RMSE first iteration", "RMSE last iteration (20 % split)", "RMSE last (test set)",
                  "total fit s"], rows))
        w("")
    # ---- Tables IV-V
    w("## Tables IV–V: feature influence\n")
    if summary["importance"]:
        for env, imp in summary["importance"].items():
            feats = FEATURES[env]
            w(f"### {env} (relative importance, rank in brackets; computed by {imp.get('source', '?')})\n")
            cols = [k for k in ("gi", "mda", "ig") if imp.get(k) is not None]
            rows = []
            for i, f in enumerate(feats):
                row = [f]
                for k in cols:
                    v = np.asarray(imp[k])
                    rank = int((v > v[i]).sum()) + 1
                    row.append(f"{rank} ({v[i]:.3f})")
                pub = PUBLISHED["influence"].get(env)
                if pub:
                    for k in ("gi", "mda", "ig"):
                        v = np.asarray(pub[k])
                        row.append(f"{int((v > v[i]).sum()) + 1} ({v[i]:.3f})")
                rows.append(row)
            names = {"gi": "GI (forest)", "mda": "MDA (forest)", "ig": "IG (teacher)"}
            w(_table(["feature"] + [names[k] for k in cols] + ["paper GI", "paper MDA", "paper IG"], rows))
            rho = imp.get("spearman_vs_ig") or {}
            if rho:
                w("Spearman rank correlation with the teacher's IG: " + ", ".join(
                    f"{k} {v:.2f}" if v is not None else f"{k} undefined (constant)" for k, v in rho.items())
                  + f" (over {imp.get('n_states', '?')} teacher states; MDA-Q, the permutation rise in Q RMSE: "
                  + ", ".join(f"{f} {v:.3f}" for f, v in zip(feats, imp.get("mda_q", []))) + ").")
            w("")
    else:
        err = summary["errors"].get("importance_CartPole-v1", "not run")
        w(f"Not produced: {err}\n")
    # ---- verification
    w("## Verification (paper Sec. V-D)\n")
    if summary["verify"]:
        v = cfg["verify"]
        rows = [[s, r["status"], f"{r['seconds']:.1f}", r["text"]] for s, r in summary["verify"].items()]
        w(f"`qbsp_rl.verify.verify_cartpole(forest, horizon={v['horizon']}, max_angle_deg={v['max_angle_deg']})` on the "
          "seed-0 CartPole forests: linearised dynamics s' = As + Ba, every initial state in gymnasium's start box "
          "[−0.05, 0.05]⁴; property |θ| ≤ 10° at every step.\n")
        w(_table(["forest", "result", "seconds", "detail"], rows))
        w("")
    else:
        w(f"Not produced: {summary['errors'].get('verify_qbsp-tree', 'not run')}\n")
    for s, png in summary["partition"].items():
        w(f"![partition {s}]({rel(png)})\n")
    if summary["partition"]:
        w("CartPole partition plots: greedy action over (pole angle, pole angular velocity) with cart position and "
          "velocity at 0, and every tree's leaf cells in that slice (`qbsp_rl.explain.export.plot_partition`).\n")
    # ---- cost
    w("## Cost of each distiller: wall time and memory\n")
    w("Wall and CPU seconds of training only (warm: numba kernels loaded first; state-size measurements "
      "excluded; for the DAgger systems environment stepping and teacher queries are included). *state* = deep "
      "size of the most the learner holds at any checkpoint of training (for offline and DAgger-aggregating learners "
      "this includes the training set they keep, plus the trees). "
      "*RSS growth* = peak RSS of the job's fresh process minus its peak after imports and data loading.\n")
    for env in cfg["envs"]:
        S = summary["systems"].get(env, {})
        if not S:
            continue
        rows = []
        for sys_ in ORDER:
            s = S.get(sys_)
            if s:
                rows.append([s["label"], s["n_seeds"], _ms(s["wall_s"], "{:.1f}"), _ms(s["cpu_s"], "{:.1f}"),
                             _ms([_mib(b) for b in s["state_bytes"]], "{:.2f}"),
                             _ms([_mib(b) for b in s["rss_growth_bytes"]], "{:.0f}")])
        w(f"### {env}\n")
        w(_table(["system", "seeds", "wall s", "CPU s", "state MiB", "RSS growth MiB"], rows))
        w("")
    if summary["memory"]:
        w("### Memory against stream length\n")
        w(f"One fresh process per system on {cfg['memory']['env']} stream 0, under tracemalloc (so these runs are "
          "not timed). *state*: deep size; *traced*: bytes allocated and still held (Python, NumPy and numba "
          "allocations); *traced peak*: the peak during learning, temporaries included. Offline systems are refit "
          "on the first *n* transitions for each *n* (they must hold them).\n")
        if "memory" in figs:
            w(f"![memory]({rel(figs['memory'])})\n")
        rows = []
        for system, rs in summary["memory"].items():
            for r in rs:
                rows.append([system, f"{r['n']:,}", f"{_mib(r['state_bytes']):.2f}", f"{_mib(r['traced_bytes']):.2f}",
                             f"{_mib(r['traced_peak_bytes']):.2f}", f"{_mib(r['rss_peak_bytes']):.0f}"])
        w(_table(["system", "stream length", "state MiB", "traced MiB", "traced peak MiB", "process peak RSS MiB"], rows))
        w("")
        q = summary["memory"].get("qbsp-tree")
        win = cfg["forest"].get("window", _DEFAULT_WINDOW)
        after = [r["state_bytes"] for r in (q or []) if r["n"] >= win]
        if len(after) >= 2:
            w(f"Q-BSP state once the stream exceeds the {win:,}-row window: {_mib(min(after)):.2f}–"
              f"{_mib(max(after)):.2f} MiB (max/min {max(after) / min(after):.2f}) over stream lengths "
              f"{win:,}–{q[-1]['n']:,}.\n")
    # ---- speed
    if summary["speed"]:
        w("## Speed (the core benchmark, `benchmarks/core_speed.py`)\n")
        rows = []
        for r in summary["speed"]:
            nk = r["n_stream"] / 1000
            rows.append([r["env"], "Q-BSP (defaults)", f"{r['qbsp_act_us']:.2f}", f"{r['qbsp_predict_Mps']:.2f}",
                         f"{r['qbsp_fit_per_1k_s']:.3f}", f"{r['qbsp_stream_s']:.1f}"])
            rows.append(["", "sklearn CART (offline)", f"{r['cart_act_us']:.2f}", f"{r['cart_predict_Mps']:.2f}",
                         f"{r['cart_fit_stream_s'] / nk:.3f}", f"{r['cart_fit_stream_s']:.1f}"])
            if np.isfinite(r.get("river_stream_s", float("nan"))):
                rows.append(["", "river HoeffdingTree", f"{r['river_act_us']:.2f}", f"{r['river_predict_Mps']:.3f}",
                             f"{r['river_stream_s'] / nk:.3f}", f"{r['river_stream_s']:.1f}"])
            rows.append(["", f"data: {r['source']}", "", "", "", ""])
        w(_table(["env", "system", "act µs", "predict M states/s", "fit s / 1k", "stream s"], rows))
        w("\nRun in parallel with another benchmark job, so slower than `python -m benchmarks.core_speed` alone.\n")
    # ---- closing note
    w("## Closing note: headline rows and where qbsp-rl loses\n")
    w("\n".join(closing_note(cfg, summary)))
    w("")
    if summary["errors"]:
        w("## Errors and missing runs\n")
        for jid, e in sorted(summary["errors"].items()):
            w(f"- `{jid}`: {e}")
        w("")
    text = "\n".join(L) + "\n"
    return text


def closing_note(cfg, summary) -> list[str]:
    """Headline rows and every place a peer beats the best qbsp-rl system, computed from the numbers."""
    out = []
    for env in cfg["envs"]:
        S = summary["systems"].get(env, {})
        if not S:
            continue
        ours = {k: v for k, v in S.items() if k.startswith("qbsp")}
        peers = {k: v for k, v in S.items() if not k.startswith("qbsp")}
        if not ours:
            continue
        mean = lambda s, k: float(np.mean(s[k])) if s[k] and s[k][0] is not None else None
        best_r = max(ours, key=lambda k: mean(ours[k], "reward"))
        reg = {k: v for k, v in ours.items() if mean(v, "rmse") is not None}
        best_e = min(reg, key=lambda k: mean(reg[k], "rmse"))
        t = summary["teacher"].get(env)
        out.append(f"- **{env}**: teacher {t['reward_mean']:.1f}. " if t else f"- **{env}**: ")
        out[-1] += (f"Best qbsp-rl reward: {ours[best_r]['label']} {_ms(ours[best_r]['reward'], '{:.1f}')} "
                    f"({_ms(ours[best_r]['leaves_per_action'], '{:.0f}')} leaves/action); lowest qbsp-rl RMSE: "
                    f"{ours[best_e]['label']} {_ms(ours[best_e]['rmse'])}.")
        lose_r = [k for k, v in peers.items() if mean(v, "reward") > mean(ours[best_r], "reward")]
        lose_e = [k for k, v in peers.items() if mean(v, "rmse") is not None and mean(v, "rmse") < mean(ours[best_e], "rmse")]
        if lose_r:
            out.append("  - Loses on reward to: " + "; ".join(
                f"{peers[k]['label']} {_ms(peers[k]['reward'], '{:.1f}')}" for k in lose_r) + ".")
        else:
            out.append("  - No peer gets a higher mean reward.")
        if lose_e:
            out.append("  - Loses on RMSE to: " + "; ".join(
                f"{peers[k]['label']} {_ms(peers[k]['rmse'])}" for k in lose_e) + ".")
        else:
            out.append("  - No peer gets a lower RMSE.")
        base = ours.get("qbsp-tree", ours[best_r])
        cheaper = [k for k, v in peers.items() if np.mean(v["cpu_s"]) < np.mean(base["cpu_s"])]
        if cheaper:
            out.append(f"  - Cheaper to train than the Q-BSP tree ({np.mean(base['cpu_s']):.1f} CPU s): " + "; ".join(
                f"{peers[k]['label']} {np.mean(peers[k]['cpu_s']):.1f} CPU s" for k in cheaper) + ".")
        q = ours.get("qbsp-tree-q")
        if t and q and env in ("CartPole-v1",):
            out.append(f"  - The paper's literal reading (target=\"q\") reaches {np.mean(q['reward']):.0f} of the "
                       f"teacher's {t['reward_mean']:.0f}; the paper reports its Q-BSP tree at the cap (200 of 200 on "
                       "CartPole-v0), which we do not reproduce on this teacher.")
    # memory: Q-BSP against VIPER (the paper's "a third of VIPER's runtime memory") and the others
    env = cfg["memory"]["env"]
    S = summary["systems"].get(env, {})
    if "qbsp-tree" in S and "viper" in S:
        qs, vs = np.mean(S["qbsp-tree"]["state_bytes"]), np.mean(S["viper"]["state_bytes"])
        qr, vr = np.mean(S["qbsp-tree"]["rss_growth_bytes"]), np.mean(S["viper"]["rss_growth_bytes"])
        out.append(f"- **Memory** ({env}, {cfg['n_train']:,} transitions): Q-BSP tree state {_mib(qs):.2f} MiB vs "
                   f"VIPER-style {_mib(vs):.2f} MiB (ratio {qs / vs:.2f}; the paper claims about a third); RSS growth "
                   f"{_mib(qr):.0f} vs {_mib(vr):.0f} MiB (VIPER's includes the teacher network's inference on its "
                   "rollouts).")
        if "amf" in S:
            out.append(f"  AMF holds {_mib(np.mean(S['amf']['state_bytes'])):.0f} MiB after only "
                       f"{S['amf']['n_train']:,} transitions.")
    mem = summary["memory"]
    if "qbsp-tree" in mem and len(mem["qbsp-tree"]) >= 2:
        win = cfg["forest"].get("window", _DEFAULT_WINDOW)
        qrows = [r for r in mem["qbsp-tree"] if r["n"] >= win] or mem["qbsp-tree"]
        grow = [f"{k} {_mib(v[0]['state_bytes']):.2f} → {_mib(v[-1]['state_bytes']):.2f} MiB" for k, v in mem.items()
                if k != "qbsp-tree" and len(v) >= 2]
        out.append(f"  Against stream length, the Q-BSP state stays at {_mib(min(r['state_bytes'] for r in qrows)):.2f}–"
                   f"{_mib(max(r['state_bytes'] for r in qrows)):.2f} MiB from {qrows[0]['n']:,} to {qrows[-1]['n']:,} "
                   "transitions (bounded window); the others grow: " + "; ".join(grow) + ".")
    return out
