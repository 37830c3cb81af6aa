"""Fisheye camera, poses and the cylinder: properties checked on random samples (float64)."""

from __future__ import annotations

import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sewer_jax.errors import InputError
from sewer_jax.geometry import (
    FisheyeCamera,
    Pose,
    WallGrid,
    axis_poses,
    clock_hour,
    matrix_to_quaternion,
    quaternion_to_matrix,
    ray_cylinder,
    rot_x,
    rot_y,
    rot_z,
    rotvec_to_matrix,
    matrix_to_rotvec,
    skew,
    small_angle_rotation,
    wall_coords,
    wall_point,
)

CAMERA_BLOCK = {"model": "equidistant", "width": 1024, "height": 1024, "cx": 511.5,
                "cy": 511.5, "circle_diameter_px": 1000.0, "fov_deg": 185.0}
KB_BLOCK = {**CAMERA_BLOCK, "model": "kannala_brandt", "fx": 312.0, "fy": 309.0,
            "k1": -0.012, "k2": 0.0031, "k3": -0.0004, "k4": 0.00002}


@pytest.fixture(autouse=True)
def float64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(params=["equidistant", "kannala_brandt"])
def camera(request):
    return FisheyeCamera.from_dict(CAMERA_BLOCK if request.param == "equidistant" else KB_BLOCK)


def random_directions(rng, count, max_angle_deg, min_angle_deg=0.0):
    """Unit rays with incidence uniform in [min, max] degrees and uniform azimuth."""
    alpha = np.deg2rad(rng.uniform(min_angle_deg, max_angle_deg, count))
    phi = rng.uniform(0, 2 * np.pi, count)
    return np.stack([np.sin(alpha) * np.cos(phi), np.sin(alpha) * np.sin(phi), np.cos(alpha)], -1)


def angle_between_deg(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.sum(a * b, -1)))


def random_poses(rng, count, max_offset=0.05, max_angle=0.3):
    w = rng.normal(size=(count, 3))
    w *= rng.uniform(0, max_angle, (count, 1)) / np.linalg.norm(w, axis=-1, keepdims=True)
    t = rng.uniform(-max_offset, max_offset, (count, 3))
    return Pose.from_rotvec(jnp.asarray(w), jnp.asarray(t))


# ---------------------------------------------------------------------- camera
def test_project_matches_opencv_fisheye_below_89_degrees(camera):
    rng = np.random.default_rng(0)
    points = random_directions(rng, 2000, 89.0) * rng.uniform(0.1, 5.0, (2000, 1))
    K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]], np.float64)
    D = np.array(camera.k, np.float64).reshape(4, 1)
    expected, _ = cv2.fisheye.projectPoints(points.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
    ours = np.asarray(camera.project(jnp.asarray(points)))
    assert np.max(np.abs(ours - expected[:, 0])) < 1e-3


def test_equidistant_radius_is_alpha_times_d_over_gamma():
    cam = FisheyeCamera.from_dict(CAMERA_BLOCK)
    alpha = np.deg2rad(np.array([0.0, 10.0, 45.0, 90.0, 92.5]))
    rays = np.stack([np.sin(alpha), np.zeros_like(alpha), np.cos(alpha)], -1)
    rho = np.asarray(cam.project(jnp.asarray(rays)))[:, 0] - 511.5
    np.testing.assert_allclose(rho, alpha * 1000.0 / np.deg2rad(185.0), atol=1e-9)
    assert rho[-1] == pytest.approx(500.0)  # the ray at fov/2 lands on the image circle


def test_project_unproject_round_trip_to_fov_edge(camera):
    rng = np.random.default_rng(1)
    rays = random_directions(rng, 5000, 92.5)
    rays[:3] = [[0, 0, 1], [math.sin(math.radians(92.5)), 0, math.cos(math.radians(92.5))],
                [0, -math.sin(math.radians(92.5)), math.cos(math.radians(92.5))]]
    back = np.asarray(camera.unproject(camera.project(jnp.asarray(rays))))
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), 1.0, atol=1e-12)
    assert np.max(angle_between_deg(back, rays)) < 1e-6


def test_unproject_project_round_trip_inside_circle(camera):
    rng = np.random.default_rng(2)
    rho = 499.0 * np.sqrt(rng.uniform(0, 1, 3000))
    phi = rng.uniform(0, 2 * np.pi, 3000)
    uv = np.stack([camera.cx + rho * np.cos(phi), camera.cy + rho * np.sin(phi)], -1)
    uv[0] = [camera.cx, camera.cy]
    back = np.asarray(camera.project(camera.unproject(jnp.asarray(uv))))
    assert np.max(np.abs(back - uv)) < 1e-8


def test_no_nan_values_or_gradients_anywhere_inside_circle(camera):
    u = jnp.linspace(camera.cx - 500, camera.cx + 500, 61)
    uu, vv = jnp.meshgrid(u, u - camera.cx + camera.cy)
    uv = jnp.stack([uu, vv], -1).reshape(-1, 2)
    uv = jnp.concatenate([uv, jnp.array([[camera.cx, camera.cy]])])
    uv = uv[np.asarray(camera.in_image(uv))]
    rays = camera.unproject(uv)
    jac = jax.vmap(jax.jacfwd(camera.unproject))(uv)
    assert np.all(np.isfinite(rays)) and np.all(np.isfinite(jac))
    jac_project = jax.vmap(jax.jacrev(camera.project))(rays * 2.0)
    assert np.all(np.isfinite(jac_project))


def central_difference(f, x, h=1e-6):
    x = np.asarray(x, np.float64)
    columns = []
    for i in range(x.size):
        step = np.zeros_like(x)
        step.flat[i] = h
        columns.append((np.asarray(f(jnp.asarray(x + step))) - np.asarray(f(jnp.asarray(x - step)))) / (2 * h))
    return np.stack(columns, axis=-1)


@pytest.mark.parametrize("point", [[0.0, 0.0, 1.0], [1e-9, -2e-9, 0.7], [0.3, -0.2, 0.5],
                                   [0.9, 0.1, -0.04]])
def test_project_gradient_matches_finite_differences_including_axis(camera, point):
    jac = np.asarray(jax.jacfwd(camera.project)(jnp.asarray(point)))
    assert np.all(np.isfinite(jac))
    np.testing.assert_allclose(jac, central_difference(camera.project, point), rtol=1e-5, atol=1e-4)


@pytest.mark.parametrize("offset", [[0.0, 0.0], [1e-7, 0.0], [130.0, -40.0], [-350.0, 340.0]])
def test_unproject_gradient_matches_finite_differences_including_axis(camera, offset):
    uv = np.array([camera.cx, camera.cy]) + np.array(offset)
    jac = np.asarray(jax.jacrev(camera.unproject)(jnp.asarray(uv)))
    assert np.all(np.isfinite(jac))
    np.testing.assert_allclose(jac, central_difference(camera.unproject, uv, h=1e-4),
                               rtol=1e-5, atol=1e-8)


def test_sees_and_in_image_stop_at_the_fov_edge():
    cam = FisheyeCamera.from_dict(CAMERA_BLOCK)
    alpha = np.deg2rad([92.4, 92.6])
    rays = jnp.asarray(np.stack([np.zeros(2), np.sin(alpha), np.cos(alpha)], -1))
    assert list(np.asarray(cam.sees(rays))) == [True, False]
    assert list(np.asarray(cam.in_image(cam.project(rays)))) == [True, False]
    # Straight behind the lens, a hair beside it, and the centre itself: none is seen, and
    # each lands outside the circle (not on the principal point).
    unseen = jnp.asarray([[0.0, 0.0, -1.0], [1e-9, 0.0, -1.0], [0.0, 0.0, 0.0]])
    assert not np.asarray(cam.sees(unseen)).any()
    assert not np.asarray(cam.in_image(cam.project(unseen))).any()


def test_camera_is_a_pytree_under_jit_and_vmap():
    cam = FisheyeCamera.from_dict(CAMERA_BLOCK)
    leaves, treedef = jax.tree_util.tree_flatten(cam)
    assert jax.tree_util.tree_unflatten(treedef, leaves) == cam
    project = jax.jit(lambda c, p: c.project(p))
    points = jnp.array([[0.1, 0.2, 1.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(project(cam, points), cam.project(points))
    # Differentiable w.r.t. the intrinsics too (calibration refinement).
    grad = jax.grad(lambda c: jnp.sum(c.project(points)))(cam)
    assert np.isfinite(grad.fx) and np.isfinite(grad.cx)


def test_camera_dict_round_trip(camera):
    assert FisheyeCamera.from_dict(camera.to_dict()) == camera


@pytest.mark.parametrize("change, key", [
    ({"model": "pinhole"}, "camera.model"),
    ({"model": None}, "camera.model"),
    ({"cx": "centre"}, "camera.cx"),
    ({"width": 0}, "camera.width"),
    ({"circle_diameter_px": 0.0}, "camera.circle_diameter_px"),
    ({"circle_diameter_px": -10.0}, "camera.circle_diameter_px"),
    ({"cx": 1100.0}, "camera.cx"),  # the centre off the sensor (a cropped circle is fine)
    ({"cy": -3.0}, "camera.cx"),
    ({"fov_deg": 0}, "camera.fov_deg"),
])
def test_bad_camera_blocks_name_the_key(change, key):
    """(A circle larger than the sensor is a cropped one, not an error: test_unroll.py.)"""
    with pytest.raises(InputError) as err:
        FisheyeCamera.from_dict({**CAMERA_BLOCK, **change})
    assert key in str(err.value)


@pytest.mark.parametrize("missing", ["model", "width", "height", "cx", "cy",
                                     "circle_diameter_px", "fov_deg"])
def test_missing_camera_key(missing):
    block = {k: v for k, v in CAMERA_BLOCK.items() if k != missing}
    with pytest.raises(InputError, match=f"camera.{missing}: missing required key"):
        FisheyeCamera.from_dict(block)


def test_kannala_brandt_needs_its_coefficients():
    block = {k: v for k, v in KB_BLOCK.items() if k != "k3"}
    with pytest.raises(InputError, match="camera.k3"):
        FisheyeCamera.from_dict(block)


# ---------------------------------------------------------------------- rotations and poses
def test_quaternion_matrix_round_trip_and_sign_convention():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[:4] = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]  # 180° turns: w = 0
    R = quaternion_to_matrix(jnp.asarray(q))
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    back = np.asarray(matrix_to_quaternion(R))
    assert np.all(back[:, 0] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(back * q, -1)), 1.0, atol=1e-12)  # q or −q
    np.testing.assert_allclose(quaternion_to_matrix(jnp.asarray(back)), R, atol=1e-12)


@pytest.mark.parametrize("angle", [0.0, 1e-9, 1e-5, 0.3, 2.0, math.pi - 1e-6])
def test_rotvec_round_trip(angle):
    rng = np.random.default_rng(4)
    axis = rng.normal(size=(50, 3))
    w = axis / np.linalg.norm(axis, axis=-1, keepdims=True) * angle
    R = rotvec_to_matrix(jnp.asarray(w))
    np.testing.assert_allclose(R, np.asarray([cv2.Rodrigues(v)[0] for v in w]), atol=1e-12)
    back = np.asarray(matrix_to_rotvec(R))
    np.testing.assert_allclose(rotvec_to_matrix(jnp.asarray(back)), R, atol=1e-9)
    if angle < 3.0:
        np.testing.assert_allclose(back, w, atol=1e-9)


def test_elementary_rotations_and_skew():
    a = 0.37
    v = jnp.array([0.2, -0.5, 0.9])
    for rot, axis in ((rot_x, 0), (rot_y, 1), (rot_z, 2)):
        w = np.zeros(3)
        w[axis] = a
        np.testing.assert_allclose(rot(jnp.asarray(a)), rotvec_to_matrix(jnp.asarray(w)), atol=1e-14)
    np.testing.assert_allclose(skew(v) @ jnp.array([1.0, 2.0, 3.0]), np.cross(v, [1.0, 2.0, 3.0]))


def test_pose_group_axioms_on_random_samples():
    rng = np.random.default_rng(5)
    A, B, C = random_poses(rng, 20), random_poses(rng, 20), random_poses(rng, 20)
    p = jnp.asarray(rng.normal(size=(20, 3)))
    # Composition acts like function composition and is associative.
    np.testing.assert_allclose((A @ B).apply(p), A.apply(B.apply(p)), atol=1e-12)
    np.testing.assert_allclose(((A @ B) @ C).as_matrix(), (A @ (B @ C)).as_matrix(), atol=1e-12)
    # Identity and inverse.
    identity = Pose.identity((20,))
    np.testing.assert_allclose((A @ identity).as_matrix(), A.as_matrix(), atol=1e-14)
    np.testing.assert_allclose((A @ A.inverse()).as_matrix(), identity.as_matrix(), atol=1e-12)
    np.testing.assert_allclose(A.apply_inverse(A.apply(p)), p, atol=1e-12)
    # Closure: the composed rotation is still a rotation.
    R = (A @ B).R
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)


def test_pose_constructors_agree():
    rng = np.random.default_rng(6)
    pose = random_poses(rng, 10)
    np.testing.assert_allclose(Pose.from_quaternion(pose.as_quaternion(), pose.t).R, pose.R, atol=1e-12)
    np.testing.assert_allclose(Pose.from_rotvec(pose.as_rotvec(), pose.t).R, pose.R, atol=1e-12)
    np.testing.assert_allclose(Pose.from_matrix(pose.as_matrix()).R, pose.R)
    np.testing.assert_allclose(Pose.from_matrix(pose.as_matrix()).t, pose.t)
    stacked = Pose.stack([pose[i] for i in range(len(pose))])
    np.testing.assert_allclose(stacked.t, pose.t)
    np.testing.assert_allclose(stacked.R, pose.R)
    assert pose.batch_shape == (10,) and pose[3].batch_shape == ()


def test_small_angle_update_is_the_papers_update_and_its_linearisation():
    rng = np.random.default_rng(7)
    pose = random_poses(rng, 1)[0]
    alpha = jnp.array([0.01, -0.02, 0.015])
    dt = jnp.array([0.001, 0.002, -0.003])
    updated = pose.small_angle_update(alpha, dt)
    np.testing.assert_allclose(updated.R, rot_x(alpha[0]) @ rot_y(alpha[1]) @ rot_z(alpha[2]) @ pose.R)
    np.testing.assert_allclose(updated.t, pose.t + dt)
    # The paper's linearised matrix [[1, -az, ay], [az, 1, -ax], [-ay, ax, 1]] = I + [α]×.
    for scale in (1e-2, 1e-3):
        error = np.abs(small_angle_rotation(alpha * scale) - (np.eye(3) + skew(alpha * scale))).max()
        assert error < 3 * (scale * 0.03) ** 2


def test_pose_works_under_jit_vmap_and_grad():
    rng = np.random.default_rng(8)
    poses = random_poses(rng, 5)
    p = jnp.asarray(rng.normal(size=(5, 3)))
    applied = jax.jit(jax.vmap(lambda pose, x: pose.apply(x)))(poses, p)
    np.testing.assert_allclose(applied, poses.apply(p), atol=1e-14)
    grad = jax.grad(lambda w: jnp.sum(Pose.from_rotvec(w, jnp.zeros(3)).apply(p[0]) ** 2))(
        jnp.array([0.0, 0.0, 0.0]))
    assert np.all(np.isfinite(grad))


def test_axis_poses():
    poses = axis_poses(4, 0.05)
    np.testing.assert_allclose(poses.t[:, 2], [0.0, 0.05, 0.10, 0.15])
    np.testing.assert_allclose(poses.R, np.broadcast_to(np.eye(3), (4, 3, 3)))


# ---------------------------------------------------------------------- cylinder
def test_ray_cylinder_hits_the_wall_forward_from_random_poses_inside_the_pipe():
    rng = np.random.default_rng(9)
    radius = 0.15
    poses = random_poses(rng, 400, max_offset=0.1, max_angle=0.5)
    rays = poses.rotate(jnp.asarray(random_directions(rng, 400, 92.5)))
    lam = np.asarray(ray_cylinder(poses.t, rays, radius))
    hit = np.asarray(poses.t) + lam[:, None] * np.asarray(rays)
    assert np.all(lam > 0)
    np.testing.assert_allclose(np.hypot(hit[:, 0], hit[:, 1]), radius, atol=1e-12)


def test_ray_cylinder_nearly_axial_and_parallel_rays():
    origin = jnp.array([[0.01, 0.02, 0.0]] * 3)
    eps = 1e-7
    dirs = jnp.array([[eps, 0.0, 1.0], [-eps, -eps, 1.0], [0.0, 0.0, 1.0]])
    lam = np.asarray(ray_cylinder(origin, dirs, 0.15))
    hit = np.asarray(origin[:2]) + lam[:2, None] * np.asarray(dirs[:2])
    np.testing.assert_allclose(np.hypot(hit[:, 0], hit[:, 1]), 0.15, rtol=1e-9)
    assert lam[2] == np.inf


def test_ray_cylinder_gradients_match_finite_differences():
    o = np.array([0.02, -0.03, 0.1])
    d = np.array([0.3, -0.6, 0.5])
    for f, x in ((lambda o_: ray_cylinder(o_, jnp.asarray(d), 0.15), o),
                 (lambda d_: ray_cylinder(jnp.asarray(o), d_, 0.15), d)):
        np.testing.assert_allclose(jax.grad(f)(jnp.asarray(x)), central_difference(f, x), rtol=1e-6)
    dr = jax.grad(lambda r: ray_cylinder(jnp.asarray(o), jnp.asarray(d), r))(0.15)
    assert np.isfinite(dr) and dr > 0


def test_wall_point_through_pose_is_differentiable_in_the_pose():
    """The pose-estimation residual chain: pixel → ray → wall point, w.r.t. (rotvec, t)."""
    cam = FisheyeCamera.from_dict(CAMERA_BLOCK)
    uv = jnp.array([[880.0, 520.0], [511.5, 60.0], [300.0, 800.0]])

    def wall_hits(params):
        pose = Pose.from_rotvec(params[:3], params[3:])
        rays = pose.rotate(cam.unproject(uv))
        origins = jnp.broadcast_to(pose.t, rays.shape)
        return origins + ray_cylinder(origins, rays, 0.15)[:, None] * rays

    params = jnp.array([0.02, -0.01, 0.03, 0.01, 0.02, 0.5])
    jac = np.asarray(jax.jacfwd(wall_hits)(params))
    assert np.all(np.isfinite(jac))
    np.testing.assert_allclose(jac, central_difference(wall_hits, params), rtol=1e-5, atol=1e-9)


def test_clock_convention():
    r = 0.15
    points = jnp.array([[0, -r, 0.0], [r, 0, 0.0], [0, r, 0.0], [-r, 0, 0.0]])
    theta, z = wall_coords(points)
    np.testing.assert_allclose(theta, [0, np.pi / 2, np.pi, 3 * np.pi / 2], atol=1e-15)
    np.testing.assert_allclose(clock_hour(theta), [12, 3, 6, 9])
    np.testing.assert_allclose(wall_point(theta, z, r), points, atol=1e-15)


def test_wall_coords_round_trip_on_random_points():
    rng = np.random.default_rng(10)
    theta = rng.uniform(0, 2 * np.pi, 1000)
    z = rng.uniform(-5, 100, 1000)
    back_theta, back_z = wall_coords(wall_point(jnp.asarray(theta), jnp.asarray(z), 0.25))
    np.testing.assert_allclose(back_theta, theta, atol=1e-12)
    np.testing.assert_allclose(back_z, z)


def test_wall_grid_pixels_round_trip_and_wrap():
    grid = WallGrid.for_pipe(300.0, rows=100, z0_m=1.5, cols=1200, theta0_deg=15.0)
    assert grid.mm_per_px == pytest.approx(math.pi * 300.0 / 1200)
    rows = jnp.array([0.0, 10.25, 99.0])
    cols = jnp.array([0.0, 600.5, 1199.75])
    theta, z = grid.coords_of(rows, cols)
    back_rows, back_cols = grid.pixel_of(theta, z)
    np.testing.assert_allclose(back_rows, rows, atol=1e-9)
    np.testing.assert_allclose(back_cols, cols, atol=1e-9)
    # Column 0 is theta0; one full turn later is column 0 again.
    _, col = grid.pixel_of(jnp.deg2rad(15.0 + 360.0), 1.5)
    assert float(col) == pytest.approx(0.0, abs=1e-9) or float(col) == pytest.approx(1200.0)
    np.testing.assert_allclose(grid.theta()[:2], np.deg2rad([15.0, 15.3]))


def test_wall_grid_sidecar_round_trip_and_errors():
    grid = WallGrid.spanning(300.0, 0.25, 1.0)
    meta = grid.to_sidecar(300.0, note="x")
    assert set(meta) >= {"mm_per_px", "z0_m", "theta0_deg", "rows", "cols", "diameter_mm"}
    assert WallGrid.from_sidecar(meta) == grid
    assert grid.z0_m + grid.rows * grid.m_per_px >= 1.0 - 1e-12
    with pytest.raises(InputError, match="m.json: rows: missing"):
        WallGrid.from_sidecar({k: v for k, v in meta.items() if k != "rows"}, file="m.json")
    with pytest.raises(InputError, match="cols: expected an integer"):
        WallGrid.from_sidecar({**meta, "cols": "1200"})


# ---------------------------------------------------------------------- fast math
def test_fast_atan2_matches_the_library_in_every_quadrant():
    from sewer_jax.geometry.fastmath import atan2

    rng = np.random.default_rng(11)
    y = np.concatenate([rng.normal(size=20000), [0.0, 1.0, -1.0, 0.0, 1e-30, 3.0]])
    x = np.concatenate([rng.normal(size=20000), [1.0, 0.0, 0.0, -1.0, 1.0, 3.0]])
    with jax.enable_x64(False):
        fast = np.asarray(atan2(jnp.asarray(y, jnp.float32), jnp.asarray(x, jnp.float32)), np.float64)
        grad = jax.vmap(jax.grad(atan2, argnums=(0, 1)))(jnp.asarray(y, jnp.float32),
                                                          jnp.asarray(x, jnp.float32))
    exact = np.arctan2(y, x)
    assert np.max(np.abs(fast - exact)) < 2e-6
    r2 = x * x + y * y
    np.testing.assert_allclose(np.asarray(grad[0])[:20000], (x / r2)[:20000], rtol=1e-3, atol=1e-4)
    # float64 takes the exact library path.
    exact64 = np.asarray(atan2(jnp.asarray(y), jnp.asarray(x)))
    np.testing.assert_allclose(exact64, exact, rtol=0, atol=1e-15)


def test_roll_yaw_pitch_inverts_the_drive_parameterisation():
    from sewer_jax.geometry import roll_yaw_pitch

    rng = np.random.default_rng(12)
    angles = rng.uniform(-0.3, 0.3, (50, 3))
    R = rot_z(jnp.asarray(angles[:, 0])) @ rot_y(jnp.asarray(angles[:, 1])) @ rot_x(jnp.asarray(angles[:, 2]))
    np.testing.assert_allclose(roll_yaw_pitch(R), angles, atol=1e-12)


def test_angles_a_hair_left_of_the_crown_stay_below_a_full_turn():
    from sewer_jax.geometry.cylinder import wall_coords

    grid = WallGrid.for_pipe(300.0, rows=4)
    col = float(grid.pixel_of(jnp.float32(-1e-7), 0.0)[1])
    assert 0.0 <= col < grid.cols
    theta = float(wall_coords(jnp.array([-1e-9, -0.15, 0.0], jnp.float32))[0])
    assert 0.0 <= theta < 2 * math.pi
