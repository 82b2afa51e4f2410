"""``python -m smlib <command>``: prepare, train, sample, evaluate, ablate.

Each command lives in the module that owns the concept; that module provides
``add_cli_arguments(parser)`` and ``cli_main(args) -> int``. Modules load lazily so that
``python -m smlib --help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "prepare": ("smlib.data", "build the cached Xia dataset (.npz) from a BVH folder or zip"),
    "train": ("smlib.train", "train the multi-task denoiser (presets cpu and gpu)"),
    "sample": ("smlib.sampling", "generate styled clips or transfer a clip's style; export BVH/GIF"),
    "evaluate": ("smlib.evaluate", "FID, KID, accuracies, diversity, foot skating, jitter"),
    "ablate": ("smlib.ablation", "train and evaluate the paper's comparison and ablation"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m smlib", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, description=help_text)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in {"-h", "--help"} or argv[0] not in COMMANDS:
        if argv and argv[0] not in {"-h", "--help"}:
            parser.error(f"unknown command {argv[0]!r}; choose from {', '.join(COMMANDS)}")
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    module = importlib.import_module(COMMANDS[name][0])
    sub = argparse.ArgumentParser(prog=f"python -m smlib {name}", description=COMMANDS[name][1])
    module.add_cli_arguments(sub)
    args = sub.parse_args(argv[1:])
    return int(module.cli_main(args) or 0)
