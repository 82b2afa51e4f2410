"""Shared fixtures. The Xia data comes from paths given by environment variables:

- ``SMLIB_DATA``: the folder of BVH files (CI points it at the 56-file test split);
- ``SMLIB_REFERENCE``: the folder with ``reference_features_*.npz``, ``xia_full.info`` and
  ``SHA256SUMS`` (defaults to the parent of ``SMLIB_DATA``).

Tests that need the data skip when it is absent, except under CI (``CI=true``), where missing
data is an error so a green run always means the golden tests ran.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("SMLIB_FAST", "1")
os.environ.setdefault("MPLBACKEND", "Agg")


def pytest_addoption(parser, pluginmanager) -> None:
    """Without the notebooks extra (no nbval), accept pyproject's nbval options: no notebooks are run."""
    if not pluginmanager.has_plugin("nbval"):
        group = parser.getgroup("nbval", "nbval is not installed (pip install -e '.[notebooks]')")
        group.addoption("--nbval-lax", action="store_true", help="ignored: nbval is not installed")
        group.addoption("--nbval-current-env", action="store_true", help="ignored: nbval is not installed")


def _need(path: Path | None, what: str) -> Path:
    if path is not None and path.exists():
        return path
    message = f"{what} not found (set SMLIB_DATA / SMLIB_REFERENCE); see README 'Getting the data'"
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message)
    pytest.skip(message)


@pytest.fixture(scope="session")
def bvh_dir() -> Path:
    value = os.environ.get("SMLIB_DATA")
    return _need(Path(value) if value else None, "Xia BVH folder")


@pytest.fixture(scope="session")
def reference_dir(bvh_dir: Path) -> Path:
    value = os.environ.get("SMLIB_REFERENCE")
    return _need(Path(value) if value else bvh_dir.parent, "Xia reference folder")
