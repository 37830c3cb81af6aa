"""Pose estimation end to end: synthetic frames → features → pairs → chain → unroll."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.geometry import Pose, axis_poses
from sewer_jax.synth import inspection as inspection_mod
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.synth.wall import CLASS_NAMES
from sewer_jax.tracking.estimate import estimate_poses, solve_matches
from sewer_jax.tracking.evaluate import pose_errors

CLASS_INDEX = {name: index for index, name in enumerate(CLASS_NAMES)}


@pytest.fixture(scope="module")
def inspection(tmp_path_factory):
    return write_synthetic_inspection(tmp_path_factory.mktemp("est") / "pipe",
                                      SynthSpec(frames=6, seed=3, preset="hard", size_px=640))


def test_cli_unroll_with_estimated_poses_beats_the_axis_assumption(inspection, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["unroll", str(inspection), "--out", str(out), "--poses", "estimated",
                 "--set", "unroll.cols=300"]) == 0
    for name in ("poses.csv", "path.png", "tracking.json", "mosaic.png", "mosaic.json"):
        assert (out / name).is_file(), name
    report = json.loads((out / "tracking.json").read_text())
    assert report["frames"] == 6 and len(report["pair_inliers"]) == 5
    assert min(report["pair_inliers"]) >= 12
    # This drive slips between frames 1 and 2 (11 mm instead of 50): matched, and flagged.
    assert report["flagged_frames"] == [2] and report["flags"]["odometry"] == [2]
    assert set(report["flag_reasons"]) == set(report["flags"])
    # 640-px frames: the detection unroll follows the camera (scale_to_camera, 0.625 x 600)
    assert report["resolution_scale"] == 0.625 and report["scale_to_camera"] is True
    assert report["detection_cols"] == 375 and report["detection_blur_px"] == 0.9375
    truth = io.read_poses_csv(inspection / "truth" / "poses.csv")
    estimated = pose_errors(io.read_poses_csv(out / "poses.csv"), truth).summary()
    axis = pose_errors(axis_poses(6, 0.05), truth).summary()
    assert estimated["lateral_mm_median"] < 0.5 * axis["lateral_mm_median"]
    assert estimated["rotation_deg_median"] < 0.5 * axis["rotation_deg_median"]
    # and in absolute terms (world axis; measured 2.4 mm, 0.93 deg, 0.5 mm on 6 frames of
    # 640 px: a short drive through displaced pipe sections, not the presets' benchmark)
    assert estimated["lateral_mm_median"] < 4.0 and estimated["rotation_deg_median"] < 1.5
    assert estimated["axial_mm_max"] < 2.0
    assert float(io.read_poses_csv(out / "poses.csv").t[0, 2]) == 0.0  # SPEC gauge


# ---------------------------------------------------------------------- robustness
def test_a_bad_truth_file_is_found_before_the_estimate(inspection, tmp_path, capsys,
                                                       monkeypatch):
    """The truth only draws path.png, but a bad one had failed the run after the whole
    estimate (minutes on a real inspection), on every rerun."""
    import shutil

    from sewer_jax.tracking import estimate as estimate_module
    copy = tmp_path / "pipe"
    shutil.copytree(inspection, copy)
    lines = (copy / "truth" / "poses.csv").read_text().splitlines()
    (copy / "truth" / "poses.csv").write_text("\n".join(lines[:-1]) + "\n")
    monkeypatch.setattr(estimate_module, "estimate_poses",
                        lambda *a, **k: pytest.fail("estimated before the truth was read"))
    assert main(["unroll", str(copy), "--out", str(tmp_path / "run")]) == 2
    assert "truth/poses.csv" in capsys.readouterr().err


# Every scenario below runs on 6 frames, the shape of the CLI test above, so they all share
# its compiled pair and chain solvers.
@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A 7-frame 'hard' drive: its loaded inspection, frames and truth."""
    folder = write_synthetic_inspection(tmp_path_factory.mktemp("drive") / "pipe",
                                        SynthSpec(frames=7, seed=5, preset="hard", size_px=640))
    ins = io.load_inspection(folder)
    truth = io.read_poses_csv(folder / "truth" / "poses.csv")
    return ins, [np.asarray(ins.frames[k]) for k in range(ins.frame_count)], truth


def _estimate(ins, frames):
    return estimate_poses(frames, ins.camera, ins.diameter_mm, ins.spacing_mm)


def _subset(poses: Pose, keep) -> Pose:
    return Pose(np.asarray(poses.R)[keep], np.asarray(poses.t)[keep])


def _assert_sane(estimate, truth, keep, *, axial_mm: float, lateral_mm: float,
                 rotation_factor: float = 0.7):
    """Poses of the frames ``keep`` (indices into the estimate) against ``truth``: lateral
    error well below the axis assumption's and below ``lateral_mm`` (median), rotation below
    ``rotation_factor`` times its, axial below ``axial_mm``."""
    errors = pose_errors(_subset(estimate.poses, keep), truth).summary()
    axis = pose_errors(axis_poses(len(truth.t), 0.05), truth).summary()
    assert errors["lateral_mm_median"] < 0.5 * axis["lateral_mm_median"], (errors, axis)
    assert errors["lateral_mm_median"] < lateral_mm, errors
    assert errors["rotation_deg_median"] < rotation_factor * axis["rotation_deg_median"], (
        errors, axis)
    assert errors["axial_mm_max"] < axial_mm, errors


def test_duplicated_frame_is_still_flagged_and_does_not_move(drive):
    ins, frames, truth = drive
    estimate = _estimate(ins, frames[:3] + [frames[2]] + frames[3:5])  # frame 2 stored twice
    assert estimate.matches.still.tolist() == [False, False, True, False, False]
    assert estimate.flags["still"].tolist() == [False, False, False, True, False, False]
    assert not estimate.flags["bridged"][2:4].any()  # held by the still prior, not bridged
    assert estimate.flagged[3] and not estimate.flagged[0]
    t, R = np.asarray(estimate.poses.t), np.asarray(estimate.poses.R)
    assert np.abs(t[3] - t[2]).max() < 1e-5 and np.abs(R[3] - R[2]).max() < 1e-4  # one pose
    _assert_sane(estimate, _subset(truth, [0, 1, 2, 3, 4]), [0, 1, 2, 4, 5],
                 axial_mm=5.0, lateral_mm=2.0)  # measured 0.70 mm


def test_dark_frame_is_bridged_and_flagged(drive):
    ins, frames, truth = drive
    dark = (frames[3] * 0.03).astype(np.uint8)  # the flash failed
    estimate = _estimate(ins, frames[:3] + [dark] + frames[4:6])
    assert estimate.matches.counts[2] < 12 and estimate.matches.counts[3] < 12
    assert estimate.flags["bridged"][3] and estimate.flagged[3]
    assert not estimate.flagged[0]
    # Frame 3's pose comes from its neighbours; every pose stays within a step's odometry
    # error of the truth.
    _assert_sane(estimate, _subset(truth, range(6)), range(6), axial_mm=25.0,
                 lateral_mm=3.0)  # measured 1.38 mm
    # The solvers alone on the same matches (bridged pairs included) give the same path:
    # benchmarks/pose_limits.py re-solves edited matches this way.
    _, _, alone, again = solve_matches(estimate.matches, ins.radius_m, ins.spacing_mm / 1000.0)
    np.testing.assert_allclose(np.asarray(again.poses.t), np.asarray(estimate.poses.t),
                               atol=1e-9)
    assert np.flatnonzero(alone).tolist() == [3]  # the dark frame is in no solved pair


def test_two_dark_frames_in_a_row_are_bridged_not_a_stop(drive):
    """Two blank frames agree with each other wherever the robot is: their pair is no stop
    (a stop would hold them together and lose the step), it is bridged by the odometer."""
    ins, frames, truth = drive
    dark = [(frame * 0.03).astype(np.uint8) for frame in frames[3:5]]
    estimate = _estimate(ins, frames[:3] + dark + frames[5:6])
    assert not estimate.matches.still.any() and not estimate.flags["still"].any()
    assert estimate.flags["bridged"][3:5].all()
    _assert_sane(estimate, _subset(truth, range(6)), range(6), axial_mm=25.0,
                 lateral_mm=6.0)  # measured 3.36 mm: two poses from the odometer alone


def test_missing_frame_is_flagged_by_the_odometer(drive):
    """Frame 4 was never stored: frames 3 and 5 are 98 mm apart, twice the spacing. (Frame 3
    of this drive lies only 13.5 mm past frame 2, so without it the step is 64 mm, within the
    odometer's tolerance, and the matcher measures it.)"""
    ins, frames, truth = drive
    estimate = _estimate(ins, frames[:4] + frames[5:])
    assert estimate.flagged[3] and (estimate.flags["odometry"][3] or estimate.flags["bridged"][3])
    assert not estimate.flagged[1]
    # Frames 0-3 are a chain of four whose last pair is bridged: their tilts are barely
    # determined. Their median rotation error is 2.4 deg with tracking.plane_polish_px = 0 and
    # 3.3 with the default 1, against the axis assumption's 3.6; over the whole 7-frame drive
    # the polish takes it from 0.62 to 0.57 deg (benchmarks/RESULTS.md, session 17).
    _assert_sane(estimate, _subset(truth, [0, 1, 2, 3]), [0, 1, 2, 3], axial_mm=5.0,
                 lateral_mm=2.0, rotation_factor=0.95)  # measured 0.56 mm


def test_connections_and_roots_in_view_do_not_break_the_estimate(tmp_path, monkeypatch):
    """A wall crowded with laterals and roots (which stick out of the cylinder): RANSAC and
    the robust chain keep the poses."""
    busy = dataclasses.replace(inspection_mod.PRESETS["hard"],
                               wall={"connections_per_m": 4.0, "defect_rate": 6.0})
    monkeypatch.setitem(inspection_mod.PRESETS, "busy", busy)
    folder = write_synthetic_inspection(tmp_path / "busy",
                                        SynthSpec(frames=6, seed=6, preset="busy", size_px=640))
    labels = io.read_mosaic(folder / "truth", stem="labels")[0]
    ins = io.load_inspection(folder)
    truth = io.read_poses_csv(folder / "truth" / "poses.csv")
    grid_rows = labels.shape[0]
    wall = io.read_sidecar(folder / "truth" / "labels.png")
    rows_in_view = slice(int((0.0 - wall["z0_m"]) * 1000 / wall["mm_per_px"]),
                         min(grid_rows, int((0.6 - wall["z0_m"]) * 1000 / wall["mm_per_px"])))
    seen = set(np.unique(labels[rows_in_view]).tolist())
    assert {CLASS_INDEX["connection"], CLASS_INDEX["root"]} <= seen, seen
    estimate = _estimate(ins, [np.asarray(ins.frames[k]) for k in range(6)])
    axis = pose_errors(axis_poses(6, 0.05), truth).summary()
    errors = pose_errors(estimate.poses, truth).summary()
    assert errors["lateral_mm_median"] < 0.5 * axis["lateral_mm_median"], (errors, axis)
    assert errors["rotation_deg_median"] < 0.5 * axis["rotation_deg_median"], (errors, axis)
    # measured 1.23 mm, 0.74 deg, 0.9 mm: as good as the plain wall's drives
    assert errors["lateral_mm_median"] < 2.5 and errors["rotation_deg_median"] < 1.5, errors
    assert errors["axial_mm_max"] < 2.0, errors


def test_motion_prior_follows_the_frame_spacing():
    """The config's sigmas are for frames 5 cm apart; second differences along a path of the
    same curvature grow with the spacing squared, and so do the chain's sigmas."""
    from sewer_jax.config import Config
    from sewer_jax.tracking.estimate import stage_configs

    tracking = Config().tracking
    at_5cm, at_10cm = stage_configs(tracking, 50.0)[2], stage_configs(tracking, 100.0)[2]
    assert at_5cm.smooth_lateral_mm == tracking.smooth_lateral_mm
    assert at_10cm.smooth_lateral_mm == pytest.approx(4 * tracking.smooth_lateral_mm)
    assert at_10cm.smooth_tilt_deg == pytest.approx(4 * tracking.smooth_tilt_deg)
    assert at_10cm.smooth_roll_deg == pytest.approx(4 * tracking.smooth_roll_deg)
    assert at_10cm.smooth_outlier_sigma == tracking.smooth_outlier_sigma
    assert at_5cm.calibrate_noise
    off = stage_configs(dataclasses.replace(tracking, calibrate_noise=False), 50.0)[2]
    assert not off.calibrate_noise


def test_chain_prior_weights_come_from_the_config():
    from sewer_jax.config import Config
    from sewer_jax.tracking.chain import ChainConfig
    from sewer_jax.tracking.estimate import stage_configs

    tracking = Config().tracking
    chain = stage_configs(tracking, 50.0)[2]
    assert (chain.weak_prior_weight, chain.still_prior_weight) == (
        ChainConfig().weak_prior_weight, ChainConfig().still_prior_weight)
    firmer = dataclasses.replace(tracking, weak_prior_weight=5.0, still_prior_weight=1e3)
    chain = stage_configs(firmer, 50.0)[2]
    assert (chain.weak_prior_weight, chain.still_prior_weight) == (5.0, 1e3)


def test_pair_second_opinion_margin_comes_from_the_config():
    from sewer_jax.config import Config
    from sewer_jax.tracking.estimate import stage_configs
    from sewer_jax.tracking.pair import PairConfig

    tracking = Config().tracking
    assert stage_configs(tracking, 50.0)[1].second_opinion_margin == (
        PairConfig().second_opinion_margin)
    eager = dataclasses.replace(tracking, pair_second_opinion_margin=0.0)
    assert stage_configs(eager, 50.0)[1].second_opinion_margin == 0.0


def test_scale_to_camera_comes_from_the_config():
    from sewer_jax.config import load_config
    from sewer_jax.synth.analytic import default_camera
    from sewer_jax.tracking.estimate import stage_configs

    camera = default_camera(640)
    on = stage_configs(load_config(None, []).tracking, 50.0)[0]
    off = stage_configs(load_config(None, ["tracking.scale_to_camera=false"]).tracking, 50.0)[0]
    assert on.for_camera(camera).cols == 375 and off.for_camera(camera).cols == 600
