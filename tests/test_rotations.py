"""smlib.rotations against scipy, numpy against torch, and autograd through the torch path."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from smlib import rotations as R

ORDERS = R.EULER_ORDERS


def _wxyz(scipy_rotation: Rotation) -> np.ndarray:
    return scipy_rotation.as_quat()[..., [3, 0, 1, 2]]  # scipy stores x, y, z, w


def _xyzw(q: np.ndarray) -> np.ndarray:
    return q[..., [1, 2, 3, 0]]


def _same_rotation(a: np.ndarray, b: np.ndarray) -> float:
    """Largest difference between unit quaternions up to sign."""
    sign = np.sign(np.sum(a * b, axis=-1, keepdims=True))
    return float(np.abs(a - sign * b).max())


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(7)


def _random_angles(rng: np.random.Generator, n: int = 500) -> np.ndarray:
    angles = rng.uniform(-180, 180, (n, 3))
    angles[:, 1] = rng.uniform(-89.5, 89.5, n)  # middle angle in its principal range
    return angles


@pytest.mark.parametrize("order", ORDERS)
def test_euler_to_quat_matches_scipy_intrinsic(order: str, rng: np.random.Generator) -> None:
    angles = _random_angles(rng)
    ours = R.euler_to_quat(angles, order)
    theirs = _wxyz(Rotation.from_euler(order.upper(), angles, degrees=True))
    assert _same_rotation(ours, theirs) < 1e-12
    assert np.allclose(np.linalg.norm(ours, axis=-1), 1.0)


@pytest.mark.parametrize("order", ORDERS)
def test_quat_to_euler_matches_scipy(order: str, rng: np.random.Generator) -> None:
    q = R.quat_normalize(rng.normal(size=(500, 4)))
    ours = R.quat_to_euler(q, order)
    theirs = Rotation.from_quat(_xyzw(q)).as_euler(order.upper(), degrees=True)
    assert np.abs(ours - theirs).max() < 1e-9
    assert _same_rotation(R.euler_to_quat(ours, order), q) < 1e-12


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip_in_principal_range(order: str, rng: np.random.Generator) -> None:
    angles = _random_angles(rng)
    assert np.abs(R.quat_to_euler(R.euler_to_quat(angles, order), order) - angles).max() < 1e-9


@pytest.mark.parametrize("order", ORDERS)
def test_gimbal_lock_still_gives_the_same_rotation(order: str) -> None:
    angles = np.array([[30.0, 90.0, 0.0], [10.0, -90.0, 20.0], [-170.0, 90.0, 45.0], [5.0, 89.99999999, 7.0]])
    q = R.euler_to_quat(angles, order)
    back = R.quat_to_euler(q, order)
    assert np.isfinite(back).all()
    assert _same_rotation(R.euler_to_quat(back, order), q) < 1e-7


def test_general_axis_strings_and_bad_orders(rng: np.random.Generator) -> None:
    angles = rng.uniform(-180, 180, (50, 3))
    theirs = _wxyz(Rotation.from_euler("ZXZ", angles, degrees=True))
    assert _same_rotation(R.euler_to_quat(angles, "zxz"), theirs) < 1e-12
    one = R.euler_to_quat(angles[:, :1], "y")
    assert _same_rotation(one, _wxyz(Rotation.from_euler("Y", angles[:, :1], degrees=True))) < 1e-12
    with pytest.raises(ValueError, match="order 'zyq'"):
        R.euler_to_quat(angles, "zyq")
    with pytest.raises(ValueError, match=r"expected \[\.\.\., 2\]"):
        R.euler_to_quat(angles, "zy")
    with pytest.raises(ValueError, match="expected one of"):
        R.quat_to_euler(R.euler_to_quat(angles, "zxz"), "zxz")


def test_products_conjugates_and_rotation_of_vectors(rng: np.random.Generator) -> None:
    a, b = R.quat_normalize(rng.normal(size=(2, 200, 4)))
    v = rng.normal(size=(200, 3))
    ra, rb = Rotation.from_quat(_xyzw(a)), Rotation.from_quat(_xyzw(b))
    assert _same_rotation(R.quat_mul(a, b), _wxyz(ra * rb)) < 1e-12
    assert np.abs(R.quat_rotate(a, v) - ra.apply(v)).max() < 1e-12
    assert np.abs(R.quat_rotate(R.quat_conj(a), R.quat_rotate(a, v)) - v).max() < 1e-12
    unnormalised = 3.0 * a
    assert np.abs(R.quat_mul(unnormalised, R.quat_inv(unnormalised)) - [1, 0, 0, 0]).max() < 1e-12
    assert np.abs(R.quat_to_matrix(a) - ra.as_matrix()).max() < 1e-12
    assert np.abs(R.quat_to_matrix(a) @ v[..., None] - R.quat_rotate(a, v)[..., None]).max() < 1e-12
    assert np.abs(R.quat_normalize(np.zeros(4))).max() == 0.0  # zero stays zero, no NaN


def test_broadcasting_over_leading_axes(rng: np.random.Generator) -> None:
    a = R.quat_normalize(rng.normal(size=(5, 1, 4)))
    b = R.quat_normalize(rng.normal(size=(1, 7, 4)))
    out = R.quat_mul(a, b)
    assert out.shape == (5, 7, 4)
    assert np.allclose(out[3, 4], R.quat_mul(a[3, 0], b[0, 4]))


def test_matrix_to_quat_inverts_quat_to_matrix_including_half_turns(rng: np.random.Generator) -> None:
    q = R.quat_normalize(rng.normal(size=(500, 4)))
    special = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0.6, 0.8, 0], [1e-9, 0, 0.6, 0.8]])
    q = np.concatenate([q, R.quat_normalize(special)])
    back = R.matrix_to_quat(R.quat_to_matrix(q))
    assert _same_rotation(back, q) < 1e-9
    assert (back[:, 0] >= 0).all()
    m = Rotation.from_quat(_xyzw(q)).as_matrix()
    assert _same_rotation(R.matrix_to_quat(m), _wxyz(Rotation.from_matrix(m))) < 1e-9


def test_axis_angle_yaw_and_shortest_arc(rng: np.random.Generator) -> None:
    axis, angle = rng.normal(size=(100, 3)), rng.uniform(-np.pi, np.pi, 100)
    rotvec = axis / np.linalg.norm(axis, axis=-1, keepdims=True) * angle[:, None]
    assert _same_rotation(R.quat_from_axis_angle(axis, angle), _wxyz(Rotation.from_rotvec(rotvec))) < 1e-12
    forward = R.quat_rotate(R.yaw_quat(angle), np.array([0.0, 0.0, 1.0]))
    assert np.abs(forward - np.stack([np.sin(angle), 0 * angle, np.cos(angle)], -1)).max() < 1e-12
    u, v = rng.normal(size=(2, 100, 3))
    turned = R.quat_rotate(R.quat_between(u, v), u)
    assert np.abs(turned / np.linalg.norm(turned, axis=-1, keepdims=True) - v / np.linalg.norm(v, axis=-1, keepdims=True)).max() < 1e-12
    # Shortest arc: the turn angle equals the angle between the vectors.
    w = R.quat_between(u, v)[:, 0]
    cos_uv = np.sum(u * v, -1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
    assert np.abs(2 * np.arccos(np.clip(w, -1, 1)) - np.arccos(cos_uv)).max() < 1e-6
    # Opposite directions: a half turn that still maps u onto v.
    u = np.array([[0.0, 0.0, 2.0], [3.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    q = R.quat_between(u, -u)
    assert np.abs(q[:, 0]).max() < 1e-12
    assert np.abs(R.quat_rotate(q, u) + u).max() < 1e-12


# ----------------------------------------------------------------------------------- torch
def test_torch_matches_numpy_and_keeps_dtype(rng: np.random.Generator) -> None:
    angles = _random_angles(rng, 100)
    q = R.quat_normalize(rng.normal(size=(100, 4)))
    v = rng.normal(size=(100, 3))
    cases = [
        (R.euler_to_quat, (angles, "yzx")),
        (R.quat_to_euler, (q, "xzy")),
        (R.quat_mul, (q, q[::-1])),
        (R.quat_rotate, (q, v)),
        (R.quat_inv, (2 * q,)),
        (R.quat_to_matrix, (q,)),
        (R.matrix_to_quat, (R.quat_to_matrix(q),)),
        (R.quat_between, (v, v[::-1])),
        (R.quat_from_axis_angle, (v, angles[:, 0])),
        (R.yaw_quat, (angles[:, 0],)),
    ]
    for fn, args in cases:
        expected = fn(*args)
        got = fn(*[torch.tensor(a.copy()) if isinstance(a, np.ndarray) else a for a in args])
        assert isinstance(got, torch.Tensor) and got.dtype == torch.float64, fn.__name__
        assert np.abs(got.numpy() - expected).max() < 1e-10, fn.__name__
    as_float32 = R.quat_mul(torch.tensor(q, dtype=torch.float32), q)  # numpy meets torch: torch wins
    assert as_float32.dtype == torch.float32


def test_autograd_gradcheck() -> None:
    gen = torch.Generator().manual_seed(0)
    angles = (torch.rand(6, 3, generator=gen, dtype=torch.float64) * 140 - 70).requires_grad_()
    q = torch.randn(6, 4, generator=gen, dtype=torch.float64).requires_grad_()
    v = torch.randn(6, 3, generator=gen, dtype=torch.float64).requires_grad_()
    assert torch.autograd.gradcheck(lambda a: R.euler_to_quat(a, "zyx"), (angles,))
    assert torch.autograd.gradcheck(lambda a: R.quat_to_euler(R.euler_to_quat(a, "xyz"), "xyz"), (angles,))
    assert torch.autograd.gradcheck(lambda a, b: R.quat_rotate(R.quat_normalize(a), b), (q, v))
    assert torch.autograd.gradcheck(lambda a: R.quat_mul(a, a.flip(0)), (q,))
    assert torch.autograd.gradcheck(lambda a: R.matrix_to_quat(R.quat_to_matrix(R.quat_normalize(a))), (q,))
    # The Euler round trip is the identity, so its gradient is too.
    (grad,) = torch.autograd.grad(R.quat_to_euler(R.euler_to_quat(angles, "zyx"), "zyx").sum(), angles)
    assert torch.allclose(grad, torch.ones_like(grad))
