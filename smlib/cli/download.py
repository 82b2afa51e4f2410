"""``smlib download``: fetch the Xia BVH files into a folder (``download.get_xia``), each checked
against its sha256; ``data_scripts/get_xia.py`` runs it too."""

from __future__ import annotations

import argparse

from smlib.download import XIA_URL, get_xia

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``smlib download``."""
    parser.add_argument("--dest", required=True, help="folder to fill with .bvh files")
    source = parser.add_mutually_exclusive_group()
    source.add_argument("--zip", help="the full release mocap_xia.zip (572 clips)")
    source.add_argument("--from-dir", help="a local folder of .bvh files")
    source.add_argument("--base-url", help=f"mirror of the subset (default: $SMLIB_XIA_URL, else {XIA_URL})")
    parser.add_argument("--no-verify", action="store_true", help="accept files whose sha256 differs")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Fill ``--dest`` and say how to point smlib at it."""
    folder = get_xia(args.dest, args.zip, args.from_dir, args.base_url, verify=not args.no_verify,
                     progress=not args.quiet)
    count = sum(1 for _ in folder.glob("*.bvh"))
    print(f"{count} BVH files in {folder}; use them with SMLIB_DATA={folder}")
    return 0
