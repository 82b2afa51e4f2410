"""The syllabus's assessment table, computed from the notebooks so that docs/syllabus.md cannot drift.

``python -m course syllabus notebooks/`` prints it; a test checks that docs/syllabus.md holds it as printed.
"""

from __future__ import annotations

from pathlib import Path

from course.notebooks import _notebooks, _read, points_table, stated_run_time

#: The study-time estimate (not a measurement): minutes to step through a notebook, per exercise, per question.
MINUTES_PER_NOTEBOOK, MINUTES_PER_EXERCISE, MINUTES_PER_QUESTION = 30, 25, 10


def study_hours(exercises: int, questions: int) -> float:
    """The estimated hours a student spends on a notebook."""
    return (MINUTES_PER_NOTEBOOK + MINUTES_PER_EXERCISE * exercises + MINUTES_PER_QUESTION * questions) / 60


def _number(value: float) -> str:
    return f"{value:g}"


def syllabus_table(src: Path) -> str:
    """The markdown table: per notebook its exercises, questions, points, weight in the course grade,
    estimated study time and the run time its header states; a last row with the totals."""
    table = points_table(src)
    runs = {path.stem: stated_run_time(_read(path)) for path in _notebooks(src)}
    grand = sum(row["autograded"] + row["by_hand"] for row in table.values())
    lines = ["| notebook | exercises | open questions | autograded points | hand-graded points | total | weight | "
             "study time (h, estimate) | run time (full mode) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, row in table.items():
        total = row["autograded"] + row["by_hand"]
        run = f"about {runs[name]:g} s" if runs[name] is not None else "not stated"
        lines.append(f"| `{name}` | {row['exercises']} | {row['questions']} | {_number(row['autograded'])} | "
                     f"{_number(row['by_hand'])} | {_number(total)} | {100 * total / grand:.1f}% | "
                     f"{study_hours(row['exercises'], row['questions']):.1f} | {run} |")
    sums = {key: sum(row[key] for row in table.values()) for key in ("exercises", "questions", "autograded", "by_hand")}
    hours = sum(study_hours(row["exercises"], row["questions"]) for row in table.values())
    lines.append(f"| all | {sums['exercises']} | {sums['questions']} | {_number(sums['autograded'])} | "
                 f"{_number(sums['by_hand'])} | {_number(grand)} | 100% | {hours:.1f} | |")
    return "\n".join(lines)
