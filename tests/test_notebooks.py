"""Every notebook follows the course convention and stays light; nbval executes them separately."""

import functools
import json
import re
from pathlib import Path

import pytest

from course.notebooks import (BEGIN, convention_problems, measured_run_time, output_texts, results_text, run_time_problems,
                              stated_run_time, student_notebook, unbacked_numbers, with_measured_run_time)

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
ROOT = Path(__file__).resolve().parent.parent
RESULTS_TEXT = functools.cache(lambda: results_text(ROOT))  # read once for all the notebooks and documents
OUTPUT_TEXTS = functools.cache(lambda: output_texts(ROOT / "notebooks"))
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


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_number_in_the_narration_is_backed_by_an_output_or_a_results_file(path):
    """Narration cannot drift: re-executing a notebook whose text quotes an old number fails here."""
    notebook = json.loads(path.read_text(encoding="utf-8"))
    assert unbacked_numbers(notebook, RESULTS_TEXT(), OUTPUT_TEXTS()) == []


def _markdown(text: str, tags: tuple[str, ...] = ()) -> dict:
    return {"cell_type": "markdown", "metadata": {"tags": list(tags)}, "source": text}


def _printing(text: str, **execution: str) -> dict:
    return {"cell_type": "code", "metadata": {"execution": execution} if execution else {}, "source": "",
            "outputs": [{"output_type": "stream", "name": "stdout", "text": text}]}


def test_the_numbers_check_reads_the_values_that_math_states():
    notebook = {"cells": [_printing("alpha_bar < 0.5 from t = 259; noise std 0.142\n"),
                          _markdown("The crossing is at $t = 252$, the noise $\\sqrt{1-\\bar\\alpha_{40}} \\approx 0.142$.")]}
    assert [p.split(": ")[1].split()[0] for p in unbacked_numbers(notebook)] == ["252"]
    notebook["cells"][1]["source"] = "The crossing is at $t = 259$."
    assert unbacked_numbers(notebook) == []


@pytest.mark.parametrize("formula", [
    "$\\beta_1 = 10^{-4}$", "$T = 1000 - t$", "$x_0 = 2.5x$", "$7500/7509 \\approx 0.9988$",
    "$n \\ge (10d - 1)/(1 - d)$", "$\\sigma = 0.5 \\times s$", "$$\\bar\\alpha_T = \\prod_{s=1}^{1000} (1 - \\beta_s)$$"])
def test_the_numbers_check_leaves_formula_constants_and_arithmetic_in_math_alone(formula):
    assert unbacked_numbers({"cells": [_printing("nothing\n"), _markdown(f"Here {formula} holds.")]}) == []


def test_a_percentage_may_come_from_a_fraction_but_a_plain_number_may_not():
    notebook = {"cells": [_printing("share 0.452, ratio 2.52\n"), _markdown("About 45.2% of them, at step 252.")]}
    assert [p.split(": ")[1].split()[0] for p in unbacked_numbers(notebook)] == ["252"]


def test_a_sentence_about_another_notebook_is_checked_against_that_notebooks_outputs():
    notebook = {"cells": [_printing("FID 3.42\n"), _markdown("Notebook 07 measured an FID of 1.67 for it.")]}
    assert len(unbacked_numbers(notebook, "", {"07": "FID 3.42 [2.01, 5.10]\n"})) == 1
    assert unbacked_numbers(notebook, "", {"07": "FID 1.67 [1.01, 2.10]\n"}) == []
    assert len(unbacked_numbers(notebook, "", {"08": "FID 1.67\n"})) == 1  # another notebook's output does not back it


def test_the_notebooks_outputs_are_read_by_number():
    texts = OUTPUT_TEXTS()
    assert sorted(texts) == [p.name[:2] for p in NOTEBOOKS]
    assert "reproduce" in texts["08"]


def _timed_notebook(header: str, *seconds: float) -> dict:
    cells, clock = [_markdown(header)], 0.0
    for duration in seconds:
        start, clock = clock, clock + duration
        stamp = lambda t: f"2026-01-01T00:{int(t // 60):02d}:{t % 60:09.6f}Z"
        cells.append(_printing("x\n", **{"iopub.execute_input": stamp(start), "shell.execute_reply": stamp(clock)}))
    return {"cells": cells}


def test_the_measured_run_time_is_the_sum_of_the_cells_execution_times():
    notebook = _timed_notebook("# 0\n**Run time:** about 25 s in full mode, about 10 s with `SMLIB_FAST=1`.", 12.5, 20.0, 7.5)
    assert measured_run_time(notebook) == pytest.approx(40.0)
    assert stated_run_time(notebook) == 25
    assert run_time_problems(notebook) and "40.0 s" in run_time_problems(notebook)[0]
    fixed = with_measured_run_time(notebook)
    assert stated_run_time(fixed) == 40 and "about 10 s with" in "".join(fixed["cells"][0]["source"])
    assert run_time_problems(fixed) == []
    assert measured_run_time({"cells": [_printing("x\n")]}) is None
    assert stated_run_time(_timed_notebook("# 0\n**Run time:** about 2 min.", 1.0)) == 120


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_the_headers_run_time_is_the_committed_runs_within_a_quarter(path):
    """The header's "about N s" is within 25% of the time the committed run's cells took
    (``python -m course runtimes notebooks/ --write`` rewrites it after a run)."""
    assert run_time_problems(json.loads(path.read_text(encoding="utf-8"))) == []


@pytest.mark.parametrize("document", ["README.md", "docs/results.md"])
def test_every_measured_number_in_the_results_documents_is_in_a_results_file(document):
    text = (ROOT / document).read_text(encoding="utf-8")
    as_notebook = {"cells": [{"cell_type": "markdown", "metadata": {}, "source": text}]}
    assert unbacked_numbers(as_notebook, RESULTS_TEXT()) == []


TAUGHT = re.compile(r"notebooks/(\d\d),\s+sections?\s+(\d+[a-z]?)(?:-(\d+))?")
HEADING = re.compile(r"^#{2,3}\s+(\d+[a-z]?)[.\s]", re.M)


def _sections(path: Path) -> dict[str, str]:
    """Section number -> the text of its cells, from each ``## K.`` heading line to the next."""
    sections, current = {}, None
    for cell in json.loads(path.read_text(encoding="utf-8"))["cells"]:
        for line in "".join(cell["source"]).splitlines():
            match = HEADING.match(line) if cell["cell_type"] == "markdown" else None
            if match:
                current = match.group(1)
            if current is not None:
                sections[current] = sections.get(current, "") + "\n" + line
    return sections


def _taught_references():
    import ast

    package = Path(__file__).resolve().parent.parent / "smlib"
    for module in sorted(package.glob("*.py")):
        if module.name == "checks.py":
            continue
        tree = ast.parse(module.read_text(encoding="utf-8"))
        nodes = [(module.stem, tree)] + [(node.name, node) for node in ast.walk(tree)
                                          if isinstance(node, (ast.FunctionDef, ast.ClassDef))]
        for name, node in nodes:
            doc = " ".join((ast.get_docstring(node) or "").split())
            for match in TAUGHT.finditer(doc):
                yield f"{module.stem}.{name}", match.group(1), match.group(2)


@pytest.mark.parametrize("owner, notebook, section", list(_taught_references()),
                         ids=lambda v: str(v))
def test_taught_in_references_name_a_section_that_uses_the_function(owner, notebook, section):
    """A docstring's "Taught in notebooks/NN, section K" points at a section that mentions it."""
    (path,) = [p for p in NOTEBOOKS if p.name.startswith(notebook)]
    sections = _sections(path)
    assert section in sections, f"{owner}: {path.name} has no section {section} (has {sorted(sections)})"
    name = owner.split(".")[-1]
    assert name in sections[section], f"{owner}: section {section} of {path.name} does not mention {name}"


def test_the_paper_maps_notebook_sections_exist():
    text = (Path(__file__).resolve().parent.parent / "docs" / "paper_map.md").read_text(encoding="utf-8")
    references = re.findall(r"notebook (\d\d) sections? (\d+[a-z]?)(?: and (\d+[a-z]?))?", text)
    assert references
    for notebook, *numbers in references:
        (path,) = [p for p in NOTEBOOKS if p.name.startswith(notebook)]
        sections = _sections(path)
        for number in filter(None, numbers):
            assert number in sections, f"docs/paper_map.md: {path.name} has no section {number}"


_FIGURE_DPI = re.compile(r"""rcParams\[["']figure\.dpi["']\]\s*=\s*(\d+(?:\.\d+)?)""")
_FONT = re.compile(r"\b(?:fontsize|labelsize)=(\d+(?:\.\d+)?)\b|rcParams\[[\"'](?:font\.size|[a-z]+\.labelsize)[\"']\]\s*=\s*(\d+(?:\.\d+)?)")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_every_font_size_a_notebook_sets_is_at_least_10_px_at_its_figure_dpi(path):
    """A label is legible at 100% zoom: size in pt x dpi / 72 >= 10 px, at the dpi the setup cell
    gives the inline figures (``rcParams["figure.dpi"]``, else matplotlib's 100) and at any
    ``dpi=`` the cell passes. Labels drawn by smlib.plotting are tested in tests/test_plotting.py."""
    sources = ["".join(c["source"]) for c in json.loads(path.read_text(encoding="utf-8"))["cells"]
               if c["cell_type"] == "code"]
    dpis = [float(d) for s in sources for d in _FIGURE_DPI.findall(s)] or [100.0]
    small = []
    for index, source in enumerate(sources):
        cell_dpis = [float(d) for d in re.findall(r"\bdpi=(\d+)", source)] + dpis
        for match in _FONT.finditer(source):
            points = float(match.group(1) or match.group(2))
            if points * min(cell_dpis) / 72 < 10:
                small.append(f"code cell {index}: {match.group(0)} is {points * min(cell_dpis) / 72:.1f} px")
    assert not small, small


def test_the_runtimes_command_lists_and_rewrites_a_stale_header(tmp_path, capsys):
    from course.__main__ import main

    path = tmp_path / "00_x.ipynb"
    path.write_text(json.dumps(_timed_notebook("# 0\n**Run time:** about 90 s in full mode.", 20.0, 10.0)))
    assert main(["runtimes", str(tmp_path)]) == 1
    assert "about 90 s" in capsys.readouterr().out
    assert main(["runtimes", str(tmp_path), "--write"]) == 0
    assert stated_run_time(json.loads(path.read_text())) == 30
    assert main(["runtimes", str(tmp_path)]) == 0


def test_a_sentence_citing_a_section_of_the_course_is_still_checked():
    notebook = {"cells": [_printing("jitter 58.9\n"), _markdown("Its jitter is 61.2 (notebook 06, section 2).")]}
    assert len(unbacked_numbers(notebook)) == 1
    notebook["cells"][1]["source"] = "The paper's section 4.1 reports 61.2."
    assert unbacked_numbers(notebook) == []
