"""Cut the committed golden subset out of the full reference folder (see README.md here).

    python tests/golden/cut_reference.py /path/to/xia tests/golden

``/path/to/xia`` holds ``reference_features_full.npz``, ``reference_features_punch.npz``,
``xia_full.info`` and ``SHA256SUMS`` as described in the data README. Writes
``reference_subset.npz`` and copies the two text files next to it.
"""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path

import numpy as np

#: One clip per style, covering every content class of the test split (walk takes 000 and 002).
CLIPS = ("neutral_01_000", "proud_01_002", "angry_13_000", "strutting_13_000", "old_16_000",
         "depressed_18_000", "sexy_22_000", "childlike_22_000")  # fmt: skip
#: Styles whose whole punch clip is kept from the older release's ``test`` entries.
PUNCH_STYLES = ("angry", "old")
#: Order of the 8 ``test`` entries of ``reference_features_punch.npz``.
PUNCH_ORDER = ("angry", "childlike", "depressed", "neutral", "old", "proud", "sexy", "strutting")


def cut(source: Path, dest: Path) -> Path:
    arrays = {}
    with np.load(source / "reference_features_full.npz") as full:
        for stem in CLIPS:
            for key in (stem, f"{stem}__phase", f"{stem}__positions"):
                arrays[key] = full[key]
    punch = np.load(source / "reference_features_punch.npz", allow_pickle=True)["test"].item()
    assert list(punch["meta"]["style"]) == list(PUNCH_ORDER), punch["meta"]["style"]
    for style in PUNCH_STYLES:
        arrays[f"punch_test__{style}_18_000"] = punch["motion"][PUNCH_ORDER.index(style)]
    dest.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(dest / "reference_subset.npz", **arrays)
    for name in ("xia_full.info", "SHA256SUMS"):
        shutil.copyfile(source / name, dest / name)
    return dest / "reference_subset.npz"


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path, help="the full reference folder")
    parser.add_argument("dest", type=Path, nargs="?", default=Path(__file__).resolve().parent)
    args = parser.parse_args()
    print(cut(args.source, args.dest))
