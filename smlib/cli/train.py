"""``smlib train``: a preset (or a config.json), the command line's overrides, then ``smlib.train.train``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
from pathlib import Path

from smlib.data import load_dataset
from smlib.errors import SmlibError
from smlib.recipe import BASELINES, PRESETS, TrainConfig, apply_fast_mode, apply_switches
from smlib.runs import export_for_sampling
from smlib.train import apply_overrides, train

__all__ = ["add_arguments", "config_from_args", "read_config", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``smlib train``."""
    parser.add_argument("--preset", choices=PRESETS, default="cpu", help="the recipe to start from")
    parser.add_argument("--config", type=Path, help="a config.json to use instead of the preset")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override any config field, e.g. --set model.width=48 --set losses.velocity=10 "
                             "(repeatable; see --print-config for the keys)")
    parser.add_argument("--print-config", action="store_true", help="print the resulting config as JSON and exit")
    parser.add_argument("--data", help="BVH folder, mocap_xia.zip or prepared .npz "
                                       "(default: $SMLIB_DATA or the downloaded 56-file subset)")
    parser.add_argument("--validation", action="store_true",
                        help="train without the validation clips (for recipe decisions; see smlib.xia)")
    parser.add_argument("--out", type=Path, help="run folder (required unless --print-config)")
    parser.add_argument("--max-steps", type=int, help="optimiser steps (default: the preset's)")
    parser.add_argument("--batch-size", type=int, help="global batch, split over DDP ranks (default: the preset's)")
    parser.add_argument("--seed", type=int, help="seed of the weights, the data order and every draw (default 0)")
    parser.add_argument("--device", help="auto (CUDA when present), cpu, cuda or cuda:N (default: auto)")
    parser.add_argument("--amp", action="store_true", help="bf16 autocast on CUDA")
    parser.add_argument("--compile", action="store_true", help="torch.compile the denoiser (faster steps; "
                                                               "resume is then not bit-exact)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--overwrite", action="store_true", help="replace the run in --out")
    parser.add_argument("--no-foot", action="store_true", help="drop the foot-contact loss (Table 3)")
    parser.add_argument("--no-root", action="store_true", help="drop the root loss (Table 3)")
    parser.add_argument("--no-physical", action="store_true", help="drop velocity/acceleration (Table 3)")
    parser.add_argument("--no-disc", action="store_true", help="drop the discriminator (Table 3)")
    parser.add_argument("--baseline", choices=BASELINES, help="train a Table 2 baseline instead")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--export", type=Path, metavar="PATH",
                        help="also write a slim checkpoint for sampling (EMA weights only) to PATH")


def read_config(path: Path) -> TrainConfig:
    """The ``TrainConfig`` saved in a ``config.json``; SmlibError naming the file if it cannot be read."""
    try:
        return TrainConfig.from_dict(json.loads(Path(path).read_text()))
    except (OSError, json.JSONDecodeError) as error:
        raise SmlibError(f"{path}: cannot read the config ({error})") from error


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    """The preset (shrunk in fast mode) or ``--config`` file, then the overrides and switches."""
    cfg = read_config(args.config) if args.config is not None else apply_fast_mode(TrainConfig.preset(args.preset))
    overrides = {"max_steps": args.max_steps, "batch_size": args.batch_size, "seed": args.seed,
                 "device": args.device, "amp": True if args.amp else None,
                 "compile": True if args.compile else None}
    cfg = dataclasses.replace(cfg, **{k: v for k, v in overrides.items() if v is not None})
    cfg = apply_overrides(cfg, args.set)
    cfg = apply_switches(cfg, no_foot=args.no_foot, no_root=args.no_root,
                         no_physical=args.no_physical, no_disc=args.no_disc, baseline=args.baseline)
    cfg.validate()
    return cfg


def run(args: argparse.Namespace) -> int:
    """Train (or with ``--print-config`` only print the config); print the last logged losses."""
    cfg = config_from_args(args)
    if args.print_config:
        print(json.dumps(cfg.to_dict(), indent=2))
        return 0
    if args.out is None:
        raise SmlibError("smlib train needs --out RUN_DIR (the run folder)")
    data = load_dataset(args.data, validation=args.validation, progress=not args.quiet)
    history = train(cfg, data, args.out, resume=args.resume, progress=not args.quiet, overwrite=args.overwrite)
    if args.export is not None and int(os.environ.get("RANK", "0")) == 0:
        print(f"slim checkpoint for sampling: {export_for_sampling(args.out, args.export)}")
    if history.get("step"):
        last = {k: v[-1] for k, v in history.items()}
        summary = ", ".join(f"{k} {v:.4g}" for k, v in last.items() if k not in ("step", "lr"))
        print(f"trained to step {last['step']}: {summary}; run folder {args.out}")
    return 0
