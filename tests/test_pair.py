"""Pairwise poses: Gauss–Newton on the 10 unknowns inside RANSAC."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sewer_jax.geometry import Pose, rot_z
from sewer_jax.synth import default_camera
from sewer_jax.synth.trajectory import TrajectorySpec, robot_trajectory
from sewer_jax.tracking import to_spec_gauge
from sewer_jax.tracking.pair import PairConfig, seen_behind_wall, solve_pair

RADIUS = 0.15
CAMERA = default_camera(1024)


def observe(pose: Pose, points, rng, noise_px):
    """Unit camera rays of wall points as a feature detector would see them (pixel noise)."""
    p = np.asarray(pose.apply_inverse(points))
    uv = np.asarray(CAMERA.project(jnp.asarray(p))) + rng.normal(0, noise_px, (len(p), 2))
    return np.array(CAMERA.unproject(jnp.asarray(uv)))


def make_pair(seed, count=150, outliers=0.0, noise_px=0.3, off_wall=0.0):
    with jax.enable_x64(True):
        rng = np.random.default_rng(seed)
        truth = robot_trajectory(TrajectorySpec(count=2, seed=seed, tilt_deg=4.0))
        poses = Pose(jnp.asarray(truth.R), jnp.asarray(truth.t))
        theta = rng.uniform(0, 2 * np.pi, count)
        z = float(poses.t[1, 2]) + rng.uniform(0.02, 0.12, count)
        radius = np.full(count, RADIUS)
        bulge = rng.random(count) < off_wall  # e.g. a root hanging 3-6 cm into the pipe
        radius[bulge] -= rng.uniform(0.03, 0.06, bulge.sum())
        points = jnp.stack([radius * np.sin(theta), -radius * np.cos(theta), z], -1)
        rays_a, rays_b = observe(poses[0], points, rng, noise_px), observe(poses[1], points, rng, noise_px)
        bad = rng.random(count) < outliers
        rays_b[bad] = observe(poses[1], points[rng.permutation(count)], rng, noise_px)[bad]
        roll_a = np.arctan2(truth.R[0, 1, 0], truth.R[0, 0, 0])
        start_a = Pose(np.asarray(rot_z(roll_a)), np.array([0.0, 0.0, truth.t[0, 2]]))
        start_b = Pose(np.eye(3), np.array([0.0, 0.0, truth.t[0, 2] + 0.05]))
        return truth, start_a, start_b, rays_a, rays_b, ~(bad | bulge)


def errors(result, truth):
    """Lateral (mm), rotation (deg) and axial-step (mm) errors after aligning both pairs in the
    SPEC gauge (a roll about and a shift along the axis are unobservable)."""
    with jax.enable_x64(True):
        est = to_spec_gauge(Pose.stack([result.pose_a, result.pose_b]))
        ref = to_spec_gauge(Pose(jnp.asarray(truth.R), jnp.asarray(truth.t)))
    lateral = np.abs(np.asarray(est.t[:, :2] - ref.t[:, :2])).max() * 1000
    relative = np.einsum("kji,kjl->kil", np.asarray(est.R), np.asarray(ref.R))
    rotation = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1) / 2, -1, 1))).max()
    axial = abs(float(est.t[1, 2] - ref.t[1, 2])) * 1000
    return lateral, rotation, axial


def test_clean_pair_recovers_the_true_poses():
    truth, a, b, rays_a, rays_b, _ = make_pair(0)
    result = solve_pair(a, b, rays_a, rays_b, np.ones(len(rays_a), bool), RADIUS)
    lateral, rotation, axial = errors(result, truth)
    assert bool(result.ok) and int(result.inlier_count) >= 140
    # One pair sees a narrow ring of wall, so lateral offset and tilt are correlated (and the
    # start's pull moves them, see the next test); the chain (each frame in two pairs)
    # tightens this.
    assert lateral < 0.7 and rotation < 0.2 and axial < 0.2
    assert float(result.rms_mm) < 0.5


def test_noise_free_pair_is_solved_exactly():
    truth, a, b, rays_a, rays_b, _ = make_pair(0, noise_px=0.0)
    exact = PairConfig(gauss_newton_steps=20, start_tilt_deg=0.0,
                       start_lateral=0.0)  # without the start's pull
    result = solve_pair(a, b, rays_a, rays_b, np.ones(len(rays_a), bool), RADIUS, config=exact)
    lateral, rotation, axial = errors(result, truth)
    assert lateral < 1e-6 and rotation < 1e-6 and axial < 1e-6
    # The pull towards the axis moves the pair's weak tilt–lateral mode a little (the chain,
    # which has no such pull, takes it out) and leaves the step alone.
    pulled = solve_pair(a, b, rays_a, rays_b, np.ones(len(rays_a), bool), RADIUS,
                        config=PairConfig(gauss_newton_steps=20))
    lateral, rotation, axial = errors(pulled, truth)
    assert 1e-3 < lateral < 0.4 and rotation < 0.1 and axial < 0.05


@pytest.mark.parametrize("outliers, off_wall", [(0.3, 0.0), (0.1, 0.25)])
def test_ransac_rejects_mismatches_and_points_off_the_cylinder(outliers, off_wall):
    truth, a, b, rays_a, rays_b, good = make_pair(1, count=200, outliers=outliers, off_wall=off_wall)
    result = solve_pair(a, b, rays_a, rays_b, np.ones(len(rays_a), bool), RADIUS)
    lateral, rotation, axial = errors(result, truth)
    inliers = np.asarray(result.inliers)
    assert lateral < 1.0 and rotation < 0.5 and axial < 0.3
    assert (inliers & ~good).sum() <= 0.05 * good.sum()  # few wrong matches accepted
    assert (inliers & good).sum() >= 0.9 * good.sum()    # nearly all right ones kept


def test_too_few_matches_return_the_start_flagged():
    truth, a, b, rays_a, rays_b, _ = make_pair(2, count=20)
    mask = np.zeros(20, bool)
    mask[:5] = True
    result = solve_pair(a, b, rays_a, rays_b, mask, RADIUS)
    assert not bool(result.ok) and int(result.inlier_count) == 0
    np.testing.assert_allclose(result.pose_b.t, b.t)


def test_padded_slots_with_axial_rays_do_not_poison_the_solve():
    truth, a, b, rays_a, rays_b, _ = make_pair(3, count=120)
    rays_a[100:] = rays_b[100:] = [0.0, 0.0, 1.0]  # how match sets pad: never meets the wall
    mask = np.arange(120) < 100
    result = solve_pair(a, b, rays_a, rays_b, mask, RADIUS)
    assert bool(result.ok) and int(result.inlier_count) >= 90
    assert np.all(np.isfinite(np.asarray(result.pose_b.t)))


def one_sided_pair(seed, count=90, arc_deg=70.0, noise_px=0.5):
    """Matches on a narrow arc of the wall only (the rest of the pipe untextured): the pose is
    then nearly degenerate, a fit can slide towards the wall."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(seed)
        truth = robot_trajectory(TrajectorySpec(count=2, seed=seed, tilt_deg=4.0))
        poses = Pose(jnp.asarray(truth.R), jnp.asarray(truth.t))
        theta = rng.uniform(0, np.radians(arc_deg), count) + rng.uniform(0, 2 * np.pi)
        z = float(poses.t[1, 2]) + rng.uniform(0.02, 0.12, count)
        points = jnp.stack([RADIUS * np.sin(theta), -RADIUS * np.cos(theta), z], -1)
        rays_a = observe(poses[0], points, rng, noise_px)
        rays_b = observe(poses[1], points, rng, noise_px)
        start_a = Pose(np.eye(3), np.array([0.0, 0.0, truth.t[0, 2]]))
        start_b = Pose(np.eye(3), np.array([0.0, 0.0, truth.t[0, 2] + 0.05]))
    return start_a, start_b, rays_a, rays_b


@pytest.mark.parametrize("seed", [37, 39])  # seeds whose refit used to end on the wall
def test_one_sided_matches_never_put_the_camera_on_the_wall(seed):
    # A camera on the wall fits every match exactly (each ray meets the wall at the camera
    # itself), so a refit that slid there looked perfect: all matches inliers, rms 0.
    start_a, start_b, rays_a, rays_b = one_sided_pair(seed)
    config = PairConfig()
    result = solve_pair(start_a, start_b, rays_a, rays_b, np.ones(len(rays_a), bool), RADIUS,
                        config=config, seed=seed)
    offsets = [np.hypot(*np.asarray(pose.t)[:2]) for pose in (result.pose_a, result.pose_b)]
    assert max(offsets) < config.max_offset * RADIUS
    assert float(result.rms_mm) > 0.05  # a real fit of noisy rays, not the degenerate one


def layered_pair(seed, wall, body, body_offset_m, wall_arc_deg, body_arc_deg):
    """Matches on the wall over ``wall_arc_deg`` and on a rigid body ``body_offset_m`` off it
    (negative: in front, e.g. a root mass; positive: behind, the inside of a lateral seen
    through its opening) over ``body_arc_deg``."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(seed)
        truth = robot_trajectory(TrajectorySpec(count=2, seed=seed, tilt_deg=2.0))
        poses = Pose(jnp.asarray(truth.R), jnp.asarray(truth.t))
        theta = np.concatenate([rng.uniform(*np.radians(wall_arc_deg), wall),
                                rng.uniform(*np.radians(body_arc_deg), body)])
        offset = body_offset_m + rng.uniform(-0.001, 0.001, body)
        radius = np.concatenate([np.full(wall, RADIUS), RADIUS + offset])
        z = float(poses.t[1, 2]) + np.concatenate([rng.uniform(0.02, 0.12, wall),
                                                   rng.uniform(0.04, 0.09, body)])
        points = jnp.stack([radius * np.sin(theta), -radius * np.cos(theta), z], -1)
        rays_a = observe(poses[0], points, rng, 0.3)
        rays_b = observe(poses[1], points, rng, 0.3)
        start_a = Pose(np.eye(3), np.array([0.0, 0.0, truth.t[0, 2]]))
        start_b = Pose(np.eye(3), np.array([0.0, 0.0, truth.t[0, 2] + 0.05]))
    return truth, start_a, start_b, rays_a, rays_b, np.arange(wall + body) < wall


def test_a_root_mass_is_not_taken_for_the_wall():
    # A root hanging 45 mm into the pipe over a quarter of it holds most matches, the plain
    # wall elsewhere a few. A rigid body nearer than the wall moves like wall seen at another
    # scale: its matches agree with one another on a step far too long.
    truth, a, b, rays_a, rays_b, on_wall = layered_pair(4, 40, 160, -0.045, (150, 330), (0, 90))
    mask = np.ones(len(rays_a), bool)
    fooled = solve_pair(a, b, rays_a, rays_b, mask, RADIUS,
                        config=PairConfig(second_opinion=False))
    assert errors(fooled, truth)[2] > 5.0  # the root's motion: the step far too long
    assert np.asarray(fooled.inliers)[~on_wall].mean() > 0.8
    with jax.enable_x64(True):
        hidden = seen_behind_wall(jnp.zeros(10), fooled.pose_a, fooled.pose_b,
                                  jnp.asarray(rays_a), jnp.asarray(rays_b), RADIUS, PairConfig())
    assert np.asarray(hidden)[on_wall].mean() > 0.8 and not np.asarray(hidden)[~on_wall].any()
    result = solve_pair(a, b, rays_a, rays_b, mask, RADIUS)
    lateral, rotation, axial = errors(result, truth)
    assert axial < 1.0 and lateral < 3.0 and rotation < 1.0
    inliers = np.asarray(result.inliers)
    assert inliers[on_wall].mean() > 0.9 and inliers[~on_wall].mean() < 0.05


def test_a_lateral_seen_through_its_opening_keeps_the_true_fit():
    # The inside of a lateral, 40 mm behind the wall surface, textured and matched: those
    # matches lie behind the wall under the true poses, but a refit of them alone moves with
    # a step further from the odometer's, so the first fit stays.
    truth, a, b, rays_a, rays_b, on_wall = layered_pair(5, 200, 60, 0.04, (60, 360), (0, 40))
    result = solve_pair(a, b, rays_a, rays_b, np.ones(len(rays_a), bool), RADIUS)
    lateral, rotation, axial = errors(result, truth)
    assert axial < 0.3 and lateral < 1.0 and rotation < 0.5
    assert np.asarray(result.inliers)[on_wall].mean() > 0.9


def test_a_lateral_keeps_the_true_fit_when_the_odometer_is_a_little_off():
    # The same lateral, the odometer 6 mm (12 %) short of the true 51.5 mm step: the fit of
    # the lateral's matches alone (a step of about 40.6 mm) is then a millimetre nearer the
    # odometer than the wall's, which is no sign that the wall's fit is wrong.
    truth, a, b, rays_a, rays_b, on_wall = layered_pair(5, 200, 60, 0.04, (60, 360), (0, 40))
    short = Pose(np.asarray(b.R), np.array([0.0, 0.0, float(truth.t[1, 2]) - 0.006]))
    mask = np.ones(len(rays_a), bool)
    result = solve_pair(a, short, rays_a, rays_b, mask, RADIUS)
    lateral, rotation, axial = errors(result, truth)
    assert axial < 0.3 and lateral < 1.0 and rotation < 0.5
    assert np.asarray(result.inliers)[on_wall].mean() > 0.9
    # Without the margin the lateral's fit would have won.
    eager = solve_pair(a, short, rays_a, rays_b, mask, RADIUS,
                       config=PairConfig(second_opinion_margin=0.0))
    assert errors(eager, truth)[2] > 5.0
