"""The feature layout: which of the 132 channels hold what, and which channels are diffused.

One owner for these facts (``smlib.features`` computes the channels, ``smlib.normalize`` scales
them, ``smlib.runs`` turns model outputs back into them):

============  ======  ==========================================================================
channels      count   content
============  ======  ==========================================================================
0-123         124     31 unit quaternions (w, x, y, z), joint-major: channel ``4 j + k``;
                      joint 0 (the root) is facing-relative
124-126       3       root position x, y (height), z
127           1       root facing yaw in radians, in (-pi, pi]
128-131       4       foot contacts 0/1: left ankle, left toe, right ankle, right toe
============  ======  ==========================================================================

Channels 0-127 are the *motion* channels that get z-scored; the contacts stay 0/1.

**Which channels are diffused.** The multi-task model (paper section 3.3.1) diffuses only the
rotations that move (``Normalizer.active``, 104 of the 124 on the Xia data); a root head and a
contact head regress the rest. A model without heads (the DDPM and Findlay et al. baselines)
diffuses the 4 root channels as well, appended after the rotations: ``n_diffused`` and
``to_diffused`` / ``from_diffused`` are the one place that rule is written down.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np
import torch

__all__ = [
    "N_JOINTS", "N_ROTATION", "N_ROOT", "N_MOTION", "N_CONTACT", "N_FEATURES", "ROTATION_CHANNELS", "ROOT_CHANNELS",
    "POSITION_CHANNELS", "GROUND_CHANNELS", "YAW_CHANNEL", "CONTACT_CHANNELS", "Array", "n_diffused", "to_diffused",
    "from_diffused",
]

N_JOINTS = 31
N_ROTATION = 4 * N_JOINTS  # 124 quaternion channels
N_ROOT = 4  # root x, y, z, yaw
N_MOTION = N_ROTATION + N_ROOT  # 128: the z-scored channels
N_CONTACT = 4  # left ankle, left toe, right ankle, right toe
N_FEATURES = N_MOTION + N_CONTACT  # 132

ROTATION_CHANNELS = slice(0, N_ROTATION)
ROOT_CHANNELS = slice(N_ROTATION, N_MOTION)  # x, y, z, yaw
POSITION_CHANNELS = slice(N_ROTATION, N_ROTATION + 3)  # x, y (up), z
GROUND_CHANNELS = (N_ROTATION, N_ROTATION + 2)  # x, z: the floor plane
YAW_CHANNEL = N_ROTATION + 3  # 127
CONTACT_CHANNELS = slice(N_MOTION, N_FEATURES)

Array = TypeVar("Array", np.ndarray, torch.Tensor)


def n_diffused(n_active: int, multitask: bool) -> int:
    """How many channels the diffusion acts on: the active rotations, plus the root without heads."""
    return n_active + (0 if multitask else N_ROOT)


def to_diffused(rot: Array, root: Array, multitask: bool) -> Array:
    """The diffused channels ``x0 [B, D, T]`` from active rotations ``[B, C, T]`` and root ``[B, 4, T]``."""
    if multitask:
        return rot
    if isinstance(rot, torch.Tensor):
        return torch.cat([rot, root], dim=-2)
    return np.concatenate([rot, root], axis=-2)


def from_diffused(x0: Array, multitask: bool) -> tuple[Array, Array | None]:
    """``(rotations [B, C, T], root [B, 4, T] or None)`` of diffused channels ``x0 [B, D, T]``.

    A multi-task model's root is not among them (None: it comes from the root head)."""
    if multitask:
        return x0, None
    return x0[..., :-N_ROOT, :], x0[..., -N_ROOT:, :]
