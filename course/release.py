"""The course as it is handed out: the student release and the nbgrader course folder.

``python -m course release OUT/`` writes what students get: a checkout they install and run
(``pip install -e "OUT[notebooks]"``) with the library, the committed results the notebooks read,
the documents they link to, the notebooks with every solution stubbed, every hidden test and
every teachers' answer removed and the outputs of solution and check cells cleared, and
``OUT/course/`` with the self-checks only. The teachers' files (``TEACHERS_ONLY``) never go there.

``python -m course nbgrader COURSE_DIR/`` writes an nbgrader course folder for the teacher:
``source/<notebook>/<notebook>.ipynb`` (the teachers' notebook with its nbgrader metadata and
hidden tests) beside ``source/<notebook>/course/`` and an ``nbgrader_config.py`` under which
``nbgrader generate_assignment`` releases the self-checks but not the hidden tests' module,
``nbgrader autograde`` has it, and ``nbgrader generate_feedback`` shows neither.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from smlib.errors import SmlibError
from smlib.files import atomic_write_text

from course.notebooks import _notebooks, _read, _write, nbgrader_metadata, student_notebook

#: The course files a student needs: the notebooks import ``course.checks``.
STUDENT_COURSE_FILES = ("__init__.py", "checks.py")
#: The course files that hold answers or the tools that make them: never in a student's hands.
TEACHERS_ONLY = ("hidden.py", "wrong_answers.py", "notebooks.py", "release.py", "__main__.py")
#: What the release copies from the repository as it is: the library (the notebooks import it; an
#: editable install makes its ``results/`` the committed ones) and what the notebooks read or link.
RELEASE_FOLDERS = ("smlib", "results", "docs", "data_scripts")
RELEASE_FILES = ("pyproject.toml", "environment.yml")
#: Never copied: caches and checkpoints of local runs.
SKIPPED = shutil.ignore_patterns("__pycache__", "*.pyc", ".ipynb_checkpoints", "*.egg-info")
#: nbgrader's default ``CourseDirectory.ignore``, and what the course adds to it outside autograde.
NBGRADER_IGNORE = [".ipynb_checkpoints", "*.pyc", "__pycache__", "feedback"]
HIDDEN_MODULE = "hidden.py"

RELEASE_README = """# smlib: the course notebooks (student release)

The ten notebooks in `notebooks/` teach the method of Chang et al., *Unifying Human Motion Synthesis and
Style Transfer with Denoising Diffusion Probabilistic Models* (GRAPP 2023), with graded exercises. Each
exercise's answer cell says `raise NotImplementedError(...)` until you write your answer; the cell after it
checks the answer (`course/checks.py`).

Set-up, running the notebooks and handing them in: [docs/student_guide.md](docs/student_guide.md).

```bash
pip install torch==2.13.0 && pip install -e ".[notebooks]" && jupyter lab notebooks/
```
"""

NBGRADER_CONFIG = '''"""nbgrader configuration of the smlib course (written by `python -m course nbgrader`)."""
import sys

c = get_config()  # noqa: F821 (nbgrader provides it)
c.CourseDirectory.root = "."
c.CourseDirectory.course_id = "smlib"
# The hidden tests' module stays out of every released and returned folder; only the folder that
# `nbgrader autograde` (the command line) builds and grades in gets it.
autograding = sys.argv[1:2] == ["autograde"]
c.CourseDirectory.ignore = {ignore_autograde!r} + ([] if autograding else ["{hidden}"])
# The feedback shows the visible checks, not the hidden tests.
c.GenerateFeedback.preprocessors = ["nbgrader.preprocessors.GetGrades", "nbgrader.preprocessors.ClearHiddenTests",
                                    "nbconvert.preprocessors.CSSHTMLHeaderPreprocessor"]
'''


def _copy_tree(src: Path, dest: Path) -> None:
    if not src.is_dir():
        raise SmlibError(f"{src}: folder not found; expected a checkout of the smlib repository")
    shutil.copytree(src, dest, ignore=SKIPPED, dirs_exist_ok=True)


def _copy_course(repo: Path, dest: Path, names: tuple[str, ...]) -> list[Path]:
    copied = []
    for name in names:
        src = repo / "course" / name
        if not src.is_file():
            raise SmlibError(f"{src}: not found; expected the course's {name}")
        dest.mkdir(parents=True, exist_ok=True)
        copied.append(Path(shutil.copy2(src, dest / name)))
    return copied


def _empty_folder(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        raise SmlibError(f"{out}: folder is not empty; give a new or empty folder")
    out.mkdir(parents=True, exist_ok=True)


def write_release(repo: Path, out: Path) -> list[Path]:
    """Write the student release of the checkout ``repo`` into the new or empty folder ``out``.

    Returns the student notebooks written. SmlibError names the notebook whose markers do not pair.
    """
    repo, out = Path(repo), Path(out)
    _empty_folder(out)
    for name in RELEASE_FOLDERS:
        _copy_tree(repo / name, out / name)
    for name in RELEASE_FILES:
        shutil.copy2(repo / name, out / name)
    _copy_course(repo, out / "course", STUDENT_COURSE_FILES)
    atomic_write_text(out / "README.md", RELEASE_README)
    written = []
    for path in _notebooks(repo / "notebooks"):
        try:
            student = student_notebook(_read(path))
        except SmlibError as error:
            raise SmlibError(f"{path}: {error}") from None
        written.append(_write(out / "notebooks" / path.name, student))
    return written


def nbgrader_config() -> str:
    """The ``nbgrader_config.py`` of the course folder."""
    return NBGRADER_CONFIG.format(ignore_autograde=NBGRADER_IGNORE, hidden=HIDDEN_MODULE)


def write_nbgrader_course(repo: Path, course_dir: Path, notebooks: Path | None = None) -> list[Path]:
    """Write an nbgrader course folder: one assignment per notebook of ``notebooks`` (default:
    ``repo/notebooks``), named by its stem, with the course's self-checks and hidden tests' module
    beside it, and ``nbgrader_config.py``. Returns the source notebooks written."""
    repo, course_dir = Path(repo), Path(course_dir)
    _empty_folder(course_dir)
    names = (*STUDENT_COURSE_FILES, HIDDEN_MODULE)
    written = []
    for path in _notebooks(Path(notebooks) if notebooks is not None else repo / "notebooks"):
        folder = course_dir / "source" / path.stem
        _copy_course(repo, folder / "course", names)
        written.append(_write(folder / path.name, nbgrader_metadata(_read(path), path.stem)))
    atomic_write_text(course_dir / "nbgrader_config.py", nbgrader_config())
    return written


def release_problems(out: Path, repo: Path) -> list[str]:
    """What in the release ``out`` comes from the teachers' side of ``repo`` (empty list = clean):
    a teachers-only course file, a solution or hidden-test marker line, a line of a solution block
    or of a hidden test that the library and documents do not publish anyway, or a teachers' answer. The library (``out/smlib``) is compared with the
    repository's own, file by file: its code is what the exercises re-implement."""
    from course.notebooks import secrets  # the teachers' lines, gathered from the notebooks

    published = [p for name in ("smlib", "docs", "data_scripts") for p in sorted((repo / name).rglob("*"))
                 if p.suffix in (".py", ".md")]
    lines, answers = secrets(repo / "notebooks", published)
    problems = [f"{out / 'course' / name}: teachers-only file" for name in TEACHERS_ONLY if (out / "course" / name).exists()]
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        relative = path.relative_to(out)
        if relative.parts[0] == "smlib":
            original = repo / relative
            if not original.is_file() or original.read_bytes() != path.read_bytes():
                problems.append(f"{path}: not the repository's library file")
            continue
        text = path.read_bytes().decode("utf-8", errors="replace")
        if path.suffix == ".ipynb":
            text = "\n".join("".join(c["source"]) if isinstance(c["source"], list) else c["source"]
                             for c in json.loads(text)["cells"]) + "\n" + text
        present = set(line.strip() for line in text.splitlines())
        for marker in ("### BEGIN SOLUTION", "### END SOLUTION", "### BEGIN HIDDEN TESTS", "### END HIDDEN TESTS"):
            if marker in present:
                problems.append(f"{path}: holds {marker!r}")
        problems += [f"{path}: holds the teachers' line {line!r}" for line in sorted(lines & present)]
        problems += [f"{path}: holds a teachers' answer ({answer[:60]!r})" for answer in answers if answer in text]
    return problems
