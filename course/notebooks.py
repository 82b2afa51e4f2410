"""The notebooks as a graded course: the cell conventions, student copies, nbgrader metadata.

Teachers keep the full notebooks (they run end to end under nbval). Every notebook follows one
convention (docs/teaching.md):

- a markdown cell tagged ``exercise`` states a task; the code cell after it, tagged
  ``solution``, holds the answer between ``### BEGIN SOLUTION`` and ``### END SOLUTION``; the
  cell after that, tagged ``check``, calls a visible self-check from ``course.checks`` and,
  between ``### BEGIN HIDDEN TESTS`` and ``### END HIDDEN TESTS``, the hidden test of the same
  name from ``course.hidden`` (both switch the library's own version off while the answer runs). A tag ``points-N`` on the check cell
  gives its points (default 1). Later cells use the library's version, so a student who is
  stuck can still run the rest;
- a markdown cell tagged ``question`` asks an open question ("show that ...", "what happens
  if ..."); the markdown cell after it, tagged ``answer``, holds the teachers' answer
  (``points-N`` on it: graded by hand).

``python -m course student notebooks/ OUT/`` writes copies in which every solution block
is replaced by ``raise NotImplementedError(...)``, every answer by a placeholder and every hidden
test block removed.
``python -m course mark notebooks/`` writes the nbgrader metadata (solution / grade /
locked, grade ids, points) into the notebooks, so that nbgrader's ``generate_assignment`` and
``autograde`` work on them as they are. ``python -m course check notebooks/`` lists the
notebooks that break the convention; ``python -m course points notebooks/`` the points.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

from smlib.errors import SmlibError
from smlib.files import atomic_write_text

BEGIN, END = "### BEGIN SOLUTION", "### END SOLUTION"
BEGIN_HIDDEN, END_HIDDEN = "### BEGIN HIDDEN TESTS", "### END HIDDEN TESTS"
STUB = 'raise NotImplementedError("Exercise: replace this line with your answer")'
ANSWER_PLACEHOLDER = "*Write your answer here.*"
SUBSTANTIAL_LINES = 10  # an exercise whose answer has at least this many lines of code
NBGRADER_SCHEMA = 3
_POINTS = re.compile(r"^points-(\d+(?:\.\d+)?)$")


def _source(cell: dict) -> str:
    src = cell.get("source", "")
    return "".join(src) if isinstance(src, list) else src


def _tags(cell: dict) -> set[str]:
    return set(cell.get("metadata", {}).get("tags", []))


def points(cell: dict) -> float:
    """The points of a check or answer cell: its ``points-N`` tag, else 1."""
    for tag in _tags(cell):
        match = _POINTS.match(tag)
        if match:
            return float(match.group(1))
    return 1.0


def _strip_blocks(source: str, begin: str, end: str, replacement: str | None) -> str:
    """``source`` without its ``begin`` ... ``end`` blocks (markers included); with ``replacement``,
    each block becomes that line at the block's indentation. Nested or unbalanced markers raise."""
    out: list[str] = []
    inside = False
    for number, line in enumerate(source.splitlines(), 1):
        marker = line.strip()
        if marker == begin:
            if inside:
                raise SmlibError(f"line {number}: nested '{begin}'")
            inside = True
            if replacement is not None:
                out.append(line[: len(line) - len(line.lstrip())] + replacement)
        elif marker == end:
            if not inside:
                raise SmlibError(f"line {number}: '{end}' without '{begin}'")
            inside = False
        elif not inside:
            out.append(line)
    if inside:
        raise SmlibError(f"'{begin}' without '{end}'")
    return "\n".join(out)


def strip_solution(source: str) -> str:
    """Replace each BEGIN/END SOLUTION block by an indented ``raise NotImplementedError``.

    A solution cell without markers is replaced whole.
    """
    if not any(line.strip() in (BEGIN, END) for line in source.splitlines()):
        return "# YOUR ANSWER HERE\n" + STUB
    return _strip_blocks(source, BEGIN, END, STUB)


def strip_hidden_tests(source: str) -> str:
    """Remove each BEGIN/END HIDDEN TESTS block (markers included), as nbgrader's release does."""
    return _strip_blocks(source, BEGIN_HIDDEN, END_HIDDEN, None)


def solution_lines(source: str) -> int:
    """Lines of code (not blank, not comments) between the solution markers."""
    lines, inside, count = source.splitlines(), False, 0
    for line in lines:
        marker = line.strip()
        if marker == BEGIN:
            inside = True
        elif marker == END:
            inside = False
        elif inside and marker and not marker.startswith("#"):
            count += 1
    return count


def student_notebook(notebook: dict) -> dict:
    """A copy of a notebook (nbformat 4 JSON dict) with the solutions stubbed, the answers and the hidden
    tests removed."""
    copy = json.loads(json.dumps(notebook))
    for cell in copy["cells"]:
        tags = _tags(cell)
        if "answer" in tags and cell["cell_type"] == "markdown":
            cell["source"] = ANSWER_PLACEHOLDER
        if cell["cell_type"] != "code" or not tags & {"solution", "check"}:
            continue
        if "solution" in tags:
            cell["source"] = strip_solution(_source(cell))
        if "check" in tags:
            cell["source"] = strip_hidden_tests(_source(cell))
        cell["outputs"], cell["execution_count"] = [], None
    return copy


def nbgrader_metadata(notebook: dict, name: str) -> dict:
    """A copy of ``notebook`` with nbgrader's cell metadata on the tagged cells (``name``: the
    notebook's stem, for unique grade ids): solution cells are solutions, check cells are locked
    autograded tests with their points, answer cells are hand-graded solutions, exercise and
    question cells are locked; other cells get no nbgrader metadata."""
    copy = json.loads(json.dumps(notebook))
    counts: dict[str, int] = {}
    for cell in copy["cells"]:
        tags = _tags(cell)
        kind = next((k for k in ("solution", "check", "answer", "exercise", "question") if k in tags), None)
        cell.setdefault("metadata", {}).pop("nbgrader", None)
        if kind is None:
            continue
        counts[kind] = counts.get(kind, 0) + 1
        meta = {"grade_id": f"{name}-{kind}-{counts[kind]}", "schema_version": NBGRADER_SCHEMA, "task": False,
                "solution": kind in ("solution", "answer"), "grade": kind in ("check", "answer"),
                "locked": kind in ("check", "exercise", "question")}
        if meta["grade"]:
            meta["points"] = points(cell)
        cell["metadata"]["nbgrader"] = meta
    return copy


def _hidden_test_problems(source: str) -> list[str]:
    """A check cell runs, for each visible check it calls, the hidden test of that name (if there is
    one) inside a BEGIN/END HIDDEN TESTS block, so that the released copy keeps the visible one only."""
    from course import hidden

    try:
        shown = strip_hidden_tests(source)
    except SmlibError as error:
        return [f"check cell: {error}"]
    problems = []
    for name in re.findall(r"\bchecks\.(check_\w+)\(", shown):
        if hasattr(hidden, name) and f"hidden.{name}(" not in source:
            problems.append(f"check cell calls checks.{name} without hidden.{name} in a '{BEGIN_HIDDEN}' block")
    if "hidden." in shown:
        problems.append(f"check cell uses course.hidden outside a '{BEGIN_HIDDEN}' block")
    return problems


def convention_problems(notebook: dict) -> list[str]:
    """What a notebook lacks under the course convention (empty list = fine)."""
    cells = notebook.get("cells", [])
    problems = []
    first = _source(cells[0]) if cells else ""
    if not cells or cells[0]["cell_type"] != "markdown" or not re.search(r"learning goals", first, re.I):
        problems.append("first cell must be markdown with 'Learning goals'")
    if cells and "paper_map.md" not in first:
        problems.append("the header must link docs/paper_map.md (where the course departs from the paper)")
    kinds = [_tags(c) for c in cells]
    exercises = [i for i, t in enumerate(kinds) if "exercise" in t]
    if len(exercises) < 2:
        problems.append(f"{len(exercises)} cell(s) tagged 'exercise'; expected at least 2")
    solutions = [i for i, t in enumerate(kinds) if "solution" in t]
    if not solutions:
        problems.append("no cell tagged 'solution'")
    for i in solutions:
        if BEGIN not in _source(cells[i]):
            problems.append(f"solution cell without '{BEGIN}': {_source(cells[i])[:40]!r}")
        if not any("check" in kinds[j] for j in range(i + 1, min(i + 3, len(cells)))):
            problems.append(f"solution cell {i} is not followed by a cell tagged 'check'")
    if solutions and max(solution_lines(_source(cells[i])) for i in solutions) < SUBSTANTIAL_LINES:
        problems.append(f"no exercise asks for {SUBSTANTIAL_LINES} or more lines of code")
    if not any("check" in t and "checks.check_" in _source(c) for c, t in zip(cells, kinds)):
        problems.append("no cell tagged 'check' calling course.checks")
    for c, t in zip(cells, kinds):
        if "check" in t:
            problems += _hidden_test_problems(_source(c))
    questions = [i for i, t in enumerate(kinds) if "question" in t]
    if not questions:
        problems.append("no open question (a markdown cell tagged 'question')")
    for i in questions:
        if i + 1 >= len(cells) or "answer" not in kinds[i + 1]:
            problems.append(f"question cell {i} is not followed by a cell tagged 'answer'")
    return problems


# ----------------------------------------------------------------------------------------------
# Narration that cannot drift: every number in the text is backed by an output or a results file
# ----------------------------------------------------------------------------------------------

_NUMBER = re.compile(r"(?<![\w.])(\d+(?:\.\d+)?)(?![\w.]*\d)")
_STRIP = [re.compile(p, re.S) for p in (r"```.*?```", r"`[^`\n]*`", r"\]\([^)]*\)",
                                        r"<[^>]*>", r"\b\d{2}_[a-z_]+\b", r"https?://\S+")]
#: LaTeX math, display first: a span is replaced by its stated values (``_math_values``).
_MATH = re.compile(r"\$\$.*?\$\$|\$[^$\n]*\$", re.S)
#: A stated value in math: a number right after ``=`` or ``\approx`` that is not a power's base
#: or a term of a formula (``$t = 252$``, ``$\bar\alpha_{40} \approx 0.98$``; not ``$10^{-4}$``,
#: ``$= 2x$``, ``$= 1 - \beta$``).
_MATH_VALUE = re.compile(r"(?:=|\\approx)\s*(-?\d+(?:\.\d+)?)(?![\d.^{_]|\s*[\\a-zA-Z(^*/+-])")
#: Words that mark a sentence as quoting the paper (or another publication): its numbers are exempt.
#: "section N" alone is not one of them: this course's own sections are cited that way.
PAPER_WORDS = re.compile(r"\b(paper|Table \d|Tables \d|et al\.|Eq\.|Eqs\.|Sec\.)", re.I)


def _numbers(text: str) -> list[tuple[str, float]]:
    return [(m.group(1), float(m.group(1))) for m in _NUMBER.finditer(text)]


def _output_text(notebook: dict) -> str:
    parts = []
    for cell in notebook.get("cells", []):
        for output in cell.get("outputs", []):
            if "text" in output:
                parts.append("".join(output["text"]) if isinstance(output["text"], list) else output["text"])
            for key in ("text/plain", "text/markdown", "text/html"):
                value = output.get("data", {}).get(key)
                if value:
                    parts.append("".join(value) if isinstance(value, list) else value)
    return "\n".join(parts)


def _backed(token: str, value: float, known: list[float], percent: bool = True) -> bool:
    """Whether ``known`` holds ``value`` to the token's precision, or (``percent``: the token is a
    percentage) holds it as a fraction."""
    decimals = len(token.split(".")[1]) if "." in token else 0
    tolerance = 0.5 * 10 ** -decimals + 1e-9
    return any(abs(v - value) <= tolerance or (percent and abs(100 * v - value) <= tolerance) for v in known)


_PERCENT = re.compile(r"\s*(?:%|\\%|per ?cent\b)")


#: A sentence ends at . ! or ? before a space, but not after an abbreviation ("Eq. 12", "et al. 2022").
_SENTENCE_END = re.compile(r"(?<!\bEq\.)(?<!\bEqs\.)(?<!\bal\.)(?<!\bSec\.)(?<!\bFig\.)(?<!\be\.g\.)(?<!\bi\.e\.)"
                           r"(?<!\bvs\.)(?<!\bcf\.)(?<=[.!?])\s+")


def _sentences(text: str) -> list[str]:
    """Sentences of markdown whose lines are wrapped: a paragraph's lines are joined before it is
    split at sentence ends; a table row, a list item and a heading each start a new unit."""
    units: list[str] = []
    for line in text.splitlines():
        stripped = line.strip()
        starts_unit = not stripped or re.match(r"(\||[-*+] |\d+\. |#)", stripped)
        if starts_unit or not units or units[-1].startswith("#"):  # a heading is a unit of its own
            units.append(stripped)
        else:
            units[-1] += " " + stripped
    return [s for unit in units for s in _SENTENCE_END.split(unit) if s]


def unbacked_numbers(notebook: dict, results_text: str = "", notebooks: dict[str, str] | None = None) -> list[str]:
    """Measured-looking numbers in the notebook's markdown (answers included: they come back to the
    student as feedback) that neither its outputs nor ``results_text`` contain, to the number's own
    precision; a percentage ("45%") may come from a fraction (0.452), a plain number may not.

    Checked: decimals and integers of three or more digits, in prose and the values that LaTeX
    math states (``_math_values``: a number right after ``=`` or ``\\approx`` whose left side is a
    symbol, ``$t = 252$``; a formula's powers and terms, and arithmetic on numbers the reader can
    redo, ``$7500/7509 \\approx 0.9988$``, are not values). A sentence naming another notebook ("notebook 08 found ...")
    may be backed by that notebook's outputs, ``notebooks`` (two-digit number -> output text, from
    ``output_texts``); its numbers are checked against them. Exempt: the header's run time (checked
    against the cells' timestamps instead), numbers in code spans, in
    links, years, and any number in a sentence (or table row) that quotes the paper or another
    publication (``PAPER_WORDS``). Method constants belong in code spans, e.g. `0.02`.
    The check is loose for short numbers: with the results files' thousands of values, almost
    any one- or two-decimal number below 10 is found somewhere; it catches drifted numbers with
    more digits and integers of three or more digits.
    """
    known = [v for _, v in _numbers(_output_text(notebook) + "\n" + results_text)]
    notebooks = notebooks or {}
    problems = []
    for index, cell in enumerate(notebook.get("cells", [])):
        if cell["cell_type"] != "markdown":
            continue
        text = _RUN_TIME.sub(r"\1\3", _source(cell))  # the header's run time: checked by run_time_problems
        text = _MATH.sub(_math_values, text)
        for pattern in _STRIP:
            text = pattern.sub(" ", text)
        for sentence in _sentences(text):
            if PAPER_WORDS.search(sentence):
                continue
            backing = known + _cited_outputs(sentence, notebooks)
            for match in _NUMBER.finditer(sentence):
                token, value = match.group(1), float(match.group(1))
                if "." not in token and (value < 100 or 1900 <= value <= 2100):
                    continue
                if not _backed(token, value, backing, bool(_PERCENT.match(sentence, match.end()))):
                    problems.append(f"cell {index}: {token} in {sentence.strip()[:90]!r}")
    return problems


def _math_values(match: re.Match) -> str:
    """A math span reduced to the values it states of a symbol (``_MATH_VALUE``: ``$t = 252$``,
    ``$\\sqrt{1-\\bar\\alpha_{40}} \\approx 0.142$``), which are then checked like the prose's
    numbers. A value computed from numbers on its left (``$7500/7509 \\approx 0.9988$``, digits in
    subscripts not counted) is arithmetic the reader can redo, and drops out with the symbols."""
    span, kept, start = match.group(0), [], 0
    for value in _MATH_VALUE.finditer(span):
        left = _SUBSCRIPT.sub("", span[start:value.start()])
        left = re.split(r"=|\\approx|[,;:]|\\quad", left)[-1]
        if not re.search(r"\d", left):
            kept.append(value.group(1).lstrip("-"))
        start = value.start()
    return " " + " ".join(kept) + " "


_SUBSCRIPT = re.compile(r"_\{[^}]*\}|_\d+")


#: A sentence that reports another notebook's result: "notebook 08 found ...", "(notebook 07, section 7)".
_CITED = re.compile(r"\b[Nn]otebooks? (\d{2})\b")


def _cited_outputs(sentence: str, notebooks: dict[str, str]) -> list[float]:
    """The numbers of the outputs of the notebooks a sentence names (``notebooks``: two-digit
    number -> output text), which may back that sentence's numbers."""
    return [v for number in _CITED.findall(sentence) for _, v in _numbers(notebooks.get(number, ""))]


def _notebooks(src: Path) -> list[Path]:
    paths = [src] if src.is_file() else sorted(src.glob("*.ipynb"))
    if not paths:
        raise FileNotFoundError(f"{src}: no .ipynb notebooks found")
    return paths


def _read(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


def _write(path: Path, notebook: dict) -> Path:
    return atomic_write_text(path, json.dumps(notebook, indent=1, ensure_ascii=False) + "\n")


def results_text(repo: Path) -> str:
    """The committed ``results/`` files of a checkout (JSON and CSV), as one text."""
    folder = Path(repo) / "results"
    return "\n".join(p.read_text() for p in sorted(folder.glob("*")) if p.suffix in (".json", ".csv"))


def write_student_copies(src: Path, out: Path) -> list[Path]:
    """Write a student copy of every ``*.ipynb`` in ``src`` (or of the file ``src``) to ``out``."""
    written = []
    for path in _notebooks(src):
        try:
            student = student_notebook(_read(path))
        except SmlibError as error:
            raise SmlibError(f"{path}: {error}") from None
        written.append(_write(Path(out) / path.name, student))
    return written


def mark(src: Path) -> list[Path]:
    """Write the nbgrader metadata into every notebook of ``src`` in place (``nbgrader_metadata``)."""
    return [_write(path, nbgrader_metadata(_read(path), path.stem)) for path in _notebooks(src)]


def points_table(src: Path) -> dict[str, dict[str, float]]:
    """Per notebook: exercises, autograded points, hand-graded points."""
    table = {}
    for path in _notebooks(src):
        cells = _read(path)["cells"]
        table[path.stem] = {
            "exercises": sum("exercise" in _tags(c) for c in cells),
            "questions": sum("question" in _tags(c) for c in cells),
            "autograded": sum(points(c) for c in cells if "check" in _tags(c)),
            "by_hand": sum(points(c) for c in cells if "answer" in _tags(c)),
        }
    return table


def output_texts(src: Path) -> dict[str, str]:
    """Two-digit notebook number -> the text of that notebook's outputs, for every notebook of ``src``
    (what a sentence naming "notebook NN" is checked against)."""
    return {path.name[:2]: _output_text(_read(path)) for path in _notebooks(src)}


# ----------------------------------------------------------------------------------------------
# The header's run time is the committed run's: measured from the cells' execution timestamps
# ----------------------------------------------------------------------------------------------

#: The header's stated full-mode run time: the first "about N s" (or "N min") after "**Run time".
_RUN_TIME = re.compile(r"(\*\*Run time[^\n]*?(?:\n[^\n]*?)??about )(\d+(?:\.\d+)?)( s| min)\b")
RUN_TIME_TOLERANCE = 0.25  # the header may be this far (relative) from the measured time


def measured_run_time(notebook: dict) -> float | None:
    """Seconds the committed run spent in the notebook's code cells: the sum over cells of
    ``shell.execute_reply - iopub.execute_input``, from the timestamps nbclient records in each
    cell's ``metadata.execution`` (``record_timing``, on by default in ``nbconvert --execute``).
    None when no cell holds them. Kernel start-up is not included."""
    from datetime import datetime

    total, timed = 0.0, 0
    for cell in notebook.get("cells", []):
        stamps = cell.get("metadata", {}).get("execution", {})
        if cell["cell_type"] == "code" and "iopub.execute_input" in stamps and "shell.execute_reply" in stamps:
            start, end = (datetime.fromisoformat(stamps[key].replace("Z", "+00:00"))
                          for key in ("iopub.execute_input", "shell.execute_reply"))
            total, timed = total + (end - start).total_seconds(), timed + 1
    return total if timed else None


def stated_run_time(notebook: dict) -> float | None:
    """Seconds the header states for the full-mode run (``_RUN_TIME``), None without a statement."""
    cells = notebook.get("cells", [])
    match = _RUN_TIME.search(_source(cells[0])) if cells else None
    if match is None:
        return None
    return float(match.group(2)) * (60 if match.group(3) == " min" else 1)


def run_time_problems(notebook: dict) -> list[str]:
    """What is wrong with the header's run time against the committed run's (empty list = fine)."""
    stated, measured = stated_run_time(notebook), measured_run_time(notebook)
    if stated is None:
        return ["the header states no run time ('**Run time:** about N s ...')"]
    if measured is None:
        return ["no cell holds execution timestamps (run it with nbconvert --execute)"]
    if abs(stated - measured) > RUN_TIME_TOLERANCE * measured:
        return [f"the header says about {stated:g} s, the committed run took {measured:.1f} s "
                f"(more than {RUN_TIME_TOLERANCE:.0%} apart; python -m course runtimes --write)"]
    return []


def _rounded(seconds: float) -> str:
    return f"{max(1, round(seconds))}" if seconds < 100 else f"{5 * round(seconds / 5)}"


def with_measured_run_time(notebook: dict) -> dict:
    """A copy of ``notebook`` whose header states the committed run's measured time."""
    measured = measured_run_time(notebook)
    copy = json.loads(json.dumps(notebook))
    if measured is None or stated_run_time(copy) is None:
        return copy
    header = copy["cells"][0]
    text = _RUN_TIME.sub(lambda m: f"{m.group(1)}{_rounded(measured)} s", _source(header), count=1)
    header["source"] = text.splitlines(keepends=True)
    return copy


def write_run_times(src: Path) -> list[Path]:
    """Rewrite the header's run time of every notebook of ``src`` from its measured time, in place;
    the notebooks whose header changed."""
    written = []
    for path in _notebooks(src):
        notebook = _read(path)
        updated = with_measured_run_time(notebook)
        if updated != notebook:
            written.append(_write(path, updated))
    return written


#: Shorter lines of a solution (``else:``, ``return x``) are everyday code, not an answer.
SECRET_LINE_CHARS = 12


def _block_lines(source: str, begin: str, end: str) -> list[str]:
    inside, lines = False, []
    for line in source.splitlines():
        marker = line.strip()
        if marker in (begin, end):
            inside = marker == begin
        elif inside:
            lines.append(marker)
    return lines


def secrets(src: Path, published: list[Path] = ()) -> tuple[set[str], list[str]]:
    """The teachers' side of the notebooks in ``src``: the stripped lines of every solution block,
    hidden test and teachers' answer that no other cell of the notebooks and no file of
    ``published`` (the library's code, the documents) holds, comments and lines under
    ``SECRET_LINE_CHARS`` left out; and the answer cells' texts."""
    secret, answers = set(), []
    public = {line.strip() for path in published for line in path.read_text(encoding="utf-8").splitlines()}
    for path in _notebooks(src):
        for cell in _read(path)["cells"]:
            source, tags = _source(cell), _tags(cell)
            hidden = _block_lines(source, BEGIN, END) + _block_lines(source, BEGIN_HIDDEN, END_HIDDEN)
            if "answer" in tags:
                answers.append(source.strip())
                hidden = [line.strip() for line in source.splitlines()]
            secret.update(hidden)
            rest = "" if "answer" in tags else strip_hidden_tests(strip_solution(source) if "solution" in tags else source)
            public.update(line.strip() for line in rest.splitlines())
    secret = {line for line in secret - public if len(line) >= SECRET_LINE_CHARS and not line.startswith("#")}
    return secret, answers
