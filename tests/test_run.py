"""sewer-jax run: the whole pipeline into one folder, and resuming an interrupted run."""

from __future__ import annotations

import json
import os
import re
import shutil

import pytest
from flax import nnx

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.geometry import Pose
from sewer_jax.segment import checkpoint, frrn
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection

FAST = ["--set", "unroll.cols=300"]  # a small mosaic: the stages, not their cost, are tested


@pytest.fixture(scope="module")
def inspection(tmp_path_factory):
    return write_synthetic_inspection(tmp_path_factory.mktemp("run") / "pipe",
                                      SynthSpec(frames=5, seed=2, preset="easy", size_px=320))


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    options = dict(base_filters=4, residual_filters=4, frrus_per_level=1, wrap=True)
    path = tmp_path_factory.mktemp("model") / "tiny.frrn"
    checkpoint.save_model(path, frrn.FRRN(**options, rngs=nnx.Rngs(0)), {
        "model": options, "input_size": [32, 64],
        "preprocessing": {"colour": "ycbcr", "window": 15, "min_std": 0.05}})
    return path


def test_run_writes_every_output_and_resumes_after_an_interruption(inspection, tiny_model,
                                                                   tmp_path, monkeypatch,
                                                                   capsys):
    out = tmp_path / "run"
    args = ["run", str(inspection), "--out", str(out), "--poses",
            str(inspection / "truth" / "poses.csv"), "--checkpoint", str(tiny_model), *FAST]

    import sewer_jax.segment.infer as infer

    def interrupted(*_, **__):
        raise KeyboardInterrupt
    with monkeypatch.context() as patch:  # the run dies while segmenting
        patch.setattr(infer, "segment_run", interrupted)
        assert main(args) == 130  # Ctrl-C's exit code
    state = json.loads((out / "run.json").read_text())
    assert set(state["stages"]) == {"poses", "mosaic"}
    assert not (out / "labels.json").exists() and not (out / "report.html").exists()
    mosaic_written = (out / "mosaic.png").stat().st_mtime_ns

    state["stages"]["mosaic"]["sewer_jax_version"] = "0.1"  # made by another version
    (out / "run.json").write_text(json.dumps(state))
    capsys.readouterr()
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "poses: reused" in err and "mosaic: reused" in err
    assert "in an earlier run, by sewer-jax 0.1)" in err and err.count("by sewer-jax") == 1
    assert (out / "mosaic.png").stat().st_mtime_ns == mosaic_written
    for name in ("poses.csv", "mosaic.json", "labels.json", "overlay.png", "observations.csv",
                 "observations.json", "report.html"):
        assert (out / name).is_file(), name
    stages = json.loads((out / "run.json").read_text())["stages"]
    assert set(stages) == {"poses", "mosaic", "labels", "report"}
    # The report's summary times every stage of the run, not only its own.
    html = (out / "report.html").read_text()
    for name in ("time: pose estimation", "time: mosaic", "time: segmentation"):
        assert name in html, name
    seconds = re.search(r"processing time</th><td>([\d.]+) s", html)
    assert seconds and float(seconds.group(1)) >= stages["mosaic"]["seconds"] - 0.05

    # A changed setting redoes the stage that reads it and those after it, no more.
    capsys.readouterr()
    assert main(args + ["--set", "report.continuous_m=0.5"]) == 0
    err = capsys.readouterr().err
    assert "labels: reused" in err and "report: reused" not in err
    assert main([a.replace("unroll.cols=300", "unroll.cols=240") for a in args]) == 0
    err = capsys.readouterr().err
    assert "poses: reused" in err and "mosaic: reused" not in err and "labels: reused" not in err


def test_a_second_run_into_a_busy_folder_is_refused(inspection, tmp_path, capsys):
    """Two runs in one folder would remove each other's temporary files and rewrite each
    other's run.json; the lock goes with the process that held it."""
    from sewer_jax.io.atomic import folder_lock
    out = tmp_path / "run"
    out.mkdir()
    (out / ".poses.csv.a1b2c3d4.tmp").write_text("the other run's write in progress")
    args = ["run", str(inspection), "--out", str(out), "--poses", "axis", *FAST]
    with folder_lock(out):  # another run holds it (a second open file is another holder)
        assert main(args) == 2
    assert "another sewer-jax process is writing into this folder" in capsys.readouterr().err
    assert (out / ".poses.csv.a1b2c3d4.tmp").is_file() and not (out / "run.json").exists()
    with folder_lock(out):  # released: it can be held again at once
        pass


def test_run_rejects_a_broken_inspection(tmp_path, capsys):
    (tmp_path / "pipe").mkdir()
    (tmp_path / "pipe" / "inspection.json").write_text('{"format": "sewer-jax/inspection@1"}')
    assert main(["run", str(tmp_path / "pipe"), "--out", str(tmp_path / "out")]) == 2
    assert "inspection.json" in capsys.readouterr().err


def test_a_bad_poses_file_costs_neither_the_records_nor_the_outputs(inspection, tmp_path, capsys):
    """run and unroll read a given poses.csv before they forget or remove anything."""
    bad = tmp_path / "bad.csv"
    bad.write_text(f"{io.POSES_HEADER}\n0,0,0,0,1,0,0,0\n")  # one pose for five frames
    out = tmp_path / "out"
    out.mkdir()
    records = {"stages": {"poses": {"seconds": 1.0}}, "sewer_jax_version": "x"}
    (out / "run.json").write_text(json.dumps(records))
    for name in ("tracking.json", "path.png"):
        (out / name).write_text("an earlier estimate's")
    assert main(["run", str(inspection), "--out", str(out), "--poses", str(bad)]) == 2
    assert "bad.csv" in capsys.readouterr().err
    assert json.loads((out / "run.json").read_text()) == records
    assert main(["unroll", str(inspection), "--out", str(out), "--poses", str(bad)]) == 2
    assert "bad.csv" in capsys.readouterr().err
    assert (out / "tracking.json").is_file() and (out / "path.png").is_file()


@pytest.mark.parametrize("z_m, expected", [
    ((0.0, -0.05, -0.1, -0.15, -0.2), "advances -50 mm a frame"),  # driven backwards
    ((0.0, 0.05, 1e300, 1e300, 1e300), "advances 2.5e+302 mm"),     # one mosaic of ~1e305 rows
    ((0.0, 50.0, 100.0, 150.0, 200.0), "advances 5e+04 mm"),        # millimetres as metres
])
def test_a_path_that_does_not_advance_by_its_spacing_is_refused(inspection, tmp_path, capsys,
                                                                z_m, expected):
    rows = "".join(f"{k},0,0,{z!r},1,0,0,0\n" for k, z in enumerate(z_m))
    given = tmp_path / "given.csv"
    given.write_text(f"{io.POSES_HEADER}\n{rows}")
    assert main(["unroll", str(inspection), "--out", str(tmp_path / "out"), "--poses",
                 str(given)]) == 2
    err = capsys.readouterr().err
    assert "given.csv: z_m:" in err and expected in err and "spacing_mm = 50 mm" in err
    assert not (tmp_path / "out" / "poses.csv").exists()


def test_a_stage_that_runs_again_is_forgotten_before_it_writes(inspection, tiny_model, tmp_path,
                                                                monkeypatch, capsys):
    out = tmp_path / "run"
    out.mkdir()
    # An earlier estimate's records, and a write that a SIGKILL cut off before its rename.
    for leftover in ("path.png", "tracking.json", ".report.html.k3j4h5g6.tmp"):
        (out / leftover).write_bytes(b"old")
    poses = tmp_path / "poses.csv"
    poses.write_bytes((inspection / "truth" / "poses.csv").read_bytes())
    args = ["run", str(inspection), "--out", str(out), "--poses", str(poses),
            "--checkpoint", str(tiny_model), *FAST]
    assert main(args) == 0
    assert not (out / "tracking.json").exists() and not (out / ".report.html.k3j4h5g6.tmp").exists()
    assert (out / "path.png").read_bytes() != b"old"  # the report draws these poses instead

    import sewer_jax.segment.infer as infer

    def cut_short(run_dir, *_, **__):
        (run_dir / "labels.json").write_text("{}")  # part of the outputs, then Ctrl-C
        raise KeyboardInterrupt
    (out / "labels.json").unlink()  # the way to have a run segment again
    with monkeypatch.context() as patch:
        patch.setattr(infer, "segment_run", cut_short)
        assert main(args) == 130
    assert set(json.loads((out / "run.json").read_text())["stages"]) == {"poses", "mosaic"}
    capsys.readouterr()
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "mosaic: reused" in err and "labels: reused" not in err and "report: reused" not in err
    (out / "confidence.png").unlink()  # any output gone: its stage is made again
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "mosaic: reused" in err and "labels: reused" not in err

    # A folder of an older version (no output stamps): its stages are taken as they are.
    state = json.loads((out / "run.json").read_text())
    for record in state["stages"].values():
        del record["outputs"]
    (out / "run.json").write_text(json.dumps(state))
    capsys.readouterr()
    assert main(args) == 0
    err = capsys.readouterr().err
    assert all(f"{stage}: reused" in err for stage in ("poses", "mosaic", "labels", "report"))
    stages = json.loads((out / "run.json").read_text())["stages"]
    assert all("outputs" in record for record in stages.values())
    # Touched, not changed: still reused (and the new times kept, so it is not hashed again).
    os.utime(out / "mosaic.png")
    assert main(args) == 0
    assert "mosaic: reused" in capsys.readouterr().err

    # Another command wrote into the folder: the stages whose outputs it changed run again.
    assert main(["unroll", str(inspection), "--out", str(out), "--poses", str(poses),
                 "--set", "unroll.cols=240"]) == 0
    capsys.readouterr()
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "poses: reused" in err and "mosaic: reused" not in err
    assert io.read_mosaic(out)[1].cols == io.read_mosaic(out, "labels")[1].cols == 300

    # The same path holding other poses is another run.
    moved = io.read_poses_csv(poses)
    io.write_poses_csv(poses, Pose(moved.R, moved.t + [0.001, 0.0, 0.0]))
    assert main(args) == 0
    assert "reused" not in capsys.readouterr().err


def test_the_identity_follows_the_files_not_their_names(inspection, tiny_model, tmp_path):
    from sewer_jax.config import Config
    from sewer_jax.run import _inputs

    copy = tmp_path / "pipe"
    shutil.copytree(inspection, copy)
    model = tmp_path / "model.frrn"
    shutil.copyfile(tiny_model, model)

    def inputs():
        return _inputs(io.load_inspection(copy), Config(), "estimated", model)

    first = inputs()
    assert inputs() == first
    frame = copy / "frames" / "00002.jpg"
    os.utime(frame, ns=(frame.stat().st_atime_ns, frame.stat().st_mtime_ns + 10**9))
    assert inputs()["inspection"]["frames"] != first["inspection"]["frames"]
    meta = json.loads((copy / "inspection.json").read_text())
    meta["pipe"]["diameter_mm"] += 50
    (copy / "inspection.json").write_text(json.dumps(meta))
    assert inputs()["inspection"]["inspection_json"] != first["inspection"]["inspection_json"]
    model.write_bytes(model.read_bytes() + b"\0")
    assert inputs()["checkpoint"] != first["checkpoint"]
