"""pyproject.toml and environment.yml must describe the same dependencies."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NAME = re.compile(r"^([A-Za-z0-9_.\-]+)\s*(.*)$")


def _split(requirement: str) -> tuple[str, str]:
    name, spec = NAME.match(requirement.strip()).groups()
    return name.lower().replace("_", "-"), spec.replace(" ", "")


def _pyproject() -> dict[str, str]:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = project["dependencies"] + project["optional-dependencies"]["dev"]
    return dict(_split(r) for r in requirements)


def _environment() -> dict[str, str]:
    entries = re.findall(r"^\s*-\s+([^\s#][^#\n]*)$", (ROOT / "environment.yml").read_text(), re.M)
    skip = {"python", "pip", "conda-forge", "-e"}
    pairs = [_split(e) for e in entries if not e.startswith(("-e", "pip:")) and e.strip() != "pip:"]
    return {name: spec for name, spec in pairs if name not in skip and not name.startswith("python")}


def test_same_dependencies_in_pyproject_and_environment():
    assert _pyproject() == _environment()


def test_torch_range_admits_the_pinned_cpu_wheel():
    spec = _pyproject()["torch"]
    lower = re.search(r">=([\d.]+)", spec).group(1)
    upper = re.search(r"<([\d.]+)", spec).group(1)
    as_tuple = lambda v: tuple(int(p) for p in v.split("."))
    assert as_tuple(lower) <= (2, 13, 0) < as_tuple(upper)


def test_ci_installs_pinned_torch_first_and_runs_the_readme_command():
    ci = (ROOT / ".ci" / "run").read_text()
    readme = (ROOT / "README.md").read_text()
    assert ci.index("torch==2.13.0") < ci.index('-e ".[dev]"')
    assert "python -m pytest" in readme and "python -m pytest" in ci
