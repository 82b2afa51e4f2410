"""``smlib prepare``: build the prepared Xia dataset (``smlib.data.prepare``) and print its summary."""

from __future__ import annotations

import argparse

from smlib.data import load_dataset, prepare
from smlib.normalize import DEFAULT_STD_FLOOR, REFERENCE_STD_FLOOR
from smlib.xia import SPLIT_RULES, ensure_xia

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``smlib prepare``."""
    parser.add_argument("--data", help="BVH folder, mocap_xia.zip or prepared .npz "
                                       "(default: $SMLIB_DATA, else the downloaded 56-file subset)")
    parser.add_argument("--out", help="the .npz to write (default: the cache, ~/.cache/smlib/prepared/)")
    parser.add_argument("--split", choices=SPLIT_RULES, default="auto", help="held-out rule (see smlib.xia)")
    parser.add_argument("--validation", action="store_true",
                        help="also carve validation clips out of the training clips (for recipe decisions)")
    parser.add_argument("--std-floor", type=float, default=DEFAULT_STD_FLOOR,
                        help=f"floor on the per-channel stds (reference: {REFERENCE_STD_FLOOR:g})")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Prepare the data into ``--out`` (or the cache) and print the per-split counts."""
    src = args.data if args.data is not None else ensure_xia(progress=not args.quiet)
    settings = {"split": args.split, "validation": args.validation, "std_floor": args.std_floor}
    if args.out is None:
        data = load_dataset(src, progress=not args.quiet, **settings)
    else:
        data = prepare(src, args.out, progress=not args.quiet, **settings)
    print(data.summary())
    if args.out is not None:
        print(f"wrote {args.out}")
    return 0
