import json
import subprocess
import sys

import pytest

from smlib.course import BEGIN, END, convention_problems, strip_solution, student_notebook, write_student_copies


def _cell(kind, source, tags=()):
    cell = {"cell_type": kind, "metadata": {"tags": list(tags)}, "source": source}
    if kind == "code":
        cell.update(outputs=[{"output_type": "stream", "name": "stdout", "text": "42\n"}], execution_count=3)
    return cell


def _notebook():
    solution = f"def double(x):\n    {BEGIN}\n    return 2 * x\n    {END}\n"
    return {
        "nbformat": 4,
        "nbformat_minor": 5,
        "metadata": {},
        "cells": [
            _cell("markdown", "# Demo\n**Learning goals**: doubling."),
            _cell("markdown", "Exercise: write `double`.", ["exercise"]),
            _cell("code", solution, ["solution"]),
            _cell("code", "assert double(3) == 6, 'double(3) should be 6'", ["check"]),
        ],
    }


def _run_cells(notebook):
    namespace = {}
    for cell in notebook["cells"]:
        if cell["cell_type"] == "code":
            exec(cell["source"], namespace)


def test_strip_keeps_indentation_and_surrounding_code():
    out = strip_solution(f"def f():\n    {BEGIN}\n    return 1\n    {END}\nprint(f)")
    assert out.splitlines() == ["def f():", '    raise NotImplementedError("Exercise: replace this line with your answer")', "print(f)"]


def test_strip_whole_cell_without_markers_and_rejects_unbalanced():
    assert "NotImplementedError" in strip_solution("x = 1")
    with pytest.raises(ValueError, match="without"):
        strip_solution(f"{BEGIN}\nx = 1")
    with pytest.raises(ValueError, match="without"):
        strip_solution(f"x = 1\n{END}")


def test_student_copy_fails_until_answered_and_teacher_copy_passes():
    teacher = _notebook()
    _run_cells(teacher)  # the full notebook's self-check passes
    student = student_notebook(teacher)
    assert teacher["cells"][2]["outputs"], "the teacher copy must not be modified"
    assert student["cells"][2]["outputs"] == [] and student["cells"][3]["source"] == teacher["cells"][3]["source"]
    with pytest.raises(NotImplementedError):
        _run_cells(student)
    student["cells"][2]["source"] = "def double(x):\n    return x + x"  # a student's answer
    _run_cells(student)
    student["cells"][2]["source"] = "def double(x):\n    return x"  # a wrong answer
    with pytest.raises(AssertionError, match="should be 6"):
        _run_cells(student)


def test_convention_problems():
    assert convention_problems(_notebook()) == []
    bare = {"cells": [_cell("markdown", "# No goals")]}
    assert len(convention_problems(bare)) == 4


def test_cli_writes_student_copies(tmp_path):
    src = tmp_path / "nb"
    src.mkdir()
    (src / "01_demo.ipynb").write_text(json.dumps(_notebook()))
    out = tmp_path / "student"
    result = subprocess.run([sys.executable, "-m", "smlib.course", "student", str(src), str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    copy = json.loads((out / "01_demo.ipynb").read_text())
    assert BEGIN not in copy["cells"][2]["source"] and "NotImplementedError" in copy["cells"][2]["source"]
    assert write_student_copies(src / "01_demo.ipynb", tmp_path / "one")[0].exists()
    with pytest.raises(FileNotFoundError, match="no .ipynb"):
        write_student_copies(tmp_path / "student" / "missing", tmp_path / "x")
