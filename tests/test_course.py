import json
import os
import subprocess
import sys

import pytest

from course.notebooks import (BEGIN, END, convention_problems, strip_solution, student_notebook, unbacked_numbers,
                          write_student_copies)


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


def test_student_copy_drops_the_hidden_tests_and_keeps_the_visible_check():
    from course.notebooks import BEGIN_HIDDEN, END_HIDDEN, strip_hidden_tests

    teacher = _notebook()
    check = "assert double(3) == 6\n" + f"{BEGIN_HIDDEN}\nassert double(-4) == -8\n{END_HIDDEN}\nprint('ok')"
    teacher["cells"][3]["source"] = check
    student = student_notebook(teacher)
    assert student["cells"][3]["source"].splitlines() == ["assert double(3) == 6", "print('ok')"]
    assert teacher["cells"][3]["source"] == check, "the teacher copy must not be modified"
    with pytest.raises(ValueError, match="without"):
        strip_hidden_tests(f"{BEGIN_HIDDEN}\nx = 1")
    with pytest.raises(ValueError, match="without"):
        strip_hidden_tests(f"x = 1\n{END_HIDDEN}")


def test_a_check_cell_must_run_its_hidden_test_inside_the_hidden_block():
    from course.notebooks import _hidden_test_problems

    good = "checks.check_fid(f)\n### BEGIN HIDDEN TESTS\nfrom course import hidden\nhidden.check_fid(f)\n### END HIDDEN TESTS"
    assert _hidden_test_problems(good) == []
    assert "without hidden.check_fid" in _hidden_test_problems("checks.check_fid(f)")[0]
    assert "outside" in _hidden_test_problems("checks.check_fid(f)\nhidden.check_fid(f)")[-1]


def test_released_notebooks_run_no_hidden_test():
    for path in NOTEBOOKS:
        released = json.dumps(student_notebook(json.loads(path.read_text())))
        assert "hidden.check_" not in released and "HIDDEN TESTS" not in released, path.name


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


def _course_notebook():
    """A notebook that meets the whole convention: two exercises (one long), a library check, a question."""
    notebook = _notebook()
    notebook["cells"][0]["source"] += "\nWhere the course departs from the paper: [docs/paper_map.md](../docs/paper_map.md)."
    long_solution = f"def table(n):\n    {BEGIN}\n" + "".join(f"    row_{i} = {i} * n\n" for i in range(10)) + \
        "    return [" + ", ".join(f"row_{i}" for i in range(10)) + f"]\n    {END}\n"
    notebook["cells"] += [
        _cell("markdown", "Exercise: the times table of `n`.", ["exercise"]),
        _cell("code", long_solution, ["solution"]),
        _cell("code", "from course import checks\nassert checks.check_q_sample is not None and table(2)[3] == 6", ["check"]),
        _cell("markdown", "Why does doubling commute with addition?", ["question"]),
        _cell("markdown", "*Write your answer here.*", ["answer"]),
    ]
    return notebook


def test_convention_problems():
    assert convention_problems(_course_notebook()) == []
    problems = convention_problems(_notebook())  # one short exercise, no library check, no question, no map
    assert len(problems) == 5 and any("paper_map" in p for p in problems) and any("question" in p for p in problems)
    bare = {"cells": [_cell("markdown", "# No goals")]}
    assert len(convention_problems(bare)) == 6


def test_unbacked_numbers_flags_a_number_no_output_prints():
    notebook = _notebook()
    notebook["cells"].insert(1, _cell("markdown", "The model reaches an FID of 3.14 after 1500 steps."))
    notebook["cells"][3]["outputs"] = [{"output_type": "stream", "name": "stdout", "text": "fid 3.141\n"}]
    assert [p.split(": ")[1] for p in unbacked_numbers(notebook)] == ["1500 in 'The model reaches an FID of 3.14 after 1500 steps.'"]
    assert unbacked_numbers(notebook, results_text="steps 1500") == []
    notebook["cells"][1]["source"] = "The paper reports 2.79 in Table 2; we keep `0.02` and $0.5$."
    assert unbacked_numbers(notebook) == []  # the paper's numbers, code spans and LaTeX are exempt
    notebook["cells"][1]["source"] = "It improves by 64%."
    notebook["cells"][3]["outputs"][0]["text"] = "ratio 0.64\n"
    assert unbacked_numbers(notebook) == []  # a percentage may come from a fraction


def test_wrapped_lines_are_one_sentence_so_a_paper_mention_covers_them():
    notebook = {"cells": [_cell("markdown", "The paper's FIDs come from its own\nclassifier on the 572-file release.\n\n"
                                            "| row | 123 |\n- a list item 456")]}
    assert [p.split(": ")[1].split(" ")[0] for p in unbacked_numbers(notebook)] == ["123", "456"]
    heading = {"cells": [_cell("markdown", "## Section 3\nThe model scores 4.2719.")]}
    assert len(unbacked_numbers(heading)) == 1  # the heading's "section 3" does not exempt the next line
    cited = {"cells": [_cell("markdown", "Song et al. 2021 report 3.33 with it.")]}
    assert unbacked_numbers(cited) == []  # one sentence, so the citation covers its number


def test_cli_names_the_notebook_with_unbalanced_markers(tmp_path):
    notebook = _notebook()
    notebook["cells"][2]["source"] = f"{BEGIN}\nreturn 2 * x\n"
    (tmp_path / "01_demo.ipynb").write_text(json.dumps(notebook))
    result = subprocess.run([sys.executable, "-m", "course", "student", str(tmp_path), str(tmp_path / "out")],
                            capture_output=True, text=True)
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [f"error: {tmp_path / '01_demo.ipynb'}: '{BEGIN}' without '{END}'"]


def test_cli_writes_student_copies(tmp_path):
    src = tmp_path / "nb"
    src.mkdir()
    (src / "01_demo.ipynb").write_text(json.dumps(_notebook()))
    out = tmp_path / "student"
    result = subprocess.run([sys.executable, "-m", "course", "student", str(src), str(out)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    copy = json.loads((out / "01_demo.ipynb").read_text())
    assert BEGIN not in copy["cells"][2]["source"] and "NotImplementedError" in copy["cells"][2]["source"]
    assert write_student_copies(src / "01_demo.ipynb", tmp_path / "one")[0].exists()
    with pytest.raises(FileNotFoundError, match="no .ipynb"):
        write_student_copies(tmp_path / "student" / "missing", tmp_path / "x")


# ----------------------------------------------------------------------------------------------
# The course as a teacher uses it: nbgrader, student copies, the real notebooks
# ----------------------------------------------------------------------------------------------

import shutil
from pathlib import Path

from course.notebooks import ANSWER_PLACEHOLDER, nbgrader_metadata, points_table

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))


def _graded_demo() -> dict:
    notebook = _notebook()
    notebook["cells"][0]["source"] += " See [the paper map](../docs/paper_map.md)."
    notebook["cells"][3]["metadata"]["tags"].append("points-2")
    notebook["cells"][3]["source"] += "\n### BEGIN HIDDEN TESTS\nassert double(-4) == -8\n### END HIDDEN TESTS"
    notebook["cells"] += [_cell("markdown", "Why does doubling twice quadruple?", ["question"]),
                          _cell("markdown", "Because 2 x 2 = 4.", ["answer", "points-1"])]
    notebook["metadata"] = {"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}}
    for cell in notebook["cells"]:
        if cell["cell_type"] == "code":
            cell["outputs"], cell["execution_count"] = [], None
    return notebook


def test_nbgrader_metadata_marks_solutions_checks_and_answers():
    marked = nbgrader_metadata(_graded_demo(), "demo")
    meta = [cell["metadata"].get("nbgrader") for cell in marked["cells"]]
    assert meta[0] is None  # the header is not part of the grading
    assert meta[1]["locked"] and not meta[1]["grade"]  # the exercise text
    assert meta[2]["solution"] and not meta[2]["grade"] and not meta[2]["locked"]
    assert meta[3]["grade"] and meta[3]["locked"] and meta[3]["points"] == 2.0
    assert meta[5]["solution"] and meta[5]["grade"] and meta[5]["points"] == 1.0
    assert len({m["grade_id"] for m in meta if m}) == 5


@pytest.mark.slow
def test_nbgrader_generates_the_assignment_and_autogrades_it(tmp_path):
    """nbgrader itself: the teachers' notebook scores full marks on its check, the released copy none."""
    pytest.importorskip("nbgrader", reason="nbgrader is not installed (pip install '.[notebooks]')")
    nbgrader = [sys.executable, "-m", "nbgrader"]  # this environment's, activated or not
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])  # its alembic
    course = tmp_path / "course"
    (course / "source" / "ps1").mkdir(parents=True)
    (course / "source" / "ps1" / "demo.ipynb").write_text(json.dumps(nbgrader_metadata(_graded_demo(), "demo")))
    (course / "nbgrader_config.py").write_text("c = get_config()\nc.CourseDirectory.root = '.'\n"
                                               "c.CourseDirectory.course_id = 'smlib'\n")
    run = lambda *args: subprocess.run([*nbgrader, *args], cwd=course, env=dict(os.environ, PATH=path),
                                       capture_output=True, text=True, timeout=300)
    done = run("generate_assignment", "ps1", "--force")
    assert done.returncode == 0, done.stderr[-2000:]
    released = json.loads((course / "release" / "ps1" / "demo.ipynb").read_text())
    assert "return 2 * x" not in json.dumps(released)
    assert "double(-4)" not in json.dumps(released) and "assert double(3) == 6" in json.dumps(released)
    for student, source in (("teacher", course / "source" / "ps1"), ("student", course / "release" / "ps1")):
        (course / "submitted" / student / "ps1").mkdir(parents=True)
        shutil.copy(source / "demo.ipynb", course / "submitted" / student / "ps1" / "demo.ipynb")
    for args in (("autograde", "ps1", "--force"), ("export",)):
        done = run(*args)
        assert done.returncode == 0, done.stderr[-2000:]
    rows = {line.split(",")[3]: line.split(",") for line in (course / "grades.csv").read_text().splitlines()[1:]}
    assert float(rows["teacher"][7]) == 2.0 and float(rows["student"][7]) == 0.0  # raw score
    assert float(rows["teacher"][10]) == 3.0  # max score: 2 autograded + 1 by hand


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_notebooks_carry_the_nbgrader_metadata_mark_writes(path):
    notebook = json.loads(path.read_text(encoding="utf-8"))
    assert notebook == nbgrader_metadata(notebook, path.stem), "run `python -m smlib.course mark notebooks/`"


def test_teaching_md_points_table_is_the_notebooks():
    text = (ROOT / "docs" / "teaching.md").read_text(encoding="utf-8")
    for name, row in points_table(ROOT / "notebooks").items():
        line = next((l for l in text.splitlines() if l.startswith(f"| `{name}` |")), None)
        assert line is not None, f"docs/teaching.md has no row for {name}"
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert [int(cells[1]), int(cells[2]), float(cells[3]), float(cells[4])] == \
            [row["exercises"], row["questions"], row["autograded"], row["by_hand"]], (name, line)


def test_every_notebook_is_worth_points():
    table = points_table(ROOT / "notebooks")
    for name, row in table.items():
        assert row["exercises"] >= 2 and row["autograded"] >= 2 and row["questions"] >= 1, (name, row)


@pytest.mark.slow
def test_student_copies_fail_only_in_solution_and_check_cells(tmp_path):
    """Executed in fast mode, a student copy errors only where the student has work to do, and every
    check after a solution errors there; every other cell runs (later cells use the library's version)."""
    nbclient = pytest.importorskip("nbclient", reason="nbclient comes with the notebooks extra")
    students = tmp_path / "student"
    write_student_copies(ROOT / "notebooks", students)
    for path in sorted(students.glob("*.ipynb")):
        notebook = json.loads(path.read_text(encoding="utf-8"))
        assert ANSWER_PLACEHOLDER in json.dumps(notebook) or "answer" not in json.dumps(notebook)
        import nbformat

        nb = nbformat.reads(json.dumps(notebook), as_version=4)
        client = nbclient.NotebookClient(nb, timeout=600, allow_errors=True, kernel_name="python3",
                                         resources={"metadata": {"path": str(ROOT / "notebooks")}})
        client.execute()
        for index, cell in enumerate(nb.cells):
            if cell.cell_type != "code":
                continue
            tags = set(cell.metadata.get("tags", []))
            failed = any(output.get("output_type") == "error" for output in cell.get("outputs", []))
            if tags & {"solution", "check"}:
                if "check" in tags and any("solution" in nb.cells[j].metadata.get("tags", [])
                                           for j in range(max(0, index - 2), index)):
                    assert failed, f"{path.name} cell {index}: a check after an unanswered solution passed"
            else:
                assert not failed, f"{path.name} cell {index} fails without the solutions: {cell.source[:200]!r}"
