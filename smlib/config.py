"""Run-wide settings: fast mode, where the data and the cache live; reading config dataclasses.

Fast mode (``SMLIB_FAST=1``) shrinks every budget (training steps, sample counts, sampler steps)
so that notebooks and the CLI finish in seconds; it never skips a teaching step.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, TypeVar

__all__ = ["T", "DEFAULT_CACHE", "fast_mode", "budget", "data_dir", "repo_root", "package_dir", "dataclass_from_dict"]

T = TypeVar("T")

#: The public 56-file subset is downloaded here when ``SMLIB_DATA`` is not set.
DEFAULT_CACHE = Path(os.environ.get("SMLIB_CACHE", Path.home() / ".cache" / "smlib"))


def fast_mode() -> bool:
    """True when ``SMLIB_FAST`` is set to 1/true/yes (read each call, so tests can flip it)."""
    return os.environ.get("SMLIB_FAST", "").strip().lower() in {"1", "true", "yes", "on"}


def budget(full: T, fast: T) -> T:
    """Return ``fast`` in fast mode and ``full`` otherwise: ``steps = budget(2000, 20)``."""
    return fast if fast_mode() else full


def data_dir() -> Path | None:
    """The BVH folder (or prepared ``.npz``) named by ``SMLIB_DATA``, or None when unset."""
    value = os.environ.get("SMLIB_DATA")
    return Path(value).expanduser() if value else None


def repo_root() -> Path:
    """The source checkout holding this package (``results/`` lives there; a clone only)."""
    return Path(__file__).resolve().parent.parent


def package_dir() -> Path:
    """The folder of the installed ``smlib`` package (the pretrained model ships inside it)."""
    return Path(__file__).resolve().parent


def dataclass_from_dict(cls: type[T], values: dict[str, Any]) -> T:
    """``cls(**values)`` for a config dataclass, naming any unknown field instead of a TypeError."""
    import dataclasses

    from smlib.errors import SmlibError

    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise SmlibError(f"unknown {cls.__name__} keys {unknown}; valid keys: {sorted(names)}")
    return cls(**values)
