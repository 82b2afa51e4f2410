"""The notebooks' student-facing text teaches; it never reads like the project's log.

Decision and bug ids ("decision D7", "bug B3") belong to docs/decisions.md and docs/reference.md,
which a notebook may link; the lesson itself names the design and gives its reason and its
measurement. Student-facing text is everything a student reads in a notebook: markdown cells
(answers included: they come back as feedback), the string literals and comments of code cells
(titles, legends, labels, printed text) and the committed outputs.
"""

from __future__ import annotations

import ast
import io
import json
import re
import tokenize
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))

#: A decision id (D1-D99) or a bug id of the reference (B1-B99) standing as a word of its own:
#: "decision D7", "(D13)", "B3's fix". "2D", "3-D", "D(fake)" and "B, C, T" do not match.
#: Embedded images (base64 data URIs in an HTML output) are not text and are skipped.
ID = re.compile(r"(?<!\w)[DB][1-9]\d?(?![\w(])")

DATA_URI = re.compile(r"data:[\w/+.-]+;base64,[A-Za-z0-9+/=\s\\]+")

#: Notebooks whose text still carries ids; each entry is removed when its notebook is clean (the
#: marks are strict, so a clean notebook left on this list fails until its entry goes).
STILL_CARRYING_IDS: set[str] = set()


def _source(cell: dict) -> str:
    source = cell.get("source", "")
    return "".join(source) if isinstance(source, list) else source


def _code_text(source: str) -> list[str]:
    """The string literals and comments of a code cell: what a student reads as titles, legends,
    labels and printed text, and as explanations beside the code."""
    python = "\n".join("" if line.lstrip().startswith(("%", "!")) else line for line in source.splitlines())
    pieces = [node.value for node in ast.walk(ast.parse(python))
              if isinstance(node, ast.Constant) and isinstance(node.value, str)]
    pieces += [token.string for token in tokenize.generate_tokens(io.StringIO(python).readline)
               if token.type == tokenize.COMMENT]
    return pieces


def _output_text(cell: dict) -> list[str]:
    pieces = []
    for output in cell.get("outputs", []):
        texts = [output.get("text", "")] + [output.get("data", {}).get(key, "")
                                           for key in ("text/plain", "text/markdown", "text/html")]
        pieces += [DATA_URI.sub(" ", "".join(text) if isinstance(text, list) else text) for text in texts if text]
    return pieces


def student_text(notebook: dict) -> list[tuple[str, str]]:
    """``(where, text)`` for every piece of student-facing text of a notebook."""
    pieces = []
    for index, cell in enumerate(notebook.get("cells", [])):
        if cell["cell_type"] == "markdown":
            pieces.append((f"cell {index} (markdown)", _source(cell)))
        elif cell["cell_type"] == "code":
            pieces += [(f"cell {index} (code text)", text) for text in _code_text(_source(cell))]
            pieces += [(f"cell {index} (output)", text) for text in _output_text(cell)]
    return pieces


def ids_in(notebook: dict) -> list[str]:
    """Every decision or bug id in a notebook's student-facing text, with where it stands."""
    found = []
    for where, text in student_text(notebook):
        for match in ID.finditer(text):
            context = text[max(0, match.start() - 50):match.end() + 30].replace("\n", " ")
            found.append(f"{where}: {match.group(0)} in ...{context}...")
    return found


def test_the_id_pattern_finds_ids_and_nothing_else():
    text = "decision D7 (D13), bug B3's fix, B19. and D1-D17"
    assert [m.group(0) for m in ID.finditer(text)] == ["D7", "D13", "B3", "B19", "D1", "D17"]
    for clean in ("a 2D image", "3-D player", "D(fake) - 1", "[B, C, T]", "B = len(x)", "0xD7", "D_real", "DDIM-50",
                  "B07"):
        assert not ID.search(clean), clean


def test_student_text_reads_markdown_code_strings_comments_and_outputs():
    notebook = {"cells": [
        {"cell_type": "markdown", "source": ["see decision D4"]},
        {"cell_type": "code", "source": "%matplotlib inline\nplt.title('as in B2')  # D9\nx = 1\n",
         "outputs": [{"output_type": "stream", "text": ["printed D15\n"]},
                     {"output_type": "display_data", "data": {"text/html": '<img src="data:image/png;base64,aB7/+D3=">'}}]},
        {"cell_type": "code", "source": "y = D1", "outputs": []},  # a name in code is not text
    ]}
    assert [hit.split(": ")[1].split()[0] for hit in ids_in(notebook)] == ["D4", "B2", "D9", "D15"]


@pytest.mark.parametrize("path", [
    pytest.param(path, marks=pytest.mark.xfail(strict=True, reason="its lesson text is being rewritten"))
    if path.name in STILL_CARRYING_IDS else path
    for path in NOTEBOOKS], ids=lambda p: p.name)
def test_no_decision_or_bug_ids_in_student_facing_text(path):
    """A lesson names the design and gives its reason and measurement; the ids stay in docs/."""
    notebook = json.loads(path.read_text(encoding="utf-8"))
    assert ids_in(notebook) == []


def test_the_list_of_notebooks_still_carrying_ids_names_real_notebooks():
    assert STILL_CARRYING_IDS <= {path.name for path in NOTEBOOKS}
