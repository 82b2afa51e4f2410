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
from course.syllabus import syllabus_table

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


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_notebooks_carry_the_nbgrader_metadata_mark_writes(path):
    notebook = json.loads(path.read_text(encoding="utf-8"))
    assert notebook == nbgrader_metadata(notebook, path.stem), "run `python -m course mark notebooks/`"


def test_the_syllabus_holds_the_points_table_the_notebooks_give():
    text = (ROOT / "docs" / "syllabus.md").read_text(encoding="utf-8")
    assert syllabus_table(ROOT / "notebooks") in text, "run `python -m course syllabus notebooks/` and paste it"


def test_every_notebook_is_worth_points():
    table = points_table(ROOT / "notebooks")
    for name, row in table.items():
        assert row["exercises"] >= 2 and row["autograded"] >= 2 and row["questions"] >= 1, (name, row)


# ----------------------------------------------------------------------------------------------
# The student release holds no answer; nbgrader releases, grades and returns the course
# ----------------------------------------------------------------------------------------------

import ast

from course.notebooks import BEGIN_HIDDEN, END_HIDDEN, strip_hidden_tests
from course.release import TEACHERS_ONLY, release_problems, write_nbgrader_course, write_release


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("release") / "smlib-course"
    write_release(ROOT, out)
    return out


def test_strip_hidden_tests_removes_the_block_and_rejects_unbalanced():
    source = f"check(f)\n{BEGIN_HIDDEN}\nassert f(2) == 4\n{END_HIDDEN}\nprint('ok')"
    assert strip_hidden_tests(source) == "check(f)\nprint('ok')"
    with pytest.raises(ValueError, match="without"):
        strip_hidden_tests(f"{BEGIN_HIDDEN}\nassert f(2) == 4")
    notebook = _notebook()
    notebook["cells"][3]["source"] += f"\n{BEGIN_HIDDEN}\nassert double(5) == 10  # hidden\n{END_HIDDEN}\n"
    assert "hidden" not in student_notebook(notebook)["cells"][3]["source"]


def test_release_holds_the_student_side_only(release):
    names = sorted(p.name for p in (release / "course").iterdir())
    assert names == ["__init__.py", "checks.py"] and not set(names) & set(TEACHERS_ONLY)
    assert sorted(p.name for p in (release / "notebooks").glob("*.ipynb")) == [p.name for p in NOTEBOOKS]
    for path in (release / "notebooks").glob("*.ipynb"):
        cells = json.loads(path.read_text(encoding="utf-8"))["cells"]
        assert sum("NotImplementedError" in "".join(c["source"]) for c in cells) >= 2, path.name
        assert all("".join(c["source"]) == ANSWER_PLACEHOLDER for c in cells if "answer" in c["metadata"].get("tags", []))
        assert all(not c.get("outputs") for c in cells if {"solution", "check"} & set(c["metadata"].get("tags", [])))
    assert not list(release.rglob("hidden.py")) and not list(release.rglob("wrong_answers.py"))


def test_release_and_nbgrader_folders_must_be_new_or_empty(tmp_path):
    (tmp_path / "old.txt").write_text("kept")
    for write in (write_release, write_nbgrader_course):
        with pytest.raises(ValueError, match="not empty"):
            write(ROOT, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old.txt"]


def test_release_holds_no_solution_hidden_test_or_teachers_answer(release):
    """Every file of the release is scanned: markers, lines of solutions and hidden tests, answers."""
    found = release_problems(release, ROOT)
    assert [p for p in found if not p.startswith(str(release / "course" / "checks.py"))] == []
    leaked = release / "notebooks" / "leak.md"
    solution = next(c for c in json.loads(NOTEBOOKS[0].read_text())["cells"] if "solution" in c["metadata"].get("tags", []))
    leaked.write_text("".join(solution["source"]))  # the scan finds a solution put back
    try:
        assert len(release_problems(release, ROOT)) > len(found) + 2
    finally:
        leaked.unlink()


def test_release_self_checks_hold_no_line_of_a_solution(release):
    assert [p for p in release_problems(release, ROOT) if p.startswith(str(release / "course" / "checks.py"))] == []


class _TopLevel(ast.NodeVisitor):
    """The names a cell binds and loads at its top level (function and class bodies left out)."""

    def __init__(self) -> None:
        self.bound: set[str] = set()
        self.loaded: set[str] = set()

    def visit_Name(self, node: ast.Name) -> None:
        (self.loaded if isinstance(node.ctx, ast.Load) else self.bound).add(node.id)

    def visit_FunctionDef(self, node) -> None:
        self.bound.add(node.name)
        for default in node.args.defaults + node.decorator_list:
            self.visit(default)

    visit_AsyncFunctionDef = visit_FunctionDef

    def visit_ClassDef(self, node: ast.ClassDef) -> None:
        self.bound.add(node.name)
        for expression in node.bases + node.decorator_list:
            self.visit(expression)

    def visit_Import(self, node) -> None:
        self.bound.update((alias.asname or alias.name).split(".")[0] for alias in node.names)

    visit_ImportFrom = visit_Import


def _top_level(source: str) -> _TopLevel:
    code = "\n".join("" if line.lstrip().startswith(("%", "!")) else line for line in source.splitlines())
    names = _TopLevel()
    names.visit(ast.parse(code))
    return names


def _answers_needed(teacher: dict) -> list[str]:
    """The places where a student copy would need an answer outside an exercise (static): a check
    that uses no name its solution binds (it would pass on the stub), or another cell using a name
    that only a solution or check cell binds (it would fail while the stub is there)."""
    problems, only_answers, solution_names, public = [], set(), set(), set()
    for index, cell in enumerate(teacher["cells"]):
        if cell["cell_type"] != "code":
            continue
        tags, names = set(cell["metadata"].get("tags", [])), _top_level("".join(cell["source"]))
        if "solution" in tags:
            solution_names = names.bound
        if "check" in tags and not names.loaded & solution_names:
            problems.append(f"cell {index}: the check uses nothing its solution defines")
        if tags & {"solution", "check"}:
            only_answers |= names.bound - public  # a name an earlier cell binds keeps that binding
            continue
        used = names.loaded & only_answers - names.bound
        if used:
            problems.append(f"cell {index} uses {sorted(used)}, which only an exercise's answer defines")
        only_answers -= names.bound
        public |= names.bound
    return problems


def test_answers_needed_finds_a_cell_that_uses_the_students_function():
    notebook = _notebook()
    assert _answers_needed(notebook) == []
    notebook["cells"].append(_cell("code", "print(double(21))"))
    notebook["cells"].insert(3, _cell("code", "from course import checks", ["check"]))
    assert [p.split(" ", 2)[2] for p in _answers_needed(notebook)] == [
        "the check uses nothing its solution defines", "uses ['double'], which only an exercise's answer defines"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_student_copy_needs_no_answer_outside_its_exercises(path):
    """Every notebook: each check fails while its stub is there, and every other cell runs on the
    library's version (the notebooks themselves run under nbval with the teachers' answers)."""
    assert _answers_needed(json.loads(path.read_text(encoding="utf-8"))) == []


@pytest.mark.slow
def test_released_notebook_runs_from_the_release_and_fails_only_at_its_checks(release):
    """One notebook of the release executed where students run it (fast mode): ``course.checks`` is
    imported from the release, every cell outside the exercises runs, every check fails on its stub."""
    nbclient = pytest.importorskip("nbclient", reason="nbclient comes with the notebooks extra")
    import nbformat

    path = release / "notebooks" / "00_motion_data.ipynb"
    nb = nbformat.read(path, as_version=4)
    nbclient.NotebookClient(nb, timeout=600, allow_errors=True, kernel_name="python3",
                            resources={"metadata": {"path": str(path.parent)}}).execute()
    checks = 0
    for index, cell in enumerate(nb.cells):
        if cell.cell_type != "code":
            continue
        errors = [o for o in cell.get("outputs", []) if o.get("output_type") == "error"]
        if "check" in cell.metadata.get("tags", []):
            checks += 1
            assert [e["ename"] for e in errors] == ["NotImplementedError"], f"cell {index}: {errors}"
        elif "solution" not in cell.metadata.get("tags", []):
            assert not errors, f"cell {index} fails in the release: {errors[0]['evalue'] if errors else ''}"
    assert checks == sum("check" in c["metadata"].get("tags", []) for c in json.loads(NOTEBOOKS[0].read_text())["cells"]) >= 2


def _exercise_notebook() -> dict:
    """A small assignment from notebook 00's own cells: its imports, two exercises (the foot contacts,
    the quaternion product), one open question; a hidden test added to the first check."""
    notebook = json.loads(NOTEBOOKS[0].read_text(encoding="utf-8"))
    cells = notebook["cells"]
    pick = [0, 1] + [i for i, c in enumerate(cells) if "grade_id" in c["metadata"].get("nbgrader", {})
                     and c["metadata"]["nbgrader"]["grade_id"].rsplit("-", 2)[1:] in
                     (["exercise", "1"], ["solution", "1"], ["check", "1"], ["question", "1"], ["answer", "1"],
                      ["exercise", "3"], ["solution", "3"], ["check", "3"])]
    notebook["cells"] = [json.loads(json.dumps(cells[i])) for i in pick]
    check = next(c for c in notebook["cells"] if "check" in c["metadata"].get("tags", []))
    check["source"] = "".join(check["source"]) + f"\n{BEGIN_HIDDEN}\nassert my_contacts is not None  # hidden probe\n{END_HIDDEN}\n"
    for cell in notebook["cells"]:
        if cell["cell_type"] == "code":
            cell["outputs"], cell["execution_count"] = [], None
    return notebook


@pytest.mark.slow
def test_nbgrader_releases_autogrades_and_returns_feedback(tmp_path):
    """nbgrader itself on a real exercise: generate_assignment releases the stubs and the self-checks
    without the solutions, the hidden tests or their module; a submission with one exercise right and
    one wrong scores full points and zero; autograde runs the hidden tests; the feedback is HTML
    without them."""
    pytest.importorskip("nbgrader", reason="nbgrader is not installed (pip install '.[notebooks]')")
    from nbgrader.api import Gradebook

    (tmp_path / "nb").mkdir()
    (tmp_path / "nb" / "ps1.ipynb").write_text(json.dumps(_exercise_notebook()))
    course = tmp_path / "course"
    write_nbgrader_course(ROOT, course, notebooks=tmp_path / "nb")
    path = os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")])  # its alembic
    run = lambda *args: subprocess.run([sys.executable, "-m", "nbgrader", *args], cwd=course,
                                       env=dict(os.environ, PATH=path), capture_output=True, text=True, timeout=300)
    done = run("generate_assignment", "ps1", "--force")
    assert done.returncode == 0, done.stderr[-2000:]
    released = course / "release" / "ps1"
    text = (released / "ps1.ipynb").read_text()
    assert "moved < 0.05" not in text and "hidden probe" not in text and "np.cross(v1, v2)" not in text
    assert sorted(p.name for p in (released / "course").iterdir()) == ["__init__.py", "checks.py"]
    assert (course / "source" / "ps1" / "course" / "hidden.py").is_file()

    source = json.loads((course / "source" / "ps1" / "ps1.ipynb").read_text())
    teacher = {c["metadata"]["nbgrader"]["grade_id"]: c for c in source["cells"] if "nbgrader" in c["metadata"]}
    submission = json.loads(text)
    for cell in submission["cells"]:
        grade_id = cell["metadata"].get("nbgrader", {}).get("grade_id", "")
        if grade_id == "ps1-solution-1":
            cell["source"] = teacher[grade_id]["source"]  # the teachers' answer: right
        elif grade_id == "ps1-solution-2":
            cell["source"] = "def my_quat_mul(a, b):\n    return a * b  # component-wise: wrong\n"
    (course / "submitted" / "ana" / "ps1").mkdir(parents=True)
    (course / "submitted" / "ana" / "ps1" / "ps1.ipynb").write_text(json.dumps(submission))
    for args in (("autograde", "ps1", "--force"), ("generate_feedback", "ps1", "--force")):
        done = run(*args)
        assert done.returncode == 0, done.stderr[-2000:]
    assert (course / "autograded" / "ana" / "ps1" / "course" / "checks.py").is_file()
    assert (course / "autograded" / "ana" / "ps1" / "course" / "hidden.py").is_file()  # the hidden tests run
    graded = (course / "autograded" / "ana" / "ps1" / "ps1.ipynb").read_text()
    assert "hidden probe" in graded  # autograde ran the hidden test
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}", course_id="smlib") as gradebook:
        score = lambda grade_id: gradebook.find_grade(grade_id, "ps1", "ps1", "ana").score
        assert (score("ps1-check-1"), score("ps1-check-2")) == (1.0, 0.0)
        assert gradebook.find_submission("ps1", "ana").max_score == 1 + 1 + 2  # two checks, one answer
    feedback = course / "feedback" / "ana" / "ps1"
    html = (feedback / "ps1.html").read_text()
    assert "<html" in html and "hidden probe" not in html and "my_contacts" in html
    assert not list(feedback.rglob("hidden.py"))
