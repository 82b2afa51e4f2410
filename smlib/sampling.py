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
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from smlib.bvh import Motion, read_bvh
from smlib.config import budget
from smlib.diffusion import DEFAULT_CLIP_X0, ClassifierFreeGuidance, SampleResult
from smlib.errors import DataError, SmlibError
from smlib.features import motion_to_features
from smlib.layout import N_FEATURES
from smlib.runs import Run, load_run, pretrained_checkpoint
from smlib.xia import CONTENTS, STYLES, parse_clip_name

Labels = str | int | Sequence[str | int]
METHODS = ("sdedit", "inversion")
SAMPLERS = ("ddim", "ddpm")


def default_checkpoint() -> Path:
    """The pretrained CPU checkpoint shipped with the package (``runs.pretrained_checkpoint``)."""
    return pretrained_checkpoint()


def load_generator(path: str | Path | None = None, device: str | torch.device = "cpu") -> Run:
    """Deprecated name of ``smlib.runs.load_run`` (which also defaults to the pretrained model)."""
    warnings.warn("smlib.sampling.load_generator is now smlib.runs.load_run", DeprecationWarning, stacklevel=2)
    return load_run(path, device)


# ----------------------------------------------------------------------------------- labels
def parse_labels(values: Labels, names: Sequence[str], kind: str) -> list[int]:
    """Label ids from ``"all"``, a name, ``"a,b"``, an int or a list of those; lists the valid names if unknown."""
    if isinstance(values, (str, int, np.integer)):
        values = [values]
    ids: list[int] = []
    for value in values:
        if isinstance(value, str):
            for part in (p.strip() for p in value.split(",") if p.strip()):
                if part == "all":
                    ids.extend(range(len(names)))
                elif part in names:
                    ids.append(names.index(part))
                elif part.isdigit() and int(part) < len(names):
                    ids.append(int(part))
                else:
                    raise DataError(f"unknown {kind} {part!r}; valid {kind}s: {', '.join(names)} (or 'all')")
        elif 0 <= int(value) < len(names):
            ids.append(int(value))
        else:
            raise DataError(f"{kind} label {value} out of range; valid: 0..{len(names) - 1} ({', '.join(names)})")
    if not ids:
        raise DataError(f"no {kind} given; valid {kind}s: {', '.join(names)} (or 'all')")
    return ids


def grid_labels(styles: Labels, contents: Labels, n: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Style and content ids ``[N]`` of ``generate``'s output: style-major, then content, then ``n`` repeats."""
    style_ids = parse_labels(styles, STYLES, "style")
    content_ids = parse_labels(contents, CONTENTS, "content")
    if n < 1:
        raise SmlibError(f"n must be a positive number of clips per label pair, got {n}")
    pairs = [(s, c) for s in style_ids for c in content_ids for _ in range(n)]
    return np.array([p[0] for p in pairs], np.int64), np.array([p[1] for p in pairs], np.int64)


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
) -> np.ndarray:
    """``n`` clips per (style, content) pair as raw features ``[N, T, 132]``, one batched sampler call.

    Args:
        run: a loaded run (``load_generator`` / ``smlib.train.load_run``).
        styles, contents: names, ids, comma lists or ``"all"``; ``grid_labels`` gives the order.
        sampler: ``"ddim"`` (``sampling_steps`` network calls, deterministic) or ``"ddpm"`` (every step).
        guidance, content_guidance: classifier-free guidance scales for the style / content label.
        seed: seeds the starting noise (and DDPM's noise); same seed, same clips.
        clip_x0: clamp of the predicted clean sample while sampling (see ``smlib.diffusion``).
        length: frames ``T`` (default the training window, 32).
        noise: the starting noise ``[N, D, T]`` instead of drawing it (e.g. one noise, many labels).
        model: a stand-in for ``run.model`` with the same call signature (e.g. a ``StyleMixture``).
    """
    style_ids, content_ids = grid_labels(styles, contents, n)
    device = run.device
    T = int(length or run.config.model.window)
    shape = (len(style_ids), run.n_diffused, T)
    if noise is None:  # drawn on the CPU, so a seed gives the same clips on any device
        noise = torch.randn(shape, generator=torch.Generator().manual_seed(int(seed)))
    elif tuple(noise.shape) != shape:
        raise SmlibError(f"noise has shape {tuple(noise.shape)}, expected {shape} (clips, channels, frames)")
    step_noise = torch.Generator(device=device).manual_seed(int(seed) + 1)  # DDPM's per-step noise
    cond = dict(style=torch.as_tensor(style_ids, device=device), content=torch.as_tensor(content_ids, device=device))
    guided = _guided(run, guidance, content_guidance, model)
    result = _run_sampler(run, guided, sampler, sampling_steps, x_T=noise.to(device), generator=step_noise,
                          clip_x0=clip_x0, **cond)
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
def _as_clip(clip: Any) -> tuple[np.ndarray, int | None, int | None]:
    """Raw features ``[T, 132]`` of a BVH path, a Motion or a feature array, with its labels if the name tells them."""
    style = content = None
    if isinstance(clip, (str, Path)):
        path = Path(clip)
        try:
            name = parse_clip_name(path)
            style, content = name.style_label, name.content_label
        except DataError:
            pass
        clip = read_bvh(path)
    if isinstance(clip, Motion):
        step = max(1, round((1 / 30) / clip.frame_time))
        return motion_to_features(clip, downsample=step), style, content
    features = clip.detach().cpu().numpy() if isinstance(clip, torch.Tensor) else np.asarray(clip, np.float64)
    if features.ndim != 2 or features.shape[1] != N_FEATURES:
        raise SmlibError(f"transfer takes a BVH path, a Motion or features [T, 132]; got shape {features.shape}")
    return features, style, content


def encode(run: Run, features: np.ndarray) -> torch.Tensor:
    """Normalised diffused channels ``[1, D, T]`` of raw features ``[T, 132]``: ``run.encode(features)[0]``."""
    return run.encode(features)[0]


def invert(run: Run, clip: Any, sampling_steps: int = 50, *, style: str | int | None = None,
           content: str | int | None = None) -> torch.Tensor:
    """The DDIM latent ``x_T [1, D, T]`` of a real clip under its own labels (``ddim_sample(x_T=...)`` rebuilds it)."""
    features, named_style, named_content = _as_clip(clip)
    style_id = named_style if style is None else parse_labels(style, STYLES, "style")[0]
    content_id = named_content if content is None else parse_labels(content, CONTENTS, "content")[0]
    if style_id is None or content_id is None:
        raise SmlibError("the clip's labels are unknown: pass style= and content= (e.g. 'neutral', 'walk')")
    device = run.device
    return run.diffusion.ddim_invert(run.model, encode(run, features), sampling_steps,
                                     style=torch.tensor([style_id], device=device),
                                     content=torch.tensor([content_id], device=device))


def transfer(
    run: Run,
    clip: Any,
    style: Labels,
    t0: float = 0.5,
    *,
    method: str = "sdedit",
    content: str | int | None = None,
    source_style: str | int | None = None,
    source_content: str | int | None = None,
    sampling_steps: int = 50,
    guidance: float = 0.0,
    seed: int = 0,
    clip_x0: Any = DEFAULT_CLIP_X0,
) -> np.ndarray:
    """Re-style one real clip into every style in ``style``: raw features ``[len(style), T, 132]``.

    Only the rotations are diffused; the root trajectory and the contacts of the result come from
    the model's heads, so a style may also change the speed and path of the clip.

    Args:
        clip: a BVH path (120 fps Xia files are downsampled to 30 fps), a ``Motion`` or features ``[T, 132]``.
        style: the target style(s): names, ids or ``"all"``.
        t0: how far to go into the chain, a fraction in [0, 1] (0 keeps the clip, 1 starts from
            pure noise for SDEdit / from the full inversion).
        method: ``"sdedit"`` (noise the clip to ``t0`` with fresh noise, then DDIM-denoise under
            the new labels) or ``"inversion"`` (deterministic DDIM inversion under the clip's own
            labels up to ``t0``, then regenerate under the new ones).
        content: the content label to generate (default: the clip's own, from its file name or
            ``source_content``).
        source_style, source_content: the clip's labels when its name does not tell them
            (inversion needs the style; both need a content).
    """
    if method not in METHODS:
        raise SmlibError(f"unknown transfer method {method!r}; choose from {', '.join(METHODS)}")
    features, named_style, named_content = _as_clip(clip)
    if source_style is not None:
        (named_style,) = parse_labels(source_style, STYLES, "style")
    if source_content is not None:
        (named_content,) = parse_labels(source_content, CONTENTS, "content")
    target_content = named_content if content is None else parse_labels(content, CONTENTS, "content")[0]
    if target_content is None:
        raise SmlibError("the clip's content is unknown: pass content= (or source_content=), e.g. 'walk'")
    if method == "inversion" and named_style is None:
        raise SmlibError("inversion needs the clip's own style: pass source_style= (e.g. 'neutral')")
    style_ids = parse_labels(style, STYLES, "style")
    device = run.device
    B = len(style_ids)
    x0 = encode(run, features).expand(B, -1, -1).contiguous()
    cond = dict(style=torch.as_tensor(style_ids, device=device),
                content=torch.full((B,), target_content, dtype=torch.long, device=device))
    source = None
    if method == "inversion":
        source = dict(style=torch.full((B,), named_style, dtype=torch.long, device=device),
                      content=torch.full((B,), named_content if named_content is not None else target_content,
                                         dtype=torch.long, device=device))
    generator = torch.Generator().manual_seed(int(seed))
    noise = torch.randn(x0.shape, generator=generator).to(device)
    model = _guided(run, guidance, 0.0)
    result = run.diffusion.style_transfer(model, x0, t0, sampler="ddim", sampling_steps=sampling_steps, source=source,
                                          noise=noise, clip_x0=clip_x0, **cond)
    return decode(run, result)


# --------------------------------------------------------------------------------------- CLI
def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", help="run folder or checkpoint.pt (default: the pretrained model)")
    parser.add_argument("--style", default="all", help="style name(s), comma-separated, or 'all' "
                        f"({', '.join(STYLES)})")
    parser.add_argument("--content", default=None, help="content name(s), comma-separated, or 'all' "
                        f"({', '.join(CONTENTS)}; default walk, or a transferred clip's own)")
    parser.add_argument("--n", type=int, default=1, help="clips per (style, content) pair")
    parser.add_argument("--sampler", choices=SAMPLERS, default="ddim",
                        help="ddim: --sampling-steps network calls, deterministic; ddpm: every timestep")
    parser.add_argument("--sampling-steps", type=int, default=None,
                        help="DDIM steps (default 50; 10 in fast mode); DDPM refuses it")
    parser.add_argument("--guidance", type=float, default=0.0, help="classifier-free guidance scale for the style")
    parser.add_argument("--length", type=int, default=None, help="frames per clip (default: the training window)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the starting noise (same seed, same clips)")
    parser.add_argument("--out", required=True, help="output folder (samples.npz, BVH files, GIF)")
    parser.add_argument("--bvh", action="store_true", help="also write one BVH file per clip")
    parser.add_argument("--gif", action="store_true", help="also write samples.gif, all clips side by side")
    parser.add_argument("--cleanup", action="store_true", help="remove foot skating before writing BVH/GIF")
    parser.add_argument("--transfer-from", metavar="CLIP.bvh", help="re-style this clip instead of generating")
    parser.add_argument("--t0", type=float, default=0.5, help="transfer noise level in [0, 1]")
    parser.add_argument("--method", choices=METHODS, default="sdedit", help="transfer method")
    parser.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")


def _write_outputs(out: Path, features: np.ndarray, names: list[str], args: argparse.Namespace) -> list[Path]:
    from smlib import postprocess

    written = []
    clips: list[Any] = list(features)
    if args.cleanup and (args.bvh or args.gif):
        clips = [postprocess.remove_foot_skating(f) for f in features]
    if args.bvh:
        for name, clip in zip(names, clips):
            written.append(postprocess.export_bvh(clip, out / f"{name}.bvh"))
    if args.gif:
        from smlib import plotting

        anim = plotting.animate_grid(clips, names, ncols=min(len(clips), 8), size=1.6, dpi=60)
        written.append(plotting.save_gif(anim, out / "samples.gif"))
    return written


def cli_main(args: argparse.Namespace) -> int:
    if args.sampler == "ddpm" and args.sampling_steps is not None:
        raise SmlibError("--sampling-steps applies to DDIM; DDPM walks every timestep of the chain "
                         "(leave --sampling-steps out, or use --sampler ddim)")
    if args.transfer_from and not Path(args.transfer_from).is_file():
        raise DataError(f"{args.transfer_from}: no such file (--transfer-from takes a BVH file)")
    run = load_run(args.checkpoint, args.device)
    steps = args.sampling_steps if args.sampling_steps is not None else budget(50, 10)
    if args.transfer_from:
        style_ids = np.asarray(parse_labels(args.style, STYLES, "style"), np.int64)
        content = args.content if args.content is not None else _named_content(args.transfer_from)
        if content is None:
            raise DataError(f"{args.transfer_from}: the file name does not tell the content; pass --content "
                            f"({', '.join(CONTENTS)})")
        (content_id,) = parse_labels(content, CONTENTS, "content")
        features = transfer(run, args.transfer_from, style_ids, args.t0, method=args.method, content=content_id,
                            sampling_steps=steps, guidance=args.guidance, seed=args.seed)
        content_ids = np.full(len(style_ids), content_id, np.int64)
        names = [f"{Path(args.transfer_from).stem}_to_{STYLES[s]}" for s in style_ids]
    else:
        contents = args.content if args.content is not None else "walk"
        style_ids, content_ids = grid_labels(args.style, contents, args.n)
        features = generate(run, args.style, contents, args.n, sampler=args.sampler, sampling_steps=steps,
                            guidance=args.guidance, seed=args.seed, length=args.length)
        repeat = np.arange(len(style_ids)) % args.n
        names = [f"{STYLES[s]}_{CONTENTS[c]}_{i:02d}" for s, c, i in zip(style_ids, content_ids, repeat)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "samples.npz", features=features.astype(np.float32), styles=style_ids, contents=content_ids,
             names=np.asarray(names), seed=np.asarray(args.seed), steps=np.asarray(steps),
             sampler=np.asarray("ddim" if args.transfer_from else args.sampler))
    written = _write_outputs(out, features, names, args)
    print(f"wrote {len(features)} clips of {features.shape[1]} frames to {out / 'samples.npz'}"
          + (f" and {len(written)} more files" if written else ""))
    return 0


def _named_content(path: str) -> str | None:
    try:
        return parse_clip_name(path).content
    except DataError:
        return None
