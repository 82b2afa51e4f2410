"""The Xia style dataset: clip names and labels, windows, the split, normalisation, the Dataset.

Pipeline (reference_pipeline sections 1, 3, 4):

1. every BVH ``style_contentIndex_take.bvh`` becomes a whole clip of raw features ``[T, 132]``
   (``smlib.features.motion_to_features`` at 30 fps);
2. the clips are split into training and held-out clips (``reference_split`` / ``holdout_split``);
3. each clip is cut into overlapping 32-frame windows (``make_windows``);
4. a ``Normalizer`` fit on the training windows maps the 128 motion channels to z-scores;
5. ``XiaDataset`` serves ``{x [128, T], contacts [4, T], style, content}`` for training.

``prepare`` runs steps 1-4 once and stores the result in a ``.npz`` (``PreparedData``);
``load_dataset`` caches it by a hash of the input files.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import tempfile
import zipfile
from collections import Counter
from dataclasses import dataclass
from functools import partial
from pathlib import Path, PurePosixPath
from typing import Any, Iterator, NamedTuple, Sequence, TypeVar

import numpy as np
import torch
from tqdm import tqdm

from smlib import config
from smlib.download import REST_FILE, is_clip_file
from smlib.errors import BVHError, DataError

# ----------------------------------------------------------------------------------------------
# Names and labels

#: Style labels in the reference order (label = position).
STYLES = ("angry", "childlike", "depressed", "neutral", "old", "proud", "sexy", "strutting")
#: Content class labels (label = position). The file's content index maps to one of these.
CONTENTS = ("walk", "run", "jump", "kick", "punch", "trans")

#: File content index (1..28) -> full motion name; the class is the part before the first "_".
CONTENT_FULL_NAMES = {
    1: "walk_s1", 2: "walk_s2", 3: "walk_lturn_s1", 4: "walk_rturn_s1", 5: "walk_lturn_l1",
    6: "walk_lturn_l2", 7: "walk_l1", 8: "walk_l2", 9: "walk_rturn_s2", 10: "walk_lturn_s2",
    11: "walk_rturn_l1", 12: "walk_lturn_l3",
    13: "run_run", 14: "run_lturn", 15: "run_rturn",
    16: "jump_1", 17: "jump_2",
    18: "punch_r", 19: "punch_l", 20: "punch_qr", 21: "punch_ql",
    22: "kick_l", 23: "kick_r",
    24: "trans_jump2walk", 25: "trans_walk2jump", 26: "trans_punch2kick", 27: "trans_walk2punch",
    28: "trans_run2jump",
}
#: File content index (1..28) -> content class name, e.g. ``CONTENT_OF_INDEX[13] == "run"``.
CONTENT_OF_INDEX = {index: name.split("_")[0] for index, name in CONTENT_FULL_NAMES.items()}

#: The reference puts the first clips of each (style, content class) into its test split.
TEST_QUOTA = {"walk": 3, "run": 1, "jump": 1, "kick": 1, "punch": 1, "trans": 0}

# Feature layout (smlib.features): 124 quaternion channels, root x, y, z, yaw, 4 foot contacts.
N_ROTATION = 124
N_MOTION = 128
N_FEATURES = 132
WINDOW = 32
STEP = 8


class ClipName(NamedTuple):
    """The parts of ``style_contentIndex_take.bvh``: ``angry_13_000.bvh`` is an angry run."""

    style: str
    content_index: int  # 1..28, see CONTENT_FULL_NAMES
    content: str  # the class: walk, run, jump, kick, punch or trans
    take: int

    @property
    def style_label(self) -> int:
        return STYLES.index(self.style)

    @property
    def content_label(self) -> int:
        return CONTENTS.index(self.content)


def style_index(name: str) -> int:
    """Label of a style name: ``style_index("old") == 4``."""
    if name not in STYLES:
        raise DataError(f"unknown style {name!r}; expected one of {', '.join(STYLES)}")
    return STYLES.index(name)


def content_index(name: str) -> int:
    """Label of a content class name: ``content_index("kick") == 3`` (not the file's index)."""
    if name not in CONTENTS:
        raise DataError(f"unknown content {name!r}; expected one of {', '.join(CONTENTS)}")
    return CONTENTS.index(name)


def parse_clip_name(path: str | os.PathLike) -> ClipName:
    """Split ``.../style_contentIndex_take.bvh`` into its labelled parts; DataError if mis-named."""
    name = Path(path).name
    expected = "expected style_contentIndex_take.bvh, e.g. angry_13_000.bvh"
    parts = name[: -len(".bvh")].split("_") if name.endswith(".bvh") else []
    if len(parts) != 3 or not parts[1].isdigit() or not parts[2].isdigit():
        raise DataError(f"{path}: file name {name!r} does not follow the Xia pattern; {expected}")
    style, index, take = parts[0], int(parts[1]), int(parts[2])
    if style not in STYLES:
        raise DataError(f"{path}: unknown style {style!r}; expected one of {', '.join(STYLES)}")
    if index not in CONTENT_OF_INDEX:
        listing = ", ".join(f"{i} {n}" for i, n in CONTENT_FULL_NAMES.items())
        raise DataError(f"{path}: unknown content index {index}; expected 1..28: {listing}")
    return ClipName(style, index, CONTENT_OF_INDEX[index], take)


def list_clips(folder: str | os.PathLike) -> list[Path]:
    """The clip files of a BVH folder in sorted order (``rest.bvh`` and hidden files skipped)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: no such folder. {_HOW_TO_GET_DATA}")
    paths = sorted(p for p in folder.glob("*.bvh") if is_clip_file(p.name))
    if not paths:
        raise DataError(f"{folder}: no .bvh files in this folder. {_HOW_TO_GET_DATA}")
    for path in paths:
        parse_clip_name(path)
    return paths


# ----------------------------------------------------------------------------------------------
# Windows and padding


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


def pad_clip(clip: np.ndarray) -> np.ndarray:
    """Mirror-pad a whole clip ``[N, C]`` to ``max(4 * (N // 4) + 4, 12)`` frames, as the reference.

    This always adds 1 to 4 frames (more for clips under 12), so the length is a multiple of 4.
    """
    n_frames = len(clip)
    if n_frames == 0:
        raise DataError(f"pad_clip expects a clip [N, C] with N >= 1, got shape {clip.shape}")
    total = max(4 * (n_frames // 4) + 4, 12)
    left = (total - n_frames + 1) // 2
    return clip[_mirror(np.arange(total) - left, n_frames)]


# ----------------------------------------------------------------------------------------------
# Splits

PathLike = TypeVar("PathLike", str, os.PathLike)
SPLIT_RULES = ("auto", "reference", "rotation")


def _sorted_clips(names: Sequence[PathLike]) -> list[tuple[PathLike, ClipName]]:
    kept = [name for name in names if Path(name).name != REST_FILE]
    return [(name, parse_clip_name(name)) for name in sorted(kept, key=lambda n: Path(n).name)]


def reference_split(names: Sequence[PathLike]) -> tuple[list[PathLike], list[PathLike]]:
    """The reference's ``(test, train)`` split of clip names, each in sorted order.

    Per style, the first 3 walk clips and the first run, jump, kick and punch clip (sorted by
    name) are test clips; everything else, trans included, is training data. ``rest.bvh`` is
    skipped. On the full 572-file release this gives 56 test and 516 training clips.
    """
    taken: Counter[tuple[str, str]] = Counter()
    test, train = [], []
    for name, clip in _sorted_clips(names):
        key = (clip.style, clip.content)
        if taken[key] < TEST_QUOTA[clip.content]:
            taken[key] += 1
            test.append(name)
        else:
            train.append(name)
    return test, train


def _rotation_split(clips: list[tuple[PathLike, ClipName]]) -> set[int]:
    """Indices held out by the rotation rule (see ``holdout_split``)."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, (_, clip) in enumerate(clips):
        groups.setdefault((clip.style, clip.content), []).append(i)
    styles = sorted({clip.style for _, clip in clips}, key=STYLES.index)
    single = {content for (_, content), members in groups.items() if len(members) == 1}
    single = sorted(single, key=CONTENTS.index)
    heldout = set()
    for (style, content), members in groups.items():
        if len(members) > 1:
            heldout.add(members[-1])
        elif styles.index(style) % len(single) == single.index(content):
            heldout.add(members[0])
    return heldout


def choose_split_rule(names: Sequence[PathLike], rule: str = "auto") -> str:
    """Resolve ``"auto"``: ``"reference"`` when the reference split trains on every content class
    it holds out (the full release), else ``"rotation"`` (the 56-file subset)."""
    if rule not in SPLIT_RULES:
        raise DataError(f"unknown split rule {rule!r}; expected one of {', '.join(SPLIT_RULES)}")
    if rule != "auto":
        return rule
    test, train = reference_split(names)
    trained = {parse_clip_name(n).content for n in train}
    return "reference" if {parse_clip_name(n).content for n in test} <= trained else "rotation"


def holdout_split(
    names: Sequence[PathLike], rule: str = "auto"
) -> tuple[list[PathLike], list[PathLike]]:
    """Split clip names into ``(heldout, train)``, each sorted, for honest evaluation.

    Held-out clips are whole clips, so no held-out window shares a frame with a training window.

    - ``"reference"``: held-out = the reference test split (``reference_split``). Right for the
      full release, where the other 516 clips train.
    - ``"rotation"``: for the 56-file public subset, which *is* the reference test split (the
      reference rule would leave nothing to train on). Every (style, content) group with several
      takes holds out its last take (walk take 002 of every style); contents with one clip per
      style hold out the clip of every m-th style, rotating (m = the number of such contents), so
      every content class has held-out clips and every style keeps most contents for training.
      On the subset: walk 002 of all 8 styles, run {angry, old}, jump {childlike, proud},
      kick {depressed, sexy}, punch {neutral, strutting}: 16 held-out and 40 training clips.
      Those 8 non-walk (style, content) pairs are never seen in training.
    - ``"auto"``: see ``choose_split_rule``.
    """
    rule = choose_split_rule(names, rule)
    if rule == "reference":
        return reference_split(names)
    clips = _sorted_clips(names)
    heldout = _rotation_split(clips)
    return (
        [name for i, (name, _) in enumerate(clips) if i in heldout],
        [name for i, (name, _) in enumerate(clips) if i not in heldout],
    )


# ----------------------------------------------------------------------------------------------
# Normalisation

#: Default floor on the per-channel std, in quaternion units: 0.01 is about 1.1 degrees of
#: rotation. Measured on the 56-file subset (rotation split, 40 training clips): the 104 moving
#: rotation channels have stds from 1e-5 to 0.55 (median 0.024), 26 of them below 0.01 (finger,
#: lower-back, neck joints). Max |z| over the held-out windows: 11.2 with the reference's 1e-9,
#: 8.6 with 0.01 (at most 4.4 on the floored channels).
DEFAULT_STD_FLOOR = 1e-2
REFERENCE_STD_FLOOR = 1e-9

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def _like(values: np.ndarray, reference: Array) -> Array:
    """numpy statistics as the array type, dtype (and device) of ``reference``."""
    if isinstance(reference, torch.Tensor):
        return torch.as_tensor(values, dtype=reference.dtype, device=reference.device)
    return values.astype(np.result_type(reference.dtype, np.float32))


def _concat(parts: list[Array], axis: int) -> Array:
    if isinstance(parts[0], torch.Tensor):
        return torch.cat(parts, dim=axis)
    return np.concatenate(parts, axis=axis)


def _wrap_angle(a: Array) -> Array:
    """Angles wrapped to (-pi, pi] (numpy or torch)."""
    return np.pi - (np.pi - a) % (2 * np.pi)


def _unit_quaternions(x: Array) -> Array:
    """Renormalise the 31 joint-major quaternions in channels 0..123 of ``x [..., 128, T]``."""
    rotations = x[..., :N_ROTATION, :]
    quats = rotations.reshape(*x.shape[:-2], N_ROTATION // 4, 4, x.shape[-1])
    if isinstance(x, torch.Tensor):
        norm = torch.linalg.vector_norm(quats, dim=-2, keepdim=True).clamp_min(1e-12)
    else:
        norm = np.maximum(np.linalg.norm(quats, axis=-2, keepdims=True), 1e-12)
    return _concat([(quats / norm).reshape(rotations.shape), x[..., N_ROTATION:, :]], axis=-2)


@dataclass
class Normalizer:
    """Per-channel z-scores of the 128 motion channels (124 quaternion + root x, y, z, yaw).

    ``mean`` and ``std`` are the mean and population std (ddof=0) over every frame of every
    training window, padded and overlapping frames included as the reference does. ``std`` is
    floored at ``std_floor``. The reference only replaces zero stds by 1e-9
    (``REFERENCE_STD_FLOOR``), so a joint that turns by a hundredth of a degree gets the same
    unit variance as a swinging arm, and its unseen clips get large z-scores;
    ``DEFAULT_STD_FLOOR`` stops amplifying motion below about a degree. ``constant`` marks the
    channels whose training values never change (identity joints: their z-score is always 0);
    ``active`` lists the other rotation channels, the ones the diffusion model sees.

    ``root_velocity_std`` is the spread of the root's per-frame steps (x, y, z, wrapped yaw):
    the unit of the root-velocity head (``root_velocity``, ``integrate_root``).
    """

    mean: np.ndarray  # [128] float64
    std: np.ndarray  # [128] float64, floored
    constant: np.ndarray  # [128] bool
    std_floor: float = DEFAULT_STD_FLOOR
    root_velocity_std: np.ndarray | None = None  # [4] float64

    @classmethod
    def fit(cls, windows: np.ndarray, std_floor: float = DEFAULT_STD_FLOOR) -> Normalizer:
        """Statistics of raw training windows ``[K, T, 132]`` (or ``[K, T, 128]``)."""
        if windows.ndim != 3 or windows.shape[-1] < N_MOTION or len(windows) == 0:
            raise DataError(f"Normalizer.fit expects windows [K, T, 132]; got {windows.shape}")
        frames = windows[..., :N_MOTION].reshape(-1, N_MOTION).astype(np.float64)
        constant = frames.max(axis=0) == frames.min(axis=0)
        std = np.maximum(frames.std(axis=0), std_floor)
        steps = np.diff(windows[..., N_ROTATION:N_MOTION].astype(np.float64), axis=1)
        steps[..., 3] = _wrap_angle(steps[..., 3])
        step_std = np.maximum(steps.reshape(-1, 4).std(axis=0), 1e-6)
        return cls(frames.mean(axis=0), std, constant, float(std_floor), step_std)

    def __repr__(self) -> str:
        return (f"Normalizer({len(self.active)} active rotation channels, "
                f"{int(self.constant.sum())} constant, std_floor={self.std_floor:g})")

    @property
    def active(self) -> np.ndarray:
        """Indices of the non-constant rotation channels among 0..123 (104 on the Xia data)."""
        return np.flatnonzero(~self.constant[:N_ROTATION])

    def normalize(self, x: Array) -> Array:
        """Raw ``[..., 128, T]`` -> z-scores ``[..., 128, T]`` (numpy or torch)."""
        return (x - _like(self.mean, x)[:, None]) / _like(self.std, x)[:, None]

    def denormalize(self, z: Array) -> Array:
        """Z-scores ``[..., 128, T]`` -> raw ``[..., 128, T]`` with unit quaternions."""
        return _unit_quaternions(z * _like(self.std, z)[:, None] + _like(self.mean, z)[:, None])

    def split(self, x: Array) -> tuple[Array, Array]:
        """Normalised ``[B, 128, T]`` -> (active rotations ``[B, C, T]``, root ``[B, 4, T]``)."""
        return x[..., self.active, :], x[..., N_ROTATION:N_MOTION, :]

    def merge(
        self, rot: Array, root: Array, contacts: Array | None = None, contact_threshold: float = 0.0
    ) -> Array:
        """Inverse of ``split`` and ``normalize``: raw features ``[B, T, 132]``.

        Constant channels get their training value back and quaternions are renormalised.
        ``contacts [B, 4, T]`` are taken as *logits*: 1 where ``> contact_threshold`` (0), which
        also keeps 0/1 labels; pass ``contact_threshold=0.5`` for probabilities. None -> zeros.
        """
        shape = (*rot.shape[:-2], N_MOTION, rot.shape[-1])
        if isinstance(rot, torch.Tensor):
            z = rot.new_zeros(shape)
            z[..., torch.as_tensor(self.active, device=rot.device), :] = rot
        else:
            z = np.zeros(shape, dtype=np.result_type(rot.dtype, root.dtype))
            z[..., self.active, :] = rot
        z[..., N_ROTATION:, :] = root
        motion = self.denormalize(z)
        feet = motion[..., :4, :] * 0  # zeros of motion's type, dtype and device
        if contacts is not None:
            feet = feet + (contacts > contact_threshold)
        joined = _concat([motion, feet], axis=-2)  # [B, 132, T]
        if isinstance(joined, torch.Tensor):
            return joined.transpose(-1, -2)
        return np.swapaxes(joined, -1, -2)

    def _root_stats(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std ``[4, 1]`` of the root channels, on ``like``'s device and dtype."""
        return tuple(torch.as_tensor(a[N_ROTATION:, None], dtype=like.dtype, device=like.device)
                     for a in (self.mean, self.std))

    def _root_raw(self, root: torch.Tensor) -> torch.Tensor:
        mean, std = self._root_stats(root)
        return root * std + mean

    def _step_std(self, like: torch.Tensor) -> torch.Tensor:
        if self.root_velocity_std is None:
            raise DataError("this Normalizer has no root_velocity_std; refit it with Normalizer.fit")
        return torch.as_tensor(self.root_velocity_std, dtype=like.dtype, device=like.device)[:, None]

    def root_velocity(self, root: torch.Tensor) -> torch.Tensor:
        """Normalised root ``[B, 4, T]`` -> its per-frame steps ``[B, 4, T - 1]`` in units of
        ``root_velocity_std`` (the yaw step wrapped to (-pi, pi]). Torch, differentiable."""
        steps = self._root_raw(root).diff(dim=-1)
        steps = torch.cat([steps[:, :3], _wrap_angle(steps[:, 3:])], dim=1)
        return steps / self._step_std(steps)

    def integrate_root(self, root: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
        """A smooth normalised root ``[B, 4, T]``: the path of ``velocity`` (``[B, 4, T - 1]``
        steps, as ``root_velocity`` gives) placed at the mean position of ``root`` ``[B, 4, T]``.

        Absolute position and facing cannot be seen in the rotations, so a head that regresses
        them frame by frame adds independent per-frame errors, and real root motion is smooth to
        a few thousandths of its spread. The path carries the motion; ``root`` only its place.
        The yaw is placed by its circular mean and wrapped to (-pi, pi].
        """
        raw = self._root_raw(root)
        steps = velocity * self._step_std(velocity)
        path = torch.cat([torch.zeros_like(steps[..., :1]), steps.cumsum(dim=-1)], dim=-1)
        offset = (raw - path).mean(dim=-1, keepdim=True)
        yaw = raw[:, 3:] - path[:, 3:]
        offset_yaw = torch.atan2(yaw.sin().mean(-1, keepdim=True), yaw.cos().mean(-1, keepdim=True))
        placed = path + torch.cat([offset[:, :3], offset_yaw], dim=1)
        placed = torch.cat([placed[:, :3], _wrap_angle(placed[:, 3:])], dim=1)
        mean, std = self._root_stats(root)
        return (placed - mean) / std

    def to_dict(self) -> dict[str, np.ndarray]:
        """Plain arrays, as stored in checkpoints and the prepared ``.npz``."""
        values = {
            "mean": self.mean,
            "std": self.std,
            "constant": self.constant,
            "std_floor": np.asarray(self.std_floor),
        }
        if self.root_velocity_std is not None:
            values["root_velocity_std"] = self.root_velocity_std
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Normalizer:
        step_std = values.get("root_velocity_std")
        return cls(
            mean=np.asarray(values["mean"], np.float64),
            std=np.asarray(values["std"], np.float64),
            constant=np.asarray(values["constant"], bool),
            std_floor=float(np.asarray(values["std_floor"])),
            root_velocity_std=None if step_std is None else np.asarray(step_std, np.float64),
        )


# ----------------------------------------------------------------------------------------------
# Windows with labels, the Dataset and the loader


@dataclass
class WindowSet:
    """Raw windows with their labels; ``clips[i]`` indexes ``PreparedData.clip_names``."""

    windows: np.ndarray  # [K, 32, 132] float64 raw features
    styles: np.ndarray  # [K] int64
    contents: np.ndarray  # [K] int64
    clips: np.ndarray  # [K] int64

    def __len__(self) -> int:
        return len(self.windows)

    def __repr__(self) -> str:
        return f"WindowSet({len(self)} windows of shape {tuple(self.windows.shape[1:])})"


_WINDOW_FIELDS = ("windows", "styles", "contents", "clips")


QUATERNION_SIGNS = ("continuous", "as_is")


def continuous_quaternion_signs(features: np.ndarray) -> np.ndarray:
    """Choose each quaternion's sign (q and -q are one rotation) in windows ``[..., T, 128|132]``.

    Per window and joint: every frame on the same hemisphere as the previous one, then the
    whole track flipped if its mean ``w`` is negative. The reference keeps the signs its Euler
    conversion gives (0-18 flips per clip, B17); a flip is a jump of up to 2 in every channel
    that the denoiser's temporal filters would smear into garbage rotations, and it makes the
    channel statistics bimodal (root ``w``: std 0.55 as is). Rotations are unchanged.
    """
    from smlib.postprocess import fix_quaternion_signs  # here: postprocess is the higher layer

    features = np.array(features, dtype=np.float64)
    quats = fix_quaternion_signs(features[..., :N_ROTATION].reshape(*features.shape[:-1], N_ROTATION // 4, 4))
    quats *= np.where(quats[..., 0].sum(axis=-2, keepdims=True) < 0, -1.0, 1.0)[..., None]
    features[..., :N_ROTATION] = quats.reshape(*features.shape[:-1], N_ROTATION)
    return features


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
    if quaternion_signs == "continuous":
        windows = continuous_quaternion_signs(windows)
    return WindowSet(windows, styles[owner], contents[owner], owner)


class XiaDataset(torch.utils.data.Dataset):
    """Training items ``{x [128, T] z-scores, contacts [4, T] 0/1, style, content}``.

    Everything is normalised once up front, so ``__getitem__`` only indexes tensors.
    """

    def __init__(self, windows: WindowSet, normalizer: Normalizer):
        raw = torch.from_numpy(windows.windows.transpose(0, 2, 1).copy())  # [K, 132, T]
        self.x = normalizer.normalize(raw[:, :N_MOTION]).float()
        self.contacts = raw[:, N_MOTION:].float()
        self.styles = torch.from_numpy(windows.styles.astype(np.int64))
        self.contents = torch.from_numpy(windows.contents.astype(np.int64))
        self.normalizer = normalizer

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {
            "x": self.x[i],
            "contacts": self.contacts[i],
            "style": self.styles[i],
            "content": self.contents[i],
        }


def make_loader(
    dataset: torch.utils.data.Dataset,
    batch_size: int,
    seed: int,
    shuffle: bool = True,
    drop_last: bool = True,
) -> torch.utils.data.DataLoader:
    """A DataLoader that draws a new order every epoch, the same sequence for the same seed.

    Iterate it once per epoch (or use ``forever``); ``itertools.cycle`` would replay the first
    epoch's batches for ever (reference bug B12).
    """
    if drop_last and batch_size > len(dataset):
        raise DataError(
            f"batch_size {batch_size} is larger than the dataset ({len(dataset)} items), so "
            "drop_last=True would give no batch; use a smaller batch or drop_last=False"
        )
    generator = torch.Generator().manual_seed(seed)
    return torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=shuffle, drop_last=drop_last, generator=generator
    )


def forever(loader: torch.utils.data.DataLoader) -> Iterator[Any]:
    """Batches epoch after epoch, reshuffled each epoch (unlike ``itertools.cycle``)."""
    while True:
        yield from loader


# ----------------------------------------------------------------------------------------------
# Preparing, caching and loading

FORMAT_VERSION = 2  # 2: windows with continuous quaternion signs
_HOW_TO_GET_DATA = (
    "Get the 56-file public subset with `python data_scripts/get_xia.py --dest DIR` (the same as "
    "`python -m smlib.download --dest DIR`) and set SMLIB_DATA=DIR; for the full release add "
    "`--zip mocap_xia.zip`, or pass the zip itself to `python -m smlib prepare --data`."
)


@dataclass
class PreparedData:
    """Everything training and evaluation need, as stored in the prepared ``.npz``."""

    clip_names: list[str]  # file stems, sorted
    clips: list[np.ndarray]  # whole clips [T_i, 132], unpadded raw features
    clip_styles: np.ndarray  # [n] int64
    clip_contents: np.ndarray  # [n] int64
    clip_heldout: np.ndarray  # [n] bool
    train: WindowSet
    heldout: WindowSet
    normalizer: Normalizer
    split_rule: str
    data_hash: str  # sha256 over the sorted input file names and bytes
    source: str = ""  # name of the folder / zip it came from
    quaternion_signs: str = "continuous"  # how the windows' quaternion signs were chosen
    format_version: int = FORMAT_VERSION

    @classmethod
    def from_clips(
        cls,
        names: Sequence[str],
        clips: Sequence[np.ndarray],
        *,
        split: str = "auto",
        std_floor: float = DEFAULT_STD_FLOOR,
        data_hash: str = "",
        source: str = "",
        quaternion_signs: str = "continuous",
    ) -> PreparedData:
        """Split, window and normalise whole clips ``[T_i, 132]`` named ``style_index_take``.

        ``clips`` keep the reference features exactly; the windows get continuous quaternion
        signs unless ``quaternion_signs="as_is"`` (see ``continuous_quaternion_signs``).
        """
        if len(names) != len(clips):
            raise DataError(f"{len(names)} names for {len(clips)} clips")
        stems = [Path(n).stem for n in names]
        order = sorted(range(len(stems)), key=lambda i: stems[i])
        stems, clips = [stems[i] for i in order], [np.asarray(clips[i], np.float64) for i in order]
        for stem, clip in zip(stems, clips):
            if clip.ndim != 2 or clip.shape[1] != N_FEATURES or len(clip) == 0:
                raise DataError(f"{stem}: expected features [T, {N_FEATURES}], got {clip.shape}")
        if len(set(stems)) != len(stems):
            twice = sorted(s for s, n in Counter(stems).items() if n > 1)
            raise DataError(f"clip names must be unique; repeated: {', '.join(twice)}")
        files = [f"{s}.bvh" for s in stems]
        parsed = [parse_clip_name(f) for f in files]
        rule = choose_split_rule(files, split)
        heldout_names, train_names = holdout_split(files, rule)
        if not train_names or not heldout_names:
            raise DataError(
                f"too few clips: {len(stems)} clip(s) give {len(train_names)} training and "
                f"{len(heldout_names)} held-out clips under the {rule!r} split; the data needs "
                "clips of several styles and contents (the 56-file subset or the full release)"
            )
        held = {Path(n).stem for n in heldout_names}
        styles = np.array([p.style_label for p in parsed], np.int64)
        contents = np.array([p.content_label for p in parsed], np.int64)
        is_held = np.array([s in held for s in stems])
        train = window_clips(clips, styles, contents, np.flatnonzero(~is_held), quaternion_signs)
        heldout = window_clips(clips, styles, contents, np.flatnonzero(is_held), quaternion_signs)
        normalizer = Normalizer.fit(train.windows, std_floor)
        return cls(
            clip_names=stems, clips=clips, clip_styles=styles, clip_contents=contents,
            clip_heldout=is_held, train=train, heldout=heldout, normalizer=normalizer,
            split_rule=rule, data_hash=data_hash, source=source, quaternion_signs=quaternion_signs,
        )

    def __repr__(self) -> str:
        return (f"PreparedData({len(self.clip_names)} clips, {len(self.train)} train / "
                f"{len(self.heldout)} held-out windows, split {self.split_rule!r})")

    def dataset(self, split: str = "train") -> XiaDataset:
        """The ``XiaDataset`` of the ``"train"`` or ``"heldout"`` windows."""
        if split not in ("train", "heldout"):
            raise DataError(f"unknown split {split!r}; expected 'train' or 'heldout'")
        return XiaDataset(getattr(self, split), self.normalizer)

    def counts(self) -> dict[str, dict[str, int]]:
        """Per split: number of clips, windows, and windows per content class."""
        result = {}
        for split, held in (("train", False), ("heldout", True)):
            windows: WindowSet = getattr(self, split)
            row = {"clips": int((self.clip_heldout == held).sum()), "windows": len(windows)}
            row |= {c: int((windows.contents == i).sum()) for i, c in enumerate(CONTENTS)}
            result[split] = row
        return result

    def summary(self) -> str:
        """A small table of the per-split counts."""
        header = ["split", "clips", "windows", *CONTENTS]
        title = (
            f"{len(self.clip_names)} clips from {self.source or 'memory'}, split rule "
            f"{self.split_rule!r}, {len(self.normalizer.active)} active rotation channels, "
            f"std floor {self.normalizer.std_floor:g}"
        )
        lines = [title, " ".join(f"{h:>8}" for h in header)]
        for split, row in self.counts().items():
            lines.append(" ".join(f"{v:>8}" for v in [split, *row.values()]))
        return "\n".join(lines)

    def save(self, path: str | os.PathLike) -> Path:
        """Write an ``.npz`` (no pickles) atomically: a temporary file, then ``os.replace``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, np.ndarray] = {
            "format_version": np.asarray(self.format_version),
            "data_hash": np.asarray(self.data_hash),
            "split_rule": np.asarray(self.split_rule),
            "source": np.asarray(self.source),
            "quaternion_signs": np.asarray(self.quaternion_signs),
            "clip_names": np.asarray(self.clip_names),
            "clip_lengths": np.array([len(c) for c in self.clips], np.int64),
            "clip_features": np.concatenate(self.clips),
            "clip_styles": self.clip_styles,
            "clip_contents": self.clip_contents,
            "clip_heldout": self.clip_heldout,
        }
        for split in ("train", "heldout"):
            for key, value in vars(getattr(self, split)).items():
                arrays[f"{split}_{key}"] = value
        arrays |= {f"normalizer_{k}": v for k, v in self.normalizer.to_dict().items()}
        partial_file = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        try:
            with open(partial_file, "wb") as handle:
                np.savez(handle, **arrays)
            os.replace(partial_file, path)
        finally:
            partial_file.unlink(missing_ok=True)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> PreparedData:
        """Read a prepared ``.npz``; DataError if it is corrupt or from another format version."""
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {key: npz[key] for key in npz.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise DataError(f"{path}: not a readable prepared .npz ({error})") from None
        version = int(arrays.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise DataError(
                f"{path}: prepared with format version {version}, this smlib reads version "
                f"{FORMAT_VERSION}; rerun `python -m smlib prepare`"
            )
        try:
            sets = {
                split: WindowSet(*(arrays[f"{split}_{k}"] for k in _WINDOW_FIELDS))
                for split in ("train", "heldout")
            }
            stats = {k: arrays[f"normalizer_{k}"] for k in ("mean", "std", "constant", "std_floor",
                                                           "root_velocity_std")}
            clips = np.split(arrays["clip_features"], np.cumsum(arrays["clip_lengths"])[:-1])
            return cls(
                clip_names=[str(n) for n in arrays["clip_names"]], clips=clips,
                clip_styles=arrays["clip_styles"], clip_contents=arrays["clip_contents"],
                clip_heldout=arrays["clip_heldout"].astype(bool), train=sets["train"],
                heldout=sets["heldout"], normalizer=Normalizer.from_dict(stats),
                split_rule=str(arrays["split_rule"]), data_hash=str(arrays["data_hash"]),
                source=str(arrays["source"]), quaternion_signs=str(arrays["quaternion_signs"]),
                format_version=version,
            )
        except KeyError as error:
            raise DataError(f"{path}: prepared .npz lacks the array {error}") from None


def _input_files(src: Path) -> list[tuple[str, Any]]:
    """``(file name, reader of its bytes)`` for the clips of a folder or zip, sorted by name."""
    if src.is_dir():
        return [(p.name, p.read_bytes) for p in list_clips(src)]
    try:
        with zipfile.ZipFile(src) as archive:
            members = [m for m in archive.namelist() if is_clip_file(m)]
    except zipfile.BadZipFile:
        raise DataError(f"{src}: not a readable zip file") from None
    by_name = {PurePosixPath(m).name: m for m in members}
    if not by_name:
        raise DataError(f"{src}: no .bvh files in this zip. {_HOW_TO_GET_DATA}")
    if len(by_name) < len(members):
        raise DataError(f"{src}: two .bvh members share a file name; expected unique clip names")
    for name in by_name:
        try:
            parse_clip_name(name)
        except DataError as error:
            raise DataError(f"{src}: {error}") from None
    return [(name, partial(_read_member, src, by_name[name])) for name in sorted(by_name)]


def _read_member(src: Path, member: str) -> bytes:
    with zipfile.ZipFile(src) as archive:
        return archive.read(member)


def _hash_file(digest: Any, name: str, content: bytes) -> None:
    digest.update(f"{name}\0{len(content)}\0".encode())
    digest.update(content)


def data_hash(src: str | os.PathLike) -> str:
    """sha256 over the sorted clip file names and their bytes (a folder and its zip agree)."""
    digest = hashlib.sha256()
    for name, read in _input_files(_existing(src)):
        _hash_file(digest, name, read())
    return digest.hexdigest()


def _existing(src: str | os.PathLike) -> Path:
    src = Path(src).expanduser()
    if not src.exists():
        raise DataError(f"{src}: no such file or folder. {_HOW_TO_GET_DATA}")
    if src.is_file() and src.suffix not in (".zip", ".npz"):
        raise DataError(f"{src}: expected a folder of .bvh files, a .zip or a prepared .npz")
    return src


def _is_npz(src: Path) -> bool:
    return src.is_file() and src.suffix == ".npz"


def _read_features(src: Path, progress: bool) -> tuple[list[str], list[np.ndarray], str]:
    """Features ``[T, 132]`` of every clip in a folder or zip, plus the inputs' hash."""
    from smlib.bvh import read_bvh
    from smlib.features import motion_to_features

    digest = hashlib.sha256()
    names, clips = [], []
    files = _input_files(src)
    with tempfile.TemporaryDirectory() as scratch:
        for name, read in tqdm(files, desc=f"reading {src.name}", disable=not progress):
            content = read()
            _hash_file(digest, name, content)
            if src.is_dir():
                clips.append(motion_to_features(read_bvh(src / name), downsample=4))
            else:  # the reader wants a file: unpack the zip member, blame the zip on error
                path = Path(scratch) / name
                path.write_bytes(content)
                try:
                    clips.append(motion_to_features(read_bvh(path), downsample=4))
                except BVHError as error:
                    message = str(error).split(": ", 1)[-1]
                    raise BVHError(f"{src}:{name}", message, error.line) from None
                path.unlink()
            names.append(name)
    return names, clips, digest.hexdigest()


def prepare(
    src: str | os.PathLike,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    *,
    split: str = "auto",
    std_floor: float = DEFAULT_STD_FLOOR,
    quaternion_signs: str = "continuous",
) -> PreparedData:
    """Build ``PreparedData`` from a BVH folder, ``mocap_xia.zip`` or an existing ``.npz``.

    Writes it to ``out`` when given. A ``.npz`` source is loaded as it is (its split and
    normaliser were fixed when it was prepared).
    """
    src = _existing(src)
    if _is_npz(src):
        data = PreparedData.load(src)
    else:
        names, clips, digest = _read_features(src, progress)
        data = PreparedData.from_clips(
            names, clips, split=split, std_floor=std_floor, data_hash=digest, source=src.name,
            quaternion_signs=quaternion_signs,
        )
    if out is not None:
        data.save(out)
    return data


def load_dataset(
    path: str | os.PathLike | None = None,
    *,
    split: str = "auto",
    std_floor: float = DEFAULT_STD_FLOOR,
    quaternion_signs: str = "continuous",
    progress: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> PreparedData:
    """Prepared data from a folder, zip or ``.npz`` (default: ``ensure_xia()``).

    Folders and zips are prepared once and cached as ``<cache_dir>/<hash>-<settings>.npz``
    (default ``~/.cache/smlib/prepared``); new or changed input files give a new hash and so a
    rebuild.
    """
    src = _existing(ensure_xia() if path is None else path)
    if _is_npz(src):
        return PreparedData.load(src)
    if split not in SPLIT_RULES:
        raise DataError(f"unknown split rule {split!r}; expected one of {', '.join(SPLIT_RULES)}")
    if quaternion_signs not in QUATERNION_SIGNS:
        raise DataError(f"quaternion_signs={quaternion_signs!r}; expected one of {QUATERNION_SIGNS}")
    digest = data_hash(src)
    folder = Path(cache_dir) if cache_dir is not None else config.DEFAULT_CACHE / "prepared"
    signs = "" if quaternion_signs == "continuous" else f"-{quaternion_signs}"
    cached = folder / f"{digest[:20]}-{split}-floor{std_floor:g}{signs}-v{FORMAT_VERSION}.npz"
    if cached.exists():
        try:
            data = PreparedData.load(cached)
            if data.data_hash == digest:
                return data
        except DataError:
            pass  # stale or damaged cache: rebuild it
    return prepare(src, cached, progress, split=split, std_floor=std_floor,
                   quaternion_signs=quaternion_signs)


def ensure_xia(dest: str | os.PathLike | None = None) -> Path:
    """The Xia data: ``dest`` if given, else ``SMLIB_DATA``, else the cached 56-file subset.

    The subset is downloaded (``smlib.download``) into ``dest`` or ``~/.cache/smlib/xia/bvh`` when
    absent; ``SMLIB_DATA`` is used as it is and must exist.
    """
    if dest is None and config.data_dir() is not None:
        path = config.data_dir()
        if not path.exists():
            raise DataError(f"SMLIB_DATA={path}: no such file or folder. {_HOW_TO_GET_DATA}")
        if path.is_dir():
            list_clips(path)
        return path
    from smlib import download

    folder = Path(dest).expanduser() if dest is not None else config.DEFAULT_CACHE / "xia" / "bvh"
    if all((folder / name).is_file() for name in download.checksums()):
        return folder
    try:
        return download.download_subset(folder)
    except DataError as error:
        raise DataError(f"{error}\n{_HOW_TO_GET_DATA}") from None


# ----------------------------------------------------------------------------------------------
# CLI: python -m smlib prepare


def add_cli_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--data",
        help="BVH folder, mocap_xia.zip or prepared .npz "
        "(default: $SMLIB_DATA, else the downloaded 56-file subset)",
    )
    parser.add_argument(
        "--out", help="the .npz to write (default: the cache, ~/.cache/smlib/prepared/)"
    )
    parser.add_argument("--split", choices=SPLIT_RULES, default="auto", help="held-out rule")
    parser.add_argument(
        "--std-floor",
        type=float,
        default=DEFAULT_STD_FLOOR,
        help=f"floor on the per-channel stds (reference: {REFERENCE_STD_FLOOR:g})",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def cli_main(args: argparse.Namespace) -> int:
    src = args.data if args.data is not None else ensure_xia()
    settings = {"split": args.split, "std_floor": args.std_floor}
    if args.out is None:
        data = load_dataset(src, progress=not args.quiet, **settings)
    else:
        data = prepare(src, args.out, progress=not args.quiet, **settings)
    print(data.summary())
    if args.out is not None:
        print(f"wrote {args.out}")
    return 0
