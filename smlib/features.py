"""The 132-channel per-frame representation of the reference pipeline, and its inverse.

``motion_to_features`` turns a 120-fps Xia :class:`~smlib.bvh.Motion` into ``[T, 132]`` at 30 fps:

============  ==============================================================================
channels      content
============  ==============================================================================
0-123         31 local unit quaternions, joint-major (channel ``4j + k``, k = w, x, y, z);
              joint 0 is made facing-relative: ``q_face * q_root``
124-126       root **global** position x, y (height), z, as in the BVH
127           absolute facing yaw ``p = atan2(f_x, f_z)`` in radians, in (-pi, pi]
128-131       foot contacts 0/1: left ankle, left toe, right ankle, right toe
============  ==============================================================================

Steps (reference pipeline section 2): normalise the quaternions; keep every 4th frame from
frame 0; forward kinematics with the global root; contacts where the squared per-frame
displacement is below 0.05 (frame 0 copies frame 1); facing ``f = across x up`` from
``across = (L knee - R knee) + (L elbow - R elbow)``, Gaussian-smoothed over time (sigma 20
frames, mode "nearest") and renormalised; ``q_face`` is the shortest arc from ``f`` to +Z.

Reference quirks kept on purpose, so that the features match the reference bit for bit:

- **Knees and elbows, not hips and shoulders**, give the facing direction (the reference
  config names chosen joints 2, 6, 14, 18 "hips" and "shoulders"; they are LeftLeg, RightLeg,
  LeftForeArm, RightForeArm).
- **No quaternion sign canonicalisation** (B19): q and -q both occur, as the Euler conversion
  gives them (0-18 hemisphere flips per clip); training windows fix them
  (``smlib.windows.continuous_quaternion_signs``).
- **Residual yaw**: the root channel is ``q_face * q_root`` with a *smoothed* facing, so it
  keeps a few degrees of yaw (3.5 deg on average).
- **Absolute root channels**: x, y, z and yaw are absolute values, not velocities.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.ndimage import gaussian_filter1d

from . import skeleton
from .bvh import Motion
from .errors import DataError
from .kinematics import forward_kinematics
from .rotations import quat_between, quat_mul, quat_normalize, quat_to_matrix, yaw_quat

from .layout import CONTACT_CHANNELS, N_FEATURES, N_JOINTS, N_MOTION, POSITION_CHANNELS, ROTATION_CHANNELS, YAW_CHANNEL

__all__ = [
    "CONTACT_THRESHOLD", "FACING_SIGMA", "UP", "FORWARD", "foot_contacts", "facing_directions",
    "motion_to_features", "features_to_motion", "joint_positions", "foot_positions", "gait_phase",
    "mirror_features",
]

CONTACT_THRESHOLD = 0.05  # squared BVH units per 30-fps frame
FACING_SIGMA = 20.0  # frames
UP = np.array([0.0, 1.0, 0.0])
FORWARD = np.array([0.0, 0.0, 1.0])


def foot_contacts(positions: np.ndarray, threshold: float = CONTACT_THRESHOLD) -> np.ndarray:
    """Foot contacts ``[T, 4]`` (0/1) from world positions ``[T, 31, 3]``.

    A foot joint (:data:`smlib.skeleton.FOOT_JOINTS`) is in contact where its squared
    displacement since the previous frame is below ``threshold``; frame 0 copies frame 1.
    A single frame counts as in contact (it does not move).
    """
    feet = positions[:, list(skeleton.FOOT_JOINTS)]  # [T, 4, 3]
    if len(feet) < 2:
        return np.ones((len(feet), 4))
    moved = np.sum(np.diff(feet, axis=0) ** 2, axis=-1)  # [T-1, 4]
    moved = np.concatenate([moved[:1], moved], axis=0)
    return (moved < threshold).astype(np.float64)


def facing_directions(positions: np.ndarray, sigma: float = FACING_SIGMA) -> np.ndarray:
    """Smoothed unit facing directions ``[T, 3]`` (horizontal) from world positions ``[T, 31, 3]``."""
    left_knee, right_knee = skeleton.KNEES
    left_elbow, right_elbow = skeleton.ELBOWS
    across = (positions[:, left_knee] - positions[:, right_knee]) + (positions[:, left_elbow] - positions[:, right_elbow])
    across = across / np.linalg.norm(across, axis=-1, keepdims=True)
    forward = np.cross(across, UP)
    forward = gaussian_filter1d(forward, sigma, axis=0, mode="nearest")
    return forward / np.linalg.norm(forward, axis=-1, keepdims=True)


def _check_cmu(motion: Motion) -> None:
    if tuple(motion.joint_names) != skeleton.JOINT_NAMES:
        names = list(motion.joint_names)
        first = next((i for i, (a, b) in enumerate(zip(names, skeleton.JOINT_NAMES)) if a != b), min(len(names), 31))
        found = f"joint {first} is {names[first]!r}" if first < len(names) else f"only {len(names)} joints"
        raise DataError(
            f"motion_to_features needs the 31-joint CMU skeleton of the Xia data ({found}); expected the joints "
            f"{', '.join(skeleton.JOINT_NAMES)} in this order"
        )
    if motion.n_frames == 0:
        raise DataError("motion_to_features: the motion has no frames")


def motion_to_features(
    motion: Motion, downsample: int = 4, return_positions: bool = False
) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The ``[T, 132]`` reference features of a Xia motion, ``T = ceil(F / downsample)``.

    Args:
        motion: a clip on the 31-joint CMU skeleton (as read from a Xia BVH, 120 fps).
        downsample: keep every ``downsample``-th frame from frame 0 (4: 120 -> 30 fps).
        return_positions: also return the world joint positions ``[T, 31, 3]`` (forward
            kinematics with the global root) that the contacts and facing come from.
    """
    _check_cmu(motion)
    if int(downsample) != downsample or downsample < 1:
        raise DataError(f"downsample = {downsample!r}: expected a positive integer")
    rotations = quat_normalize(motion.rotations[::downsample])  # [T, 31, 4]
    root = motion.root_positions[::downsample]  # [T, 3]
    offsets = motion.local_offsets()  # [31, 3], or [F, 31, 3] if some joint has translations
    offsets = offsets[::downsample] if offsets.ndim == 3 else offsets
    positions = forward_kinematics(rotations, root, offsets, motion.parents)  # [T, 31, 3]
    contacts = foot_contacts(positions)
    forward = facing_directions(positions)
    q_face = quat_between(forward, FORWARD)  # [T, 4]
    yaw = np.arctan2(forward[:, 0], forward[:, 2])
    local = rotations.copy()
    local[:, 0] = quat_mul(q_face, rotations[:, 0])
    features = np.concatenate([local.reshape(len(local), -1), root, yaw[:, None], contacts], axis=1)
    return (features, positions) if return_positions else features


def mirror_features(features: np.ndarray) -> np.ndarray:
    """The left/right mirror image of feature frames ``[..., T, 128|132]``: the motion reflected
    through the body's plane ``x = 0`` (the left side is +X), as a new array.

    A reflection ``M = diag(-1, 1, 1)`` turns every rotation ``R`` into ``M R M``, i.e. the
    quaternion ``(w, x, y, z)`` into ``(w, x, -y, -z)``; each joint then takes its partner's
    rotation (``skeleton.MIRROR_JOINTS``), root x and the facing yaw change sign, and the left
    and right contacts swap. Mirroring twice gives the input back. On a skeleton whose right
    bones are the mirror images of the left ones, forward kinematics of the result is the
    original's world positions with x negated and left and right swapped; the Xia skeleton's
    sides differ by up to 0.2 units per bone.
    """
    features = np.asarray(features, dtype=np.float64)
    if features.ndim < 2 or features.shape[-1] not in (N_MOTION, N_FEATURES):
        raise DataError(f"mirror_features: features of shape {features.shape}; expected [..., T, {N_MOTION}] "
                        f"or [..., T, {N_FEATURES}]")
    quats = features[..., ROTATION_CHANNELS].reshape(*features.shape[:-1], N_JOINTS, 4)
    quats = quats[..., list(skeleton.MIRROR_JOINTS), :] * np.array([1.0, 1.0, -1.0, -1.0])
    mirrored = features.copy()
    mirrored[..., ROTATION_CHANNELS] = quats.reshape(*features.shape[:-1], -1)
    mirrored[..., POSITION_CHANNELS.start] *= -1.0
    mirrored[..., YAW_CHANNEL] = np.pi - (np.pi + features[..., YAW_CHANNEL]) % (2 * np.pi)  # -yaw in (-pi, pi]
    if features.shape[-1] == N_FEATURES:
        mirrored[..., CONTACT_CHANNELS] = features[..., CONTACT_CHANNELS][..., list(skeleton.MIRROR_CONTACTS)]
    return mirrored


def features_to_motion(features: np.ndarray, frame_time: float = 1.0 / 30.0) -> Motion:
    """A :class:`~smlib.bvh.Motion` on the CMU skeleton from features ``[T, 128]`` or ``[T, 132]``.

    Quaternions are renormalised; the root rotation becomes global again,
    ``yaw_quat(p) * q_root_local``; the root translation is channels 124-126 as they are.
    Contact channels, if present, are ignored.
    """
    features = np.asarray(features, dtype=np.float64)
    if features.ndim != 2 or features.shape[1] not in (N_MOTION, N_FEATURES):
        raise DataError(f"features of shape {features.shape}: expected [T, {N_MOTION}] or [T, {N_FEATURES}]")
    rotations = quat_normalize(features[:, ROTATION_CHANNELS].reshape(len(features), N_JOINTS, 4))
    rotations[:, 0] = quat_normalize(quat_mul(yaw_quat(features[:, YAW_CHANNEL]), rotations[:, 0]))
    return skeleton.cmu_motion(rotations, features[:, POSITION_CHANNELS].copy(), frame_time)


def joint_positions(features, n_joints: int = N_JOINTS):
    """World joint positions ``[..., T, n_joints, 3]`` of feature frames ``[..., T, 128|132]``.

    The same pose as ``features_to_motion(...).world_positions()``, for any batch shape and on
    numpy arrays or torch tensors (differentiable: the trainer's foot-skate term uses it).
    ``n_joints`` keeps the first joints only (every parent comes before its child): 11 is the
    root and both legs down to the toes.
    """
    xp = torch if isinstance(features, torch.Tensor) else np
    rotations = quat_normalize(features[..., ROTATION_CHANNELS].reshape(*features.shape[:-1], N_JOINTS, 4))
    root = quat_normalize(quat_mul(yaw_quat(features[..., YAW_CHANNEL]), rotations[..., 0, :]))
    rotations = xp.concatenate([root[..., None, :], rotations[..., 1:n_joints, :]], axis=-2)
    return forward_kinematics(rotations, features[..., POSITION_CHANNELS], skeleton.OFFSETS[:n_joints],
                              skeleton.PARENTS[:n_joints])


def foot_positions(rotations: torch.Tensor, root: torch.Tensor) -> torch.Tensor:
    """World positions ``[..., T, 4, 3]`` of the contact joints (left ankle, left toe, right ankle,
    right toe), from the raw rotations of joints 0-10 ``[..., T, 11, 4]`` (the root's
    facing-relative) and the raw root ``[..., T, 4]`` (x, y, z, yaw). Torch, differentiable.

    The same positions as ``joint_positions``, computed along the two leg chains only (a dozen
    small matrix products), which is what the trainer's foot-skate term needs on every step.
    """
    rotations = quat_normalize(rotations)
    root_rotation = quat_mul(yaw_quat(root[..., 3]), rotations[..., 0, :])
    matrices = quat_to_matrix(torch.cat([root_rotation[..., None, :], rotations[..., 1:, :]], dim=-2))
    offsets = torch.as_tensor(np.array(skeleton.OFFSETS[:11]), dtype=rotations.dtype, device=rotations.device)
    feet = []
    for leg in ((1, 2, 3, 4, 5), (6, 7, 8, 9, 10)):
        world, position = matrices[..., 0, :, :], root[..., :3]
        for joint in leg:  # each joint's parent is the previous one (the first's is the root)
            position = position + (world @ offsets[joint, :, None])[..., 0]
            world = world @ matrices[..., joint, :, :]
            if joint in skeleton.FOOT_JOINTS:
                feet.append(position)
    return torch.stack(feet, dim=-2)


def gait_phase(contacts: np.ndarray) -> np.ndarray:
    """Gait phase ``[T]`` in [0, 2 pi) from foot contacts ``[T, 4]`` (metadata, not a channel).

    Steps start at contact onsets (0 -> 1 transitions, never at frame 0) of the left or right
    ankle (channels 0 and 2; feet landing on the same frame make one start). The phase is 0 at
    the first start if the left foot lands first (pi otherwise) and grows by pi, linearly in
    time, from each start to the next. Before the first start and after the last it goes on at
    the rate of the mean step interval, but slowly enough that the half-cycle around each end
    spans the clip's edge: at least ``first`` frames before, ``T - last + 1`` after (this is
    what the reference computes). No onsets: all zeros.
    """
    contacts = np.asarray(contacts) > 0.5
    n_frames = len(contacts)
    left, right = (np.nonzero(contacts[1:, k] & ~contacts[:-1, k])[0] + 1 for k in (0, 2))
    starts = np.union1d(left, right)
    if len(starts) == 0:
        return np.zeros(n_frames)
    left_first = len(left) > 0 and (len(right) == 0 or left[0] < right[0])
    step = float(np.mean(np.diff(starts))) if len(starts) > 1 else 0.0
    before, after = max(step, starts[0]), max(step, n_frames - starts[-1] + 1)
    knots = np.concatenate([[starts[0] - before], starts, [starts[-1] + after]])
    phases = (0.0 if left_first else np.pi) + np.pi * np.arange(-1, len(starts) + 1)
    return np.mod(np.interp(np.arange(n_frames), knots, phases), 2 * np.pi)
