"""Gauge-aligned pose errors and `sewer-jax evaluate-poses`."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.geometry import Pose
from sewer_jax.synth.trajectory import TrajectorySpec, robot_trajectory
from sewer_jax.synth.wall.layout import PipeSection
from sewer_jax.tracking.evaluate import (
    LOCAL_AXIS_LOOKAHEAD_M,
    align_gauge,
    local_axis_truth,
    pose_errors,
    section_axis_offsets,
)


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
    io.write_poses_csv(tmp_path / "one.csv", truth[:1])  # a one-frame truth is the one to blame
    assert main(["evaluate-poses", str(tmp_path / "est.csv"), str(tmp_path / "one.csv")]) == 2
    err = capsys.readouterr().err
    assert "one.csv" in err and "at least two frames" in err and "est.csv" not in err


def test_truth_relative_to_displaced_pipe_sections(tmp_path, capsys):
    """A camera that follows a displaced pipe section is exact relative to its local axis."""
    truth = robot_trajectory(TrajectorySpec(count=12, seed=5))
    z = np.asarray(truth.t)[:, 2]
    joint = float(z[6]) + LOCAL_AXIS_LOOKAHEAD_M - 0.01  # frames 0-5 look at section 0
    sections = [{"z0_m": None, "z1_m": joint, "axis_offset_mm": [0.0, 0.0]},
                {"z0_m": joint, "z1_m": None, "axis_offset_mm": [3.0, -4.0]}]
    offsets = section_axis_offsets(sections, z + LOCAL_AXIS_LOOKAHEAD_M)
    assert np.allclose(offsets[:6], 0.0) and np.allclose(offsets[6:], [0.003, -0.004])
    local = local_axis_truth(truth, sections)
    follows_wall = Pose(truth.R, np.asarray(truth.t) - np.pad(offsets, ((0, 0), (0, 1))))
    assert pose_errors(follows_wall, local).summary()["lateral_mm_max"] < 1e-9
    assert pose_errors(follows_wall, truth).summary()["lateral_mm_max"] == pytest.approx(5.0, abs=0.01)

    io.write_poses_csv(tmp_path / "poses.csv", truth)
    io.write_poses_csv(tmp_path / "est.csv", follows_wall)
    (tmp_path / "sections.json").write_text(json.dumps({"sections": sections}))
    assert main(["evaluate-poses", str(tmp_path / "est.csv"), str(tmp_path / "poses.csv"),
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["lateral_mm_max"] == pytest.approx(5.0, abs=0.01)
    assert report["local_axis"]["lateral_mm_max"] < 1e-6
    for broken, key in (([], "sections"), ([{"axis_offset_mm": [1.0, 0.0]}], "sections[0]"),
                        ([{"z0_m": 1.0, "z1_m": 0.5, "axis_offset_mm": [0, 0]}], "sections[0]"),
                        ([{"z0_m": None, "z1_m": 1.0, "axis_offset_mm": [float("nan"), True]}],
                         "sections[0]"),
                        (sections[::-1], "sections[1].z0_m"),  # open ends in the middle
                        ([sections[0], {**sections[1], "z0_m": joint - 0.5}],
                         "sections[1].z0_m")):
        (tmp_path / "sections.json").write_text(json.dumps({"sections": broken}))
        assert main(["evaluate-poses", str(tmp_path / "est.csv"), str(tmp_path / "poses.csv")]) == 2
        out, err = capsys.readouterr()
        assert f"sections.json: {key}: " in err and "Traceback" not in err
        assert out == ""  # nothing printed before the inputs were all read


def test_section_axes_follow_the_painted_offsets():
    """The synthetic wall's section offset raises the wall towards the axis at its clock
    angle, so that section's axis lies on the opposite side."""
    from sewer_jax.synth.inspection import section_axes

    section = PipeSection(z0_m=-np.inf, z1_m=np.inf, brightness=1.0, tint=(1.0, 1.0, 1.0),
                          offset_mm=2.0, offset_dir_deg=90.0)  # wall raised at 3 o'clock (+x)
    layout = type("Layout", (), {"sections": (section,)})()
    (axis,) = section_axes(layout)["sections"]
    assert axis["z0_m"] is None and axis["z1_m"] is None
    np.testing.assert_allclose(axis["axis_offset_mm"], [-2.0, 0.0], atol=1e-12)
