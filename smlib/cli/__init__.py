"""``smlib <command>`` (also ``python -m smlib <command>``): prepare, train, sample, evaluate, ablate, download.

The command line lives in this package, one module per command (``smlib.cli.train`` is
``smlib train``); each provides ``add_arguments(parser)`` and ``run(args) -> int`` and turns the
parsed options into plain arguments of library functions, so no library module knows argparse.
Command modules load lazily so that ``smlib --help`` is instant.

One way to fail: a command raises ``SmlibError`` (bad input: a missing file, an unknown style, a
truncated BVH, ...); ``main`` catches it once, prints one line ``error: ...`` on stderr and
returns 1. A missing file or folder the library did not catch itself (``OSError``) is reported
the same way. Wrong command-line syntax is argparse's: usage and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from smlib import __version__
from smlib.errors import SmlibError

__all__ = ["COMMANDS", "PROG", "build_parser", "command_parser", "main"]

PROG = "smlib"
#: Each command: the module of this package that holds it, and its one-line help.
COMMANDS = {
    "prepare": ("smlib.cli.prepare", "build the cached Xia dataset (.npz) from a BVH folder or zip"),
    "train": ("smlib.cli.train", "train the multi-task denoiser (presets cpu and gpu)"),
    "sample": ("smlib.cli.sample", "generate styled clips, transfer or edit a clip; export BVH/GIF/MP4"),
    "evaluate": ("smlib.cli.evaluate", "FID, KID, accuracies, diversity, foot skating, jitter"),
    "ablate": ("smlib.cli.ablate", "train and evaluate the paper's comparison and ablation"),
    "download": ("smlib.cli.download", "fetch the Xia BVH files into a folder, each checked against its sha256"),
}


class _Formatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """Shows every option's default in ``--help`` and keeps the description's line breaks; an
    option whose help already says its default (``default: the pretrained model``) keeps its words,
    and a required option or one without a default shows none."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        if action.help and ("default" in action.help.lower() or action.required or action.default is None):
            return action.help
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=PROG, description=__doc__.splitlines()[0], formatter_class=_Formatter)
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, description=help_text)
    return parser


def command_parser(name: str) -> argparse.ArgumentParser:
    """The parser of ``smlib <name>``, with its command module's options."""
    module = importlib.import_module(COMMANDS[name][0])
    parser = argparse.ArgumentParser(prog=f"{PROG} {name}", description=COMMANDS[name][1], formatter_class=_Formatter)
    module.add_arguments(parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if argv and argv[0] == "--version":
        parser.parse_args(argv)  # prints the version and exits
    if not argv or argv[0] in {"-h", "--help"} or argv[0] not in COMMANDS:
        if argv and argv[0] not in {"-h", "--help"}:
            parser.error(f"unknown command {argv[0]!r}; choose from {', '.join(COMMANDS)}")
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    args = command_parser(name).parse_args(argv[1:])
    module = importlib.import_module(COMMANDS[name][0])
    try:
        return int(module.run(args) or 0)
    except SmlibError as error:
        print(f"error: {error}", file=sys.stderr)
        return 1
    except OSError as error:  # a file the library did not check for itself
        where = f"{error.filename}: " if getattr(error, "filename", None) else ""
        print(f"error: {where}{error.strerror or error}", file=sys.stderr)
        return 1
