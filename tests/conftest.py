"""Shared test configuration: the ``slow`` tier.

Tests in this project's own files carry ``@pytest.mark.slow`` where they are defined. The few slow tests in
files whose owners mark them later are listed here by node id, so ``python -m pytest -m "not slow"`` stays
under 3 minutes on 2 cores today.
"""
import pytest

_SLOW_ELSEWHERE = {
    # the three tests of the paper benchmark's quick run share one 45-second fixture
    "tests/test_benchmarks_paper.py::test_quick_run_completes_every_job",
    "tests/test_benchmarks_paper.py::test_quick_run_tables_cover_every_system",
    "tests/test_benchmarks_paper.py::test_quick_run_figures_and_measurements",
    "tests/test_benchmark_core_speed.py::test_core_speed_quick",
    "tests/test_process.py::test_online_expansion_equals_batch_in_law[2]",
    "tests/test_process.py::test_online_expansion_equals_batch_in_law[3]",
    "qbsp_rl/verify/_linear.py::qbsp_rl.verify._linear.verify_horizons",
}


def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.nodeid in _SLOW_ELSEWHERE:
            item.add_marker(pytest.mark.slow)
