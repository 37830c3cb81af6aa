"""Inference on whole mosaics: tiling along the pipe is invisible, the seam is no seam, and the
run folder gets labels, overlay and confidence in the mosaic's sections."""

from __future__ import annotations

import json
import shutil

import cv2
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from sewer_jax import io
from sewer_jax.config import ReportConfig
from sewer_jax.errors import InputError
from sewer_jax.geometry import WallGrid
from sewer_jax.segment import data, infer
from sewer_jax.segment.cleanup import OpeningCleanup
from sewer_jax.synth.wall.spec import CLASS_COLOURS

CLASS_WEIGHTS = np.array([[1.5, -0.5, 0.2, 0.0], [-1.0, 1.0, 0.8, 0.1], [0.3, 0.9, -1.2, 0.2]],
                         np.float32)


def per_pixel_model(x):
    """A 'network' whose logits at a pixel depend on that pixel's input only."""
    return x @ jnp.asarray(CLASS_WEIGHTS) + jnp.array([0.0, 0.1, -0.1, 0.2])


@pytest.fixture(scope="module")
def segmenter():
    # 256 network columns and a 31-pixel window: the tiles' 75-row margins are 16 network
    # rows, as far as the window reaches, so each kept row is normalised as in one piece.
    return infer.Segmenter(per_pixel_model, net_cols=256, window=31)


def textured_mosaic(rows, cols=1200, seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.normal(0, 1, (rows, cols, 3)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), 6) * 400
    ramp = np.linspace(0, 60, rows, dtype=np.float32)[:, None, None]  # flash fall-off
    return np.clip(110 + smooth + ramp, 0, 255).astype(np.uint8)


def test_tiles_along_the_pipe_are_invisible(segmenter):
    mosaic = textured_mosaic(1000)
    labels, confidence = infer.segment_mosaic(segmenter, mosaic, tile_rows=600,
                                              overlap_rows=150, batch=2)
    assert labels.shape == confidence.shape == (1000, 1200)
    assert labels.dtype == np.uint8 and confidence.dtype == np.float32

    # The same pipeline on the whole (mirror-padded) mosaic in one piece: one resize, one
    # normalisation, one model call, bilinear interpolation back with the columns wrapped.
    top, bottom = infer.plan_tiles(1000, 600, 150).padding
    padded = np.pad(mosaic, ((top, bottom), (0, 0), (0, 0)), mode="symmetric")
    net = data.resize_image(padded, (padded.shape[0] * 256 // 1200, 256))
    logits = np.asarray(per_pixel_model(data.preprocess(net, window=31)))
    rows = (np.arange(top, top + 1000) + 0.5) * net.shape[0] / padded.shape[0] - 0.5
    cols = (np.arange(1200) + 0.5) * 256 / 1200 - 0.5
    grid = np.stack(np.meshgrid(rows, cols, indexing="ij"))
    whole = np.stack([map_coordinates(logits[..., c], grid, order=1, mode="grid-wrap")
                      for c in range(4)], -1)
    probabilities = np.exp(whole - whole.max(-1, keepdims=True))
    probabilities /= probabilities.sum(-1, keepdims=True)
    assert (labels == whole.argmax(-1)).mean() > 0.999
    np.testing.assert_allclose(confidence, probabilities.max(-1), atol=1e-4)
    assert len(np.unique(labels)) >= 3  # the test pattern exercises several classes


@pytest.mark.parametrize("rows", [1, 37, 451, 1351])
def test_any_length_gives_what_a_chunk_gives(segmenter, rows):
    # A wall that is the same along the pipe: every tile, the mirrored ends and the padded
    # tail must all give the labels of one training-sized chunk of it.
    ring = textured_mosaic(1, seed=3)
    mosaic = np.repeat(ring, rows, axis=0)
    labels, confidence = infer.segment_mosaic(segmenter, mosaic, batch=3)
    chunk_labels, chunk_confidence = segmenter.predict_chunks(np.repeat(ring, 600, 0)[None])
    assert labels.shape == (rows, 1200)
    np.testing.assert_array_equal(labels, np.broadcast_to(chunk_labels[0, :1], labels.shape))
    np.testing.assert_allclose(confidence, np.broadcast_to(chunk_confidence[0, :1],
                                                           labels.shape), atol=1e-5)


def tiny_frrn(**options):
    from flax import nnx

    from sewer_jax.segment import frrn

    return frrn.FRRN(**options, rngs=nnx.Rngs(0))


def test_the_seam_is_no_seam_for_a_wrapping_frrn():
    model = tiny_frrn(base_filters=4, residual_filters=4, frrus_per_level=1, wrap=True)
    segmenter = infer.Segmenter(model, net_cols=128, window=15)
    mosaic = np.random.default_rng(0).integers(0, 256, (400, 300, 3)).astype(np.uint8)
    # 75 mosaic columns are 32 network columns: a whole number of the FRRN's stride (16),
    # so turning the pipe by them must turn the labels with it, the seam included.
    options = dict(tile_rows=150, overlap_rows=38, batch=2)
    labels, confidence = infer.segment_mosaic(segmenter, mosaic, **options)
    turned, turned_confidence = infer.segment_mosaic(segmenter, np.roll(mosaic, 75, 1),
                                                     **options)
    assert (np.roll(labels, 75, axis=1) == turned).mean() > 0.995
    np.testing.assert_allclose(np.roll(confidence, 75, axis=1), turned_confidence, atol=0.02)


def test_bad_tiling_is_refused(segmenter):
    with pytest.raises(ValueError, match="overlap_rows"):
        infer.segment_mosaic(segmenter, np.zeros((10, 1200, 3), np.uint8), tile_rows=100,
                             overlap_rows=100)
    with pytest.raises(ValueError, match="uint8 RGB mosaic"):
        infer.segment_mosaic(segmenter, np.zeros((10, 1200), np.uint8))


@pytest.mark.parametrize("rows, tile_rows, overlap_rows", [(1, 600, 150), (37, 600, 150),
                                                         (1351, 600, 150), (200, 75, 30),
                                                         (451, 600, 0)])
def test_tiles_mirror_the_ends_like_numpy_pad(rows, tile_rows, overlap_rows):
    plan = infer.plan_tiles(rows, tile_rows, overlap_rows)
    padded = np.pad(np.arange(rows), plan.padding, mode="symmetric")
    for k in range(plan.count):
        np.testing.assert_array_equal(plan.tile_row_indices(k),
                                      padded[k * plan.stride:k * plan.stride + tile_rows])
    assert plan.count * plan.stride >= rows > (plan.count - 1) * plan.stride


def test_overlay_tints_labelled_pixels_only():
    mosaic = np.full((2, 3, 3), 100, np.uint8)
    labels = np.array([[0, 1, 4], [8, 0, 3]], np.uint8)
    out = infer.overlay(mosaic, labels, alpha=0.5)
    np.testing.assert_array_equal(out[0, 0], [100, 100, 100])
    np.testing.assert_array_equal(out[0, 1], np.round(0.5 * 100 + 0.5 * CLASS_COLOURS[1]))
    np.testing.assert_array_equal(out[1, 0], np.round(0.5 * 100 + 0.5 * CLASS_COLOURS[8]))
    long_labels = np.tile(labels, (2500, 1))          # 5000 rows: more than one block
    long_out = infer.overlay(np.tile(mosaic, (2500, 1, 1)), long_labels, alpha=0.5)
    np.testing.assert_array_equal(long_out, np.tile(out, (2500, 1, 1)))


def test_segment_run_follows_the_mosaic_sections(tmp_path, segmenter):
    mosaic = textured_mosaic(700, seed=5)
    grid = WallGrid.for_pipe(300.0, rows=700, z0_m=1.25)
    io.write_mosaic(tmp_path, mosaic, grid, 300.0, section_rows=300)
    result = infer.segment_run(tmp_path, model=segmenter, batch=2)
    assert result.grid == grid and result.checkpoint is None
    expected, expected_confidence = infer.segment_mosaic(segmenter, mosaic, batch=2)
    labels, label_grid, meta = io.read_mosaic(tmp_path, "labels", unchanged=True)
    np.testing.assert_array_equal(labels, expected)
    assert label_grid == grid and [s["rows"] for s in meta["sections"]] == [300, 300, 100]
    assert meta["classes"][4] == "crack" and (tmp_path / "labels-002.png").is_file()
    assert result.class_pixels.tolist() == np.bincount(expected.ravel(), minlength=9).tolist()
    assert result.mean_confidence == pytest.approx(float(expected_confidence.mean()), rel=1e-5)
    painted, _, _ = io.read_mosaic(tmp_path, "overlay")
    np.testing.assert_array_equal(painted, infer.overlay(mosaic, expected))
    confidence, _, meta = io.read_mosaic(tmp_path, "confidence", unchanged=True)
    np.testing.assert_array_equal(confidence, np.round(expected_confidence * 255))
    assert "value / 255" in meta["confidence"]
    with pytest.raises(ValueError, match="add up to the mosaic's 700"):
        io.write_mosaic(tmp_path, mosaic, grid, 300.0, section_rows=[120, 300])


def test_segment_run_streams_sections_as_the_whole_mosaic_would_be(tmp_path, segmenter):
    """One section in memory at a time gives the whole mosaic's maps bit for bit: sections
    shorter than a tile's kept rows (450 here), and a clean-up whose regions cross them."""
    mosaic = textured_mosaic(1400, seed=9)
    grid = WallGrid.for_pipe(300.0, rows=1400)
    cleanup = OpeningCleanup()
    expected, expected_confidence = infer.segment_mosaic(segmenter, mosaic, batch=2)
    cleaned = cleanup(expected)
    # the planted test: residue patches inside connections, some across a section boundary
    boundaries = [120, 420, 580, 1000]
    residue, connection = 3, 2
    crossing = [b for b in boundaries
                if (expected[b - 3:b + 3] == residue).any() and not np.array_equal(
                    expected[b - 40:b + 40], cleaned[b - 40:b + 40])]
    assert crossing, "no clean-up across a section boundary: the test would prove nothing"
    assert (expected == connection).any()
    io.write_mosaic(tmp_path, mosaic, grid, 300.0, section_rows=np.diff(
        [0, *boundaries, 1400]).tolist())
    calls, batches = [], []
    segment_tiles = segmenter.segment_tiles

    def recorded(tiles, *args, **kwargs):
        batches.append(tiles.sum(axis=(1, 2, 3)).tolist())
        return segment_tiles(tiles, *args, **kwargs)

    segmenter.segment_tiles = recorded
    try:
        infer.segment_mosaic(segmenter, mosaic, batch=2)
        whole_batches, batches[:] = batches[:], []
        result = infer.segment_run(tmp_path, model=segmenter, batch=2, cleanup=cleanup,
                                   progress=lambda done, total: calls.append((done, total)))
    finally:
        del segmenter.segment_tiles
    assert batches == whole_batches  # the same tiles in the same batches, each once
    labels, _, meta = io.read_mosaic(tmp_path, "labels", unchanged=True)
    np.testing.assert_array_equal(labels, cleaned)
    assert [s["rows"] for s in meta["sections"]] == [120, 300, 160, 420, 400]
    painted, _, _ = io.read_mosaic(tmp_path, "overlay")
    np.testing.assert_array_equal(painted, infer.overlay(mosaic, cleaned))
    confidence, _, _ = io.read_mosaic(tmp_path, "confidence", unchanged=True)
    np.testing.assert_array_equal(confidence, np.round(expected_confidence * 255))
    assert calls[-1] == (4, 4)  # every tile once, though five sections share them
    assert meta["model"]["segmentation_s"] == round(result.seconds, 1)


def test_a_bad_section_is_found_before_the_last_maps_are_replaced(tmp_path, segmenter):
    mosaic = textured_mosaic(300, seed=3)
    io.write_mosaic(tmp_path, mosaic, WallGrid.for_pipe(300.0, rows=300), 300.0,
                    section_rows=100)
    infer.segment_run(tmp_path, model=segmenter, batch=2)
    before = {path.name: path.read_bytes() for path in tmp_path.iterdir()}
    (tmp_path / "mosaic-002.png").write_bytes(b"not an image")
    with pytest.raises(InputError, match="mosaic-002.png"):
        infer.segment_run(tmp_path, model=segmenter, batch=2)
    (tmp_path / "mosaic-002.png").unlink()
    with pytest.raises(InputError, match="mosaic-002.png.*file not found"):
        infer.segment_run(tmp_path, model=segmenter, batch=2)
    cv2.imwrite(str(tmp_path / "mosaic-002.png"), mosaic[:90, :, ::-1])  # rows missing
    with pytest.raises(InputError, match="mosaic-002.png.*90 rows"):
        infer.segment_run(tmp_path, model=segmenter, batch=2)
    after = {path.name: path.read_bytes() for path in tmp_path.iterdir()}
    assert {name: data for name, data in after.items() if not name.startswith("mosaic-002")} \
        == {name: data for name, data in before.items() if not name.startswith("mosaic-002")}


def test_a_report_refuses_labels_of_another_mosaic(tmp_path, segmenter):
    """unroll into a segmented folder writes a new mosaic beside the old labels: the report
    had drawn the old labels over the new mosaic (the grid alone matched)."""
    from sewer_jax.report.run import report_run
    grid = WallGrid.for_pipe(300.0, rows=200)
    io.write_mosaic(tmp_path, textured_mosaic(200, seed=7), grid, 300.0, section_rows=120)
    infer.segment_run(tmp_path, model=segmenter, batch=2)
    labels_meta = json.loads((tmp_path / "labels.json").read_text())
    assert labels_meta["mosaic_sha256"] == io.mosaic_digest(tmp_path)
    report_run(tmp_path)
    io.write_mosaic(tmp_path, textured_mosaic(200, seed=8), grid, 300.0, section_rows=120)
    with pytest.raises(InputError, match="made from another mosaic"):
        report_run(tmp_path)
    (tmp_path / "mosaic-001.png").unlink()
    assert io.mosaic_digest(tmp_path) is None


@pytest.mark.parametrize("section_rows", [None, 80])
def test_a_run_cut_short_leaves_no_outputs_of_the_last_one(tmp_path, segmenter, monkeypatch,
                                                           section_rows):
    mosaic = textured_mosaic(200, seed=6)
    io.write_mosaic(tmp_path, mosaic, WallGrid.for_pipe(300.0, rows=200), 300.0,
                    section_rows=section_rows)
    infer.segment_run(tmp_path, model=segmenter, batch=2)
    assert all((tmp_path / f"{stem}.json").is_file() for stem in infer.OUTPUT_STEMS)
    write, finish = io.MosaicWriter.write, io.MosaicWriter.finish

    def stopped_at_the_overlay(method):
        def stopped(writer, *args, **kwargs):
            # in sections: at the second section; one image is written by finish()
            writing = writer.done == 1 if writer.sectioned else method is finish
            if writer.stem == "overlay" and writing:
                raise KeyboardInterrupt
            return method(writer, *args, **kwargs)
        return stopped

    monkeypatch.setattr(io.MosaicWriter, "write", stopped_at_the_overlay(write))
    monkeypatch.setattr(io.MosaicWriter, "finish", stopped_at_the_overlay(finish))
    with pytest.raises(KeyboardInterrupt):
        infer.segment_run(tmp_path, model=segmenter, batch=2)
    # One image each: the labels are whole before the overlay starts. In sections: the
    # indexes come after every section, so none is there.
    assert (tmp_path / "labels.json").is_file() == (section_rows is None)
    assert not (tmp_path / "overlay.json").exists() and not (tmp_path / "confidence.json").exists()


# ---------------------------------------------------------------------- the command line
@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from sewer_jax.segment import checkpoint

    options = dict(base_filters=4, residual_filters=4, frrus_per_level=1, wrap=True)
    path = tmp_path_factory.mktemp("model") / "tiny.frrn"
    # Trained at 32 x 64 from 75 x 150 chunks, with a 15-pixel window: inference must use
    # exactly these, read from the checkpoint.
    checkpoint.save_model(path, tiny_frrn(**options), {
        "model": options, "input_size": [32, 64],
        "preprocessing": {"colour": "ycbcr", "window": 15, "min_std": 0.05}})
    return path


def test_load_segmenter_takes_the_training_settings(tiny_checkpoint):
    segmenter, meta, path = infer.load_segmenter(tiny_checkpoint)
    assert path == tiny_checkpoint and meta["input_size"] == [32, 64]
    assert (segmenter.net_cols, segmenter.window, segmenter.min_std) == (64, 15, 0.05)
    assert segmenter.net_rows(75, 150) == 32 and segmenter.total_stride == 16


def test_cli_evaluate_segmentation_and_segment(tmp_path, tiny_checkpoint, capsys):
    import json

    from sewer_jax.cli import main

    rng = np.random.default_rng(4)
    dataset = tmp_path / "dataset"
    for k in range(3):
        image = textured_mosaic(75, cols=150, seed=k)
        io.write_image(dataset / "test" / "images" / f"{k:06d}.png", image)
        io.write_image(dataset / "test" / "labels" / f"{k:06d}.png",
                       rng.integers(0, 9, (75, 150)).astype(np.uint8))
    io.atomic_write_json(dataset / "dataset.json", {
        "format": data.FORMAT, "classes": list(infer.CLASS_NAMES), "chunk": [75, 150],
        "mm_per_px": 2.0})
    assert main(["evaluate-segmentation", str(dataset), "--checkpoint", str(tiny_checkpoint),
                 "--json", "--set", "segment.seam_px=8"]) == 0
    out = capsys.readouterr().out
    scores = json.loads(out.strip().splitlines()[-1])
    segmenter, _, _ = infer.load_segmenter(tiny_checkpoint)
    direct = infer.evaluate_dataset(segmenter, data.SegmentationDataset(dataset, "test"),
                                    seam_px=8, cleanup=OpeningCleanup(), report=ReportConfig())
    assert scores["mean_iou"] == pytest.approx(direct["mean_iou"])
    assert scores["per_class_iou"] == pytest.approx(direct["per_class_iou"])
    assert scores["objects"] == direct["objects"] and scores["object_rule"] == "report"
    assert scores["object_settings"]["group_distance_m"] == ReportConfig().group_distance_m
    assert scores["split"] == "test" and scores["images"] == 3 and scores["seam_px"] == 8
    assert "background" in out and "false pos." in out and "as the report forms them" in out
    assert scores["dataset"] == str(dataset) and scores["datasets"] == [str(dataset)]
    # Several folders are pooled: the same chunks twice score the same, with twice the objects.
    again = shutil.copytree(dataset, tmp_path / "again")
    assert main(["evaluate-segmentation", str(dataset), str(again), "--checkpoint",
                 str(tiny_checkpoint), "--json", "--set", "segment.seam_px=8"]) == 0
    pooled = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert pooled["images"] == 6 and pooled["datasets"] == [str(dataset), str(again)]
    assert "dataset" not in pooled and pooled["mean_iou"] == pytest.approx(scores["mean_iou"])
    assert {name: 2 * counts["truth_objects"] for name, counts in scores["objects"].items()} \
        == {name: counts["truth_objects"] for name, counts in pooled["objects"].items()}
    # Objects as connected pieces; a dataset without its scale needs them.
    assert main(["evaluate-segmentation", str(dataset), "--checkpoint", str(tiny_checkpoint),
                 "--json", "--set", "segment.objects=components"]) == 0
    pieces = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert pieces["object_rule"] == "components" and pieces["object_settings"] is None
    assert pieces["mean_iou"] == pytest.approx(scores["mean_iou"])
    manifest = json.loads((dataset / "dataset.json").read_text())
    io.atomic_write_json(dataset / "dataset.json", {**manifest, "mm_per_px": None})
    assert main(["evaluate-segmentation", str(dataset), "--checkpoint",
                 str(tiny_checkpoint)]) == 2
    assert "dataset.json: mm_per_px: no wall scale for test/images" in capsys.readouterr().err

    run = tmp_path / "run"
    mosaic = textured_mosaic(200, cols=150, seed=9)
    io.write_mosaic(run, mosaic, WallGrid.for_pipe(300.0, rows=200, cols=150), 300.0)
    assert main(["segment", str(run), "--checkpoint", str(tiny_checkpoint),
                 "--set", "segment.chunk_rows=75", "--set", "segment.overlap_rows=30"]) == 0
    labels, _, meta = io.read_mosaic(run, "labels", unchanged=True)
    expected, _ = infer.segment_mosaic(segmenter, mosaic, tile_rows=75, overlap_rows=30)
    np.testing.assert_array_equal(labels, OpeningCleanup()(expected))
    assert meta["cleanup"]["absorb_border_fraction"] == 0.5
    assert meta["checkpoint"] == str(tiny_checkpoint)
    assert meta["model"]["base_filters"] == 4 and meta["model"]["input_size"] == "32x64"
    assert (run / "overlay.png").is_file() and (run / "confidence.png").is_file()

    (tmp_path / "empty").mkdir()
    capsys.readouterr()
    assert main(["segment", str(tmp_path / "empty"), "--checkpoint",
                 str(tiny_checkpoint)]) == 2
    assert "mosaic.json: file not found" in capsys.readouterr().err
