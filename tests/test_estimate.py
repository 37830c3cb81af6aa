"""Pose estimation end to end: synthetic frames → features → pairs → chain → unroll."""

from __future__ import annotations

import json

import pytest

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.geometry import axis_poses
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.tracking.evaluate import pose_errors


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
    assert min(report["pair_inliers"]) >= 12 and report["flagged_frames"] == []
    truth = io.read_poses_csv(inspection / "truth" / "poses.csv")
    estimated = pose_errors(io.read_poses_csv(out / "poses.csv"), truth).summary()
    axis = pose_errors(axis_poses(6, 0.05), truth).summary()
    assert estimated["lateral_mm_median"] < 0.5 * axis["lateral_mm_median"]
    assert estimated["rotation_deg_median"] < 0.5 * axis["rotation_deg_median"]
    assert float(io.read_poses_csv(out / "poses.csv").t[0, 2]) == 0.0  # SPEC gauge
