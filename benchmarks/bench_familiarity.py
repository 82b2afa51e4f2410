"""How far clips lie from the training clips (``editing.Familiarity``), and which are warned about.

    python data_scripts/build_foreign_clips.py     # once: the foreign set, in $SMLIB_CACHE/foreign
    OMP_NUM_THREADS=1 python benchmarks/bench_familiarity.py [--checkpoint RUN_DIR]

Prints the threshold (the 99% quantile of the held-out real windows' distance), each clip's
median window distance as a maximum per set and how many clips are beyond it: the held-out Xia
clips (in-sample: the threshold comes from their windows), every variant of the foreign set, and
a held-out walk with the whole body tipped 80 degrees forward (no Xia clip moves so).
This is a measurement, not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout without installing
from smlib import config  # noqa: E402
from smlib.clips import read_clip  # noqa: E402
from smlib.data import load_dataset  # noqa: E402
from smlib.editing import Familiarity  # noqa: E402
from smlib.rotations import quat_mul  # noqa: E402
from smlib.runs import load_run  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=Path, default=None, help="the foreign set (default: $SMLIB_CACHE/foreign)")
    parser.add_argument("--checkpoint", help="RUN_DIR (default: the pretrained model)")
    args = parser.parse_args()
    run = load_run(args.checkpoint)
    data = load_dataset(None, validation="validation" in run.data_split, progress=False)
    familiarity = Familiarity.fit(run, data)
    print(f"threshold {familiarity.threshold:.3f} (held-out median window {familiarity.heldout_median:.3f})")
    heldout = [c for c, h in zip(data.clips, data.clip_heldout) if h]
    sets = {"xia held-out": heldout}
    folder = args.clips or config.DEFAULT_CACHE / "foreign"
    if (folder / "manifest.json").is_file():
        for item in json.loads((folder / "manifest.json").read_text())["clips"]:
            sets.setdefault(item["variant"], []).append(read_clip(folder / item["file"]).features)
    tilted = heldout[0].copy()
    tilt = np.broadcast_to(np.array([np.cos(0.7), np.sin(0.7), 0.0, 0.0]), tilted[:, :4].shape)
    tilted[:, :4] = quat_mul(tilt, tilted[:, :4])
    sets["tipped 80 degrees"] = [tilted]
    for name, clips in sets.items():
        distances = [float(np.median(familiarity.distances(run, c))) for c in clips]
        flagged = sum(d > familiarity.threshold for d in distances)
        print(f"{name:18s} {len(clips):3d} clips, largest median distance {max(distances):6.3f}, warned {flagged}")


if __name__ == "__main__":
    main()
