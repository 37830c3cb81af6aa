"""Class-prior calibration: the exact candidate scoring, the fit recovering a planted prior
shift, the offsets applied at inference, and the calibrate-segmentation command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.errors import InputError
from sewer_jax.segment import calibrate, data, infer
from sewer_jax.segment.metrics import CLASS_NAMES, iou_from_confusion


def shifted_logits(seed: int, pixels: int, shift: np.ndarray, frequencies: np.ndarray):
    """Noisy logits that favour the true class, with class priors moved by ``-shift``."""
    rng = np.random.default_rng(seed)
    labels = rng.choice(len(frequencies), pixels, p=frequencies / frequencies.sum())
    logits = rng.normal(0, 1.2, (pixels, len(frequencies))).astype(np.float32)
    logits[np.arange(pixels), labels] += 2.5
    return logits - shift.astype(np.float32), labels.astype(np.uint8)


def test_candidate_confusions_are_exact():
    rng = np.random.default_rng(0)
    logits = rng.normal(0, 2, (5000, 4)).astype(np.float32)
    labels = rng.integers(0, 4, 5000).astype(np.uint8)
    offsets = np.array([0.0, 0.3, -0.7, 0.1])
    grid = np.arange(-3.0, 3.0 + 1e-9, 0.25)
    fast = calibrate.candidate_confusions(logits, labels, offsets, 2, grid)
    for j, value in enumerate(grid):
        trial = offsets.copy()
        trial[2] = value
        np.testing.assert_array_equal(fast[j], calibrate.confusion_of(logits, labels, trial))


def test_fit_undoes_a_planted_prior_shift():
    # Equally frequent classes: without the shift, argmax is right, and the fit must find it.
    frequencies = np.ones(9)
    shift = np.array([0.0, 0.5, 1.5, 0.0, 2.0, 1.0, 2.5, 0.8, 1.2])
    logits, labels = shifted_logits(1, 60_000, shift, frequencies)
    # Pixels not annotated are left out, whatever their logits say.
    labels[:500] = data.IGNORE_INDEX
    result = calibrate.fit_offsets(logits, labels)
    assert result.offsets[0] == 0 and result.fitted == tuple(range(1, 9))
    assert result.pixels == 60_000 - 500
    undone = iou_from_confusion(calibrate.confusion_of(logits[500:], labels[500:], shift))
    assert result.mean_iou_before < np.mean(undone) - 0.1
    assert result.mean_iou_after >= np.mean(undone) - 0.002
    # Mean IoU is not accuracy, so its optimum need not be the planted shift exactly.
    np.testing.assert_allclose(result.offsets, shift, atol=0.3)
    np.testing.assert_allclose(result.iou_after,
                               iou_from_confusion(calibrate.confusion_of(
                                   logits[500:], labels[500:], result.offsets)))


def test_a_class_without_true_pixels_keeps_its_offset():
    frequencies = np.array([70.0, 20, 10, 0])
    logits, labels = shifted_logits(2, 20_000, np.array([0.0, 1.0, 1.0, 0.0]), frequencies)
    logits[:50, 3] += 10.0  # a few false detections of the absent class
    start = np.array([0.0, 0.0, 0.0, 0.25])
    result = calibrate.fit_offsets(logits, labels, start=start, limit=2.0)
    assert result.fitted == (1, 2) and result.offsets[3] == 0.25
    assert np.all(np.abs(result.offsets) <= 2.0)
    with pytest.raises(ValueError, match=r"logits \[P, C\]"):
        calibrate.fit_offsets(logits, labels[:10])


def test_refitting_a_calibrated_model_never_scores_below_its_start():
    # A class missing from the fitting data keeps its offset relative to background, which
    # moves it when background moves: those steps must be scored as they are taken.
    worse = []
    for seed in range(12):
        frequencies = np.array([60.0, 10, 10, 0, 20])
        logits, labels = shifted_logits(seed, 3000, np.zeros(5), frequencies)
        logits[:40, 3] += 3.0  # the absent class wins a few pixels
        start = np.array([0.0, 0.0, 0.0, 1.5, 0.0])
        result = calibrate.fit_offsets(logits, labels, start=start)
        worse += [seed] if result.mean_iou_after < result.mean_iou_before - 1e-12 else []
    assert worse == []


def test_a_start_beyond_the_limit_is_clipped_into_it():
    frequencies = np.array([60.0, 20, 20, 0])
    logits, labels = shifted_logits(3, 4000, np.array([0.0, 0.5, 0.5, 0.0]), frequencies)
    result = calibrate.fit_offsets(logits, labels, start=np.array([0.0, 0.0, 0.0, 5.0]),
                                   limit=2.0)
    assert result.offsets[3] == 2.0 and np.all(np.abs(result.offsets) <= 2.0)
    np.testing.assert_allclose(result.iou_after, iou_from_confusion(
        calibrate.confusion_of(logits, labels, result.offsets)))
    with pytest.raises(ValueError, match="evenly spaced"):
        calibrate.candidate_confusions(logits, labels, result.offsets, 0,
                                       np.array([0.0, 1.0, 1.05, 1.1]))


def constant_model(x):
    """Background wins every pixel by 1; class 3 comes second."""
    import jax.numpy as jnp

    scores = jnp.array([1.0, -2.0, -2.0, 0.0, -2.0, -2.0, -2.0, -2.0, -2.0])
    return jnp.zeros(x.shape[:-1] + (9,)) + scores


def test_segmenter_decides_with_the_offsets():
    chunk = np.random.default_rng(0).integers(0, 256, (2, 30, 64, 3)).astype(np.uint8)
    plain = infer.Segmenter(constant_model, net_cols=32, window=5)
    labels, confidence = plain.predict_chunks(chunk)
    assert (labels == 0).all()
    offsets = np.zeros(9)
    offsets[3] = 1.5
    shifted = infer.Segmenter(constant_model, net_cols=32, window=5, logit_offsets=offsets)
    labels, confidence = shifted.predict_chunks(chunk)
    assert (labels == 3).all()
    expected = 1 / (1 + np.exp(-0.5) + 7 * np.exp(-3.5))  # softmax of the shifted logits
    np.testing.assert_allclose(confidence, expected, rtol=1e-5)
    # The raw logits stay the model's: calibration is fitted on them.
    np.testing.assert_allclose(shifted.network_logits(chunk[:, :16, :32])[0, 0, 0],
                               [1.0, -2, -2, 0, -2, -2, -2, -2, -2])


def test_bad_recorded_offsets_name_the_key(tmp_path):
    path = tmp_path / "m.frrn"
    assert infer.recorded_offsets({"model": {"num_classes": 9}}, path) is None
    for bad in ([0.0] * 8, "high", [0.0] * 8 + [float("nan")]):
        with pytest.raises(InputError, match="9 finite numbers") as err:
            infer.recorded_offsets({"model": {"num_classes": 9}, "logit_offsets": bad}, path)
        assert err.value.key == "meta.logit_offsets" and err.value.file.endswith("m.frrn")


def test_cli_calibrate_segmentation_writes_a_model_that_segments_with_its_priors(
        tmp_path, capsys):
    from flax import nnx

    from sewer_jax.cli import main
    from sewer_jax.segment.checkpoint import load_model, save_model
    from sewer_jax.segment.frrn import FRRN

    options = dict(base_filters=4, residual_filters=4, frrus_per_level=1, wrap=True)
    checkpoint = save_model(tmp_path / "tiny.frrn", FRRN(**options, rngs=nnx.Rngs(0)), {
        "model": options, "input_size": [32, 64],
        "preprocessing": {"colour": "ycbcr", "window": 15, "min_std": 0.05}})
    rng = np.random.default_rng(3)
    dataset = tmp_path / "dataset"
    for k in range(3):
        image = rng.integers(0, 256, (75, 150, 3)).astype(np.uint8)
        label = np.zeros((75, 150), np.uint8)
        label[:, 40 * k:40 * k + 50] = (1, 3, 5)[k]
        io.write_image(dataset / "val" / "images" / f"{k:06d}.png", image)
        io.write_image(dataset / "val" / "labels" / f"{k:06d}.png", label)
    io.atomic_write_json(dataset / "dataset.json", {"format": data.FORMAT,
                                                    "classes": list(CLASS_NAMES),
                                                    "mm_per_px": 1.0})
    out = tmp_path / "calibrated.frrn"
    for limit in ("0.02", "inf", "nan"):  # a grid of one candidate; no grid at all
        assert main(["calibrate-segmentation", str(dataset), "--checkpoint", str(checkpoint),
                     "--out", str(out), "--limit", limit]) == 2
        assert "--limit" in capsys.readouterr().err and not out.exists()
    assert main(["calibrate-segmentation", str(dataset), "--checkpoint", str(checkpoint),
                 "--out", str(out), "--pixel-stride", "1", "--json"]) == 0
    printed = capsys.readouterr().out
    record = json.loads(printed.strip().splitlines()[-1])
    assert record["fitted"] == ["joint", "residue", "root"] and record["chunks"] == 3
    assert record["mean_iou_after"] >= record["mean_iou_before"]
    assert "(no true pixels: kept)" in printed
    at_limit = [name for name, b in zip(CLASS_NAMES, record["logit_offsets"]) if abs(b) >= 4]
    assert printed.count("(at --limit)") == len(at_limit)
    _, meta = load_model(out)
    assert meta["logit_offsets"] == record["logit_offsets"] and meta["input_size"] == [32, 64]
    assert meta["calibration"]["split"] == "val"
    segmenter, _, _ = infer.load_segmenter(out)
    np.testing.assert_allclose(segmenter.logit_offsets, record["logit_offsets"], rtol=1e-6)
    # What the fit scored is what evaluation then measures on the same chunks.
    assert main(["evaluate-segmentation", str(dataset), "--split", "val", "--checkpoint",
                 str(out), "--json", "--set", "segment.seam_px=0"]) == 0
    printed = capsys.readouterr().out
    assert "class priors calibrated on val" in printed
    scores = json.loads(printed.strip().splitlines()[-1])
    assert scores["mean_iou"] == pytest.approx(record["mean_iou_after"], abs=0.02)
    assert scores["logit_offsets"] == record["logit_offsets"]

    assert main(["calibrate-segmentation", str(tmp_path / "nowhere"), "--out",
                 str(tmp_path / "x.frrn")]) == 2
    assert "dataset folder not found" in capsys.readouterr().err
    assert main(["calibrate-segmentation", str(dataset), "--out", str(tmp_path / "x.frrn"),
                 "--limit", "0"]) == 2
    assert "--limit" in capsys.readouterr().err
    assert not (tmp_path / "x.frrn").exists()
