"""``smlib evaluate``: ``evaluate.evaluate_model`` (or, with ``--transfer``, ``evaluate.evaluate_transfer``;
with ``--transfer --clips DIR``, ``evaluate.evaluate_clips``) on a run, the metrics written as JSON and
printed as a table."""

from __future__ import annotations

import argparse

from smlib.classifiers import resolve_classifiers
from smlib.config import budget
from smlib.data import load_dataset
from smlib.diffusion import SAMPLERS
from smlib.errors import EvaluationError
from smlib.editing import Familiarity
from smlib.evaluate import (
    REFERENCE_SPLITS, WINDOW_CHOICES, evaluate_clips, evaluate_model, evaluate_transfer, format_clips, format_metrics,
    format_transfer,
)
from smlib.files import atomic_write_json
from smlib.recipe import FINAL_TIMESTEP
from smlib.runs import load_run

__all__ = ["add_arguments", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``smlib evaluate``."""
    parser.add_argument("--checkpoint", help="RUN_DIR or RUN_DIR/checkpoint.pt (default: the pretrained model)")
    parser.add_argument("--data", help="BVH folder, zip or prepared .npz the run was trained on "
                                       "(default: $SMLIB_DATA, else the downloaded 56-file subset)")
    parser.add_argument("--out", default="metrics.json", help="where to write the metrics (JSON)")
    parser.add_argument("--split", choices=REFERENCE_SPLITS, default="heldout",
                        help="the real windows to compare with: held-out (results) or validation (decisions)")
    parser.add_argument("--windows", choices=WINDOW_CHOICES, default="unpadded",
                        help="which real windows: the unpadded ones (fair) or all, mirror-padded included")
    parser.add_argument("--n-samples", type=int, help="generated windows (default: as many as real ones)")
    parser.add_argument("--sampler", choices=SAMPLERS, default="ddim", help="DDIM (--sampling-steps calls) or "
                                                                         "full-chain DDPM")
    parser.add_argument("--sampling-steps", type=int, help="DDIM steps (default 50; fast mode 10)")
    parser.add_argument("--final-timestep", type=int, help="where DDIM's chain ends (default: recipe.FINAL_TIMESTEP, "
                        f"{FINAL_TIMESTEP}; 0 walks it to the end)")
    parser.add_argument("--classifiers", help="classifiers.pt to use, or to train and write if absent "
                                              "(default: RUN_DIR/classifiers.pt, else a per-data cache file)")
    parser.add_argument("--dump-features", help="write the real and generated content features to this .npz")
    parser.add_argument("--seed", type=int, default=0, help="seed of the generated windows' noise")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, ...")
    parser.add_argument("--transfer", action="store_true",
                        help="measure style transfer instead: every clip of --split into all 8 styles, at each "
                             "--t0 and method (target style, content, contact F1, root path error, pose distance)")
    parser.add_argument("--clips", help="transfer: score the clips of this folder instead (listed in its labels.csv: "
                                        "file,style,content), each into all 8 styles at the first --t0")
    parser.add_argument("--t0", type=float, nargs="+", default=[0.1, 0.25, 0.5, 0.75], help="transfer noise levels")
    parser.add_argument("--root-guidance", type=float, default=0.0, help="transfer: RootGuidance scale (0: off)")
    parser.add_argument("--guidance", type=float, default=0.0, help="transfer: classifier-free style guidance scale")
    parser.add_argument("--keep-contacts", action="store_true", help="transfer: give results the source's contacts")
    parser.add_argument("--cleanup", action="store_true",
                        help="transfer: measure contacts and skating after the foot clean-up")


def run(args: argparse.Namespace) -> int:
    """Evaluate the run, write ``--out`` (JSON) and print the table."""
    if args.sampler == "ddpm" and (args.sampling_steps is not None or args.final_timestep is not None):
        raise EvaluationError("--sampling-steps and --final-timestep apply to DDIM; DDPM walks every timestep "
                              "of the chain")
    run_ = load_run(args.checkpoint, device=args.device)
    last = run_.diffusion.num_timesteps - 1
    if args.final_timestep is not None and not 0 <= args.final_timestep < last:
        raise EvaluationError(f"--final-timestep {args.final_timestep}: expected 0 to {last - 1}")
    data = load_dataset(args.data, validation="validation" in run_.data_split, progress=False)
    steps = budget(50, 10) if args.sampling_steps is None else args.sampling_steps
    if args.clips and not args.transfer:
        raise EvaluationError("--clips scores style transfer: add --transfer")
    if args.clips:
        classifiers = resolve_classifiers(data, args.classifiers, run_.path.parent, say=print)
        result = evaluate_clips(run_, args.clips, classifiers, t0=args.t0[0], sampling_steps=steps, seed=args.seed,
                                familiarity=Familiarity.fit(run_, data))
        atomic_write_json(args.out, result)
        print(format_clips(result))
        print(f"wrote {args.out}")
        return 0
    if args.transfer:
        result = evaluate_transfer(run_, data, args.classifiers, t0s=tuple(args.t0), split=args.split,
                                   sampling_steps=steps, root_guidance=args.root_guidance, guidance=args.guidance,
                                   keep_contacts=args.keep_contacts, cleanup=args.cleanup, seed=args.seed)
        atomic_write_json(args.out, result)
        print(format_transfer(result))
        print(f"wrote {args.out}")
        return 0
    metrics = evaluate_model(run_, data, args.classifiers, n_samples=args.n_samples, sampler=args.sampler,
                             sampling_steps=steps, seed=args.seed, features_path=args.dump_features,
                             split=args.split, windows=args.windows, final_timestep=args.final_timestep)
    atomic_write_json(args.out, metrics)
    print(format_metrics(metrics))
    print(f"wrote {args.out}" + (f" and {args.dump_features}" if args.dump_features else ""))
    return 0
