"""The ``sewer-jax`` command line, end to end on a tiny analytic inspection."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from sewer_jax import __version__, io
from sewer_jax.cli import main
from sewer_jax.synth import write_analytic_inspection
from sewer_jax.tracking.evaluate import local_axis_truth, pose_errors

SMALL = ["--set", "unroll.cols=300"]


@pytest.fixture(scope="module")
def inspection(tmp_path_factory):
    return write_analytic_inspection(tmp_path_factory.mktemp("pipe") / "inspection", frames=6,
                                     size=160)


def run(capsys, *argv):
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_version_and_help(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["--version"])
    assert exit_.value.code == 0 and __version__ in capsys.readouterr().out
    for command in ("unroll", "demo", "info", "config"):
        with pytest.raises(SystemExit) as exit_:
            main([command, "--help"])
        assert exit_.value.code == 0
        assert "--config" in capsys.readouterr().out


def test_synthetic_inspection_is_spec_conformant(inspection):
    meta = json.loads((inspection / "inspection.json").read_text())
    assert meta["format"] == "sewer-jax/inspection@1"
    assert meta["frames"]["count"] == 6 and meta["frames"]["pattern"] == "frames/{index:05d}.jpg"
    for name in ("poses.csv", "wall.png", "wall.json", "labels.png", "labels.json"):
        assert (inspection / "truth" / name).is_file()
    loaded = io.load_inspection(inspection)
    assert loaded.frame_count == 6 and loaded.camera.width == 160


def test_unroll_with_true_poses_writes_poses_and_mosaic(inspection, tmp_path, capsys):
    out = tmp_path / "run"
    code, stdout, _ = run(capsys, "unroll", inspection, "--out", out, "--poses",
                          inspection / "truth" / "poses.csv", *SMALL)
    assert code == 0, stdout
    truth = io.read_poses_csv(inspection / "truth" / "poses.csv")
    written = io.read_poses_csv(out / "poses.csv")
    np.testing.assert_allclose(written.t, truth.t)
    np.testing.assert_allclose(written.R, truth.R, atol=1e-12)
    mosaic, grid, meta = io.read_mosaic(out)
    assert mosaic.shape == (grid.rows, 300, 3)
    assert {"mm_per_px", "z0_m", "theta0_deg", "rows", "cols", "diameter_mm"} <= set(meta)
    assert meta["diameter_mm"] == 300.0 and meta["cols"] == 300
    assert grid.mm_per_px == pytest.approx(np.pi * 300.0 / 300)
    assert "mosaic.png" in stdout


def test_unroll_axis_poses_and_sections(inspection, tmp_path, capsys, monkeypatch):
    out = tmp_path / "axis"
    monkeypatch.chdir(inspection.parent)  # a relative INSPECTION is recorded absolute
    code, _, _ = run(capsys, "unroll", inspection.name, "--out", out, "--poses", "axis", *SMALL,
                     "--set", "stitch.section_m=0.1")
    assert code == 0
    poses = io.read_poses_csv(out / "poses.csv")
    np.testing.assert_allclose(poses.t[:, :2], 0.0)
    np.testing.assert_allclose(np.diff(poses.t[:, 2]), 0.05)
    index = json.loads((out / "mosaic.json").read_text())
    assert len(index["sections"]) >= 2 and not (out / "mosaic.png").exists()
    assert index["inspection"] == str(inspection.resolve())
    assert (out / "mosaic-000.png").is_file()
    whole, grid, _ = io.read_mosaic(out)
    assert whole.shape[0] == grid.rows == sum(s["rows"] for s in index["sections"])


def test_config_command_prints_effective_yaml(capsys):
    code, out, _ = run(capsys, "config", "--set", "unroll.cols=600")
    assert code == 0 and "cols: 600" in out


def test_info_summarises(inspection, capsys):
    code, out, _ = run(capsys, "info", inspection)
    assert code == 0 and "DN300" in out and "6 every 50 mm (~0.25 m driven)" in out
    # 160-px frames: the tracker's unroll follows them down to its floor (scale_to_camera)
    assert "0.16 x the pixels per radian it was tuned on: detection unroll of 96 columns" in out


def one_line_error(code, err, *needles):
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2
    assert len(lines) == 1 and lines[0].startswith("sewer-jax: error: "), err
    assert "Traceback" not in err
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_bad_inspection_folders_give_one_clear_line(inspection, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(inspection, broken)
    meta = json.loads((broken / "inspection.json").read_text())
    meta["pipe"]["diameter_mm"] = -300
    (broken / "inspection.json").write_text(json.dumps(meta))
    code, _, err = run(capsys, "unroll", broken, "--out", tmp_path / "o")
    one_line_error(code, err, "inspection.json", "pipe.diameter_mm")

    meta["pipe"]["diameter_mm"] = 300
    meta["format"] = "something-else"
    (broken / "inspection.json").write_text(json.dumps(meta))
    code, _, err = run(capsys, "info", broken)
    one_line_error(code, err, "format")

    meta["format"] = "sewer-jax/inspection@1"
    (broken / "inspection.json").write_text(json.dumps(meta))
    (broken / "frames" / "00003.jpg").unlink()
    code, _, err = run(capsys, "unroll", broken, "--out", tmp_path / "o")
    one_line_error(code, err, "00003.jpg")

    (broken / "frames" / "00003.jpg").write_bytes(b"")
    code, _, err = run(capsys, "unroll", broken, "--out", tmp_path / "o")
    one_line_error(code, err, "00003.jpg", "empty")

    (broken / "frames" / "00003.jpg").write_bytes(b"\xff\xd8 this is not a JPEG at all")
    code, _, err = run(capsys, "unroll", broken, "--out", tmp_path / "o")
    one_line_error(code, err, "00003.jpg", "decode")

    centre = meta["camera"]["cx"]
    meta["camera"]["cx"] = 400.0  # off the 160-pixel sensor
    (broken / "inspection.json").write_text(json.dumps(meta))
    code, _, err = run(capsys, "info", broken)
    one_line_error(code, err, "inspection.json", "camera.cx")

    meta["camera"]["cx"] = centre
    del meta["frames"]["count"]
    (broken / "inspection.json").write_text(json.dumps(meta))
    code, _, err = run(capsys, "info", broken)
    one_line_error(code, err, "inspection.json", "frames.count")

    code, _, err = run(capsys, "info", tmp_path / "does-not-exist")
    one_line_error(code, err, "does-not-exist")


def test_info_decodes_the_ends_and_checks_the_config(inspection, tmp_path, capsys):
    broken = tmp_path / "broken"
    shutil.copytree(inspection, broken)
    (broken / "frames" / "00005.jpg").write_bytes(b"\xff\xd8 this is not a JPEG at all")
    code, _, err = run(capsys, "info", broken)
    one_line_error(code, err, "00005.jpg", "decode")
    code, _, err = run(capsys, "info", inspection, "--set", "unroll.colz=600")
    one_line_error(code, err, "unroll.colz")


def test_an_output_that_cannot_be_written_is_one_clear_line(inspection, tmp_path, capsys):
    in_the_way = tmp_path / "a-file"
    in_the_way.write_text("not a folder")
    for out in (in_the_way, in_the_way / "sub"):
        code, _, err = run(capsys, "unroll", inspection, "--out", out, "--poses", "axis", *SMALL)
        one_line_error(code, err, "a-file")


def test_bad_poses_and_config_give_one_clear_line(inspection, tmp_path, capsys):
    short = tmp_path / "short.csv"
    lines = (inspection / "truth" / "poses.csv").read_text().splitlines()
    short.write_text("\n".join(lines[:-1]) + "\n")
    code, _, err = run(capsys, "unroll", inspection, "--out", tmp_path / "o", "--poses", short)
    one_line_error(code, err, "short.csv")

    outside = tmp_path / "outside.csv"
    rows = [lines[0]] + [f"{k},0.2,0,{0.05 * k},1,0,0,0" for k in range(6)]
    outside.write_text("\n".join(rows) + "\n")
    code, _, err = run(capsys, "unroll", inspection, "--out", tmp_path / "o", "--poses", outside)
    one_line_error(code, err, "outside.csv", "outside the 300 mm pipe")

    code, _, err = run(capsys, "unroll", inspection, "--out", tmp_path / "o",
                       "--set", "unroll.colz=3")
    one_line_error(code, err, "unroll.colz")

    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("unroll:\n  cols: many\n")
    code, _, err = run(capsys, "config", "--config", bad_yaml)
    one_line_error(code, err, "bad.yaml", "unroll.cols")


def test_demo_synthesises_runs_and_resumes(tmp_path, capsys):
    demo = ["demo", "--out", tmp_path / "demo", "--frames", 5, "--size", 160, *SMALL]
    code, out, _ = run(capsys, *demo)
    assert code == 0
    report = tmp_path / "demo" / "run" / "report.html"
    assert f"report:     {report}" in out and report.is_file()
    assert (tmp_path / "demo" / "inspection" / "truth" / "poses.csv").is_file()
    # What it prints is what it wrote (how good the path is, test_estimate.py measures: at
    # 160 px the frames hold too few features for poses, and the odometer carries them).
    run_dir, truth_dir = tmp_path / "demo" / "run", tmp_path / "demo" / "inspection" / "truth"
    local = local_axis_truth(io.read_poses_csv(truth_dir / "poses.csv"),
                             io.read_truth_sections(truth_dir / "sections.json"))
    errors = pose_errors(io.read_poses_csv(run_dir / "poses.csv"), local).summary()
    printed = float(re.search(r"lateral (\d+\.\d+) mm", out).group(1))
    assert printed == pytest.approx(errors["lateral_mm_median"], abs=0.006)
    rows = (run_dir / "observations.csv").read_text().strip().splitlines()[1:]
    assert int(re.search(r"observations: (\d+)", out).group(1)) == len(rows)
    # Again on the same folder: nothing is rendered or recomputed.
    code, out, err = run(capsys, *demo)
    assert code == 0 and "render 0.0 s" in out and "poses: reused" in err


def test_console_script_entry_point_runs():
    result = subprocess.run([sys.executable, "-m", "sewer_jax.cli", "--version"],
                            capture_output=True, text=True, check=False)
    assert result.returncode == 0 and "sewer-jax" in result.stdout


def test_compiled_programs_are_kept_in_the_users_cache_unless_told_otherwise(tmp_path,
                                                                               monkeypatch):
    from sewer_jax import cli

    home = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    assert cli.compilation_cache_dir(home) == tmp_path / "xdg" / "sewer-jax" / "xla"
    assert cli.compilation_cache_dir({**home, cli.COMPILATION_CACHE_ENV: "OFF"}) is None
    assert cli.compilation_cache_dir({cli.COMPILATION_CACHE_ENV: ""}) is None
    assert cli.compilation_cache_dir({cli.COMPILATION_CACHE_ENV: str(tmp_path / "c")}) \
        == tmp_path / "c"
    assert cli.compilation_cache_dir({}).parts[-3:] == (".cache", "sewer-jax", "xla")
    updates = []
    monkeypatch.setattr("jax.config.update", lambda key, value: updates.append((key, value)))
    monkeypatch.setenv(cli.COMPILATION_CACHE_ENV, str(tmp_path / "made" / "here"))
    cli._enable_compilation_cache()
    assert (tmp_path / "made" / "here").is_dir()
    assert ("jax_compilation_cache_dir", str(tmp_path / "made" / "here")) in updates
    updates.clear()
    blocked = tmp_path / "a-file"
    blocked.write_text("in the way")
    monkeypatch.setenv(cli.COMPILATION_CACHE_ENV, str(blocked / "xla"))
    cli._enable_compilation_cache()  # cannot be made: no cache, no error
    monkeypatch.setenv(cli.COMPILATION_CACHE_ENV, "off")
    cli._enable_compilation_cache()
    assert updates == []
