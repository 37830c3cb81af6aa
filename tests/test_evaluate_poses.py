"""Gauge-aligned pose errors and `sewer-jax evaluate-poses`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.geometry import Pose
from sewer_jax.synth.trajectory import TrajectorySpec, robot_trajectory
from sewer_jax.tracking.evaluate import align_gauge, pose_errors


def rot_z(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def test_gauge_freedoms_are_not_errors():
    truth = robot_trajectory(TrajectorySpec(count=30, seed=2))
    turn = rot_z(0.7)
    moved = Pose(turn @ truth.R, truth.t @ turn.T + [0.0, 0.0, 3.0])
    aligned = align_gauge(moved, truth)
    np.testing.assert_allclose(aligned.t, truth.t, atol=1e-12)
    summary = pose_errors(moved, truth).summary()
    assert summary["lateral_mm_max"] < 1e-9 and summary["rotation_deg_max"] < 1e-6


def test_known_errors_are_measured():
    truth = robot_trajectory(TrajectorySpec(count=30, seed=3))
    shifted = Pose(truth.R, truth.t + np.array([0.001, 0.0, 0.0]))  # 1 mm sideways everywhere
    summary = pose_errors(shifted, truth).summary()
    assert summary["lateral_mm_median"] == pytest.approx(1.0, abs=0.05)
    tilted = Pose(truth.R @ np.array([[1, 0, 0], [0, np.cos(0.01), -np.sin(0.01)],
                                      [0, np.sin(0.01), np.cos(0.01)]]), truth.t)
    assert pose_errors(tilted, truth).summary()["rotation_deg_median"] == pytest.approx(
        np.degrees(0.01), rel=0.05)
    stretched = Pose(truth.R, truth.t * np.array([1, 1, 1.01]))  # odometer 1 % long
    assert 0.4 < pose_errors(stretched, truth).summary()["axial_percent_of_distance_max"] < 1.1


def test_cli_evaluate_poses(tmp_path, capsys):
    truth = robot_trajectory(TrajectorySpec(count=10, seed=4))
    io.write_poses_csv(tmp_path / "truth.csv", truth)
    io.write_poses_csv(tmp_path / "est.csv", Pose(truth.R, truth.t + [0.0, 0.002, 0.0]))
    assert main(["evaluate-poses", str(tmp_path / "est.csv"), str(tmp_path / "truth.csv"),
                 "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert "lateral" in out[2]
    assert json.loads(out[-1])["lateral_mm_median"] == pytest.approx(2.0, abs=0.1)
    io.write_poses_csv(tmp_path / "short.csv", truth[:5])
    assert main(["evaluate-poses", str(tmp_path / "short.csv"), str(tmp_path / "truth.csv")]) == 2
    assert "short.csv" in capsys.readouterr().err
