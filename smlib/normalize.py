"""Per-channel z-scores of the 128 motion channels: ``Normalizer``.

The reference (pipeline section 4) z-scores every motion channel with the mean and population
std over every frame of every training window. ``Normalizer`` does the same, with two
documented changes: a floor on the std (``DEFAULT_STD_FLOOR``) and a mask of the channels that
never move (``constant``; their z-score is always 0, so the diffusion leaves them out).
It also owns the unit of the root-velocity head (``root_velocity_std``) and the integration of
per-frame root steps back into a trajectory (``integrate_root``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch

from smlib.errors import DataError
from smlib.layout import N_MOTION, N_ROTATION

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
