"""Benchmark teachers: DQNs the library's defaults were not tuned on, trained on demand and cached, never shipped.

The bundled zoo teachers (``qbsp_rl/zoo``) are the ones every default was chosen on, so a figure measured on
them says little about a DQN a user brings. This registry names more teachers per environment, each with
another seed *and* other hyper-parameters than the zoo's recipe, trained by the zoo's own
:func:`qbsp_rl.zoo.train_teacher` (same environment construction, one torch thread, the checkpoint format of
:func:`qbsp_rl.zoo.save_teacher`, 100 evaluation episodes on the zoo's evaluation seeds). A teacher is named
``ENV/bN`` (``CartPole-v1/b2``) and lives in the cache as ``<cache>/<ENV>/bN.json`` + ``.npz``; the cache is
``--cache DIR``, else ``$QBSP_BENCH_TEACHERS``, else ``~/.cache/qbsp-rl/benchmark-teachers``. A cached
checkpoint whose recorded recipe (seed, steps, overrides) differs from the registry's is refused as stale
rather than used under a name it does not match. Every benchmark that takes ``--teacher`` accepts these names
(:func:`resolve`), as well as anything :func:`qbsp_rl.zoo.resolve_teacher` accepts.

A teacher must solve its task on the evaluation protocol to stay in the registry (:data:`SOLVED`); one that
did not is listed in :data:`DROPPED` with its measured return, and replaced by the next index.

Examples::

    python -m benchmarks.teachers train --env CartPole-v1
    python -m benchmarks.teachers train            # every missing teacher, one at a time
    python -m benchmarks.teachers list
    python -m benchmarks.stream_fidelity --teacher CartPole-v1/b2 --seeds 0 1 2
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

#: Environment variable naming the cache directory (``--cache`` wins over it).
CACHE_ENV = "QBSP_BENCH_TEACHERS"
DEFAULT_CACHE = Path("~/.cache/qbsp-rl/benchmark-teachers")

#: What "solves its task" means here, on the zoo's evaluation (100 greedy episodes, env seeds from 100,000):
#: gymnasium's reward thresholds for CartPole-v1 (475) and LunarLander-v3 (200). MountainCar-v0's threshold
#: (-110) is missed by the zoo's own teacher (-127.1, 15 of 100 episodes at the -200 time limit), so for it
#: solving is a mean of at least -150 with at least 75 of 100 episodes reaching the flag (above -200), which
#: the zoo's teacher meets and a policy that rarely reaches the flag does not.
SOLVED = {
    "CartPole-v1": {"min_mean": 475.0, "min_reached": None},
    "MountainCar-v0": {"min_mean": -150.0, "min_reached": 0.75},
    "LunarLander-v3": {"min_mean": 200.0, "min_reached": None},
}
#: MountainCar-v0's return when the car never reaches the flag (the time limit, -1 per step).
_MOUNTAINCAR_TIMEOUT = -200.0

#: name -> recipe: the zoo recipe of ``env`` with ``overrides`` (keys of its ``hyperparams``), ``seed`` and
#: ``steps``. Every teacher differs from the zoo's in its seed (the zoo uses 0) and in at least one
#: hyper-parameter; ``why`` says which. Net widths are smaller than the zoo's 256x256 on purpose: a differently
#: shaped Q-function is what the defaults were not tuned on, and a smaller net trains in a fraction of the time.
REGISTRY = {
    "CartPole-v1/b2": {"env": "CartPole-v1", "seed": 2, "steps": 50_000,
                       "overrides": {"policy_kwargs": {"net_arch": [128, 128]}, "learning_rate": 0.001,
                                     "exploration_fraction": 0.25},
                       "why": "128x128 net, lower learning rate, longer exploration"},
    "CartPole-v1/b3": {"env": "CartPole-v1", "seed": 3, "steps": 60_000,
                       "overrides": {"policy_kwargs": {"net_arch": [64, 64]}, "learning_rate": 0.0015,
                                     "exploration_final_eps": 0.02, "batch_size": 128},
                       "why": "64x64 net, lower learning rate, less final exploration, larger batch, 60k steps"},
    "CartPole-v1/b4": {"env": "CartPole-v1", "seed": 4, "steps": 50_000,
                       "overrides": {"policy_kwargs": {"net_arch": [64, 64]}, "learning_rate": 0.001,
                                     "exploration_fraction": 0.25},
                       "why": "64x64 net, lower learning rate, longer exploration (replaces b1)"},
    "MountainCar-v0/b3": {"env": "MountainCar-v0", "seed": 3, "steps": 120_000,
                          "overrides": {"exploration_fraction": 0.25},
                          "why": "longer exploration (replaces b1)"},
    "MountainCar-v0/b4": {"env": "MountainCar-v0", "seed": 4, "steps": 120_000,
                          "overrides": {"learning_rate": 0.003, "exploration_final_eps": 0.05},
                          "why": "lower learning rate, less final exploration"},
    "LunarLander-v3/b2": {"env": "LunarLander-v3", "seed": 2, "steps": 250_000,
                          "overrides": {"policy_kwargs": {"net_arch": [128, 128]}, "learning_rate": 0.0005},
                          "why": "128x128 net, lower learning rate (replaces b1's half-update recipe, never trained "
                                 "with it)"},
    "LunarLander-v3/b3": {"env": "LunarLander-v3", "seed": 3, "steps": 250_000,
                          "overrides": {"exploration_final_eps": 0.05, "target_update_interval": 500},
                          "why": "less final exploration, slower target updates (replaces b1)"},
}

#: Teachers trained and then dropped because they did not solve their task: name -> recipe and what was
#: measured (``python -m benchmarks.teachers train``, zoo evaluation protocol). Their names are not reused.
DROPPED = {
    "CartPole-v1/b1": {"env": "CartPole-v1", "seed": 1, "steps": 50_000,
                       "overrides": {"policy_kwargs": {"net_arch": [64, 64]}},
                       "measured": "18.2 ± 5.5 over 100 episodes (the zoo's aggressive learning rate and "
                                   "10-step target updates on a 64x64 net: the final policy had collapsed)"},
    "MountainCar-v0/b1": {"env": "MountainCar-v0", "seed": 1, "steps": 120_000,
                          "overrides": {"policy_kwargs": {"net_arch": [128, 128]}},
                          "measured": "-200.0 ± 0.0 over 100 episodes, 4 min (the zoo's recipe on a 128x128 net: "
                                      "never reaches the flag)"},
    "MountainCar-v0/b2": {"env": "MountainCar-v0", "seed": 2, "steps": 120_000,
                          "overrides": {"policy_kwargs": {"net_arch": [128, 128]}, "learning_rate": 0.002,
                                        "exploration_fraction": 0.3},
                          "measured": "-200.0 ± 0.0 over 100 episodes, 4 min (128x128 net, half the learning rate, "
                                      "longer exploration: never reaches the flag either)"},
    "MountainCar-v0/b5": {"env": "MountainCar-v0", "seed": 5, "steps": 120_000,
                          "overrides": {"exploration_fraction": 0.3, "exploration_final_eps": 0.1},
                          "measured": "-158.2 ± 47.2 over 100 episodes, 8 min (longer and more final "
                                      "exploration: a mean below -150)"},
    "LunarLander-v3/b1": {"env": "LunarLander-v3", "seed": 1, "steps": 200_000,
                          "overrides": {"policy_kwargs": {"net_arch": [128, 128]}, "gradient_steps": 2},
                          "measured": "196.7 ± 69.0 over 100 episodes, 39 min (half the zoo's gradient steps "
                                      "per environment step, 200k steps: just short of 200)"},
}

ENV_ORDER = ("CartPole-v1", "MountainCar-v0", "LunarLander-v3")
#: The order ``train`` works in when no names are given: LunarLander's first teacher takes longest, so it
#: starts right after CartPole's (minutes), and its evaluation can run while the others train.
TRAIN_ORDER = ("CartPole-v1/b2", "CartPole-v1/b3", "CartPole-v1/b4", "LunarLander-v3/b2", "MountainCar-v0/b3",
               "MountainCar-v0/b4", "LunarLander-v3/b3")


def cache_dir(cache: str | os.PathLike | None = None) -> Path:
    """The cache directory: ``cache`` if given, else ``$QBSP_BENCH_TEACHERS``, else the default.

    Examples
    --------
    >>> str(cache_dir("/tmp/t"))
    '/tmp/t'
    """
    if cache is None:
        cache = os.environ.get(CACHE_ENV) or DEFAULT_CACHE
    if not isinstance(cache, (str, os.PathLike)):
        raise TypeError(f"cache must be a str or os.PathLike. Got {type(cache).__name__} instead.")
    return Path(cache).expanduser()


def names(env_id: str | None = None, registry: dict | None = None) -> list[str]:
    """Registered teacher names, environments in :data:`ENV_ORDER` then by name; only ``env_id``'s if given.

    Examples
    --------
    >>> names("MountainCar-v0")
    ['MountainCar-v0/b3', 'MountainCar-v0/b4']
    """
    registry = REGISTRY if registry is None else registry
    order = {e: i for i, e in enumerate(ENV_ORDER)}
    out = sorted(registry, key=lambda n: (order.get(registry[n]["env"], len(order)), registry[n]["env"], n))
    if env_id is not None:
        known = sorted({r["env"] for r in registry.values()})
        if env_id not in known:
            raise ValueError(f"No benchmark teacher for env {env_id!r}: expected one of {known}.")
        out = [n for n in out if registry[n]["env"] == env_id]
    return out


def _entry(name, registry):
    registry = REGISTRY if registry is None else registry
    if not isinstance(name, str):
        raise TypeError(f"A benchmark teacher name must be a str like 'CartPole-v1/b2'. Got {type(name).__name__}.")
    if name not in registry:
        raise ValueError(f"No benchmark teacher {name!r}: expected one of {names(registry=registry)}.")
    return registry[name]


def stem(name: str, cache=None, registry: dict | None = None) -> Path:
    """Checkpoint stem of teacher ``name`` in the cache (``<cache>/<ENV>/<bN>``).

    Examples
    --------
    >>> stem("CartPole-v1/b2", "/tmp/t").as_posix()
    '/tmp/t/CartPole-v1/b2'
    """
    _entry(name, registry)
    env_id, short = name.split("/", 1)
    return cache_dir(cache) / env_id / short


def _mismatch(meta: dict, entry: dict) -> list[str]:
    """How a cached checkpoint's recorded recipe differs from the registry entry (empty: it matches)."""
    rec = meta.get("recipe", {})
    diffs = []
    if meta.get("env_id") != entry["env"]:
        diffs.append(f"env {meta.get('env_id')!r} != {entry['env']!r}")
    if rec.get("seed") != entry["seed"]:
        diffs.append(f"seed {rec.get('seed')!r} != {entry['seed']!r}")
    if rec.get("steps") != entry["steps"]:
        diffs.append(f"steps {rec.get('steps')!r} != {entry['steps']!r}")
    if rec.get("overrides") != entry["overrides"]:
        diffs.append(f"overrides {rec.get('overrides')!r} != {entry['overrides']!r}")
    return diffs


def metadata(name: str, cache=None, registry: dict | None = None) -> dict | None:
    """The cached checkpoint's metadata, or ``None`` if it is not trained yet.

    Raises
    ------
    ValueError
        The cached checkpoint was trained from another recipe than the registry's (stale cache).
    """
    from qbsp_rl.zoo import read_metadata

    entry = _entry(name, registry)
    s = stem(name, cache, registry)
    if not s.with_suffix(".json").is_file():
        return None
    meta = read_metadata(s)
    diffs = _mismatch(meta, entry)
    if diffs:
        raise ValueError(f"The cached teacher {s} does not match the registry's {name!r} ({'; '.join(diffs)}): "
                         f"delete it and run `python -m benchmarks.teachers train --only {name}`.")
    return meta


def solves(meta: dict) -> bool:
    """Whether a checkpoint's recorded evaluation solves its task (:data:`SOLVED`).

    Examples
    --------
    >>> solves({"env_id": "CartPole-v1", "evaluation": {"mean_reward": 500.0, "episode_rewards": [500.0]}})
    True
    """
    ev = meta.get("evaluation")
    rule = SOLVED.get(meta["env_id"])
    if ev is None or rule is None:
        return False
    ok = ev["mean_reward"] >= rule["min_mean"]
    if rule["min_reached"] is not None:
        rewards = ev["episode_rewards"]
        ok = ok and sum(r > _MOUNTAINCAR_TIMEOUT for r in rewards) >= rule["min_reached"] * len(rewards)
    return bool(ok)


def train(name: str, cache=None, *, registry: dict | None = None, progress: bool = False,
          eval_episodes: int | None = None) -> dict:
    """Train teacher ``name`` into the cache (if not there yet) and return its metadata.

    The training is :func:`qbsp_rl.zoo.train_teacher` with the entry's seed, steps and overrides, which
    evaluates it on the zoo's protocol and writes the checkpoint atomically.

    Examples
    --------
    >>> meta = train("CartPole-v1/b2")  # doctest: +SKIP
    >>> meta["evaluation"]["mean_reward"]  # doctest: +SKIP
    500.0
    """
    from qbsp_rl.zoo import train_teacher

    entry = _entry(name, registry)
    meta = metadata(name, cache, registry)
    if meta is not None:
        return meta
    train_teacher(entry["env"], steps=entry["steps"], seed=entry["seed"], out=stem(name, cache, registry),
                  progress=progress, eval_episodes=eval_episodes, overrides=entry["overrides"])
    return metadata(name, cache, registry)


def load(name: str, cache=None, registry: dict | None = None):
    """Load a cached benchmark teacher (an SB3 ``DQN``, see :func:`qbsp_rl.zoo.load_checkpoint`).

    Raises
    ------
    FileNotFoundError
        It is not trained yet; the message gives the command that trains it.
    """
    from qbsp_rl.zoo import load_checkpoint

    if metadata(name, cache, registry) is None:
        raise FileNotFoundError(f"Benchmark teacher {name!r} is not in the cache {cache_dir(cache)}: run "
                                f"`python -m benchmarks.teachers train --only {name}` (or pass --cache).")
    return load_checkpoint(stem(name, cache, registry))


def resolve(spec: str | None, env_id: str | None, cache=None, registry: dict | None = None):
    """The benchmarks' ``--teacher``: a benchmark teacher name, else anything ``zoo.resolve_teacher`` takes.

    Parameters
    ----------
    spec : str or None
        ``None`` / ``"zoo"`` (the bundled teacher of ``env_id``), a registry name (``CartPole-v1/b2``), a
        bundled env id, an SB3 ``.zip`` or a qbsp-rl checkpoint path.
    env_id : str or None
        The environment asked for (``--env``); ``None`` takes the teacher's own.

    Returns
    -------
    (teacher, env_id, label)
        The loaded teacher, the environment it plays and the label rows are written under (``zoo`` for the
        bundled teacher, the registry name, or the path as given).

    Raises
    ------
    ValueError
        ``env_id`` is not the environment the teacher was trained on.

    Examples
    --------
    >>> resolve("CartPole-v1/b2", "MountainCar-v0")
    Traceback (most recent call last):
    ...
    ValueError: --teacher 'CartPole-v1/b2' plays CartPole-v1, but --env is 'MountainCar-v0'.
    """
    from qbsp_rl.zoo import read_metadata, resolve_teacher

    registry = REGISTRY if registry is None else registry
    if spec is None or spec == "zoo":
        if env_id is None:
            raise ValueError("The bundled ('zoo') teacher needs --env. Got none.")
        return resolve_teacher(None, env_id), env_id, "zoo"
    own = None
    if spec in registry:
        own = registry[spec]["env"]
    else:
        try:
            own = read_metadata(spec)["env_id"]
        except (FileNotFoundError, ValueError, TypeError):
            own = spec if spec in _bundled() else None
    if own is not None and env_id is not None and own != env_id:
        raise ValueError(f"--teacher {spec!r} plays {own}, but --env is {env_id!r}.")
    env_id = env_id or own
    if env_id is None:
        raise ValueError(f"--teacher {spec!r} does not record its environment (an SB3 .zip): pass --env.")
    teacher = load(spec, cache, registry) if spec in registry else resolve_teacher(spec, env_id)
    return teacher, env_id, spec


def _bundled():
    from qbsp_rl.zoo import available

    return available()


def rows(cache=None, registry: dict | None = None) -> list[dict]:
    """One row per registered teacher: name, recipe, evaluation, training steps and wall time (``None`` until
    trained)."""
    registry = REGISTRY if registry is None else registry
    out = []
    for name in names(registry=registry):
        entry = registry[name]
        meta = metadata(name, cache, registry)
        row = {"name": name, "env": entry["env"], "seed": entry["seed"], "steps": entry["steps"],
               "overrides": entry["overrides"], "why": entry["why"], "trained": meta is not None}
        if meta is not None:
            ev = meta["evaluation"] or {}
            row.update(mean_reward=ev.get("mean_reward"), std_reward=ev.get("std_reward"),
                       min_episode=min(ev["episode_rewards"]) if ev.get("episode_rewards") else None,
                       wall_time_s=meta["training"]["wall_time_s"], solves=solves(meta),
                       versions=meta.get("versions"))
        out.append(row)
    return out


def _fmt_overrides(o: dict) -> str:
    return ", ".join(f"{k}={v['net_arch'] if k == 'policy_kwargs' else v}" for k, v in o.items())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("Examples::")[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("command", choices=["train", "list"])
    p.add_argument("--env", default=None, help="only this environment's teachers")
    p.add_argument("--only", nargs="+", default=None, help="only these teacher names")
    p.add_argument("--cache", default=None, help=f"cache directory (default ${CACHE_ENV} or {DEFAULT_CACHE})")
    p.add_argument("--json", default=None, help="list: also write the rows here")
    args = p.parse_args(argv)
    try:
        chosen = names(args.env)
        if args.only:
            for n in args.only:
                _entry(n, None)
            chosen = [n for n in chosen if n in args.only]
    except ValueError as exc:
        p.error(str(exc))
    if args.command == "train":
        import torch

        chosen = [n for n in TRAIN_ORDER if n in chosen] + [n for n in chosen if n not in TRAIN_ORDER]
        torch.set_num_threads(1)
        for name in chosen:
            if metadata(name, args.cache) is not None:
                print(f"{name}: cached", flush=True)
                continue
            print(f"{name}: training ({_fmt_overrides(REGISTRY[name]['overrides'])}, seed "
                  f"{REGISTRY[name]['seed']}, {REGISTRY[name]['steps']} steps)", flush=True)
            meta = train(name, args.cache, progress=True)
            ev = meta["evaluation"]
            print(f"{name}: {ev['mean_reward']:.1f} ± {ev['std_reward']:.1f} over {ev['n_episodes']} episodes, "
                  f"{meta['training']['wall_time_s']:.0f} s, {'solves' if solves(meta) else 'DOES NOT SOLVE'}",
                  flush=True)
        return 0
    table = [r for r in rows(args.cache) if r["name"] in chosen]
    print(f"cache: {cache_dir(args.cache)}")
    print(f"{'name':20} {'return':>16} {'min':>7} {'steps':>7} {'wall s':>7}  solves  recipe (zoo's, with)")
    for r in table:
        if r["trained"]:
            ret = f"{r['mean_reward']:.1f} ± {r['std_reward']:.1f}"
            print(f"{r['name']:20} {ret:>16} {r['min_episode']:7.1f} {r['steps']:7d} {r['wall_time_s']:7.0f}  "
                  f"{'yes' if r['solves'] else 'NO':6}  seed {r['seed']}, {_fmt_overrides(r['overrides'])}")
        else:
            print(f"{r['name']:20} {'not trained':>16} {'':7} {r['steps']:7d} {'':7}  {'':6}  seed {r['seed']}, "
                  f"{_fmt_overrides(r['overrides'])}")
    dropped = {n: d for n, d in DROPPED.items() if n.split("/")[0] in {r["env"] for r in table}}
    for n, d in dropped.items():
        print(f"{n:20} dropped: {d['measured']} (seed {d['seed']}, {_fmt_overrides(d['overrides'])})")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"cache": str(cache_dir(args.cache)), "teachers": table, "dropped": dropped,
                       "command": " ".join(sys.argv)}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
