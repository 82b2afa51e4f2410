"""Time BVH parsing and feature extraction over a folder of Xia files.

    python benchmarks/bench_data.py --data PATH/TO/bvh [--repeats 5]

PATH defaults to ``SMLIB_DATA``. Prints the best of ``--repeats`` runs (the machine may be
shared; the best run is the least disturbed one), and its CPU time. The reference code needs 0.39 s for the
56-file test split on the 2-core development machine.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

try:
    import smlib  # noqa: F401
except ImportError:  # run from a source checkout without installing
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from smlib.bvh import read_bvh  # noqa: E402
from smlib.features import motion_to_features  # noqa: E402


def run_once(paths: list[Path]) -> tuple[float, float, int, float]:
    """Wall seconds parsing, wall seconds computing features, frames read (120 fps), CPU seconds."""
    parse = features = 0.0
    frames = 0
    cpu = time.process_time()
    for path in paths:
        start = time.perf_counter()
        motion = read_bvh(path)
        middle = time.perf_counter()
        motion_to_features(motion, downsample=4)
        parse += middle - start
        features += time.perf_counter() - middle
        frames += motion.n_frames
    return parse, features, frames, time.process_time() - cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=os.environ.get("SMLIB_DATA"), help="folder of .bvh files (default: $SMLIB_DATA)")
    parser.add_argument("--repeats", type=int, default=5, help="runs to take the best of (default 5)")
    args = parser.parse_args(argv)
    if args.data is None:
        parser.error("give --data or set SMLIB_DATA")
    paths = sorted(Path(args.data).glob("*.bvh"))
    if not paths:
        parser.error(f"no .bvh files in {args.data}")
    run_once(paths[:2])  # warm up: imports, caches
    runs = [run_once(paths) for _ in range(args.repeats)]
    parse, features, frames, cpu = min(runs, key=lambda r: r[0] + r[1])
    total = parse + features
    print(f"{'files':>6} {'frames':>7} {'parse s':>8} {'features s':>11} {'total s':>8} {'ms/file':>8} {'cpu s':>6}")
    print(f"{len(paths):>6} {frames:>7} {parse:>8.3f} {features:>11.3f} {total:>8.3f} {1000 * total / len(paths):>8.2f} {cpu:>6.3f}")
    print(f"best of {args.repeats} (wall clock); all totals: {', '.join(f'{r[0] + r[1]:.3f}' for r in runs)} s")
    print("cpu s = process time of the best run (less sensitive to other jobs on a shared machine)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
