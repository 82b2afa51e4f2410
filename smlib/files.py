"""Writing files so that nothing is ever half-written: ``atomic_write``.

Every file smlib writes (prepared data, checkpoints, classifiers, metrics, histories, figures)
goes through one helper: the content is written to a temporary file in the same folder (named
with the process id, so two processes never share one), flushed to disk, then renamed over the
target with ``os.replace``. A crash at any moment leaves the old file or the new one, never a
partial one.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import IO, Any, Callable


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any], fsync: bool = True) -> Path:
    """Call ``write(handle)`` on a temporary binary file beside ``path``, then rename it to ``path``.

    The folder is created if needed. On any error the temporary file is removed and ``path`` is
    left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            write(handle)
            handle.flush()
            if fsync:
                os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write(path, lambda handle: handle.write(text.encode("utf-8")), fsync=False)


def atomic_write_json(path: str | os.PathLike, values: Any) -> Path:
    """Write ``values`` as indented strict JSON (no NaN) to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(values, indent=2, allow_nan=False) + "\n")
