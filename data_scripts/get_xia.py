#!/usr/bin/env python
"""Fetch the Xia BVH files into a folder, each checked against its sha256.

    python data_scripts/get_xia.py --dest data/xia            # the 56-file public subset
    python data_scripts/get_xia.py --dest data/xia --zip mocap_xia.zip   # the full release
    python data_scripts/get_xia.py --dest data/xia --from-dir /some/copy
    python data_scripts/get_xia.py --dest data/xia --base-url https://mirror.example/xia/

Same as ``smlib download``; then ``export SMLIB_DATA=data/xia``.
"""

import sys
from pathlib import Path

# Runs from a source checkout without installing smlib.
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from smlib.cli import main  # noqa: E402

if __name__ == "__main__":
    raise SystemExit(main(["download", *sys.argv[1:]]))
