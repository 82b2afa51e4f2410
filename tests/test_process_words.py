"""The product speaks of what it is (versions, designs by name), never of how it was made.

Scanned: README.md, docs/, notebooks/ (every cell's source and its text outputs), smlib/,
course/, data_scripts/, results/ and benchmarks/. CHANGELOG.md is the one place for history
and is not scanned.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCANNED = ("README.md", "docs", "notebooks", "smlib", "course", "data_scripts", "results", "benchmarks")
TEXT_SUFFIXES = {".md", ".py", ".json", ".csv", ".txt", ".toml", ".yml", ".yaml", ".cfg", ".ipynb"}
#: What a notebook output shows as text (images and HTML widgets are left out).
TEXT_OUTPUTS = ("text/plain", "text/markdown")

#: Words about the making of the project: its steps, sessions, machines lent, drafts, reviews,
#: issues, and code that moved. Case-insensitive; at least as strict as the before-stop hook's
#: ``(first|second|this|previous) landing|was lent|this stop``.
PROCESS_WORDS = re.compile(
    r"\b(?:first|second|third|this|that|previous|last|next|earlier|later)[- ]landings?\b"
    r"|\blandings? (?:of|before|after)\b"
    r"|\b(?:this|previous|next|earlier|later) stops?\b|\bstop \d+\b"
    r"|\b(?:was|were|is|are|not|been) lent\b"
    r"|\b(?:this|that|previous|last|next|earlier|later|one) sessions?\b"
    r"|\b(?:before|after|since) the split\b|\blived here\b"
    r"|\bfirst draft\b|\b(?:first|previous) version\b"
    r"|\bprevious (?:pretrained )?model\b"
    r"|\bthe issue\b|\bissues? #?\d+\b"
    r"|\b(?:a|the|same) review (?:then )?(?:showed|found)\b"
    r"|\bno (?:gpu|device) was\b",
    re.IGNORECASE)


def _notebook_text(path: Path) -> str:
    notebook = json.loads(path.read_text(encoding="utf-8"))
    parts = []
    for cell in notebook.get("cells", []):
        parts.append("".join(cell.get("source", [])))
        for output in cell.get("outputs", []):
            parts.append("".join(output.get("text", [])))
            parts += ["".join(output.get("data", {}).get(kind, [])) for kind in TEXT_OUTPUTS]
            parts += output.get("traceback", [])
    return "\n".join(parts)


def product_files() -> list[Path]:
    files = []
    for name in SCANNED:
        path = ROOT / name
        if path.is_file():
            files.append(path)
        elif path.is_dir():
            files += [p for p in sorted(path.rglob("*")) if p.is_file() and p.suffix in TEXT_SUFFIXES
                      and not {"__pycache__", ".ipynb_checkpoints"} & set(p.parts)]
    return files


def process_words(text: str) -> list[str]:
    """The lines of ``text`` that speak of how the project was made, each with its line number."""
    return [f"{number}: {line.strip()[:160]}" for number, line in enumerate(text.splitlines(), 1)
            if PROCESS_WORDS.search(line)]


@pytest.mark.parametrize("example", [
    "0.94x the first landing's", "the first-landing entry", "every decision of this landing", "as in this stop",
    "No GPU was lent to this course", "an earlier session measured", "names that lived here before the split",
    "(transfer lived here)", "the previous pretrained model", "the issue asked for 1.5x", "stop 16",
    "A review then showed that", "The first draft of this"])
def test_the_pattern_finds_the_words_of_the_making(example):
    assert process_words(example), example


@pytest.mark.parametrize("example", [
    "0.1.0's model (x0 + filter skip)", "EDM + filter skip (0.2.0)", "feet landing on the same frame",
    "the real frames in each window (start, stop)", "all ranks stop together on a NaN", "the split into windows",
    "a JupyterLab session", "training stopped", "issued once"])
def test_the_pattern_leaves_ordinary_words_alone(example):
    assert not process_words(example), example


def test_the_product_speaks_of_versions_and_designs_not_of_how_it_was_made():
    files = product_files()
    assert ROOT / "README.md" in files and any(p.suffix == ".ipynb" for p in files)
    assert not any(p.name == "CHANGELOG.md" for p in files)
    found = {}
    for path in files:
        text = _notebook_text(path) if path.suffix == ".ipynb" else path.read_text(encoding="utf-8", errors="replace")
        lines = process_words(text)
        if lines:
            found[str(path.relative_to(ROOT))] = lines
    assert not found, "process words (name the version or the design instead):\n" + "\n".join(
        f"{name}:\n  " + "\n  ".join(lines) for name, lines in found.items())
