"""The README's quick start and quick-experiment snippet run as written."""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"


def _snippet() -> str:
    section = README.read_text(encoding="utf-8").split("## Quick experiments", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def _quick_start() -> list[str]:
    section = README.read_text(encoding="utf-8").split("## Two commands", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```bash\n(.*?)```", section, re.S)


def test_quick_experiment_snippet_runs(bvh_dir, tmp_path):
    code = _snippet()
    assert code.count("\n") <= 16, "the quick experiment should stay about ten lines"
    env = dict(os.environ, SMLIB_FAST="1", SMLIB_DATA=str(bvh_dir), SMLIB_CACHE=str(tmp_path / "cache"))
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "content_accuracy" in result.stdout
    assert (tmp_path / "proud_walk.bvh").stat().st_size > 1000
    assert (tmp_path / "runs" / "quick" / "checkpoint.pt").exists()


def test_the_quick_start_is_two_commands():
    setup, tests = _quick_start()
    assert setup.strip().count("\n") == 0 and tests.strip() == "python -m pytest"


def _ci_installs() -> list[str]:
    """The ``pip install`` commands of ``.ci/run`` as ``pip``'s arguments (``python -m``, ``--quiet`` dropped)."""
    lines = [shlex.split(line) for line in (ROOT / ".ci" / "run").read_text().splitlines()
             if re.match(r"\s*python -m pip install", line)]
    return [" ".join(arg for arg in words[3:] if arg != "--quiet") for words in lines]


@pytest.mark.slow
def test_the_quick_start_runs_as_written(bvh_dir, tmp_path):
    """The first command exactly as the README prints it, from the checkout. Its two installs are
    the ones `.ci/run` has just made in a fresh environment (checked here), so its ``pip`` records
    them instead of resolving them again (about a minute of index look-ups); its ``smlib`` is the
    one of the interpreter that runs the tests, activated or not."""
    setup = _quick_start()[0].strip()
    shim = tmp_path / "bin"
    shim.mkdir()
    (shim / "pip").write_text('#!/bin/sh\necho "$*" >> "$PIP_CALLS"\n')
    (shim / "pip").chmod(0o755)
    path = os.pathsep.join([str(shim), str(Path(sys.executable).parent), os.environ.get("PATH", "")])
    calls = tmp_path / "pip_calls"
    env = dict(os.environ, SMLIB_DATA=str(bvh_dir), SMLIB_FAST="1", PATH=path, PIP_CALLS=str(calls))
    out = ROOT / "out" / "grid"
    result = subprocess.run(["bash", "-c", setup], cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert calls.read_text().splitlines() == ["install torch==2.13.0", "install -e .[dev]"] == _ci_installs()
    assert (ROOT / "data" / "xia.npz").is_file() and (out / "samples.gif").is_file()
    assert len(list(out.glob("*.bvh"))) == 40  # 8 styles x the 5 trained contents
