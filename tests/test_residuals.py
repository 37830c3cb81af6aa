"""The pose residual and its parameterisation (shared by the pair and chain solvers)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sewer_jax.geometry import Pose, rot_x, rot_y, rot_z, wall_point
from sewer_jax.synth.trajectory import TrajectorySpec, robot_trajectory
from sewer_jax.tracking import apply_delta, gauge_delta, match_residuals, to_spec_gauge, wall_hits

RADIUS = 0.15


@pytest.fixture(autouse=True)
def float64():
    with jax.enable_x64(True):
        yield


def truth(count=4, seed=1):
    poses = robot_trajectory(TrajectorySpec(count=count, seed=seed))
    return Pose(jnp.asarray(poses.R), jnp.asarray(poses.t))


def rays_to(pose: Pose, points):
    p = pose.apply_inverse(points)
    return p / jnp.linalg.norm(p, axis=-1, keepdims=True)


def shared_points(rng, z0, count=30):
    theta = rng.uniform(0, 2 * np.pi, count)
    z = z0 + rng.uniform(0.06, 0.12, count)
    return wall_point(jnp.asarray(theta), jnp.asarray(z), RADIUS)


def test_apply_delta_is_the_papers_update():
    pose = truth()[1]
    delta = jnp.array([0.01, -0.02, 0.005, 0.001, -0.002, 0.003])
    updated = apply_delta(pose, delta)
    np.testing.assert_allclose(updated.R, rot_x(0.01) @ rot_y(-0.02) @ rot_z(0.005) @ pose.R)
    np.testing.assert_allclose(updated.t, pose.t + delta[3:])
    full = gauge_delta(jnp.array([1.0, 2.0, 3.0, 4.0]))
    np.testing.assert_array_equal(full, [1.0, 2.0, 0.0, 3.0, 4.0, 0.0])


def test_exact_matches_have_zero_residual_and_wrong_poses_do_not():
    rng = np.random.default_rng(0)
    poses = truth()
    points = shared_points(rng, float(poses.t[1, 2]))
    rays_a, rays_b = rays_to(poses[0], points), rays_to(poses[1], points)
    np.testing.assert_allclose(wall_hits(poses[0], rays_a, RADIUS), points, atol=1e-12)
    assert np.abs(match_residuals(poses[0], poses[1], rays_a, rays_b, RADIUS)).max() < 1e-9
    moved = apply_delta(poses[1], jnp.array([0.0, 0.0, 0.0, 0.002, 0.0, 0.0]))
    assert np.abs(match_residuals(poses[0], moved, rays_a, rays_b, RADIUS)).max() > 0.5


def test_the_gauge_freedoms_leave_residuals_unchanged_and_spec_gauge_removes_them():
    rng = np.random.default_rng(1)
    poses = truth()
    points = shared_points(rng, float(poses.t[1, 2]))
    rays_a, rays_b = rays_to(poses[0], points), rays_to(poses[1], points)
    turn = rot_z(0.4)
    moved = Pose(turn @ poses.R, (turn @ poses.t[..., None])[..., 0] + jnp.array([0, 0, 1.5]))
    assert np.abs(match_residuals(moved[0], moved[1], rays_a, rays_b, RADIUS)).max() < 1e-9
    back = to_spec_gauge(moved)
    np.testing.assert_allclose(back.R, poses.R, atol=1e-12)
    np.testing.assert_allclose(back.t, poses.t, atol=1e-12)
    assert float(back.t[0, 2]) == 0.0 and abs(float(back.R[0, 1, 0])) < 1e-15
