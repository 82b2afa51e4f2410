"""Every notebook follows the course convention and stays light; nbval executes them separately."""

import functools
import json
import re
from pathlib import Path

import pytest

from course.notebooks import BEGIN, convention_problems, results_text, student_notebook, unbacked_numbers

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
ROOT = Path(__file__).resolve().parent.parent
RESULTS_TEXT = functools.cache(lambda: results_text(ROOT))  # read once for all the notebooks and documents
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
    assert unbacked_numbers(notebook, RESULTS_TEXT()) == []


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
