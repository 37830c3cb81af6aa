"""Features and consecutive-frame matches (sewer_jax.tracking.features) against the truth."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.geometry import Pose, wall_point
from sewer_jax.synth.analytic import default_camera
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.tracking import features as F
from sewer_jax.tracking.residuals import wall_hits
from sewer_jax.unroll import unroll

# The mechanisms on the 600-column unroll they were tuned on (the 640-px frames would scale it:
# for_camera; tests of the scaling below).
CONFIG = F.FeatureConfig(scale_to_camera=False)


@pytest.fixture(scope="module")
def inspection(tmp_path_factory):
    folder = tmp_path_factory.mktemp("features") / "inspection"
    write_synthetic_inspection(folder, SynthSpec(frames=4, seed=1, preset="hard", size_px=640))
    ins = io.load_inspection(folder)
    truth = io.read_poses_csv(ins.truth_dir / "poses.csv", ins.frame_count)
    return ins, truth


@pytest.fixture(scope="module")
def detected(inspection):
    ins, _ = inspection
    features, _ = F.detect_all(ins.frames, ins.camera, ins.diameter_mm, CONFIG)
    return features


def test_keypoints_map_back_to_their_fisheye_pixels(inspection, detected):
    ins, _ = inspection
    feats = detected[1]
    assert len(feats) > 200
    grid = CONFIG.grid(ins.diameter_mm).at(0.0)
    theta, z = grid.coords_of(feats.rc[:, 0], feats.rc[:, 1])
    uv = np.asarray(ins.camera.project(wall_point(theta, z, ins.radius_m)))
    np.testing.assert_allclose(feats.uv, uv, atol=1e-3)
    np.testing.assert_allclose(np.linalg.norm(feats.rays, axis=1), 1.0, atol=1e-5)
    # The ray points where the pixel says: projecting it gives the pixel back.
    np.testing.assert_allclose(np.asarray(ins.camera.project(feats.rays)), feats.uv, atol=1e-2)
    assert (feats.rc[:, 1] >= 0).all() and (feats.rc[:, 1] < CONFIG.cols).all()


@pytest.mark.parametrize("scale", [1, 2])
def test_axis_unroll_samples_where_the_jax_unroll_does(inspection, scale):
    ins, _ = inspection
    frame = ins.frames[1]
    image, mask = F.axis_unroll(frame, ins.camera, ins.diameter_mm, CONFIG, scale)
    grid = CONFIG.grid(ins.diameter_mm, scale)
    values, seen = unroll(jnp.asarray(F.grey_frame(frame, CONFIG.blur_px)), ins.camera,
                          Pose.identity(), grid, ins.radius_m)
    assert image.shape == mask.shape == (grid.rows, grid.cols) and image.dtype == np.uint8
    np.testing.assert_array_equal(mask, np.asarray(seen))
    rounded = np.clip(np.asarray(values) + 0.5, 0, 255).astype(np.uint8)  # as the unroll did
    difference = np.abs(image.astype(int) - rounded)
    assert difference.max() <= 1 and (difference[mask] > 0).mean() < 0.05
    assert (image[~mask] == 0).all() and mask.mean() > 0.5


def test_matches_are_mostly_correct_and_static(inspection, detected):
    ins, truth = inspection
    matches = F.match_features(detected, ins.camera, ins.diameter_mm, CONFIG)
    pairs = ins.frame_count - 1
    assert matches.rays_a.shape == (pairs, CONFIG.max_matches, 3)
    assert matches.uv_b.shape == (pairs, CONFIG.max_matches, 2)
    assert matches.mask.shape == (pairs, CONFIG.max_matches) and matches.mask.dtype == bool
    np.testing.assert_array_equal(matches.counts, matches.mask.sum(axis=1))
    assert np.isfinite(matches.rays_a).all() and np.isfinite(matches.rays_b).all()
    stats = F.evaluate_matches(matches, truth, ins.radius_m)
    assert stats["min_matches"] >= 30
    assert stats["correct_fraction"] >= 0.8, stats


def test_iterative_finds_at_least_as_many_correct_as_plain(inspection, detected):
    ins, truth = inspection
    a, b = detected[1], detected[2]
    pose_a, pose_b = Pose(truth.R[1], truth.t[1]), Pose(truth.R[2], truth.t[2])

    def correct(config):
        m = F.match_pair(a, b, config)
        _, rays_b = F.unroll_to_camera(m.rc_b, ins.camera, ins.diameter_mm, config)
        errors = F.match_errors_mm(a.rays[m.index_a], rays_b, pose_a, pose_b, ins.radius_m)
        return int((errors <= F.CORRECT_MM).sum())

    assert correct(CONFIG) >= correct(F.plain_config(CONFIG)) > 0


def test_settings_follow_the_cameras_resolution():
    """The pixel sizes were chosen at a 1000-px circle: a smaller camera unrolls coarser and
    blurs less, a larger one keeps the columns (the speed) and blurs more; once only."""
    base = F.FeatureConfig()
    assert F.resolution_scale(default_camera(1024)) == 1.0
    assert base.for_camera(default_camera(1024)) == dataclasses.replace(base,
                                                                        scale_to_camera=False)
    small = base.for_camera(default_camera(640))
    assert F.resolution_scale(default_camera(640)) == pytest.approx(0.625)
    assert (small.cols, small.blur_px, small.polish_blur_px) == (375, 0.9375, 0.625)
    assert small.for_camera(default_camera(640)) == small  # applied once
    large = base.for_camera(default_camera(2048))
    assert (large.cols, large.blur_px, large.polish_blur_px) == (600, 3.0, 2.0)
    assert base.for_camera(default_camera(64)).cols == 2 * F._PAD_COLS  # the padding fits
    assert CONFIG.for_camera(default_camera(640)) == CONFIG  # off: as given
    # A lens that spreads the rays at 60 deg over more pixels counts them.
    camera = default_camera(640)
    stretched = dataclasses.replace(camera, model="kannala_brandt", k=(0.05, 0.0, 0.0, 0.0))
    assert F.resolution_scale(stretched) > 1.04 * F.resolution_scale(camera)


def test_a_small_camera_finds_more_correct_matches_on_a_coarser_unroll(tmp_path):
    """On 640-px frames of the poorly textured 'paper' walls the 600-column unroll is an
    upsampling: its descriptors seeded few pairs (session 29); the unroll that spans the
    fisheye pixels of the reference finds far more correct matches."""
    folder = write_synthetic_inspection(tmp_path / "paper",
                                        SynthSpec(frames=4, seed=3, preset="paper", size_px=640))
    ins = io.load_inspection(folder)
    truth = io.read_poses_csv(ins.truth_dir / "poses.csv", ins.frame_count)

    def correct(config):
        features, _ = F.detect_all(ins.frames, ins.camera, ins.diameter_mm, config)
        config = config.for_camera(ins.camera)
        found = []
        for k in range(1, ins.frame_count - 1):
            m = F.match_pair(features[k], features[k + 1], config)
            _, rays_b = F.unroll_to_camera(m.rc_b, ins.camera, ins.diameter_mm, config)
            errors = F.match_errors_mm(features[k].rays[m.index_a], rays_b,
                                       Pose(truth.R[k], truth.t[k]),
                                       Pose(truth.R[k + 1], truth.t[k + 1]), ins.radius_m)
            found.append(int((errors <= 2 * F.CORRECT_MM).sum()))
        return np.array(found)

    scaled, fixed = correct(F.FeatureConfig()), correct(CONFIG)
    assert scaled.sum() > 2 * fixed.sum() and scaled.min() >= 50, (scaled, fixed)
    features, _ = F.detect_all([ins.frames[0], ins.frames[1]], ins.camera, ins.diameter_mm, CONFIG)
    with pytest.raises(ValueError, match="detected on a 600-column unroll, .* on 375 columns"):
        F.match_features(features, ins.camera, ins.diameter_mm, F.FeatureConfig())


def test_frames_other_than_8_bit_are_refused_not_clipped():
    """A float frame in 0..1 had been clipped to black (every pair then bridged, silently)."""
    frame = np.full((8, 8, 3), 128, np.uint8)
    assert F.grey_frame(frame).dtype == np.uint8 and F.grey_frame(frame)[0, 0] == 128
    for other in (frame / 255.0, frame.astype(np.uint16) * 257):
        with pytest.raises(ValueError, match=f"8-bit frames .* got {other.dtype}"):
            F.grey_frame(other)


def test_wrapped_delta_and_prediction_cross_column_zero():
    cols = 600
    delta = F.wrapped_delta(np.array([[10.0, 2.0]]), np.array([[5.0, 597.0]]), cols)
    np.testing.assert_allclose(delta, [[5.0, 5.0]])
    # Anchors on both sides of the seam all move by (+3, +4); a query at column 0 sees them
    # as its neighbours (not the features half the pipe away, which move differently).
    anchors = np.array([[50.0, 596.0], [50.0, 598.0], [52.0, 1.0], [48.0, 3.0],
                        [50.0, 300.0], [51.0, 302.0]])
    motion = np.array([[3.0, 4.0]] * 4 + [[-20.0, -20.0]] * 2)
    predicted = F.predict_displacement(np.array([[50.0, 0.0]]), anchors, motion, 4, cols)
    np.testing.assert_allclose(predicted, [[3.0, 4.0]])


@pytest.mark.parametrize("exclude_self", [False, True])
def test_nearest_matches_brute_force_wrap_aware_distances(exclude_self):
    rng = np.random.default_rng(3)
    cols, k = 600, 5
    anchors = np.stack([rng.uniform(0, 120, 300), rng.uniform(0, cols, 300)], axis=1)
    anchors[:20, 1] = rng.uniform(cols - 4, cols, 20)  # crowd the seam from both sides
    anchors[20:40, 1] = rng.uniform(0, 4, 20)
    query = anchors if exclude_self else np.stack([rng.uniform(0, 120, 50),
                                                   rng.uniform(0, cols, 50)], axis=1)
    brute = np.linalg.norm(F.wrapped_delta(anchors[None], query[:, None], cols), axis=-1)
    if exclude_self:
        np.fill_diagonal(brute, np.inf)
    distance, index = F._nearest(query, anchors, k, cols, exclude_self)
    np.testing.assert_allclose(distance, np.sort(brute, axis=1)[:, :k], atol=1e-9)
    np.testing.assert_allclose(np.take_along_axis(brute, index, axis=1), distance, atol=1e-9)
    if exclude_self:
        assert not np.any(index == np.arange(len(query))[:, None])


@pytest.mark.parametrize("detector", ["orb", "sift"])
def test_candidates_are_the_nearest_descriptors(detector):
    rng = np.random.default_rng(5)
    if detector == "orb":
        a, b = (rng.integers(0, 256, (n, 32), dtype=np.uint8) for n in (60, 90))
    else:
        a, b = (rng.random((n, 128), np.float32) for n in (60, 90))
    index, rank, distance = F._candidates(a, b, detector, 8)
    dense = F.descriptor_distances(a, b, detector)
    np.testing.assert_allclose(distance, np.sort(dense, axis=1)[:, :8], rtol=1e-5)
    np.testing.assert_allclose(np.take_along_axis(dense, index, axis=1), distance, rtol=1e-5)
    np.testing.assert_array_equal(rank, np.broadcast_to(np.arange(8), (60, 8)))
    assert F._candidates(a, b[:3], detector, 8)[0].shape == (60, 3)  # fewer than k in b


def test_search_memory_repeats_only_searches_that_could_end_differently():
    cols, min_ncc = 600, 0.7
    memory = F._Searched(5)
    guess = np.array([[50.0, 10.0], [50.0, 20.0], [50.0, 30.0], [50.0, 40.0], [50.0, 599.5]])
    rc_b = guess + [[0.0, 0.0], [0.0, 0.0], [-1.5, 0.0], [0.0, 0.0], [0.0, 0.5]]
    ncc = np.array([0.5, -1.0, 0.9, 0.8, 0.85])   # weak, border, strong, strong, strong
    maximum = np.array([0.5, 0.8, 0.9, 0.8, 0.85])
    passed = np.array([False, False, True, False, True])   # 3: did not point back
    memory.record(np.arange(5), guess, 4.0, rc_b, ncc, passed, maximum, min_ncc)
    # The same guesses and a narrower window: only the strong border maximum is searched
    # again; the passed peaks inside the window come back without correlating.
    search, recall = memory.plan(np.arange(5), guess, 3.0, cols)
    np.testing.assert_array_equal(search, [False, True, False, False, False])
    np.testing.assert_array_equal(recall, [False, False, True, False, True])  # 4: via the seam
    np.testing.assert_allclose(memory.recalled(np.array([2]))[1], rc_b[[2]])
    # A peak outside the new window, or a prediction that moved out of the old window, and
    # features never searched are searched.
    search, recall = memory.plan(np.arange(5), guess, 1.0, cols)
    np.testing.assert_array_equal(search, [False, True, True, False, False])
    moved = guess + [2.0, 0.0]
    assert memory.plan(np.arange(5), moved, 3.0, cols)[0].all()
    assert F._Searched(2).plan(np.arange(2), guess[:2], 2.0, cols)[0].all()
    assert not memory.plan(np.arange(5), moved, 3.0, cols)[1].any()
    # A weak maximum on the border is as good as any weak one; none computed (NaN) is not.
    weak_border = F._Searched(2)
    weak_border.record(np.arange(2), guess[:2], 4.0, guess[:2], np.array([-1.0, -1.0]),
                       np.zeros(2, bool), np.array([0.6, np.nan]), min_ncc)
    np.testing.assert_array_equal(weak_border.plan(np.arange(2), guess[:2], 3.0, cols)[0],
                                  [False, True])


def test_search_memory_keeps_the_correct_matches(inspection, detected, monkeypatch):
    """The rounds with the memory find what repeating every search finds, with fewer
    correlations."""
    ins, truth = inspection
    a, b = detected[1], detected[2]
    pose_a, pose_b = Pose(truth.R[1], truth.t[1]), Pose(truth.R[2], truth.t[2])
    searched = []
    search = F._search

    def counting(a, b, index_a, *args):
        searched.append(index_a.size)
        return search(a, b, index_a, *args)

    def correct_and_searched():
        searched.clear()
        m = F.match_pair(a, b, CONFIG)
        _, rays_b = F.unroll_to_camera(m.rc_b, ins.camera, ins.diameter_mm, CONFIG)
        errors = F.match_errors_mm(a.rays[m.index_a], rays_b, pose_a, pose_b, ins.radius_m)
        return int((errors <= F.CORRECT_MM).sum()), sum(searched)

    monkeypatch.setattr(F, "_search", counting)
    with_memory, searches = correct_and_searched()
    monkeypatch.setattr(F._Searched, "plan",
                        lambda self, index, *_: (np.ones(index.size, bool),
                                                 np.zeros(index.size, bool)))
    without, searches_without = correct_and_searched()
    assert with_memory >= 0.95 * without > 0
    assert searches < 0.9 * searches_without


def _synthetic_features(rc: np.ndarray, image: np.ndarray, descriptors: np.ndarray) -> F.Features:
    n = rc.shape[0]
    padded = F._pad_circular(image)
    return F.Features(uv=np.zeros((n, 2)), rays=np.tile([0.0, 0.0, 1.0], (n, 1)), rc=rc,
                      descriptors=descriptors, cols=image.shape[1], rows=image.shape[0],
                      detector="orb", image=padded.astype(np.float32),
                      seen=np.ones(padded.shape, bool), scale=1)


def test_matching_follows_motion_across_the_seam():
    """Frame b is frame a shifted by (−20 rows, +7 columns) around the pipe: features near
    column 0 move across the seam and must still match there."""
    rng = np.random.default_rng(0)
    cols, rows, shift = 400, 120, (-20, 7)
    wall = cv2_blur(rng.uniform(0, 255, (rows + 40, cols)))
    image_a = wall[0:rows]
    image_b = np.roll(wall, shift[1], axis=1)[20:20 + rows]  # b row = a row − 20, col + 7
    n = 300
    rc_a = np.stack([rng.uniform(40, rows - 15, n), rng.uniform(0, cols, n)], axis=1)
    rc_b = np.stack([rc_a[:, 0] + shift[0], np.mod(rc_a[:, 1] + shift[1], cols)], axis=1)
    descriptors = rng.integers(0, 256, (n, 32), dtype=np.uint8)
    noisy = descriptors.copy()
    flip = rng.random(noisy.shape) < 0.08  # a few bits differ, as between real frames
    noisy[flip] ^= rng.integers(1, 256, int(flip.sum()), dtype=np.uint8)
    a = _synthetic_features(rc_a, image_a, descriptors)
    b = _synthetic_features(rc_b, image_b, noisy)
    config = dataclasses.replace(CONFIG, cols=cols, vote_radius_px=6.0)
    m = F.match_pair(a, b, config)
    error = np.linalg.norm(F.wrapped_delta(m.rc_b, rc_b[m.index_a], cols), axis=1)
    assert len(m) > 0.8 * n
    assert (error < 0.5).mean() > 0.95
    seam = (rc_a[m.index_a, 1] > cols - shift[1]) & (error < 0.5)
    assert seam.sum() >= 2  # matches that wrapped from the last columns to the first ones


def cv2_blur(noise: np.ndarray) -> np.ndarray:
    import cv2
    return cv2.GaussianBlur(noise.astype(np.float32), (0, 0), 1.5) * 4 - 3 * 127.0


def test_padding_selection_is_static_and_spread():
    score = np.linspace(1, 0, 1000)
    col = np.concatenate([np.full(900, 10.0), np.linspace(0, 599, 100)])
    pick = F.select_spread(score, col, 600, 120)
    assert pick.shape == (120,) and len(set(pick.tolist())) == 120
    assert (col[pick] > 60).sum() >= 60  # the few matches elsewhere are not crowded out


def test_glint_zone_matches_stay_out_of_the_pose_slots(inspection, detected):
    ins, _ = inspection
    matches = F.match_pair(detected[0], detected[1], CONFIG)
    assert len(matches) < CONFIG.max_matches  # every match has a slot: the counts compare
    off = dataclasses.replace(CONFIG, glint_incidence_deg=0.0)
    every = F.pad_matches(detected[0], matches, ins.camera, ins.diameter_mm, off)
    glint = dataclasses.replace(CONFIG, glint_incidence_deg=20.0)
    kept = F.pad_matches(detected[0], matches, ins.camera, ins.diameter_mm, glint)
    # The flash meets the wall within 20° of its normal where b's rays are > 70° off its axis.
    edge = np.cos(np.radians(70.0))
    rays = every["rays_b"][every["mask"]]
    in_zone = rays[:, 2] < edge
    assert 0 < in_zone.sum() < rays.shape[0]
    assert kept["mask"].sum() == (~in_zone).sum()
    assert np.all(kept["rays_b"][kept["mask"], 2] >= edge - 1e-3)
    assert not F.in_glint_zone(rays, off).any()


def test_glint_zone_is_where_the_flash_meets_the_wall_nearly_head_on():
    off_axis = np.radians([65.0, 69.0, 71.0, 80.0])
    rays = np.stack([np.sin(off_axis), np.zeros(4), np.cos(off_axis)], axis=1)
    glint = dataclasses.replace(CONFIG, glint_incidence_deg=20.0)
    np.testing.assert_array_equal(F.in_glint_zone(rays, glint), [False, False, True, True])


def test_keypoints_in_the_glint_zone_do_not_vote(detected):
    a, b = detected[0], detected[1]
    glint = dataclasses.replace(CONFIG, glint_incidence_deg=20.0)
    assert F._vote_seeds(a, b, a.rows, glint)[0].size > 0
    # Every keypoint of b seen 80° off the axis (as if all lay in its glint zone): no votes.
    at_80 = np.tile([np.sin(np.radians(80.0)), 0.0, np.cos(np.radians(80.0))], (len(b), 1))
    glinting = dataclasses.replace(b, rays=at_80)
    assert F._vote_seeds(a, glinting, a.rows, glint)[0].size == 0
    off = dataclasses.replace(CONFIG, glint_incidence_deg=0.0)
    assert F._vote_seeds(a, glinting, a.rows, off)[0].size > 0


def test_dark_frame_yields_no_matches(inspection):
    ins, _ = inspection
    dark = np.zeros((ins.camera.height, ins.camera.width, 3), np.uint8)
    feats = F.detect(dark, ins.camera, ins.diameter_mm, CONFIG)
    assert len(feats) == 0 and feats.rays.shape == (0, 3)
    matches = F.match_sequence([dark, dark, ins.frames[0]], ins.camera, ins.diameter_mm, CONFIG)
    assert matches.mask.shape == (2, CONFIG.max_matches)
    assert matches.counts.tolist() == [0, 0]
    stats = F.evaluate_matches(matches, Pose.identity((3,)), ins.radius_m)
    assert stats["matches"] == 0


def test_config_validation():
    with pytest.raises(ValueError, match="detector"):
        F.FeatureConfig(detector="akaze")
    with pytest.raises(ValueError, match="rounds"):
        F.FeatureConfig(rounds=5, windows_px=(4.0,))
    for key in ("plane_polish_px", "polish_blur_px", "glint_incidence_deg"):
        with pytest.raises(ValueError, match=key):
            F.FeatureConfig(**{key: -1.0})


def test_match_sequence_streams_like_match_features(inspection, detected):
    ins, _ = inspection
    frames = [ins.frames[k] for k in range(3)]
    calls = []
    streamed = F.match_sequence(frames, ins.camera, ins.diameter_mm, CONFIG,
                                progress=lambda done, total: calls.append((done, total)))
    batch = F.match_features(detected[:3], ins.camera, ins.diameter_mm, CONFIG)
    assert calls == [(1, 2), (2, 2)]
    np.testing.assert_array_equal(streamed.counts, batch.counts)
    np.testing.assert_allclose(streamed.rays_b, batch.rays_b)
    assert streamed.detect_ms > 0 and streamed.match_ms > 0


def test_refinement_wraps_a_guess_that_crosses_the_seam(detected):
    """A displacement predicted from neighbours can carry a guess past column ``cols``; it is
    the same wall as that column minus ``cols``."""
    a, b = detected[0], detected[1]
    points = a.rc[:30]
    plain = F.refine(a, b, points, points, 3.0, CONFIG.patch_px)
    across = F.refine(a, b, points, points + [0.0, a.cols], 3.0, CONFIG.patch_px)
    np.testing.assert_allclose(across[0], plain[0])
    np.testing.assert_allclose(across[1], plain[1])


def test_refinement_of_textureless_patches_finds_nothing():
    flat = np.full((40, 120), 90.0)
    rc = np.array([[20.0, 30.0], [20.0, 60.0]])
    a = _synthetic_features(rc, flat, np.zeros((2, 32), np.uint8))
    rc_b, ncc = F.refine(a, a, rc, rc - [4.0, 0.0], 3.0, CONFIG.patch_px)
    np.testing.assert_array_equal(ncc, [-1.0, -1.0])
    np.testing.assert_allclose(rc_b, rc - [4.0, 0.0])


def test_search_areas_are_whole_pixel_slices_and_border_areas_repeat_the_edge():
    """An area centred on a whole pixel is that block of the image itself (no resampling);
    one reaching past the image's edge repeats the edge pixels, as ``cv2.getRectSubPix``."""
    import cv2
    rng = np.random.default_rng(7)
    image = cv2_blur(rng.uniform(0, 255, (80, 120))).astype(np.float32)
    templates = np.stack([image[30:51, 40:61], image[0:21, 0:21]]).copy()
    centres = np.array([[40.0, 50.0], [4.0, 6.0]])  # the second area (25 × 25) sticks out
    areas = np.empty((2, 25, 25), np.float32)
    maps = F._template_maps(image, templates, centres, 2, cv2.TM_CCOEFF_NORMED, areas)
    np.testing.assert_array_equal(areas[0], image[28:53, 38:63])
    np.testing.assert_array_equal(areas[1], cv2.getRectSubPix(image, (25, 25), (6.0, 4.0)))
    assert np.unravel_index(np.argmax(maps[0]), maps[0].shape) == (2, 2)
    for j in range(2):
        np.testing.assert_allclose(maps[j], cv2.matchTemplate(areas[j], templates[j],
                                                              cv2.TM_CCOEFF_NORMED))


def test_plane_free_correlation_is_the_correlation_of_what_the_planes_leave():
    """Brute force at every offset: remove each side's least-squares plane, then correlate."""
    rng = np.random.default_rng(4)
    image = cv2_blur(rng.uniform(0, 255, (60, 60))).astype(np.float32)
    template = image[20:41, 22:43] + rng.normal(0, 3, (21, 21)).astype(np.float32)
    scores = F._correlate_plane_free(image, template[None], np.array([[30.0, 32.0]]), 2)[0]

    def planeless(patch):
        r, c = np.mgrid[:21, :21]
        basis = np.stack([np.ones(441), r.ravel(), c.ravel()], axis=1)
        fit = basis @ np.linalg.lstsq(basis, patch.ravel(), rcond=None)[0]
        return patch.ravel() - fit

    t = planeless(template.astype(np.float64))
    for i in range(5):
        for j in range(5):
            w = planeless(image[18 + i:39 + i, 20 + j:41 + j].astype(np.float64))
            expected = t @ w / (np.linalg.norm(t) * np.linalg.norm(w))
            assert scores[i, j] == pytest.approx(expected, abs=2e-4)
    assert np.unravel_index(np.argmax(scores), scores.shape) == (2, 2)


def _ramped_pair(gain: float, offset: float, shift: float = 5.5, n: int = 200):
    """A wall seen by a, and by b moved ``shift`` rows with a brightness ramp along the rows
    (``gain`` per row as a factor, ``offset`` grey levels per row added): a flash's falloff
    that tilts the two views' brightness differently."""
    rng = np.random.default_rng(1)
    rows, cols = 160, 400
    import cv2
    fine = cv2.GaussianBlur(rng.uniform(0, 255, (4 * rows, 4 * cols)).astype(np.float32),
                            (0, 0), 6.0)

    def view(rows_moved):
        moved = np.roll(fine, int(round(4 * rows_moved)), axis=0)
        return cv2.resize(moved, (cols, rows), interpolation=cv2.INTER_AREA)

    r = np.arange(rows, dtype=np.float32)[:, None]
    image_b = view(shift) * (1 + gain * (r - rows / 2)) + offset * r
    rc_a = np.stack([rng.uniform(30, rows - 40, n), rng.uniform(0, cols, n)], axis=1)
    truth = rc_a + [shift, 0.0]
    descriptors = np.zeros((n, 32), np.uint8)
    a = _synthetic_features(rc_a, view(0.0), descriptors)
    b = _synthetic_features(truth, image_b, descriptors)
    guess = truth + rng.uniform(-1, 1, truth.shape)
    return a, b, rc_a, truth, guess


@pytest.mark.parametrize("gain, offset", [(0.0, 0.0), (0.0, 1.5), (0.02, -1.5)])
def test_plane_polish_takes_a_brightness_ramp_out_of_the_match(gain, offset):
    a, b, rc_a, truth, guess = _ramped_pair(gain, offset)
    plain, ncc = F.refine(a, b, rc_a, guess, 3.0, CONFIG.patch_px)
    matches = F.Matches(index_a=np.arange(len(rc_a)), rc_b=plain, score=ncc,
                        round=np.zeros(len(rc_a), int), per_round=(len(rc_a),))
    polished = F.plane_polished(a, b, matches, 1.0, CONFIG.patch_px).rc_b
    error_plain = np.median(np.abs(plain[:, 0] - truth[:, 0]))
    error_polished = np.median(np.abs(polished[:, 0] - truth[:, 0]))
    assert error_polished < 0.04
    if gain or offset:  # the plain correlation follows the ramp part of the way
        assert error_polished < 0.5 * error_plain
    assert np.median(np.abs(F.wrapped_delta(polished, truth, a.cols)[:, 1])) < 0.04


def _with_log(features: F.Features) -> F.Features:
    return dataclasses.replace(
        features, log_image=(100.0 * np.log(np.maximum(features.image, 1.0))).astype(np.float32))


@pytest.mark.parametrize("falloff", [0.02, 0.04])
def test_polish_on_log_brightness_takes_out_a_multiplicative_falloff(falloff):
    """The flash's falloff multiplies the brightness, here by ``exp(falloff · row)`` in b: 2–4 %
    a pixel, 1.5–2.2× across a patch. The plane-free polish of the linear images follows it;
    on the log images (``Features.log_image``) the factor is a plane, and the polish does not."""
    a, b, rc_a, truth, guess = _ramped_pair(0.0, 0.0)
    rows = np.arange(b.image.shape[0], dtype=np.float32)[:, None]
    b = dataclasses.replace(b, image=(b.image * np.exp(falloff * (rows - b.rows / 2))
                                      ).astype(np.float32))
    plain, ncc = F.refine(a, b, rc_a, guess, 3.0, CONFIG.patch_px)
    matches = F.Matches(index_a=np.arange(len(rc_a)), rc_b=plain, score=ncc,
                        round=np.zeros(len(rc_a), int), per_round=(len(rc_a),))
    linear = F.plane_polished(a, b, matches, 1.0, CONFIG.patch_px).rc_b
    logged = F.plane_polished(_with_log(a), _with_log(b), matches, 1.0, CONFIG.patch_px).rc_b
    error_linear = np.median(np.abs(linear[:, 0] - truth[:, 0]))
    error_log = np.median(np.abs(logged[:, 0] - truth[:, 0]))
    assert error_log < 0.03
    assert error_log < 0.5 * error_linear


def test_log_unroll_turns_a_gain_into_an_offset(inspection, detected):
    """What the polish relies on: a frame twice as bright reads 100 · ln 2 higher wherever it
    is above the floor of one grey level, and the log unroll has the enhanced unroll's pixels."""
    ins, _ = inspection
    frame = np.asarray(ins.frames[0]).astype(np.float32) * 0.4
    scale = CONFIG.refine_scale
    dark = F.log_unroll(frame, ins.camera, ins.diameter_mm, CONFIG, scale)
    bright = F.log_unroll(2.0 * frame, ins.camera, ins.diameter_mm, CONFIG, scale)
    fine_mask = F._axis_maps(ins.camera, ins.diameter_mm,
                             CONFIG.grid(ins.diameter_mm, scale))[2]
    lit = fine_mask & (dark > 100.0 * np.log(2.0))  # 2 grey levels: both above the floor
    assert lit.mean() > 0.5 * fine_mask.mean()
    np.testing.assert_allclose(bright[lit] - dark[lit], 100.0 * np.log(2.0), atol=1e-3)
    assert np.all(dark[~fine_mask] == 0.0)
    assert detected[0].log_image.shape == detected[0].image.shape


def test_concurrent_pairs_equal_pairs_matched_one_by_one(inspection, detected):
    ins, _ = inspection
    together = F.match_features(detected, ins.camera, ins.diameter_mm, CONFIG)
    for k in range(1, len(detected)):
        alone = F._pair_entry(detected[k - 1], detected[k], ins.camera, ins.diameter_mm, CONFIG,
                              guide=None)
        np.testing.assert_array_equal(together.mask[k - 1], alone["mask"])
        np.testing.assert_array_equal(together.rays_b[k - 1], alone["rays_b"])


def _true_pair(truth, k):
    return Pose(truth.R[k], truth.t[k]), Pose(truth.R[k + 1], truth.t[k + 1])


def _axis_prior(ins):
    """Both cameras on the axis, the odometer's spacing apart."""
    return (Pose(np.eye(3), np.zeros(3)),
            Pose(np.eye(3), np.array([0.0, 0.0, ins.spacing_mm / 1000])))


def test_pose_prediction_lands_on_the_pixel_that_sees_the_wall_point(inspection, detected):
    ins, truth = inspection
    a = detected[0]
    pose_a, pose_b = _true_pair(truth, 0)
    rc = F.predict_rc(a.rays, pose_a, pose_b, ins.diameter_mm, CONFIG)
    # Independently: the wall point a's ray meets, seen by camera b, is the fisheye pixel
    # that b's axis unroll samples at the predicted coordinate.
    with jax.enable_x64(True):
        points = np.asarray(wall_hits(Pose(jnp.asarray(pose_a.R), jnp.asarray(pose_a.t)),
                                      jnp.asarray(a.rays), ins.radius_m))
    seen_from_b = (points - pose_b.t) @ np.asarray(pose_b.R)
    grid = CONFIG.grid(ins.diameter_mm).at(0.0)
    theta, z = grid.coords_of(rc[:, 0], rc[:, 1])
    uv_sampled = np.asarray(ins.camera.project(wall_point(theta, z, ins.radius_m)))
    uv_seen = np.asarray(ins.camera.project(jnp.asarray(seen_from_b, jnp.float32)))
    assert np.median(np.linalg.norm(uv_sampled - uv_seen, axis=1)) < 0.05
    # and the camera moved forward: the wall comes closer, towards smaller rows
    assert np.median(rc[:, 0] - a.rc[:, 0]) < -10


def test_guided_round_refills_sectors_the_rounds_left_empty(inspection, detected):
    ins, truth = inspection
    a, b = detected[0], detected[1]
    matches = F.match_pair(a, b, CONFIG)
    sector = F.clock_sector(a.rc[matches.index_a, 1], a.cols)
    emptied = sector < 6  # half the pipe: as if its motion vote had found nothing
    sparse = F.Matches(index_a=matches.index_a[~emptied], rc_b=matches.rc_b[~emptied],
                       score=matches.score[~emptied], round=matches.round[~emptied],
                       per_round=matches.per_round)
    assert F.sparse_sector_features(a, sparse, CONFIG).size > 0
    guided = F.guided_round(a, b, sparse, *_true_pair(truth, 0), ins.diameter_mm, CONFIG)
    refilled = F.clock_sector(a.rc[guided.index_a, 1], a.cols) < 6
    assert refilled.sum() >= 0.5 * emptied.sum()
    assert len(guided.per_round) == len(matches.per_round) + 1
    assert set(guided.round[refilled]) == {CONFIG.rounds + 1}
    _, rays_b = F.unroll_to_camera(guided.rc_b[refilled], ins.camera, ins.diameter_mm, CONFIG)
    errors = F.match_errors_mm(a.rays[guided.index_a[refilled]], rays_b, *_true_pair(truth, 0),
                               ins.radius_m)
    assert np.mean(errors < F.CORRECT_MM) >= 0.8


def test_guide_is_asked_only_for_pairs_with_sparse_sectors(inspection, detected):
    ins, truth = inspection
    asked = []

    def guide(rays_a, rays_b, mask):
        asked.append(int(mask.sum()))
        return _true_pair(truth, 0)

    full = dataclasses.replace(CONFIG, guided_sector_matches=0)  # no sector is ever sparse
    F._pair_entry(detected[0], detected[1], ins.camera, ins.diameter_mm, full, guide)
    assert asked == []
    eager = dataclasses.replace(CONFIG, guided_sector_matches=10 ** 6)
    entry = F._pair_entry(detected[0], detected[1], ins.camera, ins.diameter_mm, eager, guide)
    plain = F._pair_entry(detected[0], detected[1], ins.camera, ins.diameter_mm, eager, None)
    # The guide sees every match of the rounds, those the glint zone keeps from the slots too.
    every = F._pair_entry(detected[0], detected[1], ins.camera, ins.diameter_mm,
                          dataclasses.replace(eager, glint_incidence_deg=0.0), None)
    assert len(asked) == 1 and asked[0] == every["mask"].sum() > plain["mask"].sum()
    assert entry["mask"].sum() >= plain["mask"].sum()


def test_prior_round_starts_a_pair_whose_own_matches_are_too_few(inspection, detected):
    """Where the guide cannot solve the pair from the rounds' matches, the sparse sectors
    are searched where the prior (the axis, the odometer's spacing) puts them, and the guide
    is asked again with what that found."""
    ins, truth = inspection
    a, b = detected[0], detected[1]
    asked = []

    def guide(rays_a, rays_b, mask):  # refuses the rounds' matches, as for a weak pair
        asked.append(int(mask.sum()))
        return None if len(asked) == 1 else _true_pair(truth, 0)

    # Every match in the slots (no glint zone): the slots then equal what the guide saw.
    eager = dataclasses.replace(CONFIG, guided_sector_matches=10 ** 6, glint_incidence_deg=0.0)
    without = F._pair_entry(a, b, ins.camera, ins.diameter_mm, eager, guide)
    assert len(asked) == 1 and without["mask"].sum() == asked[0]
    asked.clear()
    prior = _axis_prior(ins)
    entry = F._pair_entry(a, b, ins.camera, ins.diameter_mm, eager, guide, prior)
    assert len(asked) == 2 and asked[1] > asked[0]
    mask = entry["mask"]
    errors = F.match_errors_mm(entry["rays_a"][mask], entry["rays_b"][mask], *_true_pair(truth, 0),
                               ins.radius_m)
    assert np.mean(errors < F.CORRECT_MM) >= 0.8
    off = dataclasses.replace(eager, prior_px=0.0)
    asked.clear()
    F._pair_entry(a, b, ins.camera, ins.diameter_mm, off, guide, prior)
    assert len(asked) == 1


def test_a_handful_of_matches_is_not_trusted_to_guide_where_a_prior_can_add(
        inspection, detected, monkeypatch):
    """With fewer than _GUIDE_MIN_MATCHES from the rounds, the prior round runs before the
    guide is first asked; without a prior the guide is asked with what there is."""
    ins, truth = inspection
    a, b = detected[0], detected[1]
    rounds = F.match_pair(a, b, CONFIG)
    few = F.Matches(index_a=rounds.index_a[:20], rc_b=rounds.rc_b[:20], score=rounds.score[:20],
                    round=rounds.round[:20], per_round=(20,))
    monkeypatch.setattr(F, "match_pair", lambda *_: few)
    asked = []

    def guide(rays_a, rays_b, mask):
        asked.append(int(mask.sum()))
        return _true_pair(truth, 0)

    prior = _axis_prior(ins)
    F._pair_entry(a, b, ins.camera, ins.diameter_mm, CONFIG, guide, prior)
    assert len(asked) == 1 and asked[0] > 20
    asked.clear()
    F._pair_entry(a, b, ins.camera, ins.diameter_mm, CONFIG, guide)
    assert asked == [20]


@pytest.mark.parametrize("error_mm", [0.0, 30.0, 60.0])
def test_prior_round_adds_only_correct_matches_whatever_the_prior_error(inspection, detected,
                                                                        error_mm):
    """A prior off along the axis (a wheel slip, a skipped frame) must not make the round
    accept the look-alikes it searches among: it re-centres on what it finds, or adds
    nothing; a right prior adds many."""
    ins, truth = inspection
    a, b = detected[0], detected[1]
    none = F.Matches(index_a=np.zeros(0, int), rc_b=np.zeros((0, 2)), score=np.zeros(0),
                     round=np.zeros(0, int), per_round=(0,))
    pose_a, pose_b = _true_pair(truth, 0)
    shifted = Pose(pose_b.R, pose_b.t + np.array([0.0, 0.0, error_mm / 1000.0]))
    free = np.arange(len(a))
    found = F.prior_round(a, b, none, pose_a, shifted, ins.diameter_mm, CONFIG, free)
    if error_mm == 0.0:
        assert len(found.index_a) >= 50
    if len(found.index_a):
        _, rays_b = F.unroll_to_camera(found.rc_b, ins.camera, ins.diameter_mm, CONFIG)
        errors = F.match_errors_mm(a.rays[found.index_a], rays_b, pose_a, pose_b, ins.radius_m)
        assert np.mean(errors < F.CORRECT_MM) >= 0.9, (error_mm, len(errors))
