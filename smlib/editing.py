"""Editing a clip with the trained model: style transfer that keeps the clip, trajectory following,
in-betweening and long clips.

Everything here is one mechanism of ``smlib.diffusion``, **inpainting**: the part of the sample
that is known is held to the source through the chain (``diffusion.Inpainting``), and the model
fills in the rest. What is known differs:

- **style transfer** (``transfer``): the whole pose is noised to ``t0`` and regenerated under the
  new style (SDEdit, or DDIM inversion); the source's **root path and facing are kept** exactly
  (the paper's model regresses the root with a head, so a transfer that trusts the head would
  throw the source's path away);
- **trajectory following** (``follow_path``): nothing of the pose is known, the root path is;
- **in-betweening** (``inbetween``): the first and last frames are known, the ones between are not;
- **long clips** (``generate_long``): each window's first frames are the previous window's last.

In the multi-task model the root is a head, not a diffused channel, so "keeping" or "following"
a root cannot be done by replacement. The output's root is simply the given one, and the foot
clean-up pins the feet that then slide. **Reconstruction guidance** (``RootGuidance``, after Ho
et al.'s video diffusion, 2022) can also steer the pose so that the root head agrees with the
given path, moving each step's clean estimate down the gradient of the root head's error; it was
measured and is off by default: it lowered the contact agreement of transfers and shook walks
along drawn paths (decision D14). Where known frames meet generated ones, ``smooth_joins``
removes the jolt that replacement leaves (D16). Taught in notebooks/06, sections 5-9.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from smlib.bvh import Motion
from smlib.clips import read_clip
from smlib.diffusion import (
    DEFAULT_CLIP_X0, Callback, ClassifierFreeGuidance, ClipX0, Diffusion, Inpainting, SampleResult,
)
from smlib.errors import DataError, SmlibError
from smlib.layout import CONTACT_CHANNELS, GROUND_CHANNELS, N_FEATURES, N_ROTATION, ROOT_CHANNELS, YAW_CHANNEL
from smlib.normalize import turn_ground, wrap_angle
from smlib.postprocess import place_on_floor
from smlib.recipe import FINAL_TIMESTEP
from smlib.runs import Run
from smlib.windows import make_windows
from smlib.xia import CONTENTS, STYLES, parse_clip_name, parse_labels

__all__ = [
    "METHODS", "GUIDED_STEPS", "load_clip", "check_length", "RootGuidance", "root_of", "with_root", "path_steps",
    "transfer", "read_path", "path_root", "follow_path", "JOIN_SPAN", "smooth_joins", "smooth_root_joins",
    "inbetween", "LongClip", "generate_long", "LONG_WINDOW", "LONG_OVERLAP", "FAMILIAR_QUANTILE", "Familiarity",
    "style_transfer", "transfer_windows",
]

METHODS = ("sdedit", "inversion")
#: Channels of the local root steps the guidance matches: forward, left and the turn (not the height).
GUIDED_STEPS = (0, 2, 3)
#: Window and overlap (frames) of long clips, generated (``generate_long``) or transferred (``transfer``).
LONG_WINDOW, LONG_OVERLAP = 64, 16
#: Frames over which a join's correction fades out (``smooth_joins``; decision D16, on validation).
JOIN_SPAN = 16


# ----------------------------------------------------------------------------------- clips in
def load_clip(clip: Any) -> tuple[np.ndarray, int | None, int | None]:
    """Raw features ``[T, 132]`` at 30 fps of a BVH path, a ``Motion`` or a feature array, with the
    style and content labels its file name tells (None when it does not).

    BVH files and ``Motion`` objects go through ``clips.read_clip``, the reader ``smlib prepare``
    uses: any rate from 24 fps (a whole multiple of 30 keeps every n-th frame, another rate is
    resampled), joints by name or CMU alias, a rest-pose first frame dropped, the root path
    retargeted by leg length. Feature arrays are taken as they are.
    """
    style = content = None
    if isinstance(clip, (str, Path)):
        try:
            name = parse_clip_name(Path(clip))
            style, content = name.style_label, name.content_label
        except DataError:
            pass
    if isinstance(clip, (str, Path, Motion)):
        return read_clip(clip).features, style, content
    features = clip.detach().cpu().numpy() if isinstance(clip, torch.Tensor) else np.asarray(clip, np.float64)
    if features.ndim != 2 or features.shape[1] != N_FEATURES:
        raise SmlibError(f"expected a BVH path, a Motion or features [T, {N_FEATURES}]; got shape {features.shape}")
    return features, style, content


#: Share of the held-out real windows whose distance to the training windows stays under the
#: warning threshold (``Familiarity``).
FAMILIAR_QUANTILE = 0.99


@dataclass
class Familiarity:
    """How far a clip lies from the clips a run was trained on, and when that is too far.

    The distance of one 32-frame window: for each of the run's normalised diffused channels
    (``Run.encode``), the root-mean-square difference over the frames to the training window
    nearest on that channel; the largest over the channels. A window scores high when some channel
    (a joint's rotation) does what no training window does with it, which a distance over all
    channels at once dilutes (a body pitched 80 degrees changes one joint of 31). The threshold is
    the ``FAMILIAR_QUANTILE`` quantile of the same distance over the held-out real windows. A clip
    is unfamiliar when the median of its windows' distances is beyond the threshold: most of it
    looks like nothing the model saw, and a transfer may not keep it.

    Attributes:
        train: ``[D, K, 32]`` the training windows, encoded, channel first.
        threshold: the distance beyond which a window is unusual.
        heldout_median: the median held-out window's distance (for scale in messages).
    """

    train: Tensor
    threshold: float
    heldout_median: float

    @classmethod
    def fit(cls, run: Run, data: Any, quantile: float = FAMILIAR_QUANTILE) -> Familiarity:
        """From prepared data (``data.PreparedData``): its training and held-out windows."""
        train = _encoded_windows(run, data.train.windows)
        heldout = _nearest(_encoded_windows(run, data.heldout.windows), train)
        return cls(train, float(np.quantile(heldout, quantile)), float(np.median(heldout)))

    def distances(self, run: Run, features: np.ndarray) -> np.ndarray:
        """``[K]`` each window's distance of a clip ``[T, 132]`` to the nearest training window."""
        return _nearest(_encoded_windows(run, make_windows(np.asarray(features, np.float64))), self.train)

    def check(self, run: Run, features: np.ndarray, where: str = "the clip") -> float:
        """The clip's median window distance; a ``UserWarning`` when it is beyond the threshold."""
        distance = float(np.median(self.distances(run, features)))
        if distance > self.threshold:
            warnings.warn(f"{where} lies far from the training clips (median window distance {distance:.2f}; "
                          f"{FAMILIAR_QUANTILE:.0%} of held-out real windows are within {self.threshold:.2f}, "
                          f"typically {self.heldout_median:.2f}): the result may not keep the clip", stacklevel=3)
        return distance


def _encoded_windows(run: Run, windows: np.ndarray) -> Tensor:
    """Windows ``[K, 32, 132]`` -> their encoded diffused channels ``[D, K, 32]`` (float64, CPU)."""
    x0, _ = run.encode(windows)
    return x0.double().cpu().transpose(0, 1).contiguous()


def _nearest(queries: Tensor, reference: Tensor, budget: int = 2_000_000) -> np.ndarray:
    """``[Q]`` for queries ``[D, Q, T]``: the largest over channels of the RMS distance to the nearest
    reference window ``[D, K, T]`` on that channel."""
    D, K, T = reference.shape
    chunk = max(1, budget // (D * K))
    out = [torch.cdist(queries[:, i:i + chunk], reference).min(dim=2).values.amax(dim=0)
           for i in range(0, queries.shape[1], chunk)]
    return (torch.cat(out) / math.sqrt(T)).numpy()


def check_length(run: Run, n_frames: int, what: str = "the clip") -> None:
    """SmlibError unless the network can take ``n_frames`` (at least two of its lowest-resolution steps)."""
    shortest = 2 * run.config.model.time_multiple
    if not isinstance(n_frames, (int, np.integer)) or n_frames < shortest:
        raise SmlibError(f"{what} has {n_frames} frames; the network needs at least {shortest} "
                         f"(2 x its time step of {run.config.model.time_multiple} frames)")


# ----------------------------------------------------------------------------------- guidance
class RootGuidance(nn.Module):
    """Reconstruction guidance on the root head: steer the pose so the root head follows a path.

    ``target [B, 4, T - 1]`` (or ``[1, 4, T - 1]``, shared by every row) are the wanted root
    steps in the model's root frame and units
    (``Normalizer.root_velocity``); ``mask [B, 1, T - 1]`` (optional) says which steps count.
    Each call runs the model with gradients on, measures the root head's squared error on the
    forward, left and turning steps, ``L = sum (v_hat(x_t) - target)^2``, and moves the clean
    estimate against its gradient: ``x0_hat <- x0_hat - scale * grad_{x_t} L`` (Ho et al. 2022,
    Eq. 8). One backward pass per step; the samplers run it under ``torch.no_grad`` and this
    wrapper turns gradients on for itself.
    """

    def __init__(self, model: nn.Module, target: Tensor, scale: float = 1.0, mask: Tensor | None = None):
        super().__init__()
        if getattr(model, "prediction", "eps") != "x0":
            raise SmlibError("RootGuidance needs a model that predicts x0 (the preconditioned or x0 denoiser)")
        self.model, self.target, self.scale = model, target, float(scale)
        self.mask = torch.ones_like(target[:, :1]) if mask is None else mask
        self.prediction = "x0"
        self.null_style, self.null_content = getattr(model, "null_style", None), getattr(model, "null_content", None)

    def forward(self, x_t: Tensor, t: Tensor, **cond: Any) -> dict[str, Tensor]:
        with torch.enable_grad():
            x = x_t.detach().requires_grad_(True)
            out = self.model(x, t, **cond)
            velocity = out["root_velocity"][:, list(GUIDED_STEPS)]
            error = (velocity - self.target[:, list(GUIDED_STEPS)]).square() * self.mask
            (gradient,) = torch.autograd.grad(error.sum(), x)
        return {key: value.detach() for key, value in out.items()} | {"x0": out["x0"].detach() - self.scale * gradient}


def _guided_model(run: Run, guidance: float, target: Tensor | None, root_guidance: float) -> nn.Module:
    """The denoiser wrapped in classifier-free guidance and/or root guidance, as asked."""
    model: nn.Module = run.model
    if guidance:
        model = ClassifierFreeGuidance(model, guidance, 0.0)
    if target is not None and root_guidance > 0:
        model = RootGuidance(model, target, root_guidance)
    return model


# ----------------------------------------------------------------------------------- roots out
def root_of(features: np.ndarray) -> np.ndarray:
    """The raw root channels x, y, z, yaw ``[..., T, 4]`` of features."""
    return np.asarray(features)[..., ROOT_CHANNELS]


def with_root(features: np.ndarray, root: np.ndarray, keep_height: bool = False) -> np.ndarray:
    """``features [..., T, 132]`` with the ground path (x, z) and facing (yaw) of ``root [..., T, 4]``.

    The height stays the generated one unless ``keep_height`` (a style may carry the body lower
    or higher; its path and facing are the source's).
    """
    out = np.array(features, dtype=np.float64)
    channels = [*GROUND_CHANNELS, YAW_CHANNEL] + ([GROUND_CHANNELS[0] + 1] if keep_height else [])
    offset = ROOT_CHANNELS.start
    out[..., channels] = np.asarray(root)[..., [c - offset for c in channels]]
    return out


def path_steps(run: Run, root: np.ndarray) -> Tensor:
    """The root steps ``[B, 4, T - 1]`` of raw roots ``[B, T, 4]`` in the model's frame and units:
    the target of ``RootGuidance``."""
    raw = torch.as_tensor(np.asarray(root, np.float64).transpose(0, 2, 1).copy())
    z = run.normalizer.root_normalized(raw)
    return run.normalizer.root_velocity(z, run.config.model.root_frame).float().to(run.device)


# ----------------------------------------------------------------------------------- transfer
@torch.no_grad()
def style_transfer(diffusion: Diffusion, model: Any, x0: Tensor, t0: float | int = 0.5, *, sampler: str = "ddim",
                   sampling_steps: int = 50, eta: float = 0.0, source: dict[str, Any] | None = None,
                   refine: int = 0, noise: Tensor | None = None, generator: torch.Generator | None = None,
                   clip_x0: ClipX0 = DEFAULT_CLIP_X0, inpaint: Inpainting | None = None, progress: bool = False,
                   callback: Callback | None = None, **cond: Any) -> SampleResult:
    """Re-style real samples ``x0 [B, D, T]`` by denoising them under new labels ``cond`` (e.g. ``style=``, ``content=``).

    SDEdit (Meng et al. 2021): noise ``x0`` to the level ``t0`` (a fraction of the chain in
    [0, 1], or an int timestep) with Eq. 7, then denoise from there with ``sampler``. Larger
    ``t0`` keeps less of the source. ``sampling_steps`` counts DDIM steps over the *whole*
    chain, so a partial chain takes proportionally fewer; DDPM always walks every step from ``t0``.

    With ``source`` (the source's labels, e.g. ``dict(style=s, content=c)``) the sample is
    instead DDIM-inverted under the source labels up to ``t0`` (deterministic, ``sampler="ddim"``)
    and regenerated under the target labels: with ``t0=1.0`` and the same labels it reconstructs
    (``refine`` as in ``Diffusion.ddim_invert``). One sample ``x0 [1, D, T]`` with labels for B
    rows is inverted once and regenerated B times (the inversion is deterministic, so B copies
    would only repeat it). ``transfer`` does this for a clip with a trained run. Taught in
    notebooks/06, section 5.
    """
    start = diffusion.start_step(t0)
    if sampler == "ddpm":
        if source is not None:
            raise SmlibError("inversion-based transfer (source=...) needs sampler='ddim'")
        x_t = diffusion.q_sample(x0, start, noise, generator)
        return diffusion._ddpm_loop(model, x_t, start, "beta", clip_x0, generator, progress, callback, cond, inpaint)
    if sampler != "ddim":
        raise SmlibError(f"sampler must be 'ddim' or 'ddpm', got {sampler!r}")
    grid = diffusion.timestep_grid(max(1, round(sampling_steps * (start + 1) / diffusion.num_timesteps)), start)
    if source is not None:
        x_t = diffusion.ddim_invert(model, x0, timesteps=grid, refine=refine, progress=progress, **source)
        rows = next((len(v) for v in cond.values() if isinstance(v, Tensor) and v.dim() == 1), len(x_t))
        if len(x_t) == 1 and rows > 1:
            x_t = x_t.expand(rows, *x_t.shape[1:]).contiguous()
    else:
        x_t = diffusion.q_sample(x0, start, noise, generator)
    return diffusion.ddim_sample(model, x_T=x_t, timesteps=grid, eta=eta, generator=generator, clip_x0=clip_x0,
                                 inpaint=inpaint, progress=progress, callback=callback, **cond)


@torch.no_grad()
def transfer(run: Run, clip: Any, style: Any, t0: float = 0.5, *, method: str = "sdedit",
             content: str | int | None = None, source_style: str | int | None = None,
             source_content: str | int | None = None, sampling_steps: int = 50, guidance: float = 0.0,
             keep_root: bool = True, root_guidance: float = 0.0, keep_contacts: bool = False, seed: int = 0,
             window: int = LONG_WINDOW, overlap: int = LONG_OVERLAP, join_span: int = JOIN_SPAN,
             familiarity: Familiarity | None = None, clip_x0: Any = DEFAULT_CLIP_X0, floor: bool = True) -> np.ndarray:
    """Re-style one real clip (of any length) into every style in ``style``: ``[len(style), T, 132]``.

    A clip longer than ``window`` frames is transferred in overlapping windows of about that
    length, as ``generate_long`` generates: each window's first ``overlap`` frames are held to
    the previous window's result (``Inpainting``), and the jolt where they meet the new frames is
    smoothed (``smooth_joins``) in what the model changed of the clip, not in the clip itself
    (the source is continuous, and its own quick changes are not a jolt to remove). The model
    never sees a span much longer than it was trained on, and a long take keeps its timing like
    a short one.

    Args:
        clip: a BVH path or a ``Motion`` (read by ``clips.read_clip``: any rate, CMU names, any bone
            lengths) or features ``[T, 132]`` at 30 fps.
        style: the target style(s): names, ids or ``"all"``.
        t0: how far into the chain, a fraction in [0, 1]: 0 keeps the pose, 1 regenerates it.
        method: ``"sdedit"`` (noise the clip to ``t0`` with fresh noise, then DDIM-denoise under
            the new labels; Meng et al. 2021) or ``"inversion"`` (deterministic DDIM inversion under
            the clip's own labels up to ``t0``, then regenerate under the new ones). The paper poses
            transfer and synthesis as one problem but gives no procedure; these are the standard two.
        content: the content label to generate (default: the clip's own).
        source_style, source_content: the clip's labels when its file name does not tell them.
        keep_root: keep the source's ground path and facing exactly (default); False lets the
            model's root head re-time and re-path the clip.
        root_guidance: the ``RootGuidance`` scale towards the source's root steps (0: off).
        keep_contacts: give the result the source's foot contacts (so the foot clean-up pins the
            feet where the source's were).
        floor: stand the result on the floor (``postprocess.place_on_floor``; default).
        familiarity: a ``Familiarity`` of the run's data: warns when the clip lies far from it.
    """
    if method not in METHODS:
        raise SmlibError(f"unknown transfer method {method!r}; choose from {', '.join(METHODS)}")
    features, named_style, named_content = load_clip(clip)
    check_length(run, len(features))
    if familiarity is not None:
        familiarity.check(run, features, str(clip) if isinstance(clip, (str, Path)) else "the clip")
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
    device, B = run.device, len(style_ids)
    x0, _ = run.encode(features)  # [1, D, T]
    cond = dict(style=torch.as_tensor(style_ids, device=device),
                content=torch.full((B,), target_content, dtype=torch.long, device=device))
    source = None
    if method == "inversion":  # inverted once, under the clip's own labels, then regenerated B times
        source = dict(style=torch.tensor([named_style], device=device),
                      content=torch.tensor([named_content if named_content is not None else target_content],
                                           device=device))
    else:
        x0 = x0.expand(B, -1, -1).contiguous()
    noise = torch.randn((B, *x0.shape[1:]), generator=torch.Generator().manual_seed(int(seed))).to(device)
    target = path_steps(run, root_of(features)[None]) if root_guidance else None  # [1, 4, T-1]: every row's
    generator = torch.Generator(device=device).manual_seed(int(seed) + 1)  # the held frames' noise
    pieces, starts = [], transfer_windows(len(features), window, overlap, 2 * run.config.model.time_multiple)
    for k, (start, stop) in enumerate(starts):
        frames = slice(start, stop)
        inpaint = None
        if k:  # the frames this window shares with the clip so far are known: the previous result's
            held = starts[k - 1][1] - start
            known = torch.zeros((B, x0.shape[1], stop - start), dtype=x0.dtype, device=device)
            known[..., :held] = previous[..., start - starts[k - 1][0]:]
            inpaint = Inpainting(known, _frame_mask(stop - start, held, 0, known))
        window_target = None if target is None else target[..., start:stop - 1]
        model = _guided_model(run, guidance, window_target, root_guidance)
        result = style_transfer(run.diffusion, model, x0[..., frames], t0, sampler="ddim",
                                sampling_steps=sampling_steps, source=source, noise=noise[..., frames],
                                inpaint=inpaint, generator=generator, clip_x0=clip_x0, **cond)
        if inpaint is None:
            pieces.append(run.decode(result))
        else:  # the source is continuous: smooth the join in what the model changed of it
            kept = x0[..., frames].expand(B, -1, -1)
            result.x0 = kept + smooth_joins(result.x0 - kept, inpaint.mask, join_span)
            pieces.append(_join_window(pieces, run.decode(result), held, join_span))
        previous = result.x0
    out = np.concatenate(pieces, axis=1)
    if keep_root:
        out = with_root(out, np.repeat(root_of(features)[None], B, 0))
    if keep_contacts:
        out[..., CONTACT_CHANNELS] = features[None, :, CONTACT_CHANNELS]
    return place_on_floor(out) if floor else out


# ----------------------------------------------------------------------------------- paths
def _is_number_row(line: str) -> bool:
    try:
        [float(cell) for cell in line.split(",")]
    except ValueError:
        return False
    return True


def read_path(path: Any) -> np.ndarray:
    """A root path ``[T, 2 | 3]`` (x, z and optionally yaw in radians) from a BVH (its root is used),
    a ``.npy`` / ``.csv`` file of those columns, or an array.

    SmlibError for fewer than 2 frames, NaN or infinite values, or a jump: a step more than 10
    times the median step and longer than 5 units (a teleport, not a path).
    """
    where = str(path) if isinstance(path, (str, Path)) else "path"
    if isinstance(path, (str, Path)):
        file = Path(path)
        if not file.is_file():
            raise DataError(f"{file}: no such file (expected a BVH, .npy or .csv path of x, z[, yaw] per frame)")
        if file.suffix.lower() == ".bvh":
            features, _, _ = load_clip(file)
            values = root_of(features)[:, [0, 2, 3]]
        elif file.suffix.lower() == ".npy":
            values = np.load(file, allow_pickle=False)
        elif file.suffix.lower() == ".csv":
            text = file.read_text().strip().splitlines()
            has_header = bool(text) and not _is_number_row(text[0])
            try:
                values = np.loadtxt(text[1:] if has_header else text, delimiter=",", ndmin=2)
            except ValueError as error:
                raise DataError(f"{file}: not a CSV of numbers ({error})") from None
        else:
            raise DataError(f"{file}: unknown path file type {file.suffix!r}; expected .bvh, .npy or .csv")
    else:
        values = np.asarray(path, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] not in (2, 3):
        raise DataError(f"{where}: path of shape {values.shape}; expected [T, 2] (x, z) or [T, 3] (x, z, yaw)")
    if len(values) < 2:
        raise DataError(f"{where}: a path needs at least 2 frames, got {len(values)}")
    bad = np.flatnonzero(~np.isfinite(values).all(axis=1))
    if len(bad):
        raise DataError(f"{where}: frame {bad[0]} holds NaN or infinite values; expected finite x, z[, yaw]")
    steps = np.linalg.norm(np.diff(values[:, :2], axis=0), axis=1)
    jump = np.flatnonzero((steps > 5.0) & (steps > 10 * max(np.median(steps), 1e-6)))
    if len(jump):
        raise DataError(f"{where}: jumps {steps[jump[0]]:.1f} units between frames {jump[0]} and "
                        f"{jump[0] + 1}; expected a continuous path (median step {np.median(steps):.2f})")
    return values


def path_root(path: np.ndarray, height: float) -> np.ndarray:
    """A raw root ``[T, 4]`` (x, y, z, yaw) walking ``path [T, 2 | 3]`` at ``height``.

    Without a yaw column the body faces its direction of travel (``atan2(dx, dz)``, the features'
    yaw convention), smoothed over a few frames, holding the last facing where it stands still.
    """
    x, z = path[:, 0], path[:, 1]
    if path.shape[1] == 3:
        yaw = wrap_angle(path[:, 2])
    else:
        dx, dz = np.gradient(x), np.gradient(z)
        moving = np.hypot(dx, dz) > 1e-3
        angle = np.arctan2(dx, dz)
        if not moving.any():
            angle[:] = 0.0
        else:  # hold the facing through still frames, from the nearest moving frame before (or after)
            index = np.where(moving, np.arange(len(x)), 0)
            np.maximum.accumulate(index, out=index)
            index[: np.argmax(moving)] = np.argmax(moving)
            angle = angle[index]
        from scipy.ndimage import gaussian_filter1d

        unwrapped = gaussian_filter1d(np.unwrap(angle), 2.0, mode="nearest")
        yaw = wrap_angle(unwrapped)
    return np.stack([x, np.full_like(x, height), z, yaw], axis=1)


@torch.no_grad()
def follow_path(run: Run, path: Any, style: Any = "neutral", content: Any = "walk", *, n: int = 1,
                sampling_steps: int = 50, root_guidance: float = 0.0, guidance: float = 0.0, seed: int = 0,
                keep_path: bool = True, final_timestep: int = FINAL_TIMESTEP,
                clip_x0: Any = DEFAULT_CLIP_X0, floor: bool = True) -> np.ndarray:
    """Clips ``[n, T, 132]`` of ``style`` and ``content`` walking ``path`` (see ``read_path``).

    The pose is generated from noise under the labels; the result's ground path and facing are
    the path itself, its height the model's. ``root_guidance > 0`` steers the pose with
    ``RootGuidance`` towards the path's steps; it is off by default because on drawn paths it
    shook the walk far more than it saved in skating (decision D14); the foot clean-up
    (``postprocess.remove_foot_skating``) is what pins the feet. ``T`` is the path's length. ``keep_path=False`` returns the root the model's head
    gives instead (how closely the guidance steered it).
    """
    values = read_path(path)
    check_length(run, len(values), "the path")
    (style_id,) = parse_labels(style, STYLES, "style")
    (content_id,) = parse_labels(content, CONTENTS, "content")
    height = float(run.normalizer.mean[ROOT_CHANNELS.start + 1])  # the training clips' mean root height
    root = np.repeat(path_root(values, height)[None], n, 0)
    device = run.device
    x_T = torch.randn((n, run.n_diffused, len(values)), generator=torch.Generator().manual_seed(int(seed))).to(device)
    model = _guided_model(run, guidance, path_steps(run, root), root_guidance)
    result = run.diffusion.ddim_sample(model, x_T=x_T, sampling_steps=sampling_steps, clip_x0=clip_x0,
                                       final_timestep=final_timestep,
                                       style=torch.full((n,), style_id, device=device),
                                       content=torch.full((n,), content_id, device=device))
    out = with_root(run.decode(result), root) if keep_path else run.decode(result)
    return place_on_floor(out) if floor else out


# ----------------------------------------------------------------------------------- joins
def _fade(n: int, span: int, like: Tensor) -> Tensor:
    """``1 - smoothstep(j / span)`` for ``j = 1..n``: 1 at the join, 0 from ``span`` frames on."""
    u = (torch.arange(1, n + 1, dtype=like.dtype, device=like.device) / span).clamp(max=1)
    return 1 - u * u * (3 - 2 * u)


def smooth_joins(x: Tensor, frame_mask: Tensor, span: int = JOIN_SPAN) -> Tensor:
    """Make a sample continuous where its known frames meet its generated ones: ``[B, D, T]``.

    A replacement-inpainted sample copies the known frames exactly, but the model's frames next
    to them start from a slightly different pose and speed, and the join shows as a jolt. At
    each join the generated frames get an offset that fades out over ``min(span, gap + 1)``
    frames: the difference between the known edge frame and the generated frames' backward
    extrapolation (position), plus, growing with the distance, the difference of their steps
    (velocity), so both agree at the join (the idea of inertialisation blending in games).
    ``frame_mask [T]`` (or anything reshaping to it) is 1 on known frames, which stay as they are.
    """
    known = (frame_mask.reshape(-1) > 0.5).tolist()
    out = x.clone()
    T = len(known)
    edges = [t for t in range(T - 1) if known[t] != known[t + 1]]
    for t in edges:
        if known[t]:  # known run ends at t, generated frames start at t + 1
            first, direction = t + 1, 1
        else:  # generated frames end at t, known run starts at t + 1
            first, direction = t, -1
        edge = first - direction
        gap = 0
        while 0 <= first + direction * gap < T and not known[first + direction * gap]:
            gap += 1
        frames = first + direction * torch.arange(gap, device=x.device)
        g0 = x[..., first]
        g1 = x[..., first + direction] if gap > 1 else g0
        k0 = x[..., edge]
        position = k0 - (2 * g0 - g1)
        if 0 <= edge - direction < T and known[edge - direction]:
            velocity = (k0 - x[..., edge - direction]) - (g1 - g0)
        else:  # a single known frame tells no velocity: keep the generated one
            velocity = torch.zeros_like(k0)
        steps = torch.arange(1, gap + 1, dtype=x.dtype, device=x.device)
        offset = (position[..., None] + velocity[..., None] * steps) * _fade(gap, min(span, gap + 1), x)
        out[..., frames] += offset
    return out


def smooth_root_joins(root: np.ndarray, frame_mask: Any, span: int = JOIN_SPAN) -> np.ndarray:
    """``smooth_joins`` for a root path ``[B, T, 4]`` (x, height, z, yaw; the yaw unwrapped first)."""
    unwrapped = np.array(root, dtype=np.float64)
    unwrapped[..., 3] = np.unwrap(unwrapped[..., 3], axis=-1)
    smooth = smooth_joins(torch.from_numpy(unwrapped.transpose(0, 2, 1)), torch.as_tensor(frame_mask), span)
    out = smooth.numpy().transpose(0, 2, 1)
    out[..., 3] = wrap_angle(out[..., 3])
    return out


# ----------------------------------------------------------------------------------- in-betweening
def _frame_mask(n_frames: int, keep_start: int, keep_end: int, like: Tensor) -> Tensor:
    mask = torch.zeros(1, 1, n_frames, dtype=like.dtype, device=like.device)
    mask[..., :keep_start] = 1
    if keep_end:
        mask[..., n_frames - keep_end:] = 1
    return mask


def _join_roots(generated: np.ndarray, source: np.ndarray, keep_start: int, keep_end: int) -> np.ndarray:
    """The generated root ``[B, T, 4]`` between the kept frames, moved and turned so it meets the
    source's root at both joins: the path is anchored at the last kept start frame and turned to
    its facing, and what it misses at the first kept end frame is spread over the frames between
    along a smoothstep (no jolt in speed at either join)."""
    out = np.array(generated, dtype=np.float64)
    T = out.shape[1]
    a, b = keep_start - 1, T - keep_end  # the last kept frame before the gap, the first after it
    steps = np.diff(out, axis=1)
    steps[..., 3] = wrap_angle(steps[..., 3])
    turn = wrap_angle(source[a, 3] - out[:, a, 3])  # [B]: the generated facing onto the source's
    steps[..., [0, 2]] = turn_ground(steps[..., [0, 2]], turn)
    gap = np.cumsum(steps[:, a:b], axis=1)  # [B, b - a, 4] displacement from frame a
    start = source[None, a]
    if keep_end:
        end = source[None, b]
        miss = end - (start + gap[:, -1])
        miss[..., 3] = wrap_angle(miss[..., 3])
        u = np.arange(1, b - a + 1) / (b - a)
        gap = gap + miss[:, None] * (u * u * (3 - 2 * u))[None, :, None]
    out[:, a + 1 : b + 1] = start[:, None] + gap
    out[..., 3] = wrap_angle(out[..., 3])
    out[:, : keep_start] = source[None, :keep_start]
    if keep_end:
        out[:, T - keep_end:] = source[None, T - keep_end:]
    return out


@torch.no_grad()
def inbetween(run: Run, clip: Any, keep_start: int, keep_end: int, style: Any = None, content: Any = None, *,
              n: int = 1, sampling_steps: int = 50, resample: int = 0, guidance: float = 0.0, seed: int = 0,
              join_span: int = JOIN_SPAN, final_timestep: int = FINAL_TIMESTEP,
              clip_x0: Any = DEFAULT_CLIP_X0, floor: bool = True) -> np.ndarray:
    """Fill the frames between a clip's first ``keep_start`` and last ``keep_end`` frames: ``[n, T, 132]``.

    The kept frames are known to the sampler (``Inpainting`` over whole frames, RePaint's
    ``resample`` optional) and are the source's exactly in the result; the frames between are
    generated in ``style`` (default the clip's own), made continuous with the kept ones
    (``smooth_joins`` over ``join_span`` frames), and their root joins the source's at both ends
    (``_join_roots``). The chain ends at ``final_timestep`` like ``ddim_sample``'s (D15).
    """
    features, named_style, named_content = load_clip(clip)
    T = len(features)
    check_length(run, T)
    if keep_start < 1 or keep_end < 0 or keep_start + keep_end >= T:
        raise SmlibError(f"keep_start={keep_start} and keep_end={keep_end} leave no frame to fill in a clip of "
                         f"{T} frames; expected keep_start >= 1, keep_end >= 0 and keep_start + keep_end < {T}")
    style_id = parse_labels(style, STYLES, "style")[0] if style is not None else named_style
    content_id = parse_labels(content, CONTENTS, "content")[0] if content is not None else named_content
    if style_id is None or content_id is None:
        raise SmlibError("the clip's labels are unknown: pass style= and content= (e.g. 'neutral', 'walk')")
    device = run.device
    x0, _ = run.encode(features)
    known = x0.expand(n, -1, -1).contiguous()
    inpaint = Inpainting(known, _frame_mask(T, keep_start, keep_end, known), resample)
    x_T = torch.randn(known.shape, generator=torch.Generator().manual_seed(int(seed))).to(device)
    model = _guided_model(run, guidance, None, 0.0)
    generator = torch.Generator(device=device).manual_seed(int(seed) + 1)
    result = run.diffusion.ddim_sample(model, x_T=x_T, sampling_steps=sampling_steps, clip_x0=clip_x0,
                                       inpaint=inpaint, generator=generator, final_timestep=final_timestep,
                                       style=torch.full((n,), style_id, device=device),
                                       content=torch.full((n,), content_id, device=device))
    result.x0 = smooth_joins(result.x0, inpaint.mask, join_span)
    out = run.decode(result)
    root = _join_roots(root_of(out), root_of(features), keep_start, keep_end)
    out[..., ROOT_CHANNELS] = smooth_root_joins(root, inpaint.mask.cpu(), join_span)
    kept = np.r_[0:keep_start, T - keep_end:T]
    out[:, kept] = features[kept]
    return place_on_floor(out, fixed=inpaint.mask.reshape(-1).cpu().numpy() > 0.5) if floor else out


# ----------------------------------------------------------------------------------- long clips
def transfer_windows(n_frames: int, window: int = LONG_WINDOW, overlap: int = LONG_OVERLAP,
                     shortest: int = 1) -> list[tuple[int, int]]:
    """``(start, stop)`` frames of the windows a clip of ``n_frames`` is transferred in.

    One window when the clip is at most ``window`` long; else windows of ``window`` frames, each
    starting ``overlap`` frames before the previous one's end, the last one ending on the clip's
    last frame and at least ``shortest`` long (it then overlaps its neighbour by more).
    """
    if not 0 < overlap < window:
        raise SmlibError(f"overlap={overlap}; expected 0 < overlap < window ({window})")
    if n_frames <= window:
        return [(0, n_frames)]
    spans, stop = [(0, window)], window
    while stop < n_frames:
        start = stop - overlap
        stop = min(start + window, n_frames)
        start = min(start, max(stop - shortest, 0))
        spans.append((start, stop))
    return spans


def _join_window(pieces: list[np.ndarray], raw: np.ndarray, overlap: int, join_span: int) -> np.ndarray:
    """The new frames of a window ``raw [B, L, 132]`` whose first ``overlap`` frames repeat the clip so
    far's last: its root continued from the clip's (``_continue_root``) and smoothed across the join."""
    joined = _continue_root(pieces, raw, overlap)
    before = np.concatenate(pieces, axis=1)[:, -overlap:]
    root = np.concatenate([root_of(before), root_of(joined)[:, overlap:]], axis=1)
    known = np.r_[np.ones(overlap), np.zeros(raw.shape[1] - overlap)]
    joined[:, overlap:, ROOT_CHANNELS] = smooth_root_joins(root, known, join_span)[:, overlap:]
    return joined[:, overlap:]


@dataclass
class LongClip:
    """What ``generate_long`` returns: the clips and where the windows were joined."""

    features: np.ndarray  # [n, T, 132]
    seams: list[int]  # first frame of each window after the first


@torch.no_grad()
def generate_long(run: Run, style: Any, content: Any, n_frames: int, *, n: int = 1, window: int = LONG_WINDOW,
                  overlap: int = LONG_OVERLAP, sampling_steps: int = 50, resample: int = 0, seed: int = 0,
                  trim: int = 4, join_span: int = JOIN_SPAN, final_timestep: int = FINAL_TIMESTEP,
                  clip_x0: Any = DEFAULT_CLIP_X0, floor: bool = True) -> LongClip:
    """Clips of any length by outpainting: ``window``-frame pieces, each one's first ``overlap``
    frames held to the previous piece's last (``Inpainting``), the root integrated across them.

    One window at a time keeps self-attention to the span it was trained near; the overlap
    carries pose and velocity across each join and ``smooth_joins`` removes what is left of the
    jolt, so the seams do not show (``metrics.seam_jitter``; ``benchmarks/bench_editing.py``).
    The last ``trim`` frames of every window but the last are dropped before the next one
    continues: a window's edge frames are the least sure the model makes.
    """
    check_length(run, int(n_frames), "the clip")
    check_length(run, int(window), "the window")
    if not 0 < overlap < window:
        raise SmlibError(f"overlap={overlap}; expected 0 < overlap < window ({window})")
    if not 0 <= trim < window - overlap:
        raise SmlibError(f"trim={trim}; expected 0 <= trim < window - overlap ({window - overlap})")
    (style_id,) = parse_labels(style, STYLES, "style")
    (content_id,) = parse_labels(content, CONTENTS, "content")
    device = run.device
    cond = dict(style=torch.full((n,), style_id, device=device), content=torch.full((n,), content_id, device=device))
    noise = torch.Generator().manual_seed(int(seed))
    generator = torch.Generator(device=device).manual_seed(int(seed) + 1)
    pieces, seams, previous = [], [], None
    done = 0
    while done < n_frames:
        length = window if previous is None else min(window, overlap + n_frames - done)
        length = max(length, 2 * run.config.model.time_multiple)
        x_T = torch.randn((n, run.n_diffused, length), generator=noise).to(device)
        inpaint = None
        if previous is not None:
            known = torch.zeros_like(x_T)
            known[..., :overlap] = previous[..., -overlap:]
            inpaint = Inpainting(known, _frame_mask(length, overlap, 0, known), resample)
        result = run.diffusion.ddim_sample(run.model, x_T=x_T, sampling_steps=sampling_steps, clip_x0=clip_x0,
                                           inpaint=inpaint, generator=generator, final_timestep=final_timestep,
                                           **cond)
        if inpaint is not None:
            result.x0 = smooth_joins(result.x0, inpaint.mask, join_span)
        raw = run.decode(result)
        new = length if previous is None else length - overlap
        keep = length if done + new >= n_frames else length - trim  # a window's last frames are its worst
        if previous is None:
            pieces.append(raw[:, :keep])
            done = keep
        else:
            pieces.append(_join_window(pieces, raw[:, :keep], overlap, join_span))
            seams.append(done)
            done += keep - overlap
        previous = result.x0[..., :keep]
    features = np.concatenate(pieces, axis=1)[:, :n_frames]
    return LongClip(place_on_floor(features) if floor else features, [s for s in seams if s < n_frames])


def _continue_root(pieces: list[np.ndarray], raw: np.ndarray, overlap: int) -> np.ndarray:
    """``raw``'s root moved and turned so its last overlap frame lands on the clip so far's last frame."""
    so_far = np.concatenate(pieces, axis=1)
    anchor, start = root_of(so_far)[:, -1], root_of(raw)[:, overlap - 1]
    turn = wrap_angle(anchor[:, 3] - start[:, 3])  # [n]
    out = np.array(raw)
    root = root_of(out).copy()
    # turning the facing by `turn` turns the path's world vectors the same way
    ground = turn_ground(root[..., [0, 2]] - start[:, None, [0, 2]], turn)
    root[..., 0], root[..., 2] = ground[..., 0] + anchor[:, None, 0], ground[..., 1] + anchor[:, None, 2]
    root[..., 1] += anchor[:, None, 1] - start[:, None, 1]
    root[..., 3] = wrap_angle(root[..., 3] + turn[:, None])
    out[..., ROOT_CHANNELS] = root
    return out
