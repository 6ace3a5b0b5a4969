"""The forest-file fuzzer (benchmarks/fuzz_files.py) in the suite: no mutated file hangs, crashes, allocates
past the cap or answers non-finite.

``test_no_mutated_file_hangs_crashes_or_answers_non_finite`` runs one seeded mutation of every field of six
base files (a CartPole-sized and a LunarLander-sized forest with derived features, and a thinned forest of the
LunarLander size, each as ``.qbsp`` and as FlatForest JSON): 650 mutations with seed 0, each loaded and used
(predict, act on a batch and on one state, one more ``partial_fit`` for a ``QBSPForest``) in one child process
capped at 1.5 GiB of address space, with 30 s per mutation. Measured: 42 s for this test (load average 7 on 2
shared cores); with the two first bases alone, 397 mutations: 35 s, 323 refused at load, 74 loaded and answered
finite. The same pass against the readers before
issue 33 found 59 failures: 8 crashes (SIGSEGV, SIGABRT), 1 hang, 11 other exceptions at load and 39 files that
loaded and then raised or answered NaN (docs/files.md). A longer run: ``python -m benchmarks.fuzz_files
--mutations N --seed S``.
"""
import collections

import pytest

from benchmarks import fuzz_files as fz


@pytest.fixture(scope="module")
def bases(tmp_path_factory):
    return fz.make_bases(tmp_path_factory.mktemp("fuzz"))


def test_the_plan_mutates_every_array_and_metadata_field(bases):
    jobs = fz.plan(bases, 0, seed=0)
    by_base = collections.defaultdict(set)
    for j in jobs:
        by_base[j["base"]].add(tuple(map(str, j["field"])))
    meta, arrays = fz._read_qbsp(bases["lunar.qbsp"])
    want = {("array", k) for k in arrays} | {("meta", "params", k) for k in meta["params"]} | {
        ("meta", k) for k in meta} | {("meta", "slots", str(i), k) for i in range(len(meta["slots"])) for k in
                                      ("kind", "action", "weight")} | {("raw",)}
    assert want <= by_base["lunar.qbsp"]
    assert any(f[:2] == ("meta", "arrays") and f[-1] == "shape" for f in by_base["cartpole.json"])
    # seeded: the same plan twice
    assert fz.plan(bases, 0, seed=0) == jobs and fz.plan(bases, 0, seed=1) != jobs


def test_no_mutated_file_hangs_crashes_or_answers_non_finite(bases):
    jobs = fz.plan(bases, 0, seed=0)
    results, peaks = fz.run(jobs, workers=1)
    assert len(results) == len(jobs)
    counts = collections.Counter(r["outcome"] for r in results.values())
    failures = [f"{r['outcome']}: {r['base']} {r['field']} seed {r['seed']}: {r['what']} -> {r['detail']}"
                for r in results.values() if r["outcome"] not in fz.ALLOWED]
    assert not failures, f"{len(failures)} of {len(jobs)} mutations failed:\n" + "\n".join(failures[:20])
    # both allowed outcomes occur: the mutations reach the checks, and some mutated files are used
    assert counts["refused"] > len(jobs) // 2 and counts["ok"] > 20
    assert all(p is not None and p < fz.AS_LIMIT // 1024 for p in peaks)


def test_the_harness_reports_a_crash_a_hang_and_a_huge_allocation(bases):
    """The child is killed on a segmentation fault, passes its time limit on a sleep, and cannot allocate
    16 GiB under its address-space cap: each is charged to its job, and the next job still runs."""
    path = bases["cartpole.qbsp"]
    jobs = [{"id": i, "base": "cartpole.qbsp", "path": path, "field": ["selftest", what], "seed": 0}
            for i, what in enumerate(("alloc", "crash", "hang"))]
    jobs.append({"id": 3, "base": "cartpole.qbsp", "path": path, "field": ["array", "scale"], "seed": 0})
    results, _ = fz.run_batch(jobs, time_limit=3.0, first_limit=3.0)
    assert [results[i]["outcome"] for i in range(4)] == ["error", "crash", "hang", results[3]["outcome"]]
    assert "MemoryError" in results[0]["detail"] and results[1]["detail"] == "exit status -11"
    assert results[3]["outcome"] in fz.ALLOWED


def test_the_benchmark_prints_counts_per_outcome_and_the_checks_cost(capsys):
    out = fz.main(["--mutations", "6", "--seed", "3", "--cost"])
    text = capsys.readouterr().out
    assert sum(out["counts"].values()) == 6 and "6 mutations (seed 3)" in text
    for outcome in fz.OUTCOMES:
        assert f"  {outcome:8s} {out['counts'][outcome]}" in text
    assert "lunar.qbsp: load" in text and "of which the file's checks" in text
