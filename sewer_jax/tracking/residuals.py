"""Pose residuals: two matched rays must meet the pipe wall at the same point (the paper's
§2.2), and the parameterisation both the pair and the chain solvers use.

A frame's pose is updated as in the paper, ``R* = Rx(αx)·Ry(αy)·Rz(αz)·R``, ``t* = t + Δt``,
with ``delta = (αx, αy, αz, Δtx, Δty, Δtz)``. The cylinder leaves a shift along z and a roll
about z unobservable; solvers fix ``αz`` and ``Δtz`` of one frame (the paper's first camera),
and :func:`to_spec_gauge` re-expresses any solution in the SPEC gauge (frame 0 at z = 0, its
x-axis in the world x–z plane). Everything is pure JAX; pose work runs in float64
(``with jax.enable_x64(True)``), the caller's choice.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from sewer_jax.geometry import Pose, ray_cylinder, rot_z, small_angle_rotation

FREE = 6        # parameters of a frame: αx, αy, αz, Δtx, Δty, Δtz
GAUGED = 4      # parameters of the gauge frame: αx, αy, Δtx, Δty
_GAUGE_SLOTS = jnp.array([0, 1, 3, 4])  # where those four sit in a full delta


def apply_delta(pose: Pose, delta: jax.Array) -> Pose:
    """The paper's update of ``pose`` (may be batched) by ``delta[..., 6]``."""
    return Pose(small_angle_rotation(delta[..., :3]) @ pose.R, pose.t + delta[..., 3:])


def gauge_delta(delta4: jax.Array) -> jax.Array:
    """The four free parameters of a gauge frame → a full delta with ``αz = Δtz = 0``."""
    return jnp.zeros(delta4.shape[:-1] + (FREE,), delta4.dtype).at[..., _GAUGE_SLOTS].set(delta4)


def wall_hits(pose: Pose, rays_cam: jax.Array, radius) -> jax.Array:
    """Where camera rays ``[M, 3]`` of a frame at ``pose`` meet the wall: world points ``[M, 3]``."""
    direction = pose.rotate(rays_cam)
    origin = jnp.broadcast_to(pose.t, direction.shape)
    return origin + ray_cylinder(origin, direction, radius)[..., None] * direction


def match_residuals(pose_a: Pose, pose_b: Pose, rays_a: jax.Array, rays_b: jax.Array,
                    radius) -> jax.Array:
    """``[M, 3]`` millimetres between the wall points of matched rays of two frames.

    Both points lie on the cylinder, so the residual is (to second order) tangential: its
    axial and circumferential components carry the information.
    """
    return 1000.0 * (wall_hits(pose_a, rays_a, radius) - wall_hits(pose_b, rays_b, radius))


def to_spec_gauge(poses: Pose) -> Pose:
    """Turn a whole path about and shift it along the pipe axis so that frame 0 sits at z = 0
    with its x-axis in the world x–z plane (SPEC §1). The residuals are unchanged by this."""
    x_axis = poses.R[0, :, 0]
    turn = rot_z(-jnp.arctan2(x_axis[1], x_axis[0]))
    t = (turn @ poses.t[..., None])[..., 0]
    return Pose(turn @ poses.R, t - jnp.array([0.0, 0.0, 1.0], t.dtype) * t[0, 2])
