"""Quaternion, Euler-angle and rotation-matrix maths for numpy arrays and torch tensors.

Every function takes numpy arrays *or* torch tensors and returns the same kind; torch inputs
keep autograd. There is one implementation: the array module (``numpy`` or ``torch``) is picked
from the inputs, and both are called through the names they share (``stack``, ``sum``,
``arctan2``, ``where`` ...).

Conventions (see ``docs/design.md``):

- quaternions are ``(w, x, y, z)`` in the last axis, Hamilton product, ``v' = q v q*``;
- Euler angles are in **degrees**, ``[..., 3]`` in the order of the order string, which is the
  BVH channel order: ``order="zyx"`` means ``q = qZ(a0) qY(a1) qX(a2)``, i.e. ``R = Rz Ry Rx``
  (scipy spells this ``Rotation.from_euler("ZYX", a, degrees=True)``: upper case = intrinsic);
- rotation matrices act on column vectors, ``[..., 3, 3]``.
"""

from __future__ import annotations

from types import ModuleType
from typing import Union

import numpy as np
import torch

from smlib.errors import SmlibError

__all__ = [
    "Array", "AXES", "EULER_ORDERS", "quat_normalize", "quat_mul", "quat_conj", "quat_inv", "quat_rotate",
    "quat_from_axis_angle", "yaw_quat", "quat_between", "euler_to_quat", "quat_to_euler", "quat_to_matrix",
    "matrix_to_quat", "fix_quaternion_signs",
]

Array = Union[np.ndarray, torch.Tensor]

AXES = {"x": 0, "y": 1, "z": 2}
EULER_ORDERS = ("xyz", "xzy", "yxz", "yzx", "zxy", "zyx")


def _xp(*arrays: object) -> ModuleType:
    """The array module of the inputs: torch if any input is a tensor, else numpy."""
    return torch if any(isinstance(a, torch.Tensor) for a in arrays) else np


def _as(x: object, like: Array) -> Array:
    """``x`` as an array of the kind, dtype (and device) of ``like``."""
    if isinstance(like, torch.Tensor):
        if isinstance(x, np.ndarray) and not x.flags.writeable:
            x = x.copy()  # torch refuses to share read-only memory (e.g. skeleton.OFFSETS)
        return torch.as_tensor(x, dtype=like.dtype, device=like.device)
    return np.asarray(x, dtype=like.dtype)


def _float(x: object) -> Array:
    """A floating-point array (numpy float64 unless already floating) or tensor as given."""
    if isinstance(x, np.ndarray) and x.dtype.kind == "f":
        return x
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.double()
    x = np.asarray(x)
    return x if x.dtype.kind == "f" else x.astype(np.float64)


def _pair(a: object, b: object) -> tuple[Array, Array]:
    """Two inputs as arrays of one kind; a numpy input meeting a tensor becomes a tensor."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        like = a if isinstance(a, torch.Tensor) else b
        return _as(a, _float(like)), _as(b, _float(like))
    return _float(a), _float(b)


def _cross(a: Array, b: Array) -> Array:
    """Cross product over the last axis, broadcasting the leading ones."""
    xp = _xp(a, b)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return xp.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], axis=-1)


def _dot(a: Array, b: Array) -> Array:
    """Dot product over the last axis, keeping it: ``[..., 1]``."""
    return _xp(a, b).sum(a * b, axis=-1, keepdims=True)


# ------------------------------------------------------------------------------------ basics
def quat_normalize(q: Array, eps: float = 1e-12) -> Array:
    """Scale quaternions ``[..., 4]`` to unit length (a zero quaternion stays zero)."""
    q = _float(q)
    xp = _xp(q)
    return q / xp.clip(xp.sqrt(_dot(q, q)), eps, None)


def quat_mul(a: Array, b: Array) -> Array:
    """Hamilton product ``a b`` of quaternions ``[..., 4]`` (leading axes broadcast)."""
    a, b = _pair(a, b)
    xp = _xp(a, b)
    aw, ax, ay, az = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bw, bx, by, bz = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return xp.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: Array) -> Array:
    """Conjugate ``(w, -x, -y, -z)`` of quaternions ``[..., 4]``."""
    q = _float(q)
    return q * _as([1.0, -1.0, -1.0, -1.0], q)


def quat_inv(q: Array) -> Array:
    """Inverse ``q* / |q|^2`` of quaternions ``[..., 4]`` (equals the conjugate for unit q)."""
    q = _float(q)
    return quat_conj(q) / _dot(q, q)


def quat_rotate(q: Array, v: Array) -> Array:
    """Rotate vectors ``v [..., 3]`` by unit quaternions ``q [..., 4]``: ``q v q*``."""
    q, v = _pair(q, v)
    w, u = q[..., :1], q[..., 1:]
    uv = _cross(u, v)
    return v + 2.0 * (w * uv + _cross(u, uv))


def quat_from_axis_angle(axis: Array, angle: Array) -> Array:
    """Quaternions ``[..., 4]`` turning ``angle [...]`` radians about ``axis [..., 3]``."""
    axis, angle = _pair(axis, angle)
    xp = _xp(axis, angle)
    axis = axis / xp.sqrt(_dot(axis, axis))
    half = angle[..., None] / 2.0
    return xp.concatenate([xp.cos(half), xp.sin(half) * axis], axis=-1)


def yaw_quat(angle: Array) -> Array:
    """Quaternions ``[..., 4]`` turning ``angle [...]`` radians about +Y: ``(cos a/2, 0, sin a/2, 0)``."""
    angle = _float(angle)
    xp = _xp(angle)
    zero = xp.zeros_like(angle)
    return xp.stack([xp.cos(angle / 2), zero, xp.sin(angle / 2), zero], axis=-1)


def quat_between(u: Array, v: Array) -> Array:
    """Shortest-arc unit quaternions ``[..., 4]`` turning directions ``u`` into ``v`` ``[..., 3]``.

    ``w = |u||v| + u.v``, vector part ``u x v``, normalised. Opposite directions (no unique
    shortest arc) get a half turn about an axis perpendicular to ``u``.
    """
    u, v = _pair(u, v)
    xp = _xp(u, v)
    w = xp.sqrt(_dot(u, u) * _dot(v, v)) + _dot(u, v)
    q = xp.concatenate([w, _cross(u, v)], axis=-1)
    # Opposite vectors: w and u x v vanish together; turn about u x X (or u x Z if u is along X).
    length = xp.sqrt(_dot(q, q))
    scale = xp.sqrt(_dot(u, u) * _dot(v, v))
    opposite = length <= 1e-9 * xp.clip(scale, 1e-30, None)
    if bool(opposite.any()):
        x_axis, z_axis = _as([1.0, 0.0, 0.0], u), _as([0.0, 0.0, 1.0], u)
        along_x = xp.abs(u[..., :1]) >= 0.9 * xp.sqrt(_dot(u, u))
        axis = _cross(u, xp.where(along_x, z_axis, x_axis))
        half_turn = xp.concatenate([xp.zeros_like(w), axis], axis=-1)
        q = xp.where(opposite, half_turn, q)
    return quat_normalize(q)


# ---------------------------------------------------------------------------- Euler angles
def _axis_quat(axis: str, angle_rad: Array) -> Array:
    """Quaternions ``[..., 4]`` turning ``angle_rad [...]`` about the coordinate axis 'x'|'y'|'z'."""
    xp = _xp(angle_rad)
    half = angle_rad / 2.0
    zero = xp.zeros_like(half)
    parts = [zero, zero, zero]
    parts[AXES[axis]] = xp.sin(half)
    return xp.stack([xp.cos(half), *parts], axis=-1)


def _check_order(order: str, tait_bryan: bool) -> str:
    order = order.lower()
    if tait_bryan and order not in EULER_ORDERS:
        raise SmlibError(f"Euler order {order!r}: expected one of {', '.join(EULER_ORDERS)}")
    if not order or any(a not in AXES for a in order):
        raise SmlibError(f"Euler order {order!r}: expected a string of axes 'x', 'y', 'z'")
    return order


def euler_to_quat(angles: Array, order: str = "zyx") -> Array:
    """Unit quaternions ``[..., 4]`` from Euler angles in degrees ``[..., len(order)]``.

    ``order="zyx"`` gives ``q = qZ(a[..., 0]) qY(a[..., 1]) qX(a[..., 2])`` (rotations about the
    moving axes, as BVH channels are listed). Any axis string works here ("zxz", "y" ...).
    """
    order = _check_order(order, tait_bryan=False)
    angles = _float(angles)
    if angles.shape[-1] != len(order):
        raise SmlibError(f"angles of shape {tuple(angles.shape)}: expected [..., {len(order)}] for order {order!r}")
    half = angles * (np.pi / 360.0)
    if order not in EULER_ORDERS:  # proper Euler or other axis strings: multiply the factors
        q = _axis_quat(order[0], 2 * half[..., 0])
        for k in range(1, len(order)):
            q = quat_mul(q, _axis_quat(order[k], 2 * half[..., k]))
        return q
    # Tait-Bryan: q_i(a) q_j(b) q_k(c) in closed form, using e_i x e_j = s e_k.
    xp = _xp(half)
    c, s = xp.cos(half), xp.sin(half)
    ca, cb, cc, sa, sb, sc = c[..., 0], c[..., 1], c[..., 2], s[..., 0], s[..., 1], s[..., 2]
    i, j, k = (AXES[a] for a in order)
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    parts = [ca * cb * cc - sign * sa * sb * sc, None, None, None]
    parts[1 + i] = sa * cb * cc + sign * ca * sb * sc
    parts[1 + j] = ca * sb * cc - sign * sa * cb * sc
    parts[1 + k] = sign * sa * sb * cc + ca * cb * sc
    return xp.stack(parts, axis=-1)


def quat_to_euler(q: Array, order: str = "zyx") -> Array:
    """Euler angles in degrees ``[..., 3]`` (inverse of :func:`euler_to_quat`) of quaternions ``[..., 4]``.

    Middle angle in [-90, 90], outer ones in (-180, 180]. In gimbal lock (middle angle at +-90)
    the last angle is set to 0 and the first one carries the whole turn.
    """
    order = _check_order(order, tait_bryan=True)
    xp = _xp(q)
    m = quat_to_matrix(quat_normalize(q))
    i, j, k = (AXES[a] for a in order)
    s = 1.0 if (j - i) % 3 == 1 else -1.0  # +1 for cyclic orders (xyz, yzx, zxy)
    # R = R_i(a) R_j(b) R_k(c):  R[i,k] = s sin b,  R[j,k] / R[k,k] give a,  R[i,j] / R[i,i] give c.
    cos_b = xp.sqrt(m[..., i, i] ** 2 + m[..., i, j] ** 2)
    b = xp.arctan2(s * m[..., i, k], cos_b)
    a = xp.arctan2(-s * m[..., j, k], m[..., k, k])
    c = xp.arctan2(-s * m[..., i, j], m[..., i, i])
    locked = cos_b < 1e-7
    if bool(locked.any()):  # with c = 0, column j of R is R_i(a) e_j = cos a e_j + s sin a e_k
        a = xp.where(locked, xp.arctan2(s * m[..., k, j], m[..., j, j]), a)
        c = xp.where(locked, xp.zeros_like(c), c)
    return xp.stack([a, b, c], axis=-1) * (180.0 / np.pi)


# ------------------------------------------------------------------------ rotation matrices
def quat_to_matrix(q: Array) -> Array:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``[..., 4]``."""
    q = _float(q)
    xp = _xp(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    x2, y2, z2 = 2 * x, 2 * y, 2 * z
    wx, wy, wz, xx, xy, xz, yy, yz, zz = w * x2, w * y2, w * z2, x * x2, x * y2, x * z2, y * y2, y * z2, z * z2
    entries = [1 - (yy + zz), xy - wz, xz + wy, xy + wz, 1 - (xx + zz), yz - wx, xz - wy, yz + wx, 1 - (xx + yy)]
    return xp.stack(entries, axis=-1).reshape(*q.shape[:-1], 3, 3)


def matrix_to_quat(m: Array) -> Array:
    """Unit quaternions ``[..., 4]`` (``w >= 0``) of rotation matrices ``[..., 3, 3]``.

    Each of the four classic formulas divides by one of ``4w, 4x, 4y, 4z``; per matrix the one
    with the largest denominator is kept, so no branch divides by a small number.
    """
    m = _float(m)
    xp = _xp(m)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    # 4 w^2, 4 x^2, 4 y^2, 4 z^2 from the trace and the diagonal.
    squares = xp.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], axis=-1)
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    s21, s02, s10 = m[..., 2, 1] + m[..., 1, 2], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 0] + m[..., 0, 1]
    candidates = xp.stack(
        [
            xp.stack([squares[..., 0], d21, d02, d10], axis=-1),
            xp.stack([d21, squares[..., 1], s10, s02], axis=-1),
            xp.stack([d02, s10, squares[..., 2], s21], axis=-1),
            xp.stack([d10, s02, s21, squares[..., 3]], axis=-1),
        ],
        axis=-2,
    )  # row r is 4 * q * q[r]
    best = squares.argmax(axis=-1)
    if xp is torch:
        q = torch.gather(candidates, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    else:
        q = np.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = quat_normalize(q)
    return xp.where(q[..., :1] < 0, -q, q)


# ------------------------------------------------------------------------------ sign continuity
def fix_quaternion_signs(q: Array) -> Array:
    """Flip quaternions ``[..., T, J, 4]`` so each has a non-negative dot product with the previous frame.

    ``q`` and ``-q`` are the same rotation, but a sign flip between frames is a jump of up to 2 in
    every component: harmless for a pose, fatal for anything that filters or diffuses the
    channels. A flip is needed where consecutive frames disagree, and the sign of frame t is
    the cumulative product of those flips (vectorised, no loop over frames). The first frame
    keeps its sign. numpy (float64) or torch.
    """
    if q.shape[-1] != 4 or q.ndim < 3:
        raise SmlibError(f"fix_quaternion_signs expects quaternions [..., T, J, 4], got shape {tuple(q.shape)}")
    q = _float(q) if isinstance(q, torch.Tensor) else np.asarray(q, dtype=np.float64)
    xp = _xp(q)
    agree = (q[..., 1:, :, :] * q[..., :-1, :, :]).sum(-1)  # [..., T-1, J]
    flips = xp.where(agree < 0, -1.0, 1.0)
    if xp is torch:
        flips = flips.to(q.dtype)
        signs = torch.cat([torch.ones_like(flips[..., :1, :]), torch.cumprod(flips, dim=-2)], dim=-2)
    else:
        signs = np.concatenate([np.ones_like(flips[..., :1, :]), np.cumprod(flips, axis=-2)], axis=-2)
    return q * signs[..., None]
