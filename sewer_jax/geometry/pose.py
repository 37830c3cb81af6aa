"""Rigid camera poses (camera-to-world, SPEC §1: ``p_world = R · p_cam + t``) and rotations.

A :class:`Pose` may carry leading batch dimensions (``R[..., 3, 3]``, ``t[..., 3]``): the poses
of a whole inspection are one ``Pose`` whose methods act on all frames at once, and it is a
pytree, so it passes through ``jit``/``vmap``/``grad`` as is. Quaternions are ``(w, x, y, z)``.
All conversions are smooth at the identity (series expansions where closed forms divide by 0).
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

_SMALL_ANGLE = 1e-4


# ---------------------------------------------------------------------- elementary rotations
def rot_x(angle: jax.Array) -> jax.Array:
    """Rotation matrix about the x axis, ``[..., 3, 3]``."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, i = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([i, o, o], -1), jnp.stack([o, c, -s], -1),
                      jnp.stack([o, s, c], -1)], -2)


def rot_y(angle: jax.Array) -> jax.Array:
    """Rotation matrix about the y axis, ``[..., 3, 3]``."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, i = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, o, s], -1), jnp.stack([o, i, o], -1),
                      jnp.stack([-s, o, c], -1)], -2)


def rot_z(angle: jax.Array) -> jax.Array:
    """Rotation matrix about the z axis, ``[..., 3, 3]``."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    o, i = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack([jnp.stack([c, -s, o], -1), jnp.stack([s, c, o], -1),
                      jnp.stack([o, o, i], -1)], -2)


def skew(v: jax.Array) -> jax.Array:
    """``[v]×``: the matrix with ``skew(v) @ w == cross(v, w)``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1),
                      jnp.stack([-y, x, o], -1)], -2)


# ---------------------------------------------------------------------- conversions
@jax.jit
def quaternion_to_matrix(q: jax.Array) -> jax.Array:
    """Quaternion ``(w, x, y, z)`` ``[..., 4]`` (normalised here) → rotation ``[..., 3, 3]``."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


@jax.jit
def matrix_to_quaternion(m: jax.Array) -> jax.Array:
    """Rotation ``[..., 3, 3]`` → unit quaternion ``(w, x, y, z)`` with ``w ≥ 0`` (SPEC §4).

    Shepperd's method: of the four candidate formulas, use the one with the largest divisor,
    so the result is accurate (and differentiable) for every rotation, 180° included.
    """
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    candidates = jnp.stack([
        jnp.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                   m[..., 1, 0] - m[..., 0, 1]], -1),
        jnp.stack([m[..., 2, 1] - m[..., 1, 2], 1 + m00 - m11 - m22, m[..., 0, 1] + m[..., 1, 0],
                   m[..., 0, 2] + m[..., 2, 0]], -1),
        jnp.stack([m[..., 0, 2] - m[..., 2, 0], m[..., 0, 1] + m[..., 1, 0], 1 - m00 + m11 - m22,
                   m[..., 1, 2] + m[..., 2, 1]], -1),
        jnp.stack([m[..., 1, 0] - m[..., 0, 1], m[..., 0, 2] + m[..., 2, 0],
                   m[..., 1, 2] + m[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], -2)  # [..., 4 candidates, 4 components]; candidate i has 4·q_i² in component i
    pivots = jnp.stack([1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    best = jnp.argmax(pivots, axis=-1)
    q = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return jnp.where(q[..., :1] < 0, -q, q)


@jax.jit
def rotvec_to_matrix(w: jax.Array) -> jax.Array:
    """Rotation vector (axis · angle) ``[..., 3]`` → rotation ``[..., 3, 3]`` (Rodrigues)."""
    theta2 = jnp.sum(w * w, axis=-1)
    small = theta2 < _SMALL_ANGLE ** 2
    theta = jnp.sqrt(jnp.where(small, 1.0, theta2))
    a = jnp.where(small, 1 - theta2 / 6, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24, (1 - jnp.cos(theta)) / jnp.where(small, 1.0, theta2))
    k = skew(w)
    eye = jnp.broadcast_to(jnp.eye(3, dtype=w.dtype), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


@jax.jit
def quaternion_to_rotvec(q: jax.Array) -> jax.Array:
    """Unit quaternion ``[..., 4]`` → rotation vector ``[..., 3]`` with angle in ``[0, π]``."""
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    q = jnp.where(q[..., :1] < 0, -q, q)
    w, v = q[..., 0], q[..., 1:]
    s2 = jnp.sum(v * v, axis=-1)
    small = s2 < _SMALL_ANGLE ** 2
    s = jnp.sqrt(jnp.where(small, 1.0, s2))
    # angle = 2 atan2(|v|, w); factor = angle / |v|, → 2/w (1 - s²/(3w²)) near 0.
    factor = jnp.where(small, 2.0 / w * (1 - s2 / (3 * w * w)), 2 * jnp.arctan2(s, w) / s)
    return factor[..., None] * v


def matrix_to_rotvec(m: jax.Array) -> jax.Array:
    """Rotation ``[..., 3, 3]`` → rotation vector ``[..., 3]`` (via the quaternion: stable at π)."""
    return quaternion_to_rotvec(matrix_to_quaternion(m))


def roll_yaw_pitch(R: jax.Array) -> jax.Array:
    """The angles ``(roll, yaw, pitch)`` ``[..., 3]`` of ``R = Rz(roll) · Ry(yaw) · Rx(pitch)``.

    For a camera looking down the pipe: pitch tilts the view up/down, yaw left/right, roll
    turns the image about the pipe axis (how the synthetic robot drives are parameterised).
    """
    yaw = -jnp.arcsin(jnp.clip(R[..., 2, 0], -1.0, 1.0))
    pitch = jnp.arctan2(R[..., 2, 1], R[..., 2, 2])
    roll = jnp.arctan2(R[..., 1, 0], R[..., 0, 0])
    return jnp.stack([roll, yaw, pitch], axis=-1)


def from_roll_yaw_pitch(angles: jax.Array) -> jax.Array:
    """``Rz(roll) · Ry(yaw) · Rx(pitch)`` for ``angles[..., 3] = (roll, yaw, pitch)``; the
    inverse of :func:`roll_yaw_pitch`."""
    angles = jnp.asarray(angles)
    return rot_z(angles[..., 0]) @ rot_y(angles[..., 1]) @ rot_x(angles[..., 2])


def small_angle_rotation(alpha: jax.Array) -> jax.Array:
    """``Rx(αx) · Ry(αy) · Rz(αz)``: the paper's rotation update (its linearisation is
    ``I + [α]×``, the matrix of the paper's linearised line-of-sight equation)."""
    return rot_x(alpha[..., 0]) @ rot_y(alpha[..., 1]) @ rot_z(alpha[..., 2])


# ---------------------------------------------------------------------- the pose
@dataclasses.dataclass(frozen=True)
class Pose:
    """Camera-to-world rigid transform ``p_world = R · p_cam + t``; a pytree, may be batched.

    Attributes:
        R: rotation matrices ``[..., 3, 3]`` (columns: the camera axes in world coordinates).
        t: camera centres in world coordinates ``[..., 3]``, metres.
    """

    R: jax.Array
    t: jax.Array

    # -------------------------------------------------------------- construction
    @classmethod
    def identity(cls, batch_shape: tuple[int, ...] = (), dtype=None) -> "Pose":
        dtype = dtype or jnp.result_type(float)
        return cls(jnp.broadcast_to(jnp.eye(3, dtype=dtype), (*batch_shape, 3, 3)),
                   jnp.zeros((*batch_shape, 3), dtype))

    @classmethod
    def from_quaternion(cls, q: jax.Array, t: jax.Array) -> "Pose":
        q, t = jnp.asarray(q), jnp.asarray(t)
        return cls(quaternion_to_matrix(q), t)

    @classmethod
    def from_rotvec(cls, w: jax.Array, t: jax.Array) -> "Pose":
        w, t = jnp.asarray(w), jnp.asarray(t)
        return cls(rotvec_to_matrix(w), t)

    @classmethod
    def from_matrix(cls, m: jax.Array) -> "Pose":
        """From homogeneous ``[..., 4, 4]`` matrices."""
        m = jnp.asarray(m)
        return cls(m[..., :3, :3], m[..., :3, 3])

    @classmethod
    def stack(cls, poses: "list[Pose]") -> "Pose":
        """Stack unbatched poses into one batched pose (leading axis = frame)."""
        return cls(jnp.stack([p.R for p in poses]), jnp.stack([p.t for p in poses]))

    # -------------------------------------------------------------- conversions
    def as_quaternion(self) -> jax.Array:
        """``(w, x, y, z)`` with ``w ≥ 0``, ``[..., 4]``."""
        return matrix_to_quaternion(self.R)

    def as_rotvec(self) -> jax.Array:
        return matrix_to_rotvec(self.R)

    def as_matrix(self) -> jax.Array:
        """Homogeneous ``[..., 4, 4]`` matrices."""
        top = jnp.concatenate([self.R, self.t[..., :, None]], axis=-1)
        bottom = jnp.broadcast_to(jnp.array([0, 0, 0, 1], self.R.dtype), (*top.shape[:-2], 1, 4))
        return jnp.concatenate([top, bottom], axis=-2)

    # -------------------------------------------------------------- group operations
    def compose(self, other: "Pose") -> "Pose":
        """``self ∘ other``: first ``other``, then ``self`` (``(A @ B).apply(p) == A.apply(B.apply(p))``)."""
        return Pose(self.R @ other.R, (self.R @ other.t[..., :, None])[..., 0] + self.t)

    __matmul__ = compose

    def inverse(self) -> "Pose":
        Rt = jnp.swapaxes(self.R, -1, -2)
        return Pose(Rt, -(Rt @ self.t[..., :, None])[..., 0])

    def apply(self, p_cam: jax.Array) -> jax.Array:
        """Camera-frame points ``[..., 3]`` → world; broadcasts like ``R @ p``."""
        return jnp.einsum("...ij,...j->...i", self.R, p_cam) + self.t

    def apply_inverse(self, p_world: jax.Array) -> jax.Array:
        """World points ``[..., 3]`` → camera frame."""
        return jnp.einsum("...ji,...j->...i", self.R, p_world - self.t)

    def rotate(self, d_cam: jax.Array) -> jax.Array:
        """Camera-frame directions → world directions (no translation)."""
        return jnp.einsum("...ij,...j->...i", self.R, d_cam)

    def small_angle_update(self, alpha: jax.Array, dt: jax.Array) -> "Pose":
        """The paper's iterate update: ``R* = Rx(αx)·Ry(αy)·Rz(αz)·R``, ``t* = t + Δt``."""
        return Pose(small_angle_rotation(alpha) @ self.R, self.t + dt)

    # -------------------------------------------------------------- batches
    @property
    def batch_shape(self) -> tuple[int, ...]:
        return tuple(self.t.shape[:-1])

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("an unbatched Pose has no length")
        return self.batch_shape[0]

    def __getitem__(self, index) -> "Pose":
        return Pose(self.R[index], self.t[index])


def axis_poses(count: int, spacing_m: float, dtype=None) -> Pose:
    """The commercial assumption: camera on the pipe axis, ``R = I``, ``z = k · spacing``."""
    dtype = dtype or jnp.result_type(float)
    z = jnp.arange(count, dtype=dtype) * spacing_m
    t = jnp.stack([jnp.zeros_like(z), jnp.zeros_like(z), z], axis=-1)
    return Pose(jnp.broadcast_to(jnp.eye(3, dtype=dtype), (count, 3, 3)), t)


jax.tree_util.register_dataclass(Pose, data_fields=["R", "t"], meta_fields=[])
