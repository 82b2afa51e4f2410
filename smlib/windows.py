"""Cutting whole clips into the reference's overlapping 32-frame windows, with their labels.

The reference (pipeline section 3) slides a 32-frame window in steps of 8 over each clip, starting
8 frames *before* the first frame, and mirror-pads every slice that is shorter than 32 frames
(the first one, and tails of 24-31 frames). ``make_windows`` reproduces it exactly. Padded
windows carry a mirrored seam (a turn-around of every joint), so motion statistics such as
jitter must be measured on the unpadded ones (``WindowSet.padded``).

Training windows get sign-continuous quaternions (``continuous_quaternion_signs``): q and -q are
one rotation, and the reference's sign flips would be jumps of up to 2 in four channels.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from smlib.errors import DataError
from smlib.features import mirror_features
from smlib.layout import N_FEATURES, N_ROTATION
from smlib.rotations import fix_quaternion_signs

__all__ = [
    "WINDOW", "STEP", "QUATERNION_SIGNS", "count_windows", "window_slices", "make_windows", "padded_windows",
    "continuous_quaternion_signs", "WindowSet", "WINDOW_FIELDS", "window_clips", "crop_windows",
    "augmented_windows",
]

WINDOW = 32
STEP = 8
QUATERNION_SIGNS = ("continuous", "as_is")


def _mirror(positions: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Reflect positions into ``[0, length)`` like numpy ``pad(mode="symmetric")``.

    The edge frame repeats (``... x1 x0 | x0 x1 ... xL-1 | xL-1 ...``); the pattern is periodic
    with period ``2L``, so padding longer than the slice keeps bouncing between its ends.
    """
    folded = np.mod(positions, 2 * lengths)
    return np.where(folded < lengths, folded, 2 * lengths - 1 - folded)


def count_windows(n_frames: int, window: int = WINDOW, step: int = STEP) -> int:
    """How many windows ``make_windows`` cuts from ``n_frames``: ``1 + max(0, (N - 16) // 8)``."""
    return 1 + max(0, (n_frames - window + 2 * step) // step)


def window_slices(n_frames: int, window: int = WINDOW, step: int = STEP) -> np.ndarray:
    """``[K, 2]`` (start, stop) of the real frames inside each window (before padding).

    The reference starts at ``j = -step`` and takes frames ``[max(j, 0), j + window)`` until fewer
    than ``window - step`` frames remain after ``j``, so the first slice is only
    ``window - step`` frames long and gets mirrored on both sides.
    """
    starts = -step + step * np.arange(count_windows(n_frames, window, step))
    return np.stack([np.maximum(starts, 0), np.minimum(starts + window, n_frames)], axis=1)


def make_windows(clip: np.ndarray, window: int = WINDOW, step: int = STEP) -> np.ndarray:
    """Cut a clip ``[N, C]`` into the reference's overlapping windows ``[K, window, C]``.

    Short slices (the first one, and tails of ``window - step`` to ``window - 1`` frames) are
    mirror-padded, ``ceil`` of the missing frames on the left and ``floor`` on the right.
    """
    if clip.ndim != 2 or len(clip) == 0:
        raise DataError(f"make_windows expects a clip [N, C] with N >= 1, got shape {clip.shape}")
    slices = window_slices(len(clip), window, step)
    lengths = slices[:, 1:] - slices[:, :1]  # [K, 1]
    left = (window - lengths + 1) // 2
    frames = slices[:, :1] + _mirror(np.arange(window) - left, lengths)  # [K, window]
    return clip[frames]


def padded_windows(n_frames: int, window: int = WINDOW, step: int = STEP) -> np.ndarray:
    """``[K]`` bool: which of ``make_windows``' windows of an ``n_frames`` clip hold mirrored frames."""
    slices = window_slices(n_frames, window, step)
    return (slices[:, 1] - slices[:, 0]) < window


def continuous_quaternion_signs(features: np.ndarray) -> np.ndarray:
    """Choose each quaternion's sign (q and -q are one rotation) in windows ``[..., T, 128|132]``.

    Per window and joint: every frame on the same hemisphere as the previous one
    (``rotations.fix_quaternion_signs``), then the whole track flipped if its mean ``w`` is
    negative. The reference keeps the signs its Euler conversion gives (0-18 flips per clip,
    reference bug B19 in ``docs/reference.md``); a flip is a jump of up to 2 in every channel
    that the denoiser's temporal filters would smear into garbage rotations, and it makes the
    channel statistics bimodal (root ``w``: std 0.55 as is). Rotations are unchanged.
    """
    features = np.array(features, dtype=np.float64)
    shape = features.shape[:-1]
    quats = fix_quaternion_signs(features[..., :N_ROTATION].reshape(*shape, N_ROTATION // 4, 4))
    quats *= np.where(quats[..., 0].sum(axis=-2, keepdims=True) < 0, -1.0, 1.0)[..., None]
    features[..., :N_ROTATION] = quats.reshape(*shape, N_ROTATION)
    return features


@dataclass
class WindowSet:
    """Raw windows with their labels; ``clips[i]`` indexes ``PreparedData.clip_names``.

    ``padded[i]`` marks windows that hold mirrored frames (``padded_windows``); measure motion
    statistics on the others.
    """

    windows: np.ndarray  # [K, 32, 132] float64 raw features
    styles: np.ndarray  # [K] int64
    contents: np.ndarray  # [K] int64
    clips: np.ndarray  # [K] int64
    padded: np.ndarray = field(default=None)  # [K] bool; None -> all False

    def __post_init__(self) -> None:
        if self.padded is None:
            self.padded = np.zeros(len(self.windows), bool)
        self.padded = np.asarray(self.padded, bool)

    def __len__(self) -> int:
        return len(self.windows)

    def __repr__(self) -> str:
        return (f"WindowSet({len(self)} windows of shape {tuple(self.windows.shape[1:])}, "
                f"{int(self.padded.sum())} padded)")

    def subset(self, index: np.ndarray) -> WindowSet:
        """The windows at ``index`` (an int array or a bool mask)."""
        return WindowSet(self.windows[index], self.styles[index], self.contents[index], self.clips[index],
                         self.padded[index])

    def unpadded(self) -> WindowSet:
        """Only the windows without mirrored frames."""
        return self.subset(~self.padded)


WINDOW_FIELDS = ("windows", "styles", "contents", "clips", "padded")


def window_clips(
    clips: Sequence[np.ndarray], styles: np.ndarray, contents: np.ndarray, indices: np.ndarray,
    quaternion_signs: str = "continuous",
) -> WindowSet:
    """Windows of the clips ``indices`` (each ``[T_i, 132]``), labelled by their clip.

    ``quaternion_signs="continuous"`` applies ``continuous_quaternion_signs`` to each window;
    ``"as_is"`` keeps the reference's signs.
    """
    if quaternion_signs not in QUATERNION_SIGNS:
        raise DataError(f"quaternion_signs={quaternion_signs!r}; expected one of {QUATERNION_SIGNS}")
    parts = [make_windows(clips[i]) for i in indices]
    owner = np.repeat(np.asarray(indices, np.int64), [len(p) for p in parts])
    windows = np.concatenate(parts) if parts else np.zeros((0, WINDOW, N_FEATURES))
    padded = np.concatenate([padded_windows(len(clips[i])) for i in indices]) if parts else np.zeros(0, bool)
    if quaternion_signs == "continuous":
        windows = continuous_quaternion_signs(windows)
    return WindowSet(windows, styles[owner], contents[owner], owner, padded)


def crop_windows(clip: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """Every ``window``-frame slice of a clip ``[N, C]`` that lies inside it, one per start frame:
    ``[N - window + 1, window, C]`` (none if the clip is shorter than ``window``)."""
    if clip.ndim != 2:
        raise DataError(f"crop_windows expects a clip [N, C], got shape {clip.shape}")
    if len(clip) < window:
        return np.zeros((0, window, clip.shape[1]), clip.dtype)
    return np.lib.stride_tricks.sliding_window_view(clip, window, axis=0).transpose(0, 2, 1)


def augmented_windows(
    clips: Sequence[np.ndarray], styles: np.ndarray, contents: np.ndarray, indices: np.ndarray, *,
    crops: bool = False, mirror: bool = False, quaternion_signs: str = "continuous",
) -> WindowSet:
    """Training windows of the clips ``indices`` with the data augmentation levers of the recipe.

    ``crops=False, mirror=False`` is ``window_clips``. ``crops=True`` starts a window at every
    frame of a clip, not every 8th (``crop_windows``), and keeps the reference's padded edge
    windows, so short clips (under 32 frames) still count: a superset of ``window_clips``' windows.
    ``mirror=True`` adds the left/right mirror image of every window (``features.mirror_features``),
    labelled like the original (a mirrored style stays the same style).
    """
    base = window_clips(clips, styles, contents, indices, quaternion_signs)
    if crops:
        parts = [crop_windows(clips[i]) for i in indices]
        owner = np.repeat(np.asarray(indices, np.int64), [len(p) for p in parts])
        full = np.concatenate(parts) if parts else np.zeros((0, WINDOW, N_FEATURES))
        if quaternion_signs == "continuous":
            full = continuous_quaternion_signs(full)
        edges = base.subset(base.padded)
        base = WindowSet(np.concatenate([full, edges.windows]), np.concatenate([styles[owner], edges.styles]),
                         np.concatenate([contents[owner], edges.contents]), np.concatenate([owner, edges.clips]),
                         np.concatenate([np.zeros(len(full), bool), edges.padded]))
    if mirror:
        base = WindowSet(np.concatenate([base.windows, mirror_features(base.windows)]),
                         np.tile(base.styles, 2), np.tile(base.contents, 2), np.tile(base.clips, 2),
                         np.tile(base.padded, 2))
    return base
