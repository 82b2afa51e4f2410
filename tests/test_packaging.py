"""pyproject.toml and environment.yml describe the same dependencies; the wheel installs, samples and
holds the library only (no course code, no check, no answer)."""

import re
import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # Python 3.10: the same parser, from the test extra
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent
NAME = re.compile(r"^([A-Za-z0-9_.\-]+)(\[[^\]]*\])?\s*([^;]*)(;.*)?$")
#: conda-forge names of packages that pip knows by another name.
CONDA_TO_PIP = {"pytorch-cpu": "torch"}


def _split(requirement: str) -> tuple[str, str]:
    """``name>=1.0; marker`` -> ``("name", ">=1.0")`` (extras and environment markers dropped)."""
    name, _, spec, _ = NAME.match(requirement.strip()).groups()
    return name.lower().replace("_", "-"), spec.replace(" ", "")


def _project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _extra(name: str) -> list[str]:
    """The requirements of an extra, with ``smlib[a,b]`` expanded to the extras it names."""
    requirements = []
    for requirement in _project()["optional-dependencies"][name]:
        own = re.match(r"^smlib\[([^\]]+)\]$", requirement.strip())
        requirements += [r for part in own.group(1).split(",") for r in _extra(part.strip())] if own else [requirement]
    return requirements


def _pyproject() -> dict[str, str]:
    return dict(_split(r) for r in _project()["dependencies"] + _extra("dev"))


def _environment() -> dict[str, str]:
    entries = re.findall(r"^\s*-\s+([^\s#][^#\n]*?)\s*(?:#.*)?$", (ROOT / "environment.yml").read_text(), re.M)
    skip = {"python", "pip", "conda-forge", "-e"}
    pairs = [_split(e) for e in entries if not e.startswith(("-e", "pip:")) and e.strip() != "pip:"]
    return {CONDA_TO_PIP.get(name, name): spec for name, spec in pairs if name not in skip and not name.startswith("python")}


def test_same_dependencies_in_pyproject_and_environment():
    assert _pyproject() == _environment()


def test_dev_is_test_plus_notebooks_and_each_stands_alone():
    test, notebooks = _extra("test"), _extra("notebooks")
    assert sorted(_extra("dev")) == sorted(test + notebooks)
    assert {"pytest", "hypothesis", "bvhio", "setuptools", "tomli"} <= {_split(r)[0] for r in test}
    assert {_split(r)[0] for r in notebooks} == {"jupyterlab", "nbval", "ipykernel", "ipywidgets", "nbformat", "nbconvert", "nbgrader"}
    tomli = next(r for r in test if r.startswith("tomli"))
    assert tomli.replace(" ", "").endswith(";python_version<'3.11'")  # only where tomllib is missing


def test_python_floor_matches_the_tomllib_fallback():
    assert _project()["requires-python"] == ">=3.10"
    assert re.search(r"^\s*-\s+python>=3\.10\s*$", (ROOT / "environment.yml").read_text(), re.M)


def test_torch_range_admits_the_pinned_cpu_wheel():
    for spec in (_pyproject()["torch"], _environment()["torch"]):
        lower = re.search(r">=([\d.]+)", spec).group(1)
        upper = re.search(r"<([\d.]+)", spec).group(1)
        as_tuple = lambda v: tuple(int(p) for p in v.split("."))
        assert as_tuple(lower) <= (2, 13, 0) < as_tuple(upper)


def test_conda_environment_asks_for_the_cpu_build_of_pytorch():
    text = (ROOT / "environment.yml").read_text()
    conda_part = text.split("- pip:")[0]
    assert re.search(r"^\s*-\s+pytorch-cpu[<>=]", conda_part, re.M)  # conda-forge's CPU-only metapackage
    assert not re.search(r"^\s*-\s+(torch|pytorch|pytorch-gpu|pytorch-cuda|cudatoolkit)\b(?!-cpu)", text, re.M)


def test_ci_installs_pinned_torch_first_and_runs_the_readme_command_in_a_fresh_venv():
    ci = (ROOT / ".ci" / "run").read_text()
    readme = (ROOT / "README.md").read_text()
    assert ci.index("-m venv") < ci.index("/bin/activate") < ci.index("torch==2.13.0") < ci.index('-e ".[dev]"')
    assert "python -m pytest" in readme and ci.index('-e ".[dev]"') < ci.index("python -m pytest")


def _paths_it_lacks(python: Path) -> list[str]:
    """The running interpreter's import folders (its site-packages, whatever the environment: a
    venv, conda, the system Python, the user site) that ``python`` does not have, the checkout left out."""
    import subprocess

    theirs = subprocess.run([str(python), "-c", "import sys; print('\\n'.join(sys.path))"], capture_output=True,
                            text=True, timeout=60, check=True).stdout.splitlines()
    return [p for p in sys.path if p and p not in theirs and Path(p).is_dir()
            and Path(p).resolve() not in (ROOT, ROOT / "tests")]


def _course_in_wheel(wheel: Path) -> list[str]:
    """What of the course a wheel holds (empty list = none): a ``course`` package or any of its
    files by name, a solution or hidden-test marker, a teachers' answer, or a library file that is
    not the checkout's own."""
    import zipfile

    sys.path.insert(0, str(ROOT))
    from course.notebooks import secrets

    _, answers = secrets(ROOT / "notebooks")
    problems = []
    with zipfile.ZipFile(wheel) as archive:
        for name in archive.namelist():
            if name.endswith("/") or ".dist-info/" in name:
                continue
            data = archive.read(name)
            if name.split("/")[0] != "smlib" or Path(name).name in ("checks.py", "hidden.py", "wrong_answers.py"):
                problems.append(f"{name}: not a file of the library")
            elif not (ROOT / name).is_file() or (ROOT / name).read_bytes() != data:
                problems.append(f"{name}: not the checkout's {name}")
            text = data.decode("utf-8", errors="replace")
            problems += [f"{name}: holds {marker!r}" for marker in ("### BEGIN SOLUTION", "### BEGIN HIDDEN TESTS")
                         if marker in {line.strip() for line in text.splitlines()}]
            problems += [f"{name}: holds a teachers' answer" for answer in answers if answer in text]
    return problems


def test_a_built_wheel_installs_and_samples_from_an_empty_folder(tmp_path):
    """The wheel carries the pretrained model: `smlib sample` works with no checkout and no network.

    The fresh virtual environment sees the packages of the environment that runs the tests
    (torch, numpy, ...) through a .pth file listing its import folders; only the wheel itself is
    installed into it, from the file, by the running pip. (``--system-site-packages`` would show
    it the base interpreter's packages only, not those of a venv that runs the tests.)
    """
    import os
    import subprocess
    import venv

    wheels = tmp_path / "wheels"
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "--no-build-isolation",
                            "--no-index", "-w", str(wheels), "-q"], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr[-2000:]
    (wheel,) = wheels.glob("smlib-*.whl")
    assert _course_in_wheel(wheel) == []  # no course code, no check, no answer
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(system_site_packages=False, with_pip=False).create(env_dir)
    python = env_dir / "bin" / "python"
    site_packages = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                                   capture_output=True, text=True, timeout=60, check=True).stdout.strip()
    (Path(site_packages) / "running_environment.pth").write_text("\n".join(_paths_it_lacks(python)) + "\n")
    install = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
                              "--no-index", str(wheel), "-q"], capture_output=True, text=True, timeout=300)
    assert install.returncode == 0, install.stderr[-2000:]
    empty = tmp_path / "empty"
    empty.mkdir()
    clean = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "SMLIB_DATA", "SMLIB_FAST")}
    env = {**clean, "PATH": f"{env_dir / 'bin'}{os.pathsep}{clean.get('PATH', '')}"}
    where = subprocess.run([str(python), "-c", "import smlib, smlib.runs; print(smlib.__file__); "
                            "print(smlib.runs.pretrained_checkpoint())"], cwd=empty, env=env, capture_output=True,
                           text=True, timeout=120)
    assert where.returncode == 0, where.stderr[-2000:]
    module, checkpoint = where.stdout.split()
    assert str(env_dir) in module and str(ROOT) not in module and Path(checkpoint).is_file()
    version = subprocess.run([str(env_dir / "bin" / "smlib"), "--version"], cwd=empty, env=env, capture_output=True,
                             text=True, timeout=120)
    assert version.returncode == 0 and version.stdout.startswith("smlib "), version.stderr
    sample = subprocess.run([str(env_dir / "bin" / "smlib"), "sample", "--style", "proud", "--content", "walk",
                             "--n", "2", "--bvh", "--out", "out", "--quiet"], cwd=empty, env=env, capture_output=True,
                            text=True, timeout=300)
    assert sample.returncode == 0, sample.stderr[-2000:]
    assert sorted(p.name for p in (empty / "out").glob("*.bvh")) == ["proud_walk_00.bvh", "proud_walk_01.bvh"]


def test_course_in_wheel_finds_a_course_file_and_a_changed_library_file(tmp_path):
    import zipfile

    wheel = tmp_path / "smlib-0-py3-none-any.whl"
    with zipfile.ZipFile(wheel, "w") as archive:
        archive.writestr("smlib/errors.py", (ROOT / "smlib" / "errors.py").read_text())
        archive.writestr("course/checks.py", (ROOT / "course" / "checks.py").read_text())
        archive.writestr("smlib/config.py", "x = 1\n    ### BEGIN SOLUTION\n")
    assert [p.split(":")[0] for p in _course_in_wheel(wheel)] == ["course/checks.py", "smlib/config.py", "smlib/config.py"]
