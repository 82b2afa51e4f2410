"""``smlib sample``: generate styled clips, re-style or in-between a clip, or walk a path; write them out.

Which library call makes the clips follows from the options: ``--transfer-from`` with
``--keep-start``/``--keep-end`` is ``editing.inbetween``, without them ``editing.transfer``;
``--trajectory`` is ``editing.follow_path``; ``--chain`` is ``editing.generate_long``; otherwise
``sampling.generate``. The clips go to ``samples.npz`` (``sampling.save_samples``) and, as asked,
BVH, GIF and MP4 files (``sampling.write_outputs``).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from smlib import editing
from smlib.config import budget
from smlib.diffusion import SAMPLERS
from smlib.errors import DataError, SmlibError
from smlib.runs import Run, load_run
from smlib.sampling import generate, save_samples, write_outputs
from smlib.xia import CONTENTS, STYLES, grid_labels, parse_labels

__all__ = ["add_arguments", "run", "Clips"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``smlib sample``."""
    what = parser.add_argument_group("what to make (default: generate --n clips per style and content)")
    what.add_argument("--style", default="all", help=f"style name(s), comma-separated, or 'all' ({', '.join(STYLES)})")
    what.add_argument("--content", default=None,
                      help=f"content name(s), comma-separated, or 'all' (the trained ones of {', '.join(CONTENTS)}); "
                           "default walk, or an edited clip's own")
    what.add_argument("--n", type=int, default=1, help="clips per (style, content) pair")
    what.add_argument("--length", type=int, default=None, help="frames per generated clip (default: the training "
                                                               "window, 32 frames = 1.07 s)")
    what.add_argument("--chain", action="store_true", help="make --length frames by chaining 64-frame windows "
                                                           "(outpainting), for clips of 10 s and more")
    what.add_argument("--transfer-from", "--clip", dest="clip", metavar="CLIP.bvh",
                      help="the clip to edit: re-style it (default) or, with --keep-start/--keep-end, fill between")
    what.add_argument("--t0", type=float, default=0.5, help="transfer: noise level in [0, 1] (0 keeps the pose)")
    what.add_argument("--method", choices=editing.METHODS, default="sdedit", help="transfer: SDEdit or DDIM inversion")
    what.add_argument("--free-root", action="store_true", help="transfer: let the model re-time and re-path the "
                                                               "clip instead of keeping the source's path and facing")
    what.add_argument("--keep-contacts", action="store_true", help="transfer: give the result the source's foot "
                                                                   "contacts (--cleanup then pins them)")
    what.add_argument("--root-guidance", type=float, default=0.0,
                      help="RootGuidance scale towards the kept or given path (0: off; decision D14)")
    what.add_argument("--trajectory", metavar="PATH", help="walk this path: a BVH (its root), or a .npy/.csv of x, z "
                                                         "(and optionally yaw) per frame")
    what.add_argument("--keep-start", type=int, default=0, help="in-betweening: frames kept at the clip's start")
    what.add_argument("--keep-end", type=int, default=0, help="in-betweening: frames kept at the clip's end")
    how = parser.add_argument_group("how")
    how.add_argument("--checkpoint", help="run folder or checkpoint.pt (default: the pretrained model)")
    how.add_argument("--sampler", choices=SAMPLERS, default="ddim",
                     help="ddim: --sampling-steps network calls, deterministic; ddpm: every timestep (generation)")
    how.add_argument("--sampling-steps", type=int, default=None,
                     help="DDIM steps (default 50; 10 in fast mode); DDPM refuses it")
    how.add_argument("--guidance", type=float, default=0.0, help="classifier-free guidance scale for the style")
    how.add_argument("--resample", type=int, default=0, help="in-betweening and --chain: RePaint resamplings per step")
    how.add_argument("--seed", type=int, default=0, help="seed of the starting noise (same seed, same clips)")
    how.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    how.add_argument("--quiet", action="store_true", help="no progress bar")
    out = parser.add_argument_group("output")
    out.add_argument("--out", required=True, help="output folder (samples.npz, BVH files, GIF, MP4)")
    out.add_argument("--bvh", action="store_true", help="also write one BVH file per clip")
    out.add_argument("--units", choices=["native", "m", "cm"], default="native",
                     help="BVH length unit: native (CMU, 1/0.45 inch), m or cm (Blender reads 1 unit as 1 m)")
    out.add_argument("--gif", action="store_true", help="also write samples.gif, styles as rows, contents as columns")
    out.add_argument("--mp4", action="store_true", help="also write samples.mp4 (H.264), laid out like the GIF")
    out.add_argument("--cleanup", action="store_true", help="remove foot skating before writing BVH/GIF/MP4")


@dataclass
class Clips:
    """What one mode made: ``features [N, T, 132]``, label ids ``[N]``, file names, grid labels."""

    features: np.ndarray
    styles: np.ndarray
    contents: np.ndarray
    names: list[str]
    rows: list[str] | None = None
    columns: list[str] | None = None


def _check(args: argparse.Namespace) -> None:
    """Refuse option combinations that cannot work, before any model is loaded."""
    if args.sampler == "ddpm" and args.sampling_steps is not None:
        raise SmlibError("--sampling-steps applies to DDIM; DDPM walks every timestep of the chain "
                         "(leave --sampling-steps out, or use --sampler ddim)")
    if args.clip and not Path(args.clip).is_file():
        raise DataError(f"{args.clip}: no such file (--transfer-from takes a BVH file)")
    if (args.keep_start or args.keep_end) and not args.clip:
        raise SmlibError("--keep-start/--keep-end fill between the frames of a clip: give it with --transfer-from")
    if args.n < 1:
        raise SmlibError(f"--n {args.n}: expected at least 1 clip per label pair")


def _edit_clip(run_: Run, args: argparse.Namespace, steps: int) -> Clips:
    """``--transfer-from``: in-between (``--keep-start``/``--keep-end``) or re-style the clip."""
    source, named_style, named_content = editing.load_clip(args.clip)
    content = args.content if args.content is not None else (CONTENTS[named_content] if named_content is not None
                                                              else None)
    if content is None:
        raise DataError(f"{args.clip}: the file name does not tell the content; pass --content "
                        f"({', '.join(CONTENTS)})")
    (content_id,) = parse_labels(content, CONTENTS, "content")
    stem = Path(args.clip).stem
    if args.keep_start or args.keep_end:
        style = args.style if args.style != "all" else (STYLES[named_style] if named_style is not None else "neutral")
        (style_id,) = parse_labels(style, STYLES, "style")
        features = editing.inbetween(run_, source, args.keep_start, args.keep_end, style_id, content_id,
                                     n=args.n, sampling_steps=steps, resample=args.resample,
                                     guidance=args.guidance, seed=args.seed)
        names = [f"{stem}_inbetween_{STYLES[style_id]}_{i:02d}" for i in range(args.n)]
        return Clips(features, np.full(args.n, style_id, np.int64), np.full(args.n, content_id, np.int64), names)
    style_ids = np.asarray(parse_labels(args.style, STYLES, "style"), np.int64)
    features = editing.transfer(run_, source, style_ids, args.t0, method=args.method, content=content_id,
                                source_style=named_style, source_content=named_content,
                                sampling_steps=steps, guidance=args.guidance, keep_root=not args.free_root,
                                root_guidance=args.root_guidance, keep_contacts=args.keep_contacts,
                                seed=args.seed)
    names = [f"{stem}_to_{STYLES[s]}" for s in style_ids]
    return Clips(features, style_ids, np.full(len(style_ids), content_id, np.int64), names,
                 columns=[STYLES[s] for s in style_ids])


def _follow_path(run_: Run, args: argparse.Namespace, steps: int) -> Clips:
    """``--trajectory``: ``--n`` clips of one style and content walking the given path."""
    style = args.style if args.style != "all" else "neutral"
    (style_id,) = parse_labels(style, STYLES, "style")
    (content_id,) = parse_labels(args.content or "walk", CONTENTS, "content")
    features = editing.follow_path(run_, args.trajectory, style_id, content_id, n=args.n, sampling_steps=steps,
                                   root_guidance=args.root_guidance, guidance=args.guidance, seed=args.seed)
    names = [f"{STYLES[style_id]}_{CONTENTS[content_id]}_path_{i:02d}" for i in range(args.n)]
    return Clips(features, np.full(args.n, style_id, np.int64), np.full(args.n, content_id, np.int64), names)


def _generate_grid(run_: Run, args: argparse.Namespace, steps: int) -> Clips:
    """The default: ``--n`` clips per (style, content) pair, or ``--chain``ed long clips."""
    contents = args.content if args.content is not None else "walk"
    if contents == "all":
        contents = run_.trained_contents()
    style_ids, content_ids = grid_labels(args.style, contents, args.n)
    if args.chain:
        if args.length is None:
            raise SmlibError("--chain makes long clips: give their --length in frames (e.g. 300 for 10 s)")
        features = np.stack([editing.generate_long(run_, int(s), int(c), args.length, sampling_steps=steps,
                                                   seed=args.seed + i, resample=args.resample).features[0]
                             for i, (s, c) in enumerate(zip(style_ids, content_ids))])
    else:
        features = generate(run_, args.style, contents, args.n, sampler=args.sampler, sampling_steps=steps,
                            guidance=args.guidance, seed=args.seed, length=args.length, progress=not args.quiet)
    repeat = np.arange(len(style_ids)) % args.n
    names = [f"{STYLES[s]}_{CONTENTS[c]}_{i:02d}" for s, c, i in zip(style_ids, content_ids, repeat)]
    clips = Clips(features, style_ids, content_ids, names)
    if args.n == 1:
        clips.rows = [STYLES[s] for s in dict.fromkeys(style_ids.tolist())]
        clips.columns = [CONTENTS[c] for c in dict.fromkeys(content_ids.tolist())]
    return clips


def _warn_unseen(run_: Run, style_ids: np.ndarray, content_ids: np.ndarray) -> None:
    unseen = run_.unseen_pairs(style_ids, content_ids)
    if unseen:
        pairs = ", ".join(f"{STYLES[s]} {CONTENTS[c]}" for s, c in unseen)
        print(f"warning: the model saw no training window of {pairs}; those clips are extrapolations",
              file=sys.stderr)


def run(args: argparse.Namespace) -> int:
    """Make the clips the options ask for and write them to ``--out``."""
    _check(args)
    run_ = load_run(args.checkpoint, args.device)
    steps = args.sampling_steps if args.sampling_steps is not None else budget(50, 10)
    make = _edit_clip if args.clip else _follow_path if args.trajectory else _generate_grid
    clips = make(run_, args, steps)
    _warn_unseen(run_, clips.styles, clips.contents)
    sampler = "ddim" if args.clip or args.trajectory else args.sampler
    path = save_samples(args.out, clips.features, clips.styles, clips.contents, clips.names, seed=args.seed,
                        sampling_steps=steps, sampler=sampler)
    written = write_outputs(args.out, clips.features, clips.names, bvh=args.bvh, units=args.units, gif=args.gif,
                            mp4=args.mp4, cleanup=args.cleanup, rows=clips.rows, columns=clips.columns)
    print(f"wrote {len(clips.features)} clips of {clips.features.shape[1]} frames to {path}"
          + (f" and {len(written)} more files" if written else ""))
    return 0
