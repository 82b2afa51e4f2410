"""Generating styled clips and transferring a clip's style with a trained run; writing them out.

- ``generate(run, styles, contents, n)``: ``n`` clips for every (style, content) pair, all in
  one batch (the 8 x 6 grid is a single sampler call), returned as raw features ``[N, T, 132]``
  in style-major order (see ``grid_labels``).
- ``editing.transfer(run, clip, style)``: re-style a real clip, by SDEdit (noise to ``t0``, denoise under
  the new label; Meng et al. 2021) or by DDIM inversion (invert under the clip's own labels,
  regenerate under the new ones; Song et al. 2020). The paper (section 3.1) poses synthesis and
  transfer as one problem but gives no transfer procedure; these are the two standard ones.

Both decode the network's outputs the same way: the active rotation channels come from the
diffusion, the root trajectory and foot contacts from the multi-task heads (or, for a model
without heads, from 4 extra diffused channels), and ``Normalizer.merge`` turns them into raw
features with unit quaternions and 0/1 contacts. ``save_samples`` and ``write_outputs`` write
generated clips as ``samples.npz``, BVH files, a GIF and an MP4 (what ``smlib sample`` writes:
``smlib sample --checkpoint RUN --style all --content walk --n 2 --out OUT --bvh --gif``).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from smlib.diffusion import DEFAULT_CLIP_X0, SAMPLERS, ClassifierFreeGuidance, SampleResult
from smlib.errors import SmlibError
from smlib.files import atomic_write
from smlib.postprocess import place_on_floor
from smlib.editing import check_length, load_clip
from smlib.recipe import FINAL_TIMESTEP
from smlib.runs import Run
from smlib.xia import CONTENTS, STYLES, Labels, grid_labels, parse_labels

__all__ = [
    "generate", "StyleMixture", "style_vector", "interpolate_styles", "slerp", "invert", "save_samples",
    "write_outputs",
]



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
    floor: bool = True,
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
        floor: stand the clips on the floor (``postprocess.place_on_floor``; default); False
            returns the network's output as it is.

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
    return place_on_floor(run.decode(result)) if floor else run.decode(result)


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
def invert(run: Run, clip: Any, sampling_steps: int = 50, *, style: str | int | None = None,
           content: str | int | None = None) -> torch.Tensor:
    """The DDIM latent ``x_T [1, D, T]`` of a real clip under its own labels (``ddim_sample(x_T=...)`` rebuilds it)."""
    features, named_style, named_content = load_clip(clip)
    style_id = named_style if style is None else parse_labels(style, STYLES, "style")[0]
    content_id = named_content if content is None else parse_labels(content, CONTENTS, "content")[0]
    if style_id is None or content_id is None:
        raise SmlibError("the clip's labels are unknown: pass style= and content= (e.g. 'neutral', 'walk')")
    device = run.device
    return run.diffusion.ddim_invert(run.model, run.encode(features)[0], sampling_steps,
                                     style=torch.tensor([style_id], device=device),
                                     content=torch.tensor([content_id], device=device))


# ------------------------------------------------------------------------------------ writing
def save_samples(out: str | os.PathLike, features: np.ndarray, styles: np.ndarray, contents: np.ndarray,
                 names: Sequence[str], *, seed: int, sampling_steps: int, sampler: str) -> Path:
    """Write ``out/samples.npz`` (atomically): ``features [N, T, 132]`` float32, the label ids
    ``styles [N]`` and ``contents [N]``, ``names [N]`` and how they were sampled. Returns its path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    arrays = dict(features=np.asarray(features, np.float32), styles=np.asarray(styles), contents=np.asarray(contents),
                  names=np.asarray(list(names)), seed=np.asarray(seed), sampling_steps=np.asarray(sampling_steps),
                  sampler=np.asarray(sampler))
    atomic_write(out / "samples.npz", lambda handle: np.savez(handle, **arrays))
    return out / "samples.npz"


def write_outputs(out: str | os.PathLike, features: np.ndarray, names: Sequence[str], *, bvh: bool = False,
                  units: str = "native", gif: bool = False, mp4: bool = False, cleanup: bool = False,
                  rows: Sequence[str] | None = None, columns: Sequence[str] | None = None) -> list[Path]:
    """Write clips ``features [N, T, 132]`` into ``out``; returns the paths written.

    ``bvh``: one ``<names[i]>.bvh`` per clip in ``units`` (``postprocess.export_bvh``); ``gif`` /
    ``mp4``: ``samples.gif`` / ``samples.mp4``, one animated grid of every clip, labelled by
    ``rows`` x ``columns`` when they cover the clips, else titled by ``names``. ``cleanup``
    removes foot skating (``postprocess.remove_foot_skating``) before any of them is written.
    """
    from smlib import postprocess

    out = Path(out)
    written = []
    if bvh or gif or mp4:
        out.mkdir(parents=True, exist_ok=True)
    clips: list[Any] = list(features)
    if cleanup and (bvh or gif or mp4):
        clips = [postprocess.remove_foot_skating(f) for f in features]
    if bvh:
        for name, clip in zip(names, clips):
            written.append(postprocess.export_bvh(clip, out / f"{name}.bvh", units=units))
    if gif or mp4:
        from smlib import plotting

        ncols = len(columns) if columns else min(len(clips), 8)
        titles = None if rows and columns and len(rows) * len(columns) == len(clips) else list(names)
        grid = {"row_labels": rows, "column_labels": columns} if titles is None else {}
        anim = plotting.animate_grid(clips, titles, ncols=ncols, size=1.6, dpi=60, **grid)
        if gif:
            written.append(plotting.save_gif(anim, out / "samples.gif"))
        if mp4:
            written.append(plotting.save_mp4(anim, out / "samples.mp4"))
    return written
