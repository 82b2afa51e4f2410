"""Whether the joins of a windowed transfer show, and whether t0 = 0 still keeps the clip.

    python data_scripts/build_foreign_clips.py     # once: the foreign set, in $SMLIB_CACHE/foreign
    OMP_NUM_THREADS=1 python benchmarks/bench_transfer_joins.py [--checkpoint RUN_DIR]

Two of the set's 20-s takes go into three styles (SDEdit, t0 = 0.5, the network's heights). At
the joins of the 64-frame windows (``editing.transfer_windows``) ``metrics.seam_peaks`` gives the
largest per-frame jitter within 2 frames of a join over that of spans elsewhere (1: no seam), next
to the same ratio of the source at the same frames. Then a held-out walk of 82 frames (two windows)
is transferred into its own style at t0 = 0, where nothing should change: the largest
``1 - |q . q_source|`` over joints and frames. This is a measurement, not a test.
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
from smlib.editing import LONG_OVERLAP, LONG_WINDOW, transfer, transfer_windows  # noqa: E402
from smlib.features import joint_positions  # noqa: E402
from smlib.metrics import seam_peaks  # noqa: E402
from smlib.runs import load_run  # noqa: E402
from smlib.xia import ensure_xia  # noqa: E402
from smlib.xia import read_labels  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=Path, default=None, help="the foreign set (default: $SMLIB_CACHE/foreign)")
    parser.add_argument("--checkpoint", help="RUN_DIR (default: the pretrained model)")
    args = parser.parse_args()
    run = load_run(args.checkpoint)
    folder = args.clips or config.DEFAULT_CACHE / "foreign"
    labels = read_labels(folder)
    takes = [m["file"] for m in json.loads((folder / "manifest.json").read_text())["clips"] if m["variant"] == "long"]
    ratios = []
    for file in takes[:2]:
        source = read_clip(folder / file).features
        style, content = labels[file]
        out = transfer(run, source, ["old", "proud", "sexy"], 0.5, content=content, source_style=style, floor=False)
        spans = transfer_windows(len(source), LONG_WINDOW, LONG_OVERLAP, 2 * run.config.model.time_multiple)
        joins = [stop for _, stop in spans[:-1]]
        near, away = seam_peaks(joint_positions(out), joins)
        own_near, own_away = seam_peaks(joint_positions(source[None]), joins)
        ratios.append((near / away, own_near / own_away))
    result, source = np.mean(ratios, axis=0)
    print(f"joins: {result:.3f}x the jitter peaks elsewhere (the sources at the same frames: {source:.3f}x)")
    walk = read_clip(ensure_xia() / "neutral_01_000.bvh").features
    kept = transfer(run, walk, "neutral", 0.0, content="walk", sampling_steps=10, floor=False)[0]
    q, q_source = kept[:, :124].reshape(-1, 31, 4), walk[:, :124].reshape(-1, 31, 4)
    print(f"t0 = 0 over {len(walk)} frames: largest 1 - |q . q_source| = {(1 - np.abs((q * q_source).sum(-1))).max():.5f}")


if __name__ == "__main__":
    main()
