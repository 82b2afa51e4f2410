"""Every notebook follows the course convention and stays light; nbval executes them separately."""

import json
import re
from pathlib import Path

import pytest

from smlib.course import BEGIN, convention_problems, student_notebook

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
MACHINE_PATH = re.compile(r"/(work|tmp|root|home)/[A-Za-z]")


def test_notebooks_are_numbered_in_sequence():
    numbers = [int(p.name[:2]) for p in NOTEBOOKS]
    assert numbers == list(range(len(numbers))), [p.name for p in NOTEBOOKS]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_convention_size_and_paths(path):
    text = path.read_text(encoding="utf-8")
    assert path.stat().st_size < 2 * 1024 * 1024, f"{path.name} is over 2 MB"
    assert not MACHINE_PATH.search(text), f"{path.name} contains a machine path: {MACHINE_PATH.search(text).group(0)}"
    notebook = json.loads(text)
    assert convention_problems(notebook) == []
    student = student_notebook(notebook)
    assert BEGIN not in json.dumps(student)
    assert "NotImplementedError" in json.dumps(student)
