"""The README's quick-experiment snippet runs as written (fast mode shrinks its budgets)."""

import os
import re
import subprocess
import sys
from pathlib import Path

README = Path(__file__).resolve().parent.parent / "README.md"


def _snippet() -> str:
    section = README.read_text(encoding="utf-8").split("## Quick experiments", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_quick_experiment_snippet_runs(bvh_dir, tmp_path):
    code = _snippet()
    assert code.count("\n") <= 16, "the quick experiment should stay about ten lines"
    env = dict(os.environ, SMLIB_FAST="1", SMLIB_DATA=str(bvh_dir), SMLIB_CACHE=str(tmp_path / "cache"))
    result = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "content_accuracy" in result.stdout
    assert (tmp_path / "proud_walk.bvh").stat().st_size > 1000
    assert (tmp_path / "runs" / "quick" / "checkpoint.pt").exists()
