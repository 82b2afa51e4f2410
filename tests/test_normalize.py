"""smlib.normalize: z-scores, the std floor, constant channels, split/merge and the root's steps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from smlib import normalize as N
from smlib.errors import DataError
from smlib.windows import make_windows
from synthetic import synthetic_clip


@pytest.fixture(scope="module")
def windows() -> np.ndarray:
    clips = [synthetic_clip(n, seed) for seed, n in enumerate([40, 57, 90])]
    return np.concatenate([make_windows(c) for c in clips])


def test_normalizer_statistics(windows):
    norm = N.Normalizer.fit(windows, std_floor=N.REFERENCE_STD_FLOOR)
    frames = windows[..., :128].reshape(-1, 128)
    assert np.allclose(norm.mean, frames.mean(0)) and norm.mean.shape == (128,)
    moving = frames.std(0) > 0
    assert np.allclose(norm.std[moving], frames.std(0, ddof=0)[moving])
    assert np.all(norm.std[~moving] == 1e-9)
    constant = np.zeros(128, bool)
    for joint in (16, 22, 23, 29, 30):
        constant[4 * joint : 4 * joint + 4] = True
    assert np.array_equal(norm.constant, constant)
    assert norm.active.tolist() == [c for c in range(124) if not constant[c]]
    assert len(norm.active) == 104


def test_std_floor_bounds_small_stds(windows):
    still = windows.copy()
    still[..., 8] = 0.5 + 1e-6 * np.arange(still[..., 8].size).reshape(still.shape[:2])
    reference = N.Normalizer.fit(still, N.REFERENCE_STD_FLOOR)
    floored = N.Normalizer.fit(still)
    assert reference.std[8] < 1e-3 and floored.std[8] == N.DEFAULT_STD_FLOOR
    assert np.all(floored.std >= N.DEFAULT_STD_FLOOR) and not floored.constant[8]


def test_normalize_denormalize_round_trip_numpy_and_torch(windows):
    norm = N.Normalizer.fit(windows)
    x = windows[..., :128].transpose(0, 2, 1)  # [K, 128, T]
    z = norm.normalize(x)
    assert np.allclose(norm.denormalize(z), x)
    zt = norm.normalize(torch.from_numpy(x).float())
    assert zt.dtype == torch.float32 and torch.allclose(zt, torch.from_numpy(z).float(), atol=1e-5)
    back = norm.denormalize(zt * 1.1)  # off-manifold z: quaternions must come back unit
    quats = back[:, :124].reshape(len(x), 31, 4, -1)
    assert torch.allclose(quats.norm(dim=2), torch.ones(()), atol=1e-6)


def test_split_and_merge_restore_raw_features(windows):
    norm = N.Normalizer.fit(windows)
    z = norm.normalize(windows[..., :128].transpose(0, 2, 1))
    rot, root = norm.split(z)
    assert rot.shape == (len(z), 104, 32) and root.shape == (len(z), 4, 32)
    contacts = windows[..., 128:].transpose(0, 2, 1)
    merged = norm.merge(rot, root, contacts)
    assert merged.shape == windows.shape and np.allclose(merged, windows)
    logits = np.where(contacts > 0, 3.0, -3.0)
    assert np.array_equal(norm.merge(rot, root, logits)[..., 128:], windows[..., 128:])
    assert np.array_equal(norm.merge(rot, root, contacts * 0.8, 0.5)[..., 128:], windows[..., 128:])
    assert np.all(norm.merge(rot, root)[..., 128:] == 0)


def test_merge_keeps_autograd(windows):
    norm = N.Normalizer.fit(windows)
    z = torch.from_numpy(norm.normalize(windows[:2, :, :128].transpose(0, 2, 1))).float()
    rot, root = norm.split(z)
    rot = rot.clone().requires_grad_()
    merged = norm.merge(rot, root, torch.zeros(2, 4, 32))
    assert merged.shape == (2, 32, 132) and merged.dtype == torch.float32
    merged[..., :128].square().sum().backward()
    assert rot.grad is not None and rot.grad.abs().sum() > 0


def test_normalizer_dict_round_trip(windows):
    norm = N.Normalizer.fit(windows, std_floor=0.05)
    again = N.Normalizer.from_dict(norm.to_dict())
    assert again.std_floor == 0.05 and np.array_equal(again.active, norm.active)
    for key, value in norm.to_dict().items():
        assert np.array_equal(again.to_dict()[key], value)


def test_root_velocity_integrates_back_to_the_root(windows):
    """Steps of a true root, integrated and placed by that root, give the root again (yaw wrap too)."""
    wrapped = windows.copy()
    wrapped[..., 127] = N.wrap_angle(wrapped[:, :1, 127] + np.linspace(0, 9, wrapped.shape[1]))  # crosses +-pi
    norm = N.Normalizer.fit(wrapped)
    root = torch.from_numpy(norm.normalize(wrapped[..., :128].transpose(0, 2, 1)))[:, 124:]
    steps = norm.root_velocity(root)
    assert steps.shape == (len(root), 4, root.shape[-1] - 1)
    raw_steps = np.diff(wrapped[..., 124:128], axis=1)
    assert np.abs(raw_steps[..., 3]).max() > np.pi  # the raw yaw jumps at the wrap ...
    assert (steps[:, 3].abs() * norm.root_velocity_std[3]).max() < 0.5  # ... its steps do not
    assert torch.allclose(norm.integrate_root(root, steps), root, atol=1e-9)


def test_integrate_root_is_smooth_where_the_root_head_is_not():
    """Per-frame noise on the placed root does not reach the trajectory: only its mean does."""
    rng = np.random.default_rng(0)
    norm = N.Normalizer(np.zeros(128), np.ones(128), np.zeros(128, bool), root_velocity_std=np.ones(4))
    steps = torch.full((1, 4, 9), 0.1, dtype=torch.float64)
    noisy = torch.from_numpy(rng.normal(size=(1, 4, 10)))
    path = norm.integrate_root(noisy, steps)
    assert torch.allclose(path.diff(dim=-1)[:, :3], steps[:, :3])
    assert torch.allclose(path[:, :3].mean(-1), noisy[:, :3].mean(-1))
    with pytest.raises(DataError, match="root_velocity_std"):
        N.Normalizer(np.zeros(128), np.ones(128), np.zeros(128, bool)).root_velocity(noisy)



def test_local_root_steps_integrate_back_and_do_not_depend_on_the_world_direction(windows):
    """The local steps of a root turned about the vertical are the same; integrating them gives the root."""
    wrapped = windows.copy()
    wrapped[..., 127] = N.wrap_angle(wrapped[..., 127])
    norm = N.Normalizer.fit(wrapped)
    raw = torch.from_numpy(wrapped[..., 124:128].transpose(0, 2, 1).copy())
    root = norm.root_normalized(raw)
    steps = norm.root_velocity(root, "local")
    assert torch.allclose(norm.integrate_root(root, steps, "local"), root, atol=1e-9)
    turned = raw.clone()
    angle = 1.3
    turned[:, 0] = raw[:, 0] * np.cos(angle) + raw[:, 2] * np.sin(angle)
    turned[:, 2] = -raw[:, 0] * np.sin(angle) + raw[:, 2] * np.cos(angle)
    turned[:, 3] = N.wrap_angle(raw[:, 3] + angle)
    local = N.root_steps(raw, "local")
    assert torch.allclose(N.root_steps(turned, "local"), local, atol=1e-9)
    assert not torch.allclose(N.root_steps(turned, "world"), N.root_steps(raw, "world"), atol=1e-3)
    # a body facing +Z (yaw 0) that steps +1 in z walks forward; facing +X (yaw pi/2) and stepping +1 in x too
    for yaw, step in ((0.0, (0.0, 0.0, 1.0)), (np.pi / 2, (1.0, 0.0, 0.0))):
        walk = torch.zeros(1, 4, 2, dtype=torch.float64)
        walk[0, :3, 1] = torch.tensor(step)
        walk[0, 3] = yaw
        assert torch.allclose(N.root_steps(walk, "local")[0, :, 0], torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64))
    with pytest.raises(DataError, match="root frame 'body'"):
        N.root_steps(raw, "body")


def test_turn_ground_turns_the_facing_of_ground_vectors_and_keeps_their_length():
    rng = np.random.default_rng(0)
    ground, turn = rng.normal(size=(3, 5, 2)), rng.uniform(-4, 4, size=3)
    turned = N.turn_ground(ground, turn)
    yaw = np.arctan2(ground[..., 0], ground[..., 1])  # the features' yaw convention, atan2(x, z)
    np.testing.assert_allclose(N.wrap_angle(np.arctan2(turned[..., 0], turned[..., 1]) - yaw - turn[:, None]), 0,
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(turned, axis=-1), np.linalg.norm(ground, axis=-1), rtol=1e-12)
    np.testing.assert_allclose(N.turn_ground(np.array([[[0.0, 1.0]]]), np.array([np.pi / 2])), [[[1.0, 0.0]]],
                               atol=1e-15)


def test_diffused_channels_are_the_active_rotations_then_the_root_without_heads(windows):
    normalizer = N.Normalizer.fit(windows)
    x = normalizer.normalize(torch.from_numpy(windows[:3, :, :128].transpose(0, 2, 1).copy()))
    rot, root = normalizer.split(x)
    heads_x0, heads_root = normalizer.diffused_channels(x, multitask=True)
    plain_x0, _ = normalizer.diffused_channels(x, multitask=False)
    assert torch.equal(heads_x0, rot) and torch.equal(heads_root, root)
    assert torch.equal(plain_x0, torch.cat([rot, root], dim=1))
