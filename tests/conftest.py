"""Shared test configuration: the ``slow`` tier.

Tests in this project's own files carry ``@pytest.mark.slow`` where they are defined. The few slow tests in
files whose owners mark them later are listed here by node id, so ``python -m pytest -m "not slow"`` stays
under 3 minutes on 2 cores today.

SB3's ``learn()`` without a log folder makes an empty ``SB3-<date>`` folder in the system temp directory per call
(its logger's default, unless ``SB3_LOGDIR`` is set); a test run made about a hundred. They go under pytest's
own temporary directory instead.
"""
import os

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


@pytest.fixture(autouse=True, scope="session")
def _sb3_log_folders(tmp_path_factory):
    """Point SB3's default log folders at one directory of this run (restored afterwards)."""
    previous = os.environ.get("SB3_LOGDIR")
    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3-logs"))
    yield
    if previous is None:
        os.environ.pop("SB3_LOGDIR", None)
    else:
        os.environ["SB3_LOGDIR"] = previous
