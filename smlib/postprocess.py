"""Post-processing of generated motion: sign continuity, smoothing, foot-skate clean-up, export.

Paper section 4.1 applies "a Gaussian filter and inverse kinematics" to generated clips. Here:

- ``fix_quaternion_signs`` (``smlib.rotations``): ``q`` and ``-q`` are the same rotation; flipping
  signs so that each quaternion stays in the hemisphere of the previous frame makes a clip safe to filter.
- ``smooth_features``: a Gaussian filter along time on the 132 feature channels.
- ``remove_foot_skating``: feet that the contact channels say are planted are pinned in place
  and the legs are re-posed by inverse kinematics (IK) so the ankles and toes reach the pins;
  the rest of the body is untouched. The leg IK (``solve_leg_ik``) is damped least squares in
  torch (float64 on CPU, analytic lever-arm Jacobian, every frame at once); numpy in and out.
  Unlike the reference (bug B11) the contacts are thresholded at 0.5, and feet are pinned at
  the height where they actually stand, not forced to y = 0.
- ``place_on_floor``: the root height moved, frame by frame, so the toes in contact stand on the
  floor (y = 0) and no foot joint goes under it; the generation and editing functions apply it
  to everything they return.
- ``foot_skating`` (``smlib.metrics``): the metric, mean horizontal foot speed while in contact.
- ``export_bvh``: features -> BVH on the CMU skeleton at 30 fps, in native units, metres or cm.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from scipy.ndimage import distance_transform_edt, gaussian_filter1d, maximum_filter1d

from smlib.bvh import Motion, write_bvh
from smlib.errors import SmlibError
from smlib.features import features_to_motion, foot_contacts, joint_positions
from smlib.layout import CONTACT_CHANNELS, N_FEATURES, N_MOTION, POSITION_CHANNELS, ROTATION_CHANNELS, YAW_CHANNEL
from smlib.rotations import fix_quaternion_signs, quat_mul, quat_normalize, quat_to_matrix
from smlib.skeleton import FOOT_JOINTS, unit_scale

__all__ = [
    "LEGS", "smooth_features", "contact_targets", "solve_leg_ik", "remove_foot_skating", "export_bvh",
    "FLOOR_SIGMA", "FLOOR_FADE", "floor_offsets", "place_on_floor",
]

#: The two leg chains of the CMU skeleton (upper leg, lower leg, foot, toe), left then right.
#: IK rotates the first three joints of each; the last two are the contact joints (FOOT_JOINTS).
LEGS = ((2, 3, 4, 5), (7, 8, 9, 10))


def _numpy(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


# ------------------------------------------------------------------------------------ smoothing
def _check_features(features: np.ndarray, name: str = "features") -> np.ndarray:
    features = np.asarray(features, dtype=np.float64)
    if features.ndim < 2 or features.shape[-1] not in (N_MOTION, N_FEATURES):
        raise SmlibError(f"{name} must be [..., T, 128|132] feature frames, got shape {features.shape}")
    return features


def smooth_features(features: Any, sigma: float = 1.0, *, contacts: bool = False) -> np.ndarray:
    """Gaussian-filter feature clips ``[..., T, 128|132]`` along time (sigma in frames).

    Quaternions are made sign-continuous first and renormalised after; the yaw is unwrapped
    before filtering and wrapped back to (-pi, pi]. Contacts stay as they are unless
    ``contacts=True`` (then they are filtered and re-thresholded at 0.5). ``sigma <= 0`` copies.
    """
    features = _check_features(_numpy(features)).copy()
    if sigma is None or sigma <= 0:
        return features
    time = features.ndim - 2
    quats = features[..., ROTATION_CHANNELS].reshape(*features.shape[:-1], -1, 4)
    quats = fix_quaternion_signs(quats)
    quats = quat_normalize(gaussian_filter1d(quats, sigma, axis=time, mode="nearest"))
    features[..., ROTATION_CHANNELS] = quats.reshape(*features.shape[:-1], -1)
    features[..., POSITION_CHANNELS] = gaussian_filter1d(features[..., POSITION_CHANNELS], sigma, axis=time, mode="nearest")
    yaw = gaussian_filter1d(np.unwrap(features[..., YAW_CHANNEL], axis=-1), sigma, axis=-1, mode="nearest")
    features[..., YAW_CHANNEL] = np.pi - np.mod(np.pi - yaw, 2 * np.pi)
    if contacts and features.shape[-1] == N_FEATURES:
        smoothed = gaussian_filter1d(features[..., CONTACT_CHANNELS], sigma, axis=time, mode="nearest")
        features[..., CONTACT_CHANNELS] = (smoothed >= 0.5).astype(np.float64)
    return features


# ---------------------------------------------------------------------------------- the floor
#: Gaussian sigma (frames) of the height correction: the body is lowered or raised smoothly.
FLOOR_SIGMA = 6.0
#: Frames over which the correction fades in next to frames that must not move (``fixed``).
FLOOR_FADE = 16
_TOES = (1, 3)  # the toes among the foot joints / contact channels (skeleton.FOOT_JOINTS order)
_HEIGHT = POSITION_CHANNELS.start + 1


def _fill_gaps(values: np.ndarray) -> np.ndarray:
    """``values [N, T]`` with NaNs linearly interpolated along T (held at the ends); a row that is all
    NaN becomes 0."""
    out = np.zeros_like(values)
    frames = np.arange(values.shape[1])
    for i, row in enumerate(values):  # one row per clip, not per frame
        known = np.isfinite(row)
        if known.any():
            out[i] = np.interp(frames, frames[known], row[known])
    return out


def floor_offsets(features: np.ndarray, sigma: float = FLOOR_SIGMA) -> np.ndarray:
    """How far ``features [..., T, 128|132]`` stand above the floor, per frame: ``[..., T]``.

    The mean height of the toes in contact (the contact channels > 0.5, or ``foot_contacts`` of
    the joints for 128-channel features), interpolated across frames without a toe down and
    Gaussian-smoothed along time; a clip with no toe ever down gives its lowest toe height.
    """
    features = _check_features(features)
    positions = joint_positions(features, n_joints=11)[..., list(FOOT_JOINTS), 1]  # [..., T, 4]
    if features.shape[-1] == N_FEATURES:
        contacts = features[..., CONTACT_CHANNELS] > 0.5
    else:
        flat = joint_positions(features.reshape(-1, *features.shape[-2:]))
        contacts = np.stack([foot_contacts(p) > 0.5 for p in flat]).reshape(positions.shape)
    toes, down = positions[..., list(_TOES)], contacts[..., list(_TOES)]
    count = down.sum(-1)
    heights = np.where(count > 0, (toes * down).sum(-1) / np.maximum(count, 1), np.nan)  # [..., T]
    rows = heights.reshape(-1, heights.shape[-1])
    never = ~np.isfinite(rows).any(axis=1)
    rows = _fill_gaps(rows)
    rows[never] = toes.reshape(len(rows), -1).min(axis=1)[never, None]
    return gaussian_filter1d(rows, sigma, axis=-1, mode="nearest").reshape(heights.shape)


def place_on_floor(features: Any, *, sigma: float = FLOOR_SIGMA, fixed: Any = None,
                   fade: int = FLOOR_FADE) -> np.ndarray:
    """``features [..., T, 128|132]`` with the root height moved so the clip stands on the floor (y = 0).

    Two corrections of the root height channel, both smooth along time: the toes in contact are
    brought to the floor (minus ``floor_offsets``, which also takes out a drift of the height
    over a long clip), then the body is lifted wherever a foot joint would still be under it (the
    lift is the largest need within ``sigma`` frames, smoothed, never less than the need). The
    pose and the ground path are untouched. ``fixed [T]`` (bool) marks frames that must stay as
    they are (e.g. the kept frames of an in-betweening): the correction is 0 there and fades in
    over ``fade`` frames. Vectorised over clips and frames.
    """
    features = _check_features(_numpy(features)).copy()
    offset = floor_offsets(features, sigma)  # [..., T]
    lowest = joint_positions(features, n_joints=11)[..., list(FOOT_JOINTS), 1].min(-1) - offset
    need = np.maximum(-lowest, 0.0)
    width = 2 * int(np.ceil(sigma)) + 1
    lift = np.maximum(need, gaussian_filter1d(maximum_filter1d(need, width, axis=-1, mode="nearest"), sigma,
                                              axis=-1, mode="nearest"))
    change = lift - offset
    if fixed is not None:
        fixed = np.asarray(fixed, dtype=bool).reshape(-1)
        if fixed.shape[0] != features.shape[-2]:
            raise SmlibError(f"fixed has {fixed.shape[0]} frames, the clip {features.shape[-2]}")
        if fixed.any():
            change = change * _smoothstep(distance_transform_edt(~fixed) / max(fade, 1))
    features[..., _HEIGHT] += change
    return features


# ---------------------------------------------------------------------- foot-contact targets
def _smoothstep(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _run_ids(contact: np.ndarray) -> np.ndarray:
    """Per frame ``[T]``, the index of its contact run (0, 1, ...) or -1 outside contact."""
    starts = contact & ~np.concatenate([[False], contact[:-1]])
    return np.where(contact, np.cumsum(starts) - 1, -1)


def contact_targets(positions: np.ndarray, contacts: np.ndarray, blend: int = 5) -> np.ndarray:
    """Where each foot joint should be: ``targets [T, K, 3]`` for ``positions [T, K, 3]``, ``contacts [T, K]``.

    Each run of contact frames is pinned to its mean ground position (x, z). Its height is the
    joint's median height over all its contact frames in the clip: the floor that joint stands
    on (an ankle stays ankle-high). Non-contact frames within ``blend`` frames of a run ease in
    and out: they are moved by the pin's correction faded with a smoothstep, and between two
    nearby runs the corrections are cross-faded, so the target path has no jumps. Frames far
    from any contact keep their position.
    """
    T, K, _ = positions.shape
    targets = positions.copy()
    frames = np.arange(T)
    for k in range(K):
        on = contacts[:, k]
        if not on.any():
            continue
        runs = _run_ids(on)
        n_runs = runs.max() + 1
        counts = np.bincount(runs[on], minlength=n_runs)[:, None]
        means = np.stack([np.bincount(runs[on], positions[on, k, c], n_runs) for c in range(3)], -1) / counts
        means[:, 1] = np.median(positions[on, k, 1])
        correction = np.zeros((T, 3))
        correction[on] = means[runs[on]] - positions[on, k]
        # Nearest contact frame before / after each frame (-1 / T when there is none).
        before = np.maximum.accumulate(np.where(on, frames, -1))
        after = np.minimum.accumulate(np.where(on, frames, T)[::-1])[::-1]
        gap = ~on
        has_before, has_after = before >= 0, after < T
        fade_before = np.where(has_before, 1 - _smoothstep((frames - before) / (blend + 1)), 0.0)
        fade_after = np.where(has_after, 1 - _smoothstep((after - frames) / (blend + 1)), 0.0)
        cross = np.where(has_before & has_after, _smoothstep((frames - before) / np.maximum(after - before, 1)),
                         np.where(has_after, 1.0, 0.0))
        c_before = correction[np.clip(before, 0, T - 1)]
        c_after = correction[np.clip(after, 0, T - 1)]
        eased = ((1 - cross) * fade_before)[:, None] * c_before + (cross * fade_after)[:, None] * c_after
        correction[gap] = eased[gap]
        targets[:, k] += correction
    return targets


# ----------------------------------------------------------------------------------------- IK
def _rotvec_to_quat(v: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``[..., 4]`` of rotation vectors ``[..., 3]`` (axis * angle in radians)."""
    angle = torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    scale = torch.where(angle > 1e-12, torch.sin(angle / 2) / angle.clamp_min(1e-12), 0.5)
    return torch.cat([torch.cos(angle / 2), scale * v], dim=-1)


def _leg_jacobian(axes: torch.Tensor, positions: torch.Tensor, moving: int) -> torch.Tensor:
    """``J [2, T, 6, 3 * moving]``: effector motion per small turn of each moving joint about its local axes.

    ``axes [2, T, moving, 3, 3]`` are the joints' world rotation matrices (columns = local axes),
    ``positions [2, T, 4, 3]`` the chain's joints. A turn of joint ``j`` about unit axis ``a``
    moves effector ``p`` by ``a x (p - p_j)`` (the lever arm). Rows are (effector, xyz),
    columns (joint, axis).
    """
    axes = axes.transpose(-1, -2)[:, :, :, None, :, :]  # [2, T, joint, 1, axis, 3]
    lever = (positions[:, :, None, 2:, :] - positions[:, :, :moving, None, :])[:, :, :, :, None, :]
    columns = torch.linalg.cross(axes, lever)  # [2, T, joint, effector, axis, 3]
    return columns.permute(0, 1, 3, 5, 2, 4).reshape(*positions.shape[:2], 6, 3 * moving)


def _chain_fk(base_mat: torch.Tensor, base_pos: torch.Tensor, offsets: torch.Tensor,
              local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Forward kinematics of leg chains: ``positions [2, T, L, 3]`` and world matrices ``[2, T, L, 3, 3]``.

    ``base_mat [2, T, 3, 3]`` is the world rotation above the first joint, which sits at
    ``base_pos [2, T, 3]``; ``offsets [2, T, L, 3]`` and local rotations ``local [2, T, L, 4]``.
    Joint ``k`` hangs from joint ``k - 1``. (A plain loop over the chain: cheaper than the
    general ``forward_kinematics`` for four joints.)
    """
    local_mat = quat_to_matrix(quat_normalize(local))
    world, positions = [base_mat @ local_mat[:, :, 0]], [base_pos]
    for k in range(1, local.shape[2]):
        positions.append(positions[-1] + (world[-1] @ offsets[:, :, k, :, None])[..., 0])
        world.append(world[-1] @ local_mat[:, :, k])
    return torch.stack(positions, dim=2), torch.stack(world, dim=2)


def solve_leg_ik(
    motion: Motion,
    targets: np.ndarray,
    legs: Sequence[Sequence[int]] = LEGS,
    iterations: int = 10,
    damping: float = 1.0,
) -> np.ndarray:
    """Local rotations ``[T, J, 4]`` with only the leg joints changed so the feet reach ``targets [T, 4, 3]``.

    Each leg is a chain hanging from a fixed hip: upper leg, lower leg, foot, toe (``legs``;
    CMU ``(2, 3, 4, 5)`` and ``(7, 8, 9, 10)``); its foot and toe are the effectors (targets in
    contact-channel order). Damped least squares (Levenberg-Marquardt IK) in torch (float64,
    CPU), for every frame and both legs at once: the Jacobian of an effector ``p`` for a small
    turn of joint ``j`` about world axis ``a`` is ``a x (p - p_j)`` (the lever arm), with the
    axes the three local axes of the hip, knee and ankle. Each iteration solves
    ``dtheta = J^T (J J^T + damping^2 I)^-1 e`` for the error ``e`` and turns the joints by
    ``dtheta`` in their local frames. Frames whose targets are already met get ``dtheta = 0``,
    so they keep their pose exactly. numpy in, numpy out.
    """
    legs = np.asarray(legs)  # [2, 4]
    T = motion.n_frames
    world, global_rot = motion.world_positions(return_rotations=True)
    offsets = motion.local_offsets()  # [J, 3], or [T, J, 3] when joints carry translations
    offsets = offsets[legs][:, None] if offsets.ndim == 2 else np.moveaxis(offsets[:, legs], 0, 1)

    def tensor(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float64))

    base_rot = tensor(np.moveaxis(global_rot[:, motion.parents[legs[:, 0]]], 0, 1))  # [2, T, 4] above the hips
    base_pos = tensor(np.moveaxis(world[:, legs[:, 0]], 0, 1))  # [2, T, 3] the hips (fixed)
    offsets = tensor(offsets).expand(2, T, legs.shape[1], 3)
    local = tensor(np.moveaxis(motion.rotations[:, legs], 0, 1))  # [2, T, 4, 4]
    target = tensor(np.moveaxis(targets.reshape(T, 2, 2, 3), 0, 1))  # [2, T, 2, 3] foot, toe
    base_mat = quat_to_matrix(quat_normalize(base_rot))
    moving = 3  # hip, knee, ankle turn; the toe joint moves nothing that is tracked
    eye = torch.eye(6, dtype=torch.float64)
    with torch.no_grad():
        for _ in range(iterations):
            positions, axes = _chain_fk(base_mat, base_pos, offsets, local)
            error = (target - positions[:, :, 2:]).reshape(2, T, 6)
            if error.abs().max() < 1e-6:
                break
            jacobian = _leg_jacobian(axes[:, :, :moving], positions, moving)
            jjt = jacobian @ jacobian.transpose(-1, -2) + damping**2 * eye
            step = (jacobian.transpose(-1, -2) @ torch.linalg.solve(jjt, error[..., None]))[..., 0]
            turn = _rotvec_to_quat(step.reshape(2, T, moving, 3))
            local = torch.cat([quat_normalize(quat_mul(local[:, :, :moving], turn)), local[:, :, moving:]], dim=2)
    rotations_out = motion.rotations.copy()
    rotations_out[:, legs] = np.moveaxis(local.numpy(), 0, 1)
    return rotations_out


def _as_motion_and_contacts(clip: Any, contacts: Any | None) -> tuple[Motion, np.ndarray]:
    if isinstance(clip, Motion):
        motion = clip
        if contacts is None:
            raise SmlibError("remove_foot_skating(Motion) needs `contacts` [T, 4] (e.g. from the contact head)")
    else:
        features = _check_features(_numpy(clip), "remove_foot_skating input")
        if features.ndim != 2:
            raise SmlibError(f"remove_foot_skating takes one clip [T, 128|132], got shape {features.shape}")
        if contacts is None:
            if features.shape[1] != N_FEATURES:
                raise SmlibError("features [T, 128] carry no contact channels: pass `contacts` [T, 4]")
            contacts = features[:, CONTACT_CHANNELS]
        motion = features_to_motion(features)
    contacts = _numpy(contacts)
    if contacts.shape != (motion.n_frames, len(FOOT_JOINTS)):
        raise SmlibError(f"contacts must be [T={motion.n_frames}, {len(FOOT_JOINTS)}], got shape {contacts.shape}")
    return motion, contacts >= 0.5


def remove_foot_skating(
    clip: Motion | Any,
    contacts: Any | None = None,
    *,
    blend: int = 5,
    iterations: int = 10,
    damping: float = 1.0,
    legs: Sequence[Sequence[int]] = LEGS,
) -> Motion:
    """Pin planted feet and re-pose the legs by IK; every other joint keeps its motion exactly.

    Args:
        clip: a ``Motion`` or raw features ``[T, 128|132]`` (decoded with ``features_to_motion``).
        contacts: ``[T, 4]`` contact probabilities or 0/1 for (L ankle, L toe, R ankle, R toe),
            thresholded at 0.5; defaults to the features' channels 128-131.
        blend: frames over which a foot eases into and out of its pin.
        iterations, damping: of the damped-least-squares IK solve (``solve_leg_ik``).

    Returns:
        A new ``Motion`` (same skeleton, frame rate and root path) with corrected leg rotations.
    """
    motion, planted = _as_motion_and_contacts(clip, contacts)
    positions = motion.world_positions()
    feet = [joint for leg in legs for joint in leg[-2:]]
    targets = contact_targets(positions[:, feet], planted, blend)
    rotations = solve_leg_ik(motion, targets, legs, iterations, damping)
    return replace(motion, rotations=fix_quaternion_signs(rotations))


# ------------------------------------------------------------------------------------- export
def export_bvh(clip: Any, path: str | Path, *, cleanup: bool = False, contacts: Any | None = None,
               order: str = "zyx", units: str = "native") -> Path:
    """Write a clip (features ``[T, 128|132]`` or a ``Motion``) as a BVH file; returns the path.

    Features are decoded onto the CMU skeleton at 30 fps (``features_to_motion``). With
    ``cleanup=True`` the foot skating is removed first (contacts from the features' channels,
    or ``contacts [T, 4]``). ``units`` sets the length unit written: ``"native"`` (the Xia/CMU
    unit, 1/0.45 inch; a figure is about 24 units tall), ``"m"`` or ``"cm"``
    (``skeleton.UNIT_SCALES``); only offsets and positions are scaled, never rotations.
    See docs/export.md for opening the files in Blender.
    """
    scale = unit_scale(units)
    if cleanup:
        motion = remove_foot_skating(clip, contacts)
    elif isinstance(clip, Motion):
        motion = clip
    else:
        motion = features_to_motion(_check_features(_numpy(clip)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bvh(path, motion, order=order, scale=scale)
    return path
