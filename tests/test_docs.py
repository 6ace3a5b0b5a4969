"""The API reference builds from the docstrings with warnings as errors, and a drifted docstring fails it."""
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

pytest.importorskip("sphinx")
pytest.importorskip("numpydoc")

DOCS = Path(__file__).resolve().parents[1] / "docs" / "api"


def _build(src: Path, out: Path, *extra_path: Path) -> subprocess.CompletedProcess:
    env = None
    if extra_path:
        import os

        env = dict(os.environ, PYTHONPATH=os.pathsep.join([*map(str, extra_path), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, "-m", "sphinx", "-E", "-W", "--keep-going", "-q", "-b", "html", str(src),
                           str(out)], capture_output=True, text=True, env=env, timeout=900)


@pytest.mark.slow
def test_the_api_reference_builds_without_warnings(tmp_path):
    res = _build(DOCS, tmp_path / "html")
    assert res.returncode == 0, res.stderr[-3000:]
    html = (tmp_path / "html" / "loop.html").read_text()
    assert "OnlineStep" in html and "distill" in html
    assert (tmp_path / "html" / "toplevel.html").is_file()


@pytest.mark.slow
def test_a_docstring_that_documents_a_missing_parameter_fails_the_build(tmp_path):
    # the reference's own configuration, on a module whose docstring drifted from its signature
    (tmp_path / "drifted.py").write_text(textwrap.dedent('''
        def scale(x, factor=2.0):
            """Scale a number.

            Parameters
            ----------
            x : float
            gain : float
                Renamed to ``factor`` in the signature, not here.
            """
            return x * factor
    '''))
    src = tmp_path / "src"
    src.mkdir()
    conf = (DOCS / "conf.py").read_text().replace("import qbsp_rl", "").replace("qbsp_rl.__version__", '"0"')
    (src / "conf.py").write_text(conf)
    (src / "index.rst").write_text("drifted\n=======\n\n.. automodule:: drifted\n")
    res = _build(src, tmp_path / "html", tmp_path)
    assert res.returncode != 0
    assert "PR02" in res.stderr and "gain" in res.stderr
