"""Back-projection: render the analytic pipe, unroll it, get the formula back."""

from __future__ import annotations

import json

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.geometry import Pose, WallGrid, axis_poses, rot_x, rot_y, rot_z
from sewer_jax.stitch import frame_bands, plain_mosaic
from sewer_jax.synth import default_camera, render_frames, render_truth_wall, render_wall, \
    smooth_wall, wavy_trajectory
from sewer_jax.unroll import UnrollGrid, bilinear_sample, unroll, unroll_batch, \
    wall_to_pixels

RADIUS = 0.15
DIAMETER = 300.0
CAMERA = default_camera(256)


def tilted_pose(z=0.0):
    R = rot_z(jnp.deg2rad(2.0)) @ rot_y(jnp.deg2rad(3.0)) @ rot_x(jnp.deg2rad(-2.5))
    return Pose(R, jnp.array([0.012, 0.018, z]))


@pytest.fixture(scope="module")
def rendered():
    pose = tilted_pose()
    image = np.asarray(render_wall(CAMERA, pose, RADIUS, smooth_wall, 1))
    return pose, image


GRID = UnrollGrid.for_pipe(DIAMETER, z_near_m=0.02, z_far_m=0.12, cols=400)


def truth_on(grid: WallGrid):
    theta, z = jnp.meshgrid(grid.theta(), grid.z())
    return np.asarray(smooth_wall(theta, z))


def test_a_circle_cropped_by_the_sensor_unrolls_what_it_sees(tmp_path, capsys):
    """A 185° lens on a wide sensor loses the circle's top and bottom: the inspection loads,
    the cropped parts of each band would stay unseen at the default look-ahead, so the bands
    move to where every frame sees the crown and the invert (unless asked not to)."""
    from sewer_jax.synth.analytic import write_analytic_inspection

    folder = write_analytic_inspection(tmp_path / "pipe", frames=4, size=256)
    meta = json.loads((folder / "inspection.json").read_text())
    top, rows = 38, 180  # the middle 180 of 256 rows: the circle (250 px) is cut
    for path in sorted((folder / "frames").glob("*.jpg")):
        io.write_image(path, io.read_image(path)[top:top + rows], quality=95)
    meta["camera"].update(height=rows, cy=meta["camera"]["cy"] - top)
    (folder / "inspection.json").write_text(json.dumps(meta))
    seen, noted, began = {}, {}, {}
    for auto in ("true", "false"):
        out = tmp_path / f"run-{auto}"
        assert main(["unroll", str(folder), "--out", str(out), "--poses",
                     str(folder / "truth" / "poses.csv"),
                     "--set", f"unroll.lookahead_auto={auto}"]) == 0
        meta = json.loads((out / "mosaic.json").read_text())
        seen[auto], began[auto] = meta["seen_fraction"], meta["lookahead_m"]
        noted[auto] = "larger unroll.lookahead_m" in capsys.readouterr().out
    assert seen["false"] < 0.99 and seen["true"] > 0.999
    assert began["false"] == 0.05 and 0.06 < began["true"] < 0.12
    assert noted == {"false": True, "true": False}  # the user is told what to do about it
    # evaluate-mosaic's references take the run's band as it was, not a look-ahead of theirs
    capsys.readouterr()
    assert main(["evaluate-mosaic", str(tmp_path / "run-true"), str(folder)]) == 0
    reference = json.loads((tmp_path / "run-true" / "evaluate" / "axis" / "mosaic.json")
                           .read_text())
    assert reference["lookahead_m"] == began["true"] and reference["lookahead_auto"] is False


def test_unroll_with_the_true_pose_recovers_the_painted_pattern(rendered):
    pose, image = rendered
    values, mask = unroll(image, CAMERA, pose, GRID, RADIUS)
    mask = np.asarray(mask)
    assert mask.mean() > 0.99  # the whole band 2–12 cm ahead is in view
    error = np.abs(np.asarray(values) - truth_on(GRID.at(pose.t[2])))[mask]
    assert error.mean() < 0.5 and error.max() < 4.0  # grey levels, from bilinear interpolation only


def test_unroll_with_the_axis_assumption_does_not(rendered):
    pose, image = rendered
    axis = Pose(jnp.eye(3), jnp.array([0.0, 0.0, 0.0]))
    values, mask = unroll(image, CAMERA, axis, GRID, RADIUS)
    error = np.abs(np.asarray(values) - truth_on(GRID.at(0.0)))[np.asarray(mask)]
    assert error.mean() > 10.0


def test_unroll_batch_matches_single_frames(rendered):
    pose, image = rendered
    poses = Pose.stack([pose, Pose(pose.R, pose.t + jnp.array([0.0, 0.0, 0.03]))])
    batch_values, batch_mask = unroll_batch(np.stack([image, image]), CAMERA, poses, GRID, RADIUS)
    for k in range(2):
        values, mask = unroll(image, CAMERA, poses[k], GRID, RADIUS)
        np.testing.assert_allclose(batch_values[k], values, rtol=1e-5, atol=1e-3)  # float32 op order
        np.testing.assert_array_equal(batch_mask[k], mask)


def test_unroll_far_down_the_pipe_samples_where_it_does_at_the_start(rendered):
    """The grid is relative to the camera: 1 km down the pipe, float32 had lost 0.2 px."""
    pose, image = rendered
    far = Pose(pose.R, pose.t + jnp.array([0.0, 0.0, 1000.0]))
    near_values, near_mask = unroll(image, CAMERA, pose, GRID, RADIUS)
    far_values, far_mask = unroll(image, CAMERA, far, GRID, RADIUS)
    np.testing.assert_array_equal(far_mask, near_mask)
    np.testing.assert_allclose(far_values, near_values, atol=1e-3)


def test_a_ray_along_the_axis_renders_the_far_pipe_not_nan():
    camera = default_camera(65)  # an odd size: a pixel centre on the principal point
    image = np.asarray(render_wall(camera, Pose(jnp.eye(3), jnp.zeros(3)), RADIUS, smooth_wall))
    assert np.isfinite(image).all() and image[32, 32].tolist() == [0.0, 0.0, 0.0]


def test_unroll_of_a_grey_frame_keeps_its_shape(rendered):
    pose, image = rendered
    grey = image.mean(axis=-1).astype(np.uint8)
    values, mask = unroll(grey, CAMERA, pose, GRID, RADIUS)
    assert values.shape == (GRID.rows, GRID.cols) and mask.shape == values.shape


def test_mask_marks_wall_behind_the_camera_as_unseen():
    pose = Pose(jnp.eye(3), jnp.zeros(3))
    behind = UnrollGrid.for_pipe(DIAMETER, z_near_m=-0.2, z_far_m=-0.1, cols=400)
    _, mask = unroll(np.zeros((256, 256, 3), np.uint8), CAMERA, pose, behind, RADIUS)
    assert not np.asarray(mask).any()


def test_bilinear_sampling_is_exact_on_linear_images_and_matches_cv2_remap():
    height, width = 40, 60
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float32)
    image = np.stack([2.0 * uu + 3.0 * vv, 100 - uu, 0.5 * vv], -1).astype(np.float32)
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(0, width - 1, 500), rng.uniform(0, height - 1, 500)], -1)
    sampled = np.asarray(bilinear_sample(jnp.asarray(image), jnp.asarray(uv)))
    expected = np.stack([2 * uv[:, 0] + 3 * uv[:, 1], 100 - uv[:, 0], 0.5 * uv[:, 1]], -1)
    np.testing.assert_allclose(sampled, expected, atol=1e-3)
    # Against OpenCV on a real picture (cv2 interpolates with 5-bit fixed-point weights).
    textured = (rng.uniform(0, 255, (height, width, 3))).astype(np.uint8)
    maps = uv.astype(np.float32).reshape(1, -1, 2)
    reference = cv2.remap(textured, maps, None, cv2.INTER_LINEAR)[0]
    ours = np.asarray(bilinear_sample(jnp.asarray(textured), jnp.asarray(uv)))
    assert np.abs(ours - reference).max() <= 5.0 and np.abs(ours - reference).mean() < 1.0


def test_wall_to_pixels_agrees_with_the_renderer_rays(rendered):
    """Round trip: the pixel a wall sample projects to traces back to that wall sample."""
    from sewer_jax.synth import pixel_wall_hits

    pose, _ = rendered
    grid = GRID.at(pose.t[2])
    uv, mask = wall_to_pixels(CAMERA, pose, grid, RADIUS)
    theta, z, _ = pixel_wall_hits(CAMERA, pose, uv, RADIUS)
    expected_theta, expected_z = jnp.meshgrid(grid.theta(), grid.z())
    dtheta = np.angle(np.exp(1j * (np.asarray(theta) - np.asarray(expected_theta))))
    assert np.abs(dtheta[np.asarray(mask)]).max() < 1e-4
    assert np.abs(np.asarray(z - expected_z)[np.asarray(mask)]).max() < 1e-5


# ---------------------------------------------------------------------- plain mosaic
def test_frame_bands_partition_rows_and_skip_frames_that_do_not_advance():
    px = 0.001
    z0, bounds = frame_bands(np.array([0.0, 0.05, 0.05, 0.04, 0.10]), 0.05, 0.05, px)
    assert z0 == pytest.approx(0.05)
    assert list(np.diff(bounds)) == [50, 0, 0, 50, 50]  # duplicate and step back: empty bands
    assert bounds[0] == 0 and bounds[-1] == 150


@pytest.fixture(scope="module")
def wavy_frames():
    poses = wavy_trajectory(6, 0.05, RADIUS)
    return poses, render_frames(CAMERA, poses, RADIUS, smooth_wall, supersample=1)


def test_plain_mosaic_with_true_poses_matches_the_wall_and_axis_does_not(wavy_frames):
    poses, frames = wavy_frames
    mosaic, seen, grid = plain_mosaic(list(frames), CAMERA, poses, DIAMETER, cols=400,
                                      batch_frames=4)
    assert seen.all()
    assert grid.z0_m == pytest.approx(float(poses.t[0, 2]) + 0.05)
    assert grid.rows == pytest.approx((float(poses.t[-1, 2]) - float(poses.t[0, 2]) + 0.05)
                                      / grid.m_per_px, abs=1.5)
    error_true = np.abs(mosaic.astype(float) - render_truth_wall(grid, smooth_wall)).mean()
    axis_mosaic, _, axis_grid = plain_mosaic(list(frames), CAMERA, axis_poses(6, 0.05), DIAMETER,
                                             cols=400, batch_frames=4)
    error_axis = np.abs(axis_mosaic.astype(float) - render_truth_wall(axis_grid, smooth_wall)).mean()
    assert error_true < 1.0
    assert error_axis > 8 * error_true


def test_plain_mosaic_far_down_the_pipe_keeps_float32_precision(wavy_frames):
    """Poses 500 m down the pipe: bands are sampled relative to the camera, no precision loss."""
    poses, frames = wavy_frames
    shifted = Pose(np.asarray(poses.R), np.asarray(poses.t, np.float64) + [0.0, 0.0, 500.0])
    near, _, _ = plain_mosaic(list(frames), CAMERA, poses, DIAMETER, cols=400, batch_frames=4)
    far, _, grid = plain_mosaic(list(frames), CAMERA, shifted, DIAMETER, cols=400, batch_frames=4)
    assert grid.z0_m == pytest.approx(float(poses.t[0, 2]) + 500.05)
    assert np.abs(near.astype(int) - far.astype(int)).max() <= 1


def test_bilinear_sample_picks_the_right_pixel_in_a_frame_past_16_megapixels():
    height, width = 4200, 4100  # 17.2 MP: flat indices beyond float32's exact integers
    image = np.zeros((height, width, 1), np.uint8)
    image[height - 2, width - 3] = 7
    uv = jnp.array([[width - 3.0, height - 2.0], [width - 2.5, height - 2.0]])
    np.testing.assert_allclose(np.asarray(bilinear_sample(jnp.asarray(image), uv))[:, 0],
                               [7.0, 3.5])
