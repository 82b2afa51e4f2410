"""Forward kinematics: local joint rotations + root translation -> world joint positions.

For joints in parent-before-child order (BVH files list them so)::

    root:          pos_0 = root translation,        G_0 = R(q_0)
    joint i (p):   pos_i = G_p offset_i + pos_p,    G_i = G_p R(q_i)

Works on numpy arrays and torch tensors (autograd flows through rotations, root positions and
offsets), batched over any leading axes. The Python loop runs over the depths of the tree
(10 for the CMU skeleton), each step handling all joints of that depth together.
"""

from __future__ import annotations

import functools
from typing import Sequence

import numpy as np
import torch

from .errors import SmlibError
from .rotations import Array, _pair, _xp, quat_mul, quat_normalize, quat_to_matrix

__all__ = ["forward_kinematics"]


def _depth_levels(parents: Sequence[int] | np.ndarray, n_joints: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """Checked parents ``[J]`` and the joints grouped by depth in the tree (roots first)."""
    parents = tuple(int(p) for p in np.asarray(parents).reshape(-1))
    if len(parents) != n_joints:
        raise SmlibError(f"parents has {len(parents)} entries, expected one per joint ({n_joints})")
    return _levels_of(parents)


@functools.lru_cache(maxsize=64)
def _levels_of(parents: tuple[int, ...]) -> tuple[np.ndarray, list[np.ndarray]]:
    depth = np.zeros(len(parents), dtype=np.int64)
    for j, p in enumerate(parents):
        if not -1 <= p < j:
            raise SmlibError(f"parents[{j}] = {p}: expected -1 (root) or an earlier joint index (< {j})")
        depth[j] = 0 if p < 0 else depth[p] + 1
    levels = [np.nonzero(depth == d)[0] for d in range(depth.max() + 1)] if parents else []
    return np.asarray(parents, dtype=np.int64), levels


def forward_kinematics(
    rotations: Array,
    root_positions: Array,
    offsets: Array,
    parents: Sequence[int] | np.ndarray,
    return_rotations: bool = False,
) -> Array | tuple[Array, Array]:
    """World joint positions ``[..., F, J, 3]`` (and optionally global rotations ``[..., F, J, 4]``).

    Args:
        rotations: local joint rotations ``[..., F, J, 4]`` (w, x, y, z); normalised here.
        root_positions: root translation ``[..., F, 3]`` (joints with parent -1 sit there).
        offsets: bone offsets from the parent ``[J, 3]``, or per frame ``[..., F, J, 3]``.
        parents: parent index per joint ``[J]``, -1 for the root, every parent before its child.
        return_rotations: also return the global rotations ``G``.
    """
    rotations, root_positions = _pair(rotations, root_positions)
    rotations, offsets = _pair(rotations, offsets)
    xp = _xp(rotations)
    parents, levels = _depth_levels(parents, rotations.shape[-2])
    rotations = quat_normalize(rotations)
    n_joints = rotations.shape[-2]
    batch = np.broadcast_shapes(tuple(rotations.shape[:-2]), tuple(root_positions.shape[:-1]), tuple(offsets.shape[:-2]))
    local = quat_to_matrix(rotations)  # [..., F, J, 3, 3]: matrices make each step two matmuls
    global_mat = xp.zeros((*batch, n_joints, 3, 3), dtype=rotations.dtype)
    positions = xp.zeros((*batch, n_joints, 3), dtype=rotations.dtype)
    global_rot = xp.zeros((*batch, n_joints, 4), dtype=rotations.dtype) if return_rotations else None
    if xp is torch:
        global_mat, positions = global_mat.to(rotations.device), positions.to(rotations.device)
        global_rot = global_rot.to(rotations.device) if return_rotations else None
    # All joints of one depth at once: a handful of steps instead of one per joint.
    # (Filling the outputs in place is fine for autograd: no step reads back what it wrote over.)
    for depth, joints in enumerate(levels):
        if depth == 0:
            global_mat[..., joints, :, :] = local[..., joints, :, :]
            positions[..., joints, :] = root_positions[..., None, :]
            if return_rotations:
                global_rot[..., joints, :] = rotations[..., joints, :]
            continue
        up = parents[joints]
        parent_mat = global_mat[..., up, :, :]
        positions[..., joints, :] = (parent_mat @ offsets[..., joints, :, None])[..., 0] + positions[..., up, :]
        global_mat[..., joints, :, :] = parent_mat @ local[..., joints, :, :]
        if return_rotations:
            global_rot[..., joints, :] = quat_mul(global_rot[..., up, :], rotations[..., joints, :])
    return (positions, global_rot) if return_rotations else positions
