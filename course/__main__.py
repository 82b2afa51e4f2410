"""`python -m course`: the student release, the nbgrader course folder, student copies, nbgrader metadata,
the points and the convention checks of the notebooks."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from smlib.errors import SmlibError

from course.notebooks import (_notebooks, _read, convention_problems, mark, output_texts, points_table, results_text,
                              run_time_problems, unbacked_numbers, write_run_times, write_student_copies)
from course.release import write_nbgrader_course, write_release
from course.syllabus import syllabus_table


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m course", description="The notebooks as a graded course")
    sub = parser.add_subparsers(dest="command", required=True)
    student = sub.add_parser("student", help="write student copies with solutions and answers removed")
    student.add_argument("src", type=Path, help="a notebook or a folder of notebooks")
    student.add_argument("out", type=Path, help="folder for the student copies")
    release = sub.add_parser("release", help="write the student release (a checkout without answers) into a new folder")
    release.add_argument("out", type=Path, help="new or empty folder")
    nbgrader = sub.add_parser("nbgrader", help="write an nbgrader course folder (source/, nbgrader_config.py)")
    nbgrader.add_argument("course_dir", type=Path, help="new or empty folder")
    for name, text in (("syllabus", "print the syllabus's points table (docs/syllabus.md holds it)"),
                       ("check", "list notebooks that break the course convention"),
                       ("numbers", "list numbers in the text that no output or results file backs"),
                       ("mark", "write nbgrader metadata into the notebooks"),
                       ("points", "print the exercises and points of each notebook")):
        sub.add_parser(name, help=text).add_argument("src", type=Path)
    runtimes = sub.add_parser("runtimes", help="compare each header's run time with the committed run's measured time")
    runtimes.add_argument("src", type=Path)
    runtimes.add_argument("--write", action="store_true", help="rewrite the headers from the measured times")
    args = parser.parse_args(argv)
    if args.command == "runtimes":
        return _runtimes(args.src, args.write)
    repo = Path(__file__).resolve().parent.parent
    if args.command == "release":
        written = write_release(repo, args.out)
        print(f"{args.out}: {len(written)} student notebooks, the library and course/checks.py")
        return 0
    if args.command == "nbgrader":
        written = write_nbgrader_course(repo, args.course_dir)
        print(f"{args.course_dir}: {len(written)} assignments in source/, nbgrader_config.py")
        return 0
    if args.command == "syllabus":
        print(syllabus_table(args.src))
        return 0
    if args.command == "student":
        for path in write_student_copies(args.src, args.out):
            print(path)
        return 0
    if args.command == "mark":
        for path in mark(args.src):
            print(path)
        return 0
    if args.command == "points":
        for name, row in points_table(args.src).items():
            print(f"{name:40} {row['exercises']:3d} exercises {row['questions']:3d} questions "
                  f"{row['autograded']:5.1f} autograded + {row['by_hand']:4.1f} by hand")
        return 0
    if args.command == "numbers":
        results = results_text(Path(args.src).resolve().parent if Path(args.src).is_dir() else Path(args.src).resolve().parents[1])
        bad = 0
        for path in _notebooks(args.src):
            for problem in unbacked_numbers(_read(path), results, output_texts(path.parent)):
                print(f"{path}: {problem}")
                bad += 1
        return 1 if bad else 0
    bad = 0
    for path in _notebooks(args.src):
        for problem in convention_problems(_read(path)):
            print(f"{path}: {problem}")
            bad += 1
    return 1 if bad else 0


def _runtimes(src: Path, write: bool) -> int:
    """List the notebooks whose header's run time is off the measured one; with ``write``, fix them."""
    if write:
        for path in write_run_times(src):
            print(f"{path}: run time rewritten")
    bad = 0
    for path in _notebooks(src):
        for problem in run_time_problems(_read(path)):
            print(f"{path}: {problem}")
            bad += 1
    return 1 if bad else 0


if __name__ == "__main__":
    try:
        raise SystemExit(main())
    except SmlibError as error:  # one line naming the notebook and the line, as the smlib CLI does
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(1) from None
