"""Student copies of the notebooks, for course use.

Teachers keep the full notebooks (they run end to end under nbval). Exercises follow one
convention (see docs/design.md):

- a markdown cell tagged ``exercise`` states the task;
- a code cell tagged ``solution`` holds the answer between ``### BEGIN SOLUTION`` and
  ``### END SOLUTION`` lines;
- a code cell tagged ``check`` holds plain ``assert`` self-checks.

``python -m smlib.course student notebooks/ OUT/`` writes copies in which every solution block
is replaced by ``raise NotImplementedError(...)`` (indentation kept), so the self-checks fail
clearly until the student's answer is right. ``python -m smlib.course check notebooks/`` lists
notebooks that break the convention.
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

BEGIN, END = "### BEGIN SOLUTION", "### END SOLUTION"
STUB = 'raise NotImplementedError("Exercise: replace this line with your answer")'


def _source(cell: dict) -> str:
    src = cell.get("source", "")
    return "".join(src) if isinstance(src, list) else src


def _tags(cell: dict) -> set[str]:
    return set(cell.get("metadata", {}).get("tags", []))


def strip_solution(source: str) -> str:
    """Replace each BEGIN/END SOLUTION block by an indented ``raise NotImplementedError``.

    A solution cell without markers is replaced whole.
    """
    lines = source.splitlines()
    if not any(line.strip() in (BEGIN, END) for line in lines):
        return "# YOUR ANSWER HERE\n" + STUB
    out: list[str] = []
    inside = False
    for number, line in enumerate(lines, 1):
        marker = line.strip()
        if marker == BEGIN:
            if inside:
                raise ValueError(f"line {number}: nested '{BEGIN}'")
            inside = True
            out.append(line[: len(line) - len(line.lstrip())] + STUB)
        elif marker == END:
            if not inside:
                raise ValueError(f"line {number}: '{END}' without '{BEGIN}'")
            inside = False
        elif not inside:
            out.append(line)
    if inside:
        raise ValueError(f"'{BEGIN}' without '{END}'")
    return "\n".join(out)


def student_notebook(notebook: dict) -> dict:
    """Return a copy of a notebook (nbformat 4 JSON dict) with the solutions stubbed out."""
    copy = json.loads(json.dumps(notebook))
    for cell in copy["cells"]:
        tags = _tags(cell)
        if cell["cell_type"] != "code" or not tags & {"solution", "check"}:
            continue
        if "solution" in tags:
            cell["source"] = strip_solution(_source(cell))
        cell["outputs"], cell["execution_count"] = [], None
    return copy


def convention_problems(notebook: dict) -> list[str]:
    """What a notebook lacks under the course convention (empty list = fine)."""
    cells = notebook.get("cells", [])
    problems = []
    first = _source(cells[0]) if cells else ""
    if not cells or cells[0]["cell_type"] != "markdown" or not re.search(r"learning goals", first, re.I):
        problems.append("first cell must be markdown with 'Learning goals'")
    kinds = [_tags(c) for c in cells]
    if not any("exercise" in t for t in kinds):
        problems.append("no cell tagged 'exercise'")
    solutions = [c for c, t in zip(cells, kinds) if "solution" in t]
    if not solutions:
        problems.append("no cell tagged 'solution'")
    for cell in solutions:
        if BEGIN not in _source(cell):
            problems.append(f"solution cell without '{BEGIN}': {_source(cell)[:40]!r}")
    if not any("check" in t and "assert" in _source(c) for c, t in zip(cells, kinds)):
        problems.append("no cell tagged 'check' with an assert")
    return problems


def write_student_copies(src: Path, out: Path) -> list[Path]:
    """Write a student copy of every ``*.ipynb`` in ``src`` (or of the file ``src``) to ``out``."""
    paths = [src] if src.is_file() else sorted(src.glob("*.ipynb"))
    if not paths:
        raise FileNotFoundError(f"{src}: no .ipynb notebooks found")
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for path in paths:
        notebook = json.loads(path.read_text(encoding="utf-8"))
        try:
            student = student_notebook(notebook)
        except ValueError as error:
            raise ValueError(f"{path}: {error}") from None
        target = out / path.name
        target.write_text(json.dumps(student, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
        written.append(target)
    return written


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m smlib.course", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    student = sub.add_parser("student", help="write student copies with solutions stubbed out")
    student.add_argument("src", type=Path, help="a notebook or a folder of notebooks")
    student.add_argument("out", type=Path, help="folder for the student copies")
    check = sub.add_parser("check", help="list notebooks that break the exercise convention")
    check.add_argument("src", type=Path)
    args = parser.parse_args(argv)
    if args.command == "student":
        for path in write_student_copies(args.src, args.out):
            print(path)
        return 0
    bad = 0
    for path in [args.src] if args.src.is_file() else sorted(args.src.glob("*.ipynb")):
        for problem in convention_problems(json.loads(path.read_text(encoding="utf-8"))):
            print(f"{path}: {problem}")
            bad += 1
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
