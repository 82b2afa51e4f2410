"""Shared fixtures: the Xia BVH files and the golden reference data.

- ``bvh_dir``: the folder of BVH files, found as the quick start finds it: ``SMLIB_DATA`` if
  set, else the 56-file subset in the cache (``smlib.data.ensure_xia()`` downloads it to
  ``~/.cache/smlib/xia/bvh``, or under ``SMLIB_CACHE``). Tests that need it skip only when
  there is neither data nor network, and fail instead under CI (``CI=true``), so a green CI run
  always means they ran.
- The golden reference (features, positions, phase of the reference code) is committed in
  ``tests/golden/`` for 8 clips and 2 punch-release entries, and always checked. When
  ``SMLIB_REFERENCE`` names the full reference folder (``reference_features_*.npz``,
  ``xia_full.info``, ``SHA256SUMS``), all 56 clips and 8 punch entries are checked as well.
- ``xia``: the prepared data (prepared once per session from the BVH files, in a fresh cache),
  ``classifiers``: the two evaluation classifiers trained briefly on it, ``clips``: three raw
  clips of different styles. Tests must not modify them.
"""

from __future__ import annotations

import os
import socket
import urllib.parse
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("SMLIB_FAST", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

GOLDEN = Path(__file__).resolve().parent / "golden"
PUNCH_STYLES = ("angry", "childlike", "depressed", "neutral", "old", "proud", "sexy", "strutting")


def pytest_addoption(parser, pluginmanager) -> None:
    """Without the notebooks extra (no nbval), accept pyproject's nbval options: no notebooks are run."""
    if not pluginmanager.has_plugin("nbval"):
        group = parser.getgroup("nbval", "nbval is not installed (pip install -e '.[notebooks]')")
        group.addoption("--nbval-lax", action="store_true", help="ignored: nbval is not installed")
        group.addoption("--nbval-current-env", action="store_true", help="ignored: nbval is not installed")


def _no_data(message: str) -> None:
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(message)
    pytest.skip(message)


def _reachable(url: str, timeout: float = 5.0) -> bool:
    """Whether a TCP connection to the URL's host opens (so a download can start)."""
    parts = urllib.parse.urlsplit(url)
    try:
        port = parts.port or (80 if parts.scheme == "http" else 443)
        socket.create_connection((parts.hostname, port), timeout=timeout).close()
        return True
    except OSError:
        return False


@pytest.fixture(scope="session")
def bvh_dir() -> Path:
    from smlib import config, download
    from smlib.xia import ensure_xia
    from smlib.errors import DataError

    if config.data_dir() is not None:
        try:
            return ensure_xia()
        except DataError as error:
            pytest.fail(f"SMLIB_DATA is set but unusable: {error}")
    cached = config.DEFAULT_CACHE / "xia" / "bvh"
    url = os.environ.get("SMLIB_XIA_URL") or download.XIA_URL
    if not all((cached / name).is_file() for name in download.checksums()) and not _reachable(url):
        _no_data(f"no Xia BVH data: SMLIB_DATA is not set, {cached} is incomplete and {url} cannot be "
                 "reached; see README 'Getting the data'")
    try:
        return ensure_xia()
    except DataError as error:
        _no_data(f"could not download the Xia BVH data: {error}")


@pytest.fixture(scope="session")
def xia(bvh_dir: Path, tmp_path_factory):
    from smlib.data import load_dataset

    return load_dataset(bvh_dir, progress=False, cache_dir=tmp_path_factory.mktemp("prepared"))


@pytest.fixture(scope="session")
def classifiers(xia, tmp_path_factory):
    from smlib.classifiers import train_classifiers

    return train_classifiers(xia, steps=40, seed=0, path=tmp_path_factory.mktemp("cls") / "classifiers.pt")


@pytest.fixture(scope="session")
def clips(bvh_dir: Path) -> dict[str, np.ndarray]:
    from smlib.bvh import read_bvh
    from smlib.features import motion_to_features

    return {n: motion_to_features(read_bvh(bvh_dir / f"{n}.bvh")) for n in ("neutral_01_000", "old_13_000", "angry_18_000")}


@pytest.fixture(scope="session")
def full_reference_dir() -> Path | None:
    """The full reference folder named by ``SMLIB_REFERENCE``, or None when it is not set."""
    value = os.environ.get("SMLIB_REFERENCE")
    if not value:
        return None
    path = Path(value).expanduser()
    if not (path / "reference_features_full.npz").is_file():
        pytest.fail(f"SMLIB_REFERENCE={value}: no reference_features_full.npz there")
    return path


@pytest.fixture(scope="session")
def reference_dir(full_reference_dir: Path | None) -> Path:
    """A folder with ``xia_full.info`` and ``SHA256SUMS``: ``SMLIB_REFERENCE``, else ``tests/golden``."""
    return full_reference_dir or GOLDEN


@pytest.fixture(scope="session")
def golden_subset() -> dict[str, np.ndarray]:
    """The committed golden file: ``stem``, ``stem__phase``, ``stem__positions``, ``punch_test__stem``."""
    with np.load(GOLDEN / "reference_subset.npz") as data:
        return {key: data[key] for key in data.files}


@pytest.fixture(scope="session")
def reference_features(golden_subset, full_reference_dir) -> dict[str, np.ndarray]:
    """stem -> reference features ``[T, 132]`` (and ``__phase [T]``, ``__positions [T, 31, 3]``).

    The committed clips, plus all 56 when ``SMLIB_REFERENCE`` is set.
    """
    features = {key: value for key, value in golden_subset.items() if not key.startswith("punch_test__")}
    if full_reference_dir is not None:
        with np.load(full_reference_dir / "reference_features_full.npz") as data:
            features.update({key: data[key] for key in data.files})
    return features


@pytest.fixture(scope="session")
def punch_reference(golden_subset, full_reference_dir) -> dict[str, np.ndarray]:
    """style -> the older release's padded punch clip ``[T, 127]``: 2 committed, all 8 with SMLIB_REFERENCE."""
    clips = {key.split("__")[1].split("_")[0]: value for key, value in golden_subset.items()
             if key.startswith("punch_test__")}
    if full_reference_dir is not None:
        test = np.load(full_reference_dir / "reference_features_punch.npz", allow_pickle=True)["test"].item()
        assert len(test["motion"]) == len(PUNCH_STYLES)
        clips.update(zip(PUNCH_STYLES, test["motion"]))
    return clips
