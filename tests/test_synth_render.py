"""The robot's camera: trajectories and the flash-lit, noisy fisheye renderer."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sewer_jax.geometry import Pose, WallGrid, wall_point
from sewer_jax.synth import default_camera
from sewer_jax.synth.render import RenderSettings, SensorRays, WallTexture, render_photos
from sewer_jax.synth.trajectory import TrajectorySpec, robot_trajectory

RADIUS = 0.15
CAMERA = default_camera(256)
SENSOR = SensorRays.of(CAMERA)
CLEAN = RenderSettings(read_noise=0.0, shot_noise=0.0, vignetting=0.0, specular=0.0)


# ---------------------------------------------------------------------- trajectories
def test_trajectory_respects_gauge_and_limits():
    spec = TrajectorySpec(count=300, seed=3, offset_below_axis_m=0.013, wander_m=0.012,
                          tilt_deg=5.0, roll_deg=5.0, jerk_probability=0.1)
    poses = robot_trajectory(spec)
    R, t = np.asarray(poses.R), np.asarray(poses.t)
    assert t[0, 2] == 0.0 and abs(R[0, 1, 0]) < 1e-15  # frame 0: z = 0, x-axis in the x–z plane
    assert np.hypot(t[:, 0], t[:, 1]).max() <= 0.025 + 1e-12
    assert np.mean(t[:, 1]) > 0.005  # below the axis (+y is down)
    optical_axis = R[:, :, 2]
    tilt = np.degrees(np.arccos(np.clip(optical_axis[:, 2], -1, 1)))
    assert tilt.max() <= 5.0 * math.sqrt(2) + 1e-9
    np.testing.assert_allclose(np.einsum("kij,kil->kjl", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    steps = np.diff(t[:, 2])
    assert np.all(steps >= 0) and abs(np.median(steps) - 0.05) < 0.003


def test_trajectory_is_seeded_and_smooth():
    a = robot_trajectory(TrajectorySpec(count=100, seed=1))
    b = robot_trajectory(TrajectorySpec(count=100, seed=1))
    c = robot_trajectory(TrajectorySpec(count=100, seed=2))
    np.testing.assert_array_equal(a.t, b.t)
    assert not np.allclose(a.t, c.t)
    smooth = robot_trajectory(TrajectorySpec(count=200, seed=4, jerk_probability=0.0))
    lateral_steps = np.abs(np.diff(np.asarray(smooth.t)[:, 0]))
    assert lateral_steps.max() < 0.003  # no jumps of more than 3 mm between frames


@pytest.mark.parametrize("bad, message", [
    (dict(count=0), "count must be at least 1"), (dict(count=5, tilt_deg=6.0), "tilt_deg"),
    (dict(count=5, offset_below_axis_m=0.02, wander_m=0.01), "offset_below_axis_m"),
    (dict(count=5, spacing_m=0.0), "spacing_m")])
def test_trajectory_spec_validation(bad, message):
    with pytest.raises(ValueError, match=message):
        robot_trajectory(TrajectorySpec(**bad))


# ---------------------------------------------------------------------- renderer
def dotted_wall(dots, grid: WallGrid, albedo=0.08, sigma_px=2.0):
    """A dark wall with bright Gaussian dots at the given (theta, z)."""
    rows, cols = np.mgrid[0:grid.rows, 0:grid.cols].astype(np.float32)
    grey = np.full((grid.rows, grid.cols), albedo * 255, np.float32)
    for theta, z in dots:
        r0, c0 = (z - grid.z0_m) / grid.m_per_px, theta / (2 * np.pi) * grid.cols
        dc = (cols - c0 + grid.cols / 2) % grid.cols - grid.cols / 2
        grey += 230 * np.exp(-0.5 * ((rows - r0) ** 2 + dc ** 2) / sigma_px ** 2)
    rgb = np.repeat(np.clip(grey, 0, 255)[..., None], 3, axis=-1).astype(np.uint8)
    return rgb


def render_one(pose, texture, settings=CLEAN, seed=0):
    batch = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32)[None], pose)
    keys = jax.random.PRNGKey(seed)[None]
    return np.asarray(render_photos(batch, SENSOR, texture, RADIUS, keys, settings))[0]


def test_a_wall_point_is_drawn_where_the_truth_pose_projects_it():
    grid = WallGrid.spanning(300.0, -0.1, 0.5, cols=1200)
    # Dots a few image pixels wide (the renderer point-samples each pixel, like a sensor
    # without an anti-aliasing filter, so sub-pixel dots would alias).
    dots = [(math.radians(a), z) for a, z in ((30, 0.05), (100, 0.08), (200, 0.03), (290, 0.10),
                                                (355, 0.06), (160, 0.09))]
    rgb = dotted_wall(dots, grid, sigma_px=4.0)
    zeros = np.zeros(rgb.shape[:2], np.float32)
    texture = WallTexture.from_arrays(rgb, zeros, zeros, grid.z0_m, grid.mm_per_px)
    R = np.asarray(robot_trajectory(TrajectorySpec(count=9, seed=5, tilt_deg=4.0)).R[8])
    pose = Pose(R, np.array([0.011, 0.017, 0.0]))
    image = render_one(pose, texture).astype(np.float64).mean(axis=-1)
    for theta, z in dots:
        expected = np.asarray(CAMERA.project(pose.apply_inverse(wall_point(theta, z, RADIUS))))
        u0, v0 = np.round(expected).astype(int)
        window = image[v0 - 6:v0 + 7, u0 - 6:u0 + 7]
        border = np.concatenate([window[0], window[-1], window[:, 0], window[:, -1]])
        weight = np.clip(window - np.median(border), 0, None)
        vv, uu = np.mgrid[v0 - 6:v0 + 7, u0 - 6:u0 + 7]
        found = np.array([np.sum(weight * uu), np.sum(weight * vv)]) / weight.sum()
        assert np.linalg.norm(found - expected) < 0.5, (theta, z, found, expected)


def test_flash_falloff_vignetting_and_noise():
    grid = WallGrid.spanning(300.0, -0.2, 2.5, cols=600)
    rgb = np.full((grid.rows, grid.cols, 3), 128, np.uint8)
    zeros = np.zeros((grid.rows, grid.cols), np.float32)
    texture = WallTexture.from_arrays(rgb, zeros, zeros, grid.z0_m, grid.mm_per_px)
    pose = Pose(np.eye(3), np.zeros(3))
    clean = render_one(pose, texture).astype(float).mean(-1)
    centre = CAMERA.cx
    ring = lambda rho: clean[int(centre), int(centre + rho)]
    # Bright beside the camera, dark down the pipe (inverse square × incidence cosine).
    assert ring(115) > 100 and ring(15) < 5 and ring(115) > ring(80) > ring(40)
    assert clean[0, 0] == 0  # outside the image circle
    noisy = render_one(pose, texture, RenderSettings(vignetting=0.0, specular=0.0), seed=1)
    again = render_one(pose, texture, RenderSettings(vignetting=0.0, specular=0.0), seed=1)
    other = render_one(pose, texture, RenderSettings(vignetting=0.0, specular=0.0), seed=2)
    np.testing.assert_array_equal(noisy, again)
    residual = noisy.astype(float).mean(-1) - clean
    inside = np.asarray(CAMERA.in_image(jnp.asarray(np.stack(np.meshgrid(np.arange(256.0), np.arange(256.0)), -1))))
    assert 1.0 < residual[inside].std() < 10.0 and np.abs(residual[inside].mean()) < 0.5
    assert np.any(noisy != other)
    vignetted = render_one(pose, texture, dataclasses.replace(CLEAN, vignetting=0.5))
    assert vignetted[int(centre), int(centre + 115)].mean() < 0.85 * ring(115)


def test_relief_moves_what_the_camera_sees():
    """A deep opening (a lateral) is seen at a different place than a flat wall would be."""
    grid = WallGrid.spanning(300.0, -0.1, 0.6, cols=1200)
    dot = (math.radians(90), 0.10)
    rgb = dotted_wall([dot], grid)
    flat = np.zeros(rgb.shape[:2], np.float32)
    deep = np.full(rgb.shape[:2], -40.0, np.float32)  # the whole wall 40 mm further out
    pose = Pose(np.eye(3), np.array([0.0, 0.01, 0.0]))
    images = [render_one(pose, WallTexture.from_arrays(rgb, h, flat, grid.z0_m, grid.mm_per_px))
              .astype(float).mean(-1) for h in (flat, deep)]
    peaks = [np.unravel_index(np.argmax(im), im.shape) for im in images]
    assert peaks[0] != peaks[1]
    expected_deep = np.asarray(CAMERA.project(pose.apply_inverse(
        jnp.array([0.19 * math.sin(dot[0]), -0.19 * math.cos(dot[0]), dot[1]]))))
    assert np.hypot(peaks[1][1] - expected_deep[0], peaks[1][0] - expected_deep[1]) < 1.5
