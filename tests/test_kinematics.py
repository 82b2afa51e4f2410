"""Forward kinematics: hand-checked chains, golden positions, torch agreement and gradients."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from smlib import skeleton
from smlib.bvh import read_bvh
from smlib.kinematics import forward_kinematics
from smlib.rotations import euler_to_quat, quat_mul, quat_normalize, yaw_quat


def test_two_bone_chain_by_hand() -> None:
    # Root at (1, 2, 3) turned +90 deg about Y; bone 1 along +X, joint 1 bent +90 deg about Z.
    rotations = np.stack([yaw_quat(np.pi / 2), euler_to_quat([90.0, 0, 0], "zyx"), np.array([1.0, 0, 0, 0])])
    offsets = np.array([[0.0, 0, 0], [1.0, 0, 0], [1.0, 0, 0]])
    positions, global_rot = forward_kinematics(rotations[None], np.array([[1.0, 2, 3]]), offsets, [-1, 0, 1], return_rotations=True)
    # Yaw +90 maps +X to -Z; the bend maps the next +X to +Y first.
    assert np.allclose(positions[0], [[1, 2, 3], [1, 2, 2], [1, 3, 2]])
    assert np.allclose(global_rot[0, 2], quat_mul(rotations[0], rotations[1]))


def test_batched_leading_axes_and_per_frame_offsets() -> None:
    rng = np.random.default_rng(0)
    rotations = quat_normalize(rng.normal(size=(2, 3, 5, 31, 4)))
    roots = rng.normal(size=(2, 3, 5, 3))
    batched = forward_kinematics(rotations, roots, skeleton.OFFSETS, skeleton.PARENTS)
    assert batched.shape == (2, 3, 5, 31, 3)
    single = forward_kinematics(rotations[1, 2], roots[1, 2], skeleton.OFFSETS, skeleton.PARENTS)
    assert np.allclose(batched[1, 2], single)
    per_frame = np.broadcast_to(skeleton.OFFSETS, (5, 31, 3))
    assert np.allclose(forward_kinematics(rotations[0, 0], roots[0, 0], per_frame, skeleton.PARENTS), batched[0, 0])
    # Unnormalised quaternions describe the same rotations.
    assert np.allclose(forward_kinematics(3.0 * rotations, roots, skeleton.OFFSETS, skeleton.PARENTS), batched)


def test_bad_parents_are_rejected() -> None:
    rotations, root = np.tile([1.0, 0, 0, 0], (1, 3, 1)), np.zeros((1, 3))
    with pytest.raises(ValueError, match=r"parents\[1\] = 2"):
        forward_kinematics(rotations, root, np.zeros((3, 3)), [-1, 2, 0])
    with pytest.raises(ValueError, match="one per joint"):
        forward_kinematics(rotations, root, np.zeros((3, 3)), [-1, 0])


def test_golden_positions(bvh_dir: Path, reference_features) -> None:
    golden = reference_features
    for stem in ("angry_13_000", "neutral_01_000", "sexy_22_000"):
        motion = read_bvh(bvh_dir / f"{stem}.bvh").downsample(4)
        positions = forward_kinematics(motion.rotations, motion.root_positions, motion.offsets, motion.parents)
        assert np.abs(positions - golden[f"{stem}__positions"]).max() < 1e-6, stem


def test_torch_matches_numpy_and_gradients_flow() -> None:
    rng = np.random.default_rng(1)
    rotations = quat_normalize(rng.normal(size=(4, 31, 4)))
    roots = rng.normal(size=(4, 3))
    expected, expected_rot = forward_kinematics(rotations, roots, skeleton.OFFSETS, skeleton.PARENTS, return_rotations=True)
    q = torch.tensor(rotations, requires_grad=True)
    r = torch.tensor(roots, requires_grad=True)
    positions, global_rot = forward_kinematics(q, r, skeleton.OFFSETS, skeleton.PARENTS, return_rotations=True)
    assert np.abs(positions.detach().numpy() - expected).max() < 1e-12
    assert np.abs(global_rot.detach().numpy() - expected_rot).max() < 1e-12
    positions[..., 1].sum().backward()
    assert torch.allclose(r.grad[:, 1], torch.full((4,), 31.0, dtype=torch.float64))  # every joint follows the root
    assert q.grad.abs().sum() > 0


def test_gradcheck_through_rotations_root_and_offsets() -> None:
    gen = torch.Generator().manual_seed(0)
    parents = [-1, 0, 1, 1, 3]
    q = torch.randn(2, 5, 4, generator=gen, dtype=torch.float64, requires_grad=True)
    root = torch.randn(2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    offsets = torch.randn(5, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b, c: forward_kinematics(a, b, c, parents), (q, root, offsets))
