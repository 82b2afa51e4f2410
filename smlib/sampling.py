"""Generating styled clips and transferring a clip's style with a trained run; the ``sample`` CLI.

- ``generate(run, styles, contents, n)``: ``n`` clips for every (style, content) pair, all in
  one batch (the 8 x 6 grid is a single sampler call), returned as raw features ``[N, T, 132]``
  in style-major order (see ``grid_labels``).
- ``transfer(run, clip, style)``: re-style a real clip, by SDEdit (noise to ``t0``, denoise under
  the new label; Meng et al. 2021) or by DDIM inversion (invert under the clip's own labels,
  regenerate under the new ones; Song et al. 2020). The paper (section 3.1) poses synthesis and
  transfer as one problem but gives no transfer procedure; these are the two standard ones.

Both decode the network's outputs the same way: the active rotation channels come from the
diffusion, the root trajectory and foot contacts from the multi-task heads (or, for a model
without heads, from 4 extra diffused channels), and ``Normalizer.merge`` turns them into raw
features with unit quaternions and 0/1 contacts.

``python -m smlib sample --checkpoint RUN --style all --content walk --n 2 --out OUT --bvh --gif``
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from smlib.config import budget
from smlib.diffusion import DEFAULT_CLIP_X0, SAMPLERS, ClassifierFreeGuidance, SampleResult
from smlib.errors import DataError, SmlibError
from smlib.files import atomic_write
from smlib.editing import METHODS, check_length, load_clip, transfer  # noqa: F401  (transfer re-exported)
from smlib.recipe import FINAL_TIMESTEP
from smlib.runs import Run, load_run, pretrained_checkpoint
from smlib.xia import CONTENTS, STYLES, Labels, grid_labels, parse_clip_name, parse_labels  # noqa: F401



def default_checkpoint() -> Path:
    """The pretrained CPU checkpoint shipped with the package (``runs.pretrained_checkpoint``)."""
    return pretrained_checkpoint()


def load_generator(path: str | Path | None = None, device: str | torch.device = "cpu") -> Run:
    """Deprecated name of ``smlib.runs.load_run`` (which also defaults to the pretrained model)."""
    warnings.warn("smlib.sampling.load_generator is now smlib.runs.load_run", DeprecationWarning, stacklevel=2)
    return load_run(path, device)


# ----------------------------------------------------------------------------------- decoding
def decode(run: Run, result: SampleResult) -> np.ndarray:
    """Raw features ``[B, T, 132]`` of a sampler's result: ``run.decode(result)``."""
    return run.decode(result)


def _guided(run: Run, guidance: float, content_guidance: float, model: Any = None) -> Any:
    model = run.model if model is None else model
    if guidance == 0 and content_guidance == 0:
        return model
    cfg = run.config.model
    return ClassifierFreeGuidance(model, guidance, content_guidance, cfg.null_style, cfg.null_content)


def _run_sampler(run: Run, model: Any, sampler: str, sampling_steps: int, **kwargs: Any) -> SampleResult:
    if sampler == "ddim":
        return run.diffusion.ddim_sample(model, sampling_steps=sampling_steps, **kwargs)
    if sampler == "ddpm":
        return run.diffusion.ddpm_sample(model, **kwargs)
    raise SmlibError(f"unknown sampler {sampler!r}; choose from {', '.join(SAMPLERS)}")


# ---------------------------------------------------------------------------------- generate
def generate(
    run: Run,
    styles: Labels = "all",
    contents: Labels = "all",
    n: int = 1,
    *,
    sampler: str = "ddim",
    sampling_steps: int = 50,
    guidance: float = 0.0,
    content_guidance: float = 0.0,
    seed: int = 0,
    clip_x0: Any = DEFAULT_CLIP_X0,
    length: int | None = None,
    noise: torch.Tensor | None = None,
    model: torch.nn.Module | None = None,
    progress: bool = False,
    final_timestep: int = FINAL_TIMESTEP,
) -> np.ndarray:
    """``n`` clips per (style, content) pair as raw features ``[N, T, 132]``, one batched sampler call.

    Args:
        run: a loaded run (``smlib.runs.load_run``).
        styles, contents: names, ids, comma lists or ``"all"``; ``grid_labels`` gives the order.
        sampler: ``"ddim"`` (``sampling_steps`` network calls, deterministic) or ``"ddpm"`` (every step).
        guidance, content_guidance: classifier-free guidance scales for the style / content label.
        seed: seeds the starting noise (and DDPM's noise); same seed, same clips.
        clip_x0: clamp of the predicted clean sample while sampling (see ``smlib.diffusion``).
        length: frames ``T`` (default the training window, 32).
        noise: the starting noise ``[N, D, T]`` instead of drawing it (e.g. one noise, many labels).
        model: a stand-in for ``run.model`` with the same call signature (e.g. a ``StyleMixture``).
        progress: show a progress bar over the sampling steps.
        final_timestep: where DDIM's chain ends (``recipe.FINAL_TIMESTEP``, decision D15; 0 walks
            it to the end). DDPM always walks every step.

    Taught in notebooks/06, section 1.
    """
    style_ids, content_ids = grid_labels(styles, contents, n)
    device = run.device
    T = int(length or run.config.model.window)
    check_length(run, T)
    shape = (len(style_ids), run.n_diffused, T)
    if noise is None:  # drawn on the CPU, so a seed gives the same clips on any device
        noise = torch.randn(shape, generator=torch.Generator().manual_seed(int(seed)))
    elif tuple(noise.shape) != shape:
        raise SmlibError(f"noise has shape {tuple(noise.shape)}, expected {shape} (clips, channels, frames)")
    step_noise = torch.Generator(device=device).manual_seed(int(seed) + 1)  # DDPM's per-step noise
    cond = dict(style=torch.as_tensor(style_ids, device=device), content=torch.as_tensor(content_ids, device=device))
    guided = _guided(run, guidance, content_guidance, model)
    extra = dict(final_timestep=final_timestep) if sampler == "ddim" else {}
    result = _run_sampler(run, guided, sampler, sampling_steps, x_T=noise.to(device), generator=step_noise,
                          clip_x0=clip_x0, progress=progress, **extra, **cond)
    return decode(run, result)


class StyleMixture(torch.nn.Module):
    """The denoiser with style label ``i`` standing for ``vectors[i]`` instead of a learned style.

    ``vectors [K, cond_dim]`` (K <= n_styles) are e.g. blends of two styles' embeddings; the
    null label keeps its own row, so classifier-free guidance still works. The weights are
    swapped in per call (``torch.func.functional_call``); the model itself is not modified.
    """

    def __init__(self, model: torch.nn.Module, vectors: torch.Tensor | Sequence[torch.Tensor]):
        super().__init__()
        table = model.style_embedding.weight.detach()
        vectors = torch.stack(list(vectors)) if not isinstance(vectors, torch.Tensor) else vectors
        vectors = vectors.to(table)
        if vectors.ndim != 2 or vectors.shape[1] != table.shape[1] or not 1 <= len(vectors) < len(table):
            raise SmlibError(f"StyleMixture takes 1..{len(table) - 1} vectors of size {table.shape[1]}, "
                             f"got shape {tuple(vectors.shape)}")
        self.model, self.prediction = model, model.prediction
        self.register_buffer("table", torch.cat([vectors, table[len(vectors):]]))

    def forward(self, x_t: torch.Tensor, t: torch.Tensor, style: torch.Tensor, content: torch.Tensor) -> Any:
        return torch.func.functional_call(self.model, {"style_embedding.weight": self.table}, (x_t, t),
                                          dict(style=style, content=content))


def style_vector(run: Run, style: str | int) -> torch.Tensor:
    """The learned style embedding ``[cond_dim]`` of one style (for interpolating between styles)."""
    (label,) = parse_labels(style, STYLES, "style")
    return run.model.style_embedding.weight[label].detach().clone()


def interpolate_styles(
    run: Run, style_a: str | int, style_b: str | int, weights: Sequence[float], content: str | int = "walk",
    *, seed: int = 0, sampling_steps: int = 50, length: int | None = None,
) -> np.ndarray:
    """Clips ``[K, T, 132]`` under blends ``(1 - w) e_a + w e_b`` of two style embeddings, one shared noise."""
    weights = [float(w) for w in weights]
    e_a, e_b = style_vector(run, style_a), style_vector(run, style_b)
    mixture = StyleMixture(run.model, [(1 - w) * e_a + w * e_b for w in weights])
    T = int(length or run.config.model.window)
    noise = torch.randn((1, run.n_diffused, T), generator=torch.Generator().manual_seed(int(seed)))
    return generate(run, list(range(len(weights))), content, 1, sampling_steps=sampling_steps, seed=seed, length=T,
                    noise=noise.expand(len(weights), -1, -1).contiguous(), model=mixture)


def slerp(a: torch.Tensor, b: torch.Tensor, weight: float) -> torch.Tensor:
    """Spherical interpolation between two tensors of the same shape (e.g. two DDIM latents)."""
    a_flat, b_flat = a.reshape(-1).double(), b.reshape(-1).double()
    cos = torch.dot(a_flat, b_flat) / (a_flat.norm() * b_flat.norm()).clamp_min(1e-12)
    angle = torch.arccos(cos.clamp(-1, 1))
    if angle < 1e-6:
        return ((1 - weight) * a + weight * b).to(a.dtype)
    mixed = (torch.sin((1 - weight) * angle) * a_flat + torch.sin(weight * angle) * b_flat) / torch.sin(angle)
    return mixed.reshape(a.shape).to(a.dtype)


# ---------------------------------------------------------------------------------- transfer
def encode(run: Run, features: np.ndarray) -> torch.Tensor:
    """Normalised diffused channels ``[1, D, T]`` of raw features ``[T, 132]``: ``run.encode(features)[0]``."""
    return run.encode(features)[0]


def invert(run: Run, clip: Any, sampling_steps: int = 50, *, style: str | int | None = None,
           content: str | int | None = None) -> torch.Tensor:
    """The DDIM latent ``x_T [1, D, T]`` of a real clip under its own labels (``ddim_sample(x_T=...)`` rebuilds it)."""
    features, named_style, named_content = load_clip(clip)
    style_id = named_style if style is None else parse_labels(style, STYLES, "style")[0]
    content_id = named_content if content is None else parse_labels(content, CONTENTS, "content")[0]
    if style_id is None or content_id is None:
        raise SmlibError("the clip's labels are unknown: pass style= and content= (e.g. 'neutral', 'walk')")
    device = run.device
    return run.diffusion.ddim_invert(run.model, encode(run, features), sampling_steps,
                                     style=torch.tensor([style_id], device=device),
                                     content=torch.tensor([content_id], device=device))


# --------------------------------------------------------------------------------------- CLI
def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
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
    what.add_argument("--method", choices=METHODS, default="sdedit", help="transfer: SDEdit or DDIM inversion")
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


def _write_outputs(out: Path, features: np.ndarray, names: list[str], args: argparse.Namespace,
                   rows: list[str] | None, columns: list[str] | None) -> list[Path]:
    from smlib import postprocess

    written = []
    clips: list[Any] = list(features)
    if args.cleanup and (args.bvh or args.gif or args.mp4):
        clips = [postprocess.remove_foot_skating(f) for f in features]
    if args.bvh:
        for name, clip in zip(names, clips):
            written.append(postprocess.export_bvh(clip, out / f"{name}.bvh", units=args.units))
    if args.gif or args.mp4:
        from smlib import plotting

        ncols = len(columns) if columns else min(len(clips), 8)
        titles = None if rows and columns and len(rows) * len(columns) == len(clips) else names
        grid = {"row_labels": rows, "column_labels": columns} if titles is None else {}
        anim = plotting.animate_grid(clips, titles, ncols=ncols, size=1.6, dpi=60, **grid)
        if args.gif:
            written.append(plotting.save_gif(anim, out / "samples.gif"))
        if args.mp4:
            written.append(plotting.save_mp4(anim, out / "samples.mp4"))
    return written


def _warn_unseen(run: Run, style_ids: np.ndarray, content_ids: np.ndarray) -> None:
    unseen = run.unseen_pairs(style_ids, content_ids)
    if unseen:
        pairs = ", ".join(f"{STYLES[s]} {CONTENTS[c]}" for s, c in unseen)
        print(f"warning: the model saw no training window of {pairs}; those clips are extrapolations",
              file=sys.stderr)


def cli_main(args: argparse.Namespace) -> int:
    from smlib import editing

    if args.sampler == "ddpm" and args.sampling_steps is not None:
        raise SmlibError("--sampling-steps applies to DDIM; DDPM walks every timestep of the chain "
                         "(leave --sampling-steps out, or use --sampler ddim)")
    if args.clip and not Path(args.clip).is_file():
        raise DataError(f"{args.clip}: no such file (--transfer-from takes a BVH file)")
    if (args.keep_start or args.keep_end) and not args.clip:
        raise SmlibError("--keep-start/--keep-end fill between the frames of a clip: give it with --transfer-from")
    if args.n < 1:
        raise SmlibError(f"--n {args.n}: expected at least 1 clip per label pair")
    run = load_run(args.checkpoint, args.device)
    steps = args.sampling_steps if args.sampling_steps is not None else budget(50, 10)
    progress = not args.quiet
    rows = columns = None
    if args.clip:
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
            features = editing.inbetween(run, source, args.keep_start, args.keep_end, style_id, content_id,
                                         n=args.n, sampling_steps=steps, resample=args.resample,
                                         guidance=args.guidance, seed=args.seed)
            style_ids = np.full(args.n, style_id, np.int64)
            names = [f"{stem}_inbetween_{STYLES[style_id]}_{i:02d}" for i in range(args.n)]
        else:
            style_ids = np.asarray(parse_labels(args.style, STYLES, "style"), np.int64)
            features = editing.transfer(run, source, style_ids, args.t0, method=args.method, content=content_id,
                                        source_style=named_style, source_content=named_content,
                                        sampling_steps=steps, guidance=args.guidance, keep_root=not args.free_root,
                                        root_guidance=args.root_guidance, keep_contacts=args.keep_contacts,
                                        seed=args.seed)
            names = [f"{stem}_to_{STYLES[s]}" for s in style_ids]
            columns = [STYLES[s] for s in style_ids]
        content_ids = np.full(len(style_ids), content_id, np.int64)
    elif args.trajectory:
        style = args.style if args.style != "all" else "neutral"
        (style_id,) = parse_labels(style, STYLES, "style")
        (content_id,) = parse_labels(args.content or "walk", CONTENTS, "content")
        guidance = args.root_guidance
        features = editing.follow_path(run, args.trajectory, style_id, content_id, n=args.n, sampling_steps=steps,
                                       root_guidance=guidance, guidance=args.guidance, seed=args.seed)
        style_ids, content_ids = np.full(args.n, style_id, np.int64), np.full(args.n, content_id, np.int64)
        names = [f"{STYLES[style_id]}_{CONTENTS[content_id]}_path_{i:02d}" for i in range(args.n)]
    else:
        contents = args.content if args.content is not None else "walk"
        if contents == "all":
            contents = run.trained_contents()
        style_ids, content_ids = grid_labels(args.style, contents, args.n)
        if args.chain:
            if args.length is None:
                raise SmlibError("--chain makes long clips: give their --length in frames (e.g. 300 for 10 s)")
            chained = [editing.generate_long(run, int(s), int(c), args.length, sampling_steps=steps, seed=args.seed + i,
                                             resample=args.resample).features[0]
                       for i, (s, c) in enumerate(zip(style_ids, content_ids))]
            features = np.stack(chained)
        else:
            features = generate(run, args.style, contents, args.n, sampler=args.sampler, sampling_steps=steps,
                                guidance=args.guidance, seed=args.seed, length=args.length, progress=progress)
        repeat = np.arange(len(style_ids)) % args.n
        names = [f"{STYLES[s]}_{CONTENTS[c]}_{i:02d}" for s, c, i in zip(style_ids, content_ids, repeat)]
        unique_styles = list(dict.fromkeys(style_ids.tolist()))
        unique_contents = list(dict.fromkeys(content_ids.tolist()))
        if args.n == 1:
            rows, columns = [STYLES[s] for s in unique_styles], [CONTENTS[c] for c in unique_contents]
    _warn_unseen(run, style_ids, content_ids)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    arrays = dict(features=features.astype(np.float32), styles=style_ids, contents=content_ids, names=np.asarray(names),
                  seed=np.asarray(args.seed), sampling_steps=np.asarray(steps),
                  sampler=np.asarray("ddim" if args.clip or args.trajectory else args.sampler))
    atomic_write(out / "samples.npz", lambda handle: np.savez(handle, **arrays))
    written = _write_outputs(out, features, names, args, rows, columns)
    print(f"wrote {len(features)} clips of {features.shape[1]} frames to {out / 'samples.npz'}"
          + (f" and {len(written)} more files" if written else ""))
    return 0
