"""The stitched mosaic on a small synthetic inspection: the straight-cut limit equals the plain
mosaic, the stream does not depend on its batch size, stitching removes the seams' ripple and
keeps the texture, and the files and the CLI (unroll flags, evaluate-mosaic) work."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil

import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.config import Config, StitchConfig, load_config
from sewer_jax.errors import ConfigError, InputError
from sewer_jax.geometry import WallGrid
from sewer_jax.pipeline import run_unroll
from sewer_jax.stitch import mosaic_quality, plain_mosaic, plan_mosaic, stitched_mosaic
from sewer_jax.stitch.mosaic import MosaicBlock, write_mosaic_stream
from sewer_jax.stitch.quality import local_fidelity, truth_rows
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection

STRAIGHT = StitchConfig(lighting=False, seam=False, poisson=False)


@pytest.fixture(scope="module")
def inspection(tmp_path_factory):
    root = write_synthetic_inspection(tmp_path_factory.mktemp("stitch") / "inspection",
                                      SynthSpec(frames=10, seed=3, preset="paper", size_px=256))
    return io.load_inspection(root)


@pytest.fixture(scope="module")
def truth(inspection):
    wall, grid, _ = io.read_mosaic(inspection.truth_dir, stem="wall")
    return io.read_poses_csv(inspection.truth_dir / "poses.csv"), wall, grid


def stitch(inspection, poses, settings, **kwargs):
    return stitched_mosaic(inspection.frames, inspection.camera, poses, inspection.diameter_mm,
                           settings, last_band_m=inspection.spacing_mm / 1000.0, **kwargs)


@pytest.fixture(scope="module")
def straight(inspection, truth):
    return stitch(inspection, truth[0], STRAIGHT)


@pytest.fixture(scope="module")
def stitched(inspection, truth):
    return stitch(inspection, truth[0], StitchConfig())


def quality(result, truth):
    mosaic, _, plan, _ = result
    return mosaic_quality(mosaic, plan.grid, truth[1], truth[2], plan.bounds[1:-1],
                          max_shift_px=2, local_shift_px=3)  # true poses: small searches do


def test_plan_keeps_advancing_frames_and_skips_stops():
    z = np.array([0.0, 0.05, 0.05, 0.052, 0.10, 0.15])  # a stop after frame 1
    plan = plan_mosaic(z, 300.0, cols=1200, lookahead_m=0.05, last_band_m=0.05, overlap_px=12)
    np.testing.assert_array_equal(plan.frames, [0, 1, 4, 5])
    assert np.all(np.diff(plan.bounds) >= 2 * 12)
    assert plan.grid.rows == plan.bounds[-1] and plan.grid.z0_m == pytest.approx(0.05)
    for broken in (np.array([np.nan, 0.05]), np.array([0.0, np.inf]), np.zeros(0)):
        with pytest.raises(ValueError, match="finite z"):
            plan_mosaic(broken, 300.0, cols=1200, lookahead_m=0.05, last_band_m=0.05,
                        overlap_px=12)


def test_the_true_wall_is_read_at_the_mosaics_own_rows():
    """A mosaic's first row is rarely on the true wall's lattice: its rows are interpolated
    there, so the same wall sampled off the lattice scores as itself, shift 0."""
    truth_grid = WallGrid.spanning(300.0, -0.5, 0.5, cols=96)
    rows = np.arange(truth_grid.rows, dtype=np.float64)[:, None]
    ramp = np.repeat((rows / 8.0 + np.zeros((1, 96)))[..., None], 3, axis=-1)
    start = 20.3  # truth rows from the true wall's first to the mosaic's
    grid = dataclasses.replace(truth_grid, rows=60,
                               z0_m=truth_grid.z0_m + start * truth_grid.m_per_px)
    got = truth_rows(ramp, truth_grid, grid, margin=2)
    np.testing.assert_allclose(got[:, 0], (start - 2 + np.arange(64)) / 8.0, atol=1e-4)
    rng = np.random.default_rng(0)
    texture = np.repeat(rng.uniform(0, 255, (truth_grid.rows, 96))[..., None], 3, axis=-1)
    sampled = np.asarray(truth_rows(texture, truth_grid, grid, margin=0))
    mosaic = np.clip(np.round(np.repeat(sampled[..., None], 3, axis=-1)), 1, 255).astype(np.uint8)
    score = mosaic_quality(mosaic, grid, texture.astype(np.uint8), truth_grid,
                           np.array([30]), max_shift_px=2, local_shift_px=2)
    assert score.shift_rows == 0 and score.fidelity > 0.99
    # The same wall unrolled from 90 degrees on: its columns are the truth's, turned.
    turned = dataclasses.replace(grid, theta0_deg=90.0)
    score = mosaic_quality(np.roll(mosaic, -24, axis=1), turned, texture.astype(np.uint8),
                           truth_grid, np.array([30]), max_shift_px=2, local_shift_px=2)
    assert (score.shift_rows, score.shift_cols) == (0, 0) and score.fidelity > 0.99
    with pytest.raises(InputError, match="whole number of columns"):
        truth_rows(texture, truth_grid, dataclasses.replace(grid, theta0_deg=1.0), margin=0)
    # Nothing seen: NaN, not a score below -1 or a division by zero.
    blank = mosaic_quality(np.zeros_like(mosaic), grid, texture.astype(np.uint8), truth_grid,
                           np.array([30]), max_shift_px=2, local_shift_px=2)
    assert np.isnan(blank.fidelity) and np.isnan(blank.local_fidelity)
    # A tail shorter than half a block joins the last block; a short mosaic is one block.
    hp = rng.standard_normal((14, 96))
    truth_hp = np.pad(hp, ((2, 2), (0, 0)))
    truth_hp[2 + 10:2 + 14] *= -1.0                      # the last four rows disagree
    seen = np.ones(hp.shape, bool)
    assert local_fidelity(hp, truth_hp, seen, block_rows=10, max_shift=2) < 0.9
    assert local_fidelity(hp[:4], np.pad(hp[:4], ((2, 2), (0, 0))), seen[:4], 10, 2) > 0.99


def test_straight_cut_is_the_plain_mosaic(inspection, truth, straight):
    mosaic, seen, plan, _ = straight
    assert plan.frames.size == inspection.frame_count  # every frame advanced enough
    plain, plain_seen, grid = plain_mosaic(inspection.frames, inspection.camera, truth[0],
                                           inspection.diameter_mm,
                                           last_band_m=inspection.spacing_mm / 1000.0)
    assert grid == plan.grid
    difference = np.abs(mosaic.astype(np.int16) - plain)
    # The same rows from the same frames; only float32 rounding of the window origins differs.
    assert difference.mean() < 0.05 and difference.max() <= 2
    np.testing.assert_array_equal(seen, plain_seen)


def test_stream_does_not_depend_on_the_batch_size(inspection, truth, stitched):
    mosaic, _, _, seams = stitched
    other, _, _, other_seams = stitch(inspection, truth[0], StitchConfig(), batch_frames=3)
    assert np.abs(mosaic.astype(np.int16) - other).mean() < 0.05
    assert np.mean(np.concatenate(seams) == np.concatenate(other_seams)) > 0.99


def test_stitching_removes_the_seams_and_keeps_the_texture(inspection, truth, straight,
                                                           stitched):
    plain, enhanced = quality(straight, truth), quality(stitched, truth)
    assert plain.seam_ripple > 1.0  # lighting jumps at every hand-over
    assert enhanced.seam_ripple < 0.6 * plain.seam_ripple
    assert enhanced.fidelity > plain.fidelity and enhanced.fidelity > 0.5
    assert abs(enhanced.ghosting) < 0.2
    _, _, plan, seams = stitched
    # Every seam stays within its overlap (2 x overlap_px rows around the boundary).
    for boundary, seam in zip(plan.bounds[1:-1], seams):
        assert np.all(np.abs(seam - boundary) <= plan.overlap)
    assert enhanced.local_fidelity > 0.5  # (the axis assumption: test_cli_... below)


def test_run_unroll_writes_sections_with_the_steps_recorded(inspection, truth, stitched,
                                                            tmp_path):
    config = dataclasses.replace(Config(), stitch=StitchConfig(section_m=0.2))
    result = run_unroll(inspection, truth[0], tmp_path, config, poses_source="truth")
    mosaic, grid, meta = io.read_mosaic(tmp_path)
    assert len(meta["sections"]) == int(np.ceil(grid.rows / io.rows_per_section(grid, 0.2)))
    np.testing.assert_array_equal(mosaic, stitched[0])
    assert meta["kind"] == "stitched" and meta["stitch"]["seam"] is True
    assert meta["frame_rows"] == stitched[2].bounds[1:-1].tolist()
    for section in meta["sections"]:  # each section's hand-overs, in its own rows
        part = json.loads((tmp_path / section["file"]).with_suffix(".json").read_text())
        rows = np.asarray(meta["frame_rows"])
        inside = rows[(rows >= part["row0"]) & (rows < part["row0"] + part["rows"])]
        assert part["frame_rows"] == (inside - part["row0"]).tolist()
    assert result.rows == grid.rows and (tmp_path / "poses.csv").is_file()


def test_cli_unroll_flags_and_evaluate_mosaic(inspection, tmp_path, capsys):
    run = tmp_path / "run"
    truth_csv = str(inspection.truth_dir / "poses.csv")
    assert main(["unroll", str(inspection.root), "--out", str(run), "--poses", truth_csv,
                 "--no-lighting", "--no-seam", "--no-poisson",
                 "--set", "unroll.lookahead_m=0.04"]) == 0
    _, _, meta = io.read_mosaic(run)
    assert meta["kind"] == "plain" and meta["stitch"]["lighting"] is False
    capsys.readouterr()
    assert main(["evaluate-mosaic", str(run), str(inspection.root), "--json"]) == 0
    out = capsys.readouterr().out
    numbers = json.loads(out.strip().splitlines()[-1])
    assert list(numbers) == [truth_csv, "true poses", "axis"]
    assert "fidelity (NCC)" in out and "seam ripple / wall" in out
    # The run used the true poses: the same mosaic as the reference made with them (with the
    # run's steps and band, not the defaults).
    assert numbers[truth_csv] == numbers["true poses"]
    assert io.read_mosaic(run / "evaluate" / "true-poses")[2]["lookahead_m"] == 0.04
    assert numbers["axis"]["fidelity"] < 0.5 * numbers["true poses"]["fidelity"]
    assert (run / "evaluate" / "axis" / "mosaic.json").is_file()
    # Asked again, the references are reused; for another inspection (a copy elsewhere, as
    # far as the run folder can tell) they are made again, not read for it.
    evaluate = ["evaluate-mosaic", str(run), str(inspection.root), "--json"]
    capsys.readouterr()
    assert main(evaluate) == 0 and "stitching with" not in capsys.readouterr().err
    (run / "evaluate" / "axis" / "mosaic.png").unlink()  # a reference missing a file
    assert main(evaluate) == 0 and capsys.readouterr().err.count("stitching with") == 1
    copy = tmp_path / "copy"
    shutil.copytree(inspection.root, copy)
    assert main(["evaluate-mosaic", str(run), str(copy)]) == 0
    assert capsys.readouterr().err.count("stitching with") == 2


def test_quality_numbers_are_json_without_nan():
    """A textureless mosaic's correlation is NaN, which ``--json`` had printed bare."""
    from sewer_jax.stitch.quality import MosaicQuality
    quality = MosaicQuality(math.nan, 0.5, 1.0, 2.0, 2.0, math.nan, 0, 1, 10)
    assert json.loads(json.dumps(quality.as_dict(), allow_nan=False))["fidelity"] is None


def test_evaluate_mosaic_of_an_axis_run_keeps_the_runs_column(inspection, tmp_path, capsys):
    run = tmp_path / "axis-run"
    assert main(["unroll", str(inspection.root), "--out", str(run), "--poses", "axis"]) == 0
    capsys.readouterr()
    assert main(["evaluate-mosaic", str(run), str(inspection.root), "--json"]) == 0
    numbers = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert list(numbers) == ["this run (axis)", "true poses", "axis"]
    assert numbers["this run (axis)"] == numbers["axis"]  # the same poses and steps


def test_evaluate_mosaic_needs_a_synthetic_inspection(inspection, tmp_path, capsys):
    real = tmp_path / "real"
    real.mkdir()
    (real / "inspection.json").write_text((inspection.root / "inspection.json").read_text())
    (real / "frames").symlink_to(inspection.root / "frames")
    assert main(["evaluate-mosaic", str(tmp_path), str(real)]) == 2
    assert "no truth/ folder" in capsys.readouterr().err


def test_stream_writer_fills_sections_across_block_boundaries(tmp_path):
    rng = np.random.default_rng(8)
    grid = WallGrid(rows=230, cols=40, mm_per_px=math.pi * 300.0 / 40, z0_m=0.05)
    image = rng.integers(0, 256, (230, 40, 3), dtype=np.uint8)
    cuts = [0, 7, 60, 61, 150, 230]  # blocks straddle the 50-row sections

    def blocks():
        for a, b in zip(cuts[:-1], cuts[1:]):
            yield MosaicBlock(a, image[a:b], np.ones((b - a, 40), bool))

    files, seen = write_mosaic_stream(blocks(), tmp_path, grid, 300.0, section_rows=50,
                                      extra={"kind": "test"})
    back, back_grid, meta = io.read_mosaic(tmp_path)
    np.testing.assert_array_equal(back, image)
    assert back_grid == grid and seen == 1.0 and len(meta["sections"]) == 5
    assert meta["seen_fraction"] == 1.0 and files[-1] == tmp_path / "mosaic.json"
    # A shorter mosaic over it: fewer sections, then a single image; no stale file survives.
    small = WallGrid(rows=120, cols=40, mm_per_px=grid.mm_per_px, z0_m=0.05)
    cuts = [0, 120]
    write_mosaic_stream(blocks(), tmp_path, small, 300.0, section_rows=50)
    assert sorted(p.name for p in tmp_path.glob("mosaic-*.png")) == [
        "mosaic-000.png", "mosaic-001.png", "mosaic-002.png"]
    write_mosaic_stream(blocks(), tmp_path, small, 300.0, section_rows=500)
    assert not list(tmp_path.glob("mosaic-*")) and (tmp_path / "mosaic.png").is_file()
    np.testing.assert_array_equal(io.read_mosaic(tmp_path)[0], image[:120])


def test_evaluate_mosaic_names_a_mosaic_without_hand_over_rows(inspection, truth, tmp_path,
                                                               capsys):
    _, wall, grid = truth
    io.write_mosaic(tmp_path, wall[:200], WallGrid(rows=200, cols=grid.cols,
                                                   mm_per_px=grid.mm_per_px, z0_m=0.0),
                    inspection.diameter_mm, extra={"kind": "plain"})  # an older run's mosaic
    assert main(["evaluate-mosaic", str(tmp_path), str(inspection.root)]) == 2
    err = capsys.readouterr().err
    assert "mosaic.json: frame_rows:" in err and len(err.strip().splitlines()) == 1


def test_a_pixel_one_frame_missed_takes_the_others_value():
    from sewer_jax.stitch.mosaic import _hand_over

    overlap, cols = 6, 64
    wall = np.full((2 * overlap, cols, 3), 100.0, np.float32)
    wall[:, :, 1] += np.linspace(0, 30, cols)[None, :]  # some texture around the pipe
    seen = np.ones((2 * overlap, cols), bool)
    current_seen = seen.copy()
    current_seen[:, 20:30] = False  # e.g. outside the current frame's image circle
    current = np.where(current_seen[..., None], wall, 0.0)  # unseen pixels hold 0
    blended, mosaic_seen, _ = _hand_over(wall, seen, current, current_seen, 0, overlap,
                                         StitchConfig())
    assert np.asarray(mosaic_seen).all()  # the previous frame saw those columns
    np.testing.assert_allclose(np.asarray(blended, np.float32), np.round(wall), atol=1.0)


def test_a_seam_on_a_flat_wall_is_blended_not_cut_at_the_overlaps_edge():
    """On a featureless wall every seam row costs the same and the search took the first,
    row 0: the later frame's brightness then started right below the earlier frame's last
    row, a step the blend (which fixes the overlap's first row) could not touch."""
    from sewer_jax.stitch.mosaic import _hand_over

    overlap, cols = 6, 32
    seen = np.ones((2 * overlap, cols), bool)
    previous = np.full((2 * overlap, cols, 3), 100.0, np.float32)
    blended, _, seam = _hand_over(previous, seen, previous + 20.0, seen, 0, overlap,
                                  StitchConfig())
    margin = StitchConfig().poisson_band_px + 1
    assert np.all((np.asarray(seam) >= margin) & (np.asarray(seam) <= 2 * overlap - margin))
    column = np.asarray(blended, np.float32)[:, 0, 0]
    steps = np.diff(np.concatenate([[100.0], column, [120.0]]))  # the rows above and below
    assert np.all(steps >= 0) and steps.max() <= 6.0, column


def test_the_blended_band_must_fit_inside_the_overlap():
    with pytest.raises(ConfigError, match="poisson_band_px.*must be below overlap_px"):
        load_config(overrides=["stitch.overlap_px=4", "stitch.poisson_band_px=4"])
    load_config(overrides=["stitch.overlap_px=4", "stitch.poisson_band_px=3"])
    load_config(overrides=["stitch.overlap_px=4", "stitch.poisson_band_px=4",
                           "stitch.poisson=false"])  # nothing to fit without the blend
