"""Synthetic inspections and datasets on disk: SPEC layouts, exact truth, seeds, arguments."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.errors import InputError
from sewer_jax.synth.dataset import DatasetSpec, split_walls, write_dataset
from sewer_jax.synth.analytic import write_analytic_inspection
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.synth.trajectory import TrajectorySpec

TINY = SynthSpec(frames=6, seed=3, size_px=160, batch_frames=4)


def digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return write_synthetic_inspection(tmp_path_factory.mktemp("synth") / "a", TINY)


def test_synthetic_inspection_is_a_valid_inspection_with_truth(tiny):
    inspection = io.load_inspection(tiny)
    assert inspection.frame_count == 6 and inspection.spacing_mm == 50.0
    assert inspection.material == "stoneware" and inspection.diameter_mm == 300.0
    frame = inspection.frames[0]
    assert frame.shape == (160, 160, 3) and frame.max() > 100  # lit by the flash
    meta = json.loads((tiny / "inspection.json").read_text())
    assert meta["synthetic"]["preset"] == "paper" and meta["synthetic"]["jpeg_quality"] == 30
    poses = io.read_poses_csv(tiny / "truth" / "poses.csv", expected_count=6)
    assert poses.t[0, 2] == 0.0


def test_wall_and_labels_share_one_grid_covering_the_drive(tiny):
    wall, grid, wall_meta = io.read_mosaic(tiny / "truth", stem="wall")
    labels, label_grid, _ = io.read_mosaic(tiny / "truth", stem="labels", unchanged=True)
    assert grid == label_grid and labels.shape == wall.shape[:2] and labels.dtype == np.uint8
    assert labels.max() <= 8
    poses = io.read_poses_csv(tiny / "truth" / "poses.csv")
    assert grid.z0_m < 0 and grid.z0_m + grid.rows * grid.m_per_px > poses.t[-1, 2]
    assert wall_meta["diameter_mm"] == 300.0
    assert (labels[:20] == 8).all()  # the start shaft


def test_same_seed_gives_identical_files(tiny, tmp_path):
    again = write_synthetic_inspection(tmp_path / "b", TINY)
    assert digest(again) == digest(tiny)
    other = write_synthetic_inspection(tmp_path / "c", SynthSpec(**{**TINY.__dict__, "seed": 4}))
    assert digest(other)["frames/00000.jpg"] != digest(tiny)["frames/00000.jpg"]


def test_presets_and_overrides_resolve():
    hard = SynthSpec(preset="hard").resolved()
    assert hard.material == "concrete" and hard.jpeg_quality == 15
    custom = SynthSpec(diameter_mm=400, material="concrete", jpeg_quality=20).resolved()
    assert (custom.diameter_mm, custom.material, custom.jpeg_quality) == (400.0, "concrete", 20)


@pytest.mark.parametrize("bad, message", [
    (dict(preset="medium"), "unknown preset"), (dict(diameter_mm=100), "diameter_mm"),
    (dict(material="pvc"), "material"), (dict(jpeg_quality=0), "jpeg_quality"),
    (dict(frames=1), "frames"), (dict(batch_frames=0), "batch_frames"),
    (dict(batch_frames=-1), "batch_frames"), (dict(seed=-1), "seed"),
    (dict(seed=2 ** 32), "seed")])
def test_bad_synth_specs(bad, message):
    with pytest.raises(ValueError, match=message):
        SynthSpec(**bad).resolved()


def test_an_interrupted_render_leaves_no_inspection_behind(tmp_path):
    """The old inspection.json goes first: half the new frames beside it would pass for the
    old inspection (the demo reuses a folder rendered as it asks)."""
    out = write_synthetic_inspection(tmp_path / "s", SynthSpec(frames=2, size_px=64, seed=1))

    def interrupted(done, total):
        raise KeyboardInterrupt
    with pytest.raises(KeyboardInterrupt):
        write_synthetic_inspection(out, SynthSpec(frames=2, size_px=64, seed=2),
                                   progress=interrupted)
    assert not (out / "inspection.json").exists()
    # ... and the interrupted render is rendered again (truth/ marks it), a shorter render
    # taking the longer one's extra frames with it.
    with pytest.raises(KeyboardInterrupt):
        write_synthetic_inspection(out, SynthSpec(frames=3, size_px=64, seed=2),
                                   progress=interrupted)
    write_synthetic_inspection(out, SynthSpec(frames=2, size_px=64, seed=2))
    assert sorted(f.name for f in (out / "frames").iterdir()) == ["00000.jpg", "00001.jpg"]


def test_a_real_inspection_is_not_rendered_over(tmp_path, capsys):
    """synth had replaced a real inspection's inspection.json and first frames in silence."""
    out = write_synthetic_inspection(tmp_path / "s", SynthSpec(frames=2, size_px=64, seed=1))
    real = json.loads((out / "inspection.json").read_text())
    del real["synthetic"]
    (out / "inspection.json").write_text(json.dumps(real))
    before = (out / "frames" / "00000.jpg").read_bytes()
    assert main(["synth", str(out), "--frames", "2", "--size", "64"]) == 2
    assert "did not render" in capsys.readouterr().err
    assert (out / "frames" / "00000.jpg").read_bytes() == before
    frames_only = tmp_path / "frames-only"
    (frames_only / "frames").mkdir(parents=True)
    (frames_only / "frames" / "00000.jpg").write_bytes(before)
    with pytest.raises(InputError, match="frames without truth"):
        write_synthetic_inspection(frames_only, SynthSpec(frames=2, size_px=64))


def test_bad_arguments_fail_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="section_m"):
        write_synthetic_inspection(tmp_path / "s", SynthSpec(frames=2, size_px=64), section_m=0.0)
    with pytest.raises(ValueError, match="frame"):
        write_analytic_inspection(tmp_path / "a", frames=0, size=64)
    assert list(tmp_path.iterdir()) == []
    for change in (dict(tilt_deg=-50.0), dict(roll_deg=-1.0), dict(seed=-3),
                   dict(smoothness_frames=-5.0)):
        with pytest.raises(ValueError, match=next(iter(change))):
            TrajectorySpec(count=4, **change).validate()


def test_cli_synth_and_its_argument_errors(tmp_path, capsys):
    code = main(["synth", str(tmp_path / "cli"), "--frames", "4", "--size", "128",
                 "--preset", "easy", "--seed", "1"])
    assert code == 0 and (tmp_path / "cli" / "frames" / "00003.jpg").is_file()
    assert "preset easy" in capsys.readouterr().out
    code = main(["synth", str(tmp_path / "bad"), "--diameter-mm", "90"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "diameter_mm must be within 200..500" in err[0]
    with pytest.raises(SystemExit) as exit_:
        main(["synth", str(tmp_path / "bad"), "--preset", "medium"])
    assert exit_.value.code == 2
    with pytest.raises(SystemExit):
        main(["synth", str(tmp_path / "bad"), "--frames", "1"])
    for spacing in ("inf", "0.01"):  # 0.01: an inspection no other command would read
        code = main(["synth", str(tmp_path / "bad"), "--spacing-mm", spacing])
        assert code == 2 and "spacing_mm must be within 0.1..1000" in capsys.readouterr().err


# ---------------------------------------------------------------------- dataset
def test_split_walls_keeps_every_split_and_whole_walls():
    rng = np.random.default_rng(0)
    for count in (3, 4, 7, 20, 41):
        splits = split_walls(count, rng)
        assert len(splits) == count and set(splits) == {"train", "val", "test"}
        assert splits.count("train") >= round(0.6 * count) - 1


def test_dataset_layout_and_exact_labels(tmp_path, capsys):
    code = main(["synth-dataset", str(tmp_path / "ds"), "--walls", "3", "--seed", "5",
                 "--length-m", "2.0", "--diameter-mm", "300"])
    assert code == 0
    meta = json.loads((tmp_path / "ds" / "dataset.json").read_text())
    assert meta["format"] == "sewer-jax/dataset@1" and meta["chunk"] == [600, 1200]
    assert meta["classes"][0] == "background" and len(meta["classes"]) == 9
    assert meta["mm_per_px"] == pytest.approx(np.pi * 300 / 1200)
    seeds = [w["seed"] for split in ("train", "val", "test") for w in meta["walls"][split]]
    assert len(set(seeds)) == 3  # a wall never spans two splits
    for split in ("train", "val", "test"):
        images = sorted((tmp_path / "ds" / split / "images").glob("*.png"))
        labels = sorted((tmp_path / "ds" / split / "labels").glob("*.png"))
        assert images and [p.name for p in images] == [p.name for p in labels]
        image, label = io.read_image(images[0]), io.read_image(labels[0], unchanged=True)
        assert image.shape == (600, 1200, 3) and label.shape == (600, 1200)
        assert label.dtype == np.uint8 and label.max() <= 8


def test_dataset_argument_errors(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["synth-dataset", str(tmp_path / "x"), "--walls", "2", "--seed", "0"])
    code = main(["synth-dataset", str(tmp_path / "x"), "--walls", "3", "--seed", "0",
                 "--length-m", "0.1"])
    assert code == 2 and "length_m" in capsys.readouterr().err
    for length in ("1.0", "nan", "inf"):  # no pipe between the shafts; not a length
        code = main(["synth-dataset", str(tmp_path / "x"), "--walls", "3", "--seed", "0",
                     "--length-m", length])
        err = capsys.readouterr().err
        assert code == 2 and "length_m must be at least" in err and "Traceback" not in err
    for change in (dict(cols=0), dict(cols=-1200), dict(chunk_rows=16.5)):
        with pytest.raises(ValueError, match=next(iter(change))):
            DatasetSpec(walls=3, **change).validate()
    with pytest.raises(ValueError, match="walls"):
        DatasetSpec(walls=1).validate()
    with pytest.raises(ValueError, match="diameter_mm"):
        write_dataset(tmp_path / "y", DatasetSpec(walls=3, diameter_mm=600))
