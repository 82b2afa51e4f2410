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
from smlib.layout import N_MOTION, N_ROTATION, to_diffused

__all__ = [
    "DEFAULT_STD_FLOOR", "REFERENCE_STD_FLOOR", "Array", "wrap_angle", "turn_ground", "ROOT_FRAMES", "root_steps",
    "Normalizer",
]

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


def wrap_angle(a: Array) -> Array:
    """Angles wrapped to (-pi, pi] (numpy or torch)."""
    return np.pi - (np.pi - a) % (2 * np.pi)


def turn_ground(ground: np.ndarray, turn: np.ndarray) -> np.ndarray:
    """Ground vectors ``[B, T, 2]`` (x, z) turned by ``turn [B]`` radians of yaw (yaw = atan2(f_x, f_z)):
    turning a root's facing by ``turn`` turns its path's world vectors this way."""
    cos, sin = np.cos(turn)[:, None], np.sin(turn)[:, None]
    return np.stack([ground[..., 0] * cos + ground[..., 1] * sin, -ground[..., 0] * sin + ground[..., 1] * cos], -1)


def _unit_quaternions(x: Array) -> Array:
    """Renormalise the 31 joint-major quaternions in channels 0..123 of ``x [..., 128, T]``."""
    rotations = x[..., :N_ROTATION, :]
    quats = rotations.reshape(*x.shape[:-2], N_ROTATION // 4, 4, x.shape[-1])
    if isinstance(x, torch.Tensor):
        norm = torch.linalg.vector_norm(quats, dim=-2, keepdim=True).clamp_min(1e-12)
    else:
        norm = np.maximum(np.linalg.norm(quats, axis=-2, keepdims=True), 1e-12)
    return _concat([(quats / norm).reshape(rotations.shape), x[..., N_ROTATION:, :]], axis=-2)


ROOT_FRAMES = ("world", "local")


def _to_local(steps: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """World steps ``[B, 3, N]`` (x, y, z) -> (forward, up, left) in the frame facing ``yaw [B, 1, N]``.

    Facing ``yaw`` means forward ``(sin yaw, 0, cos yaw)`` (the features' ``atan2(f_x, f_z)``) and
    left ``(cos yaw, 0, -sin yaw)``.
    """
    dx, dy, dz = steps[:, 0:1], steps[:, 1:2], steps[:, 2:3]
    sin, cos = yaw.sin(), yaw.cos()
    return torch.cat([dx * sin + dz * cos, dy, dx * cos - dz * sin], dim=1)


def _to_world(steps: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """The inverse of ``_to_local``."""
    forward, dy, left = steps[:, 0:1], steps[:, 1:2], steps[:, 2:3]
    sin, cos = yaw.sin(), yaw.cos()
    return torch.cat([forward * sin + left * cos, dy, forward * cos - left * sin], dim=1)


def root_steps(raw: torch.Tensor, frame: str = "world") -> torch.Tensor:
    """Per-frame steps ``[B, 4, T - 1]`` of a raw root ``[B, 4, T]`` (x, y, z, yaw).

    ``"world"``: the x, y, z and yaw steps (the yaw step wrapped to (-pi, pi]). ``"local"``: the
    position step from frame t - 1 to t expressed as (forward, up, left) of the body's facing at
    t - 1, then the yaw step: what the pose itself can tell (how fast, which way it turns).
    """
    if frame not in ROOT_FRAMES:
        raise DataError(f"root frame {frame!r}; expected one of {', '.join(ROOT_FRAMES)}")
    steps = raw.diff(dim=-1)
    turn = wrap_angle(steps[:, 3:])
    position = steps[:, :3] if frame == "world" else _to_local(steps[:, :3], raw[:, 3:, :-1])
    return torch.cat([position, turn], dim=1)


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

    The root-velocity head predicts the root's per-frame steps in one of two frames
    (``ModelConfig.root_frame``): ``"world"`` (x, y, z, yaw steps) or ``"local"`` (the step
    forward and to the left of where the body faces, the height step and the turn). The pose
    tells how fast the body moves forward and turns, but nothing in it says which world
    direction it faces, so only the local steps are observable (decision D13).
    ``root_velocity_std`` and ``local_velocity_std`` are the spreads of the steps in each frame:
    the head's units (``root_velocity``, ``integrate_root``).
    """

    mean: np.ndarray  # [128] float64
    std: np.ndarray  # [128] float64, floored
    constant: np.ndarray  # [128] bool
    std_floor: float = DEFAULT_STD_FLOOR
    root_velocity_std: np.ndarray | None = None  # [4] float64: world x, y, z, yaw steps
    local_velocity_std: np.ndarray | None = None  # [4] float64: forward, up, left, yaw steps

    @classmethod
    def fit(cls, windows: np.ndarray, std_floor: float = DEFAULT_STD_FLOOR) -> Normalizer:
        """Statistics of raw training windows ``[K, T, 132]`` (or ``[K, T, 128]``)."""
        if windows.ndim != 3 or windows.shape[-1] < N_MOTION or len(windows) == 0:
            raise DataError(f"Normalizer.fit expects windows [K, T, 132]; got {windows.shape}")
        frames = windows[..., :N_MOTION].reshape(-1, N_MOTION).astype(np.float64)
        constant = frames.max(axis=0) == frames.min(axis=0)
        std = np.maximum(frames.std(axis=0), std_floor)
        root = torch.from_numpy(np.ascontiguousarray(windows[..., N_ROTATION:N_MOTION].transpose(0, 2, 1), np.float64))
        spreads = [np.maximum(root_steps(root, frame).numpy().transpose(0, 2, 1).reshape(-1, 4).std(axis=0), 1e-6)
                   for frame in ROOT_FRAMES]
        return cls(frames.mean(axis=0), std, constant, float(std_floor), *spreads)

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

    def diffused_channels(self, x: torch.Tensor, multitask: bool) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised ``x [B, 128, T]`` -> (``x0 [B, D, T]``, what the diffusion acts on
        (``layout.to_diffused`` of ``split``), and the clean root ``[B, 4, T]``)."""
        rot, root = self.split(x)
        return to_diffused(rot, root, multitask), root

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

    def joint_rotations(self, rot: torch.Tensor, n_joints: int) -> torch.Tensor:
        """Raw (not renormalised) quaternions ``[B, T, n_joints, 4]`` of the first ``n_joints`` joints
        from active rotation z-scores ``[B, C, T]`` (those joints' channels must all be active)."""
        channels = np.arange(4 * n_joints)
        where = np.searchsorted(self.active, channels)
        if where.max() >= len(self.active) or not np.array_equal(self.active[where], channels):
            raise DataError(f"joints 0..{n_joints - 1} have constant channels; their rotations are not diffused")
        mean, std = (torch.as_tensor(a[channels, None], dtype=rot.dtype, device=rot.device) for a in (self.mean, self.std))
        raw = rot[:, torch.as_tensor(where, device=rot.device)] * std + mean  # [B, 4 J, T]
        return raw.transpose(1, 2).reshape(len(rot), rot.shape[-1], n_joints, 4)

    def _root_stats(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std ``[4, 1]`` of the root channels, on ``like``'s device and dtype."""
        return tuple(torch.as_tensor(a[N_ROTATION:, None], dtype=like.dtype, device=like.device)
                     for a in (self.mean, self.std))

    def root_raw(self, root: torch.Tensor) -> torch.Tensor:
        """Normalised root ``[B, 4, T]`` -> raw x, y, z, yaw."""
        mean, std = self._root_stats(root)
        return root * std + mean

    def root_normalized(self, raw: torch.Tensor) -> torch.Tensor:
        """Raw root x, y, z, yaw ``[B, 4, T]`` -> z-scores (the inverse of ``root_raw``)."""
        mean, std = self._root_stats(raw)
        return (raw - mean) / std

    def _step_std(self, like: torch.Tensor, frame: str) -> torch.Tensor:
        key = "root_velocity_std" if frame == "world" else "local_velocity_std"
        if getattr(self, key) is None:
            raise DataError(f"this Normalizer has no {key} ({frame} root steps); refit it with Normalizer.fit")
        spread = getattr(self, key)
        return torch.as_tensor(spread, dtype=like.dtype, device=like.device)[:, None]

    def root_velocity(self, root: torch.Tensor, frame: str = "world") -> torch.Tensor:
        """Normalised root ``[B, 4, T]`` -> its per-frame steps ``[B, 4, T - 1]`` in ``frame``
        (``root_steps``), in units of their training spread. Torch, differentiable."""
        steps = root_steps(self.root_raw(root), frame)
        return steps / self._step_std(steps, frame)

    def root_from_head(self, root: torch.Tensor, velocity: torch.Tensor | None, frame: str = "world") -> torch.Tensor:
        """The normalised root ``[B, 4, T]`` a root head gives: its steps ``velocity`` integrated
        (``integrate_root``) when it predicts them, else its per-frame output ``root`` as it is."""
        return root if velocity is None else self.integrate_root(root, velocity, frame)

    def integrate_root(self, root: torch.Tensor, velocity: torch.Tensor, frame: str = "world") -> torch.Tensor:
        """A smooth normalised root ``[B, 4, T]``: the path of ``velocity`` (``[B, 4, T - 1]``
        steps in ``frame``, as ``root_velocity`` gives) placed where ``root [B, 4, T]`` says.

        Absolute position and facing cannot be seen in the rotations, so a head that regresses
        them frame by frame adds independent per-frame errors, and real root motion is smooth to
        a few thousandths of its spread. The steps carry the motion; ``root`` only its place:
        the facing is turned to the circular mean of ``root``'s yaw minus the path's, then the
        position is shifted to the mean of ``root``'s. Taught in notebooks/03, section 7.
        """
        raw = self.root_raw(root)
        steps = velocity * self._step_std(velocity, frame)
        turned = torch.cat([torch.zeros_like(steps[:, 3:, :1]), steps[:, 3:].cumsum(dim=-1)], dim=-1)
        yaw_offset = raw[:, 3:] - turned
        yaw = turned + torch.atan2(yaw_offset.sin().mean(-1, keepdim=True), yaw_offset.cos().mean(-1, keepdim=True))
        if frame == "local":
            steps = torch.cat([_to_world(steps[:, :3], yaw[..., :-1]), steps[:, 3:]], dim=1)
        path = torch.cat([torch.zeros_like(steps[:, :3, :1]), steps[:, :3].cumsum(dim=-1)], dim=-1)
        path = path + (raw[:, :3] - path).mean(dim=-1, keepdim=True)
        return self.root_normalized(torch.cat([path, wrap_angle(yaw)], dim=1))

    def to_dict(self) -> dict[str, np.ndarray]:
        """Plain arrays, as stored in checkpoints and the prepared ``.npz``."""
        values = {
            "mean": self.mean,
            "std": self.std,
            "constant": self.constant,
            "std_floor": np.asarray(self.std_floor),
        }
        for key in ("root_velocity_std", "local_velocity_std"):
            if getattr(self, key) is not None:
                values[key] = getattr(self, key)
        return values

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> Normalizer:
        spreads = {key: None if values.get(key) is None else np.asarray(values[key], np.float64)
                   for key in ("root_velocity_std", "local_velocity_std")}
        return cls(
            mean=np.asarray(values["mean"], np.float64),
            std=np.asarray(values["std"], np.float64),
            constant=np.asarray(values["constant"], bool),
            std_floor=float(np.asarray(values["std_floor"])),
            **spreads,
        )
