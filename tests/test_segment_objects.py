"""Objects as the report forms them: clean-up, grouping, size; and the evaluation's use of it."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.config import ReportConfig
from sewer_jax.errors import InputError
from sewer_jax.geometry import WallGrid
from sewer_jax.report import extract_observations, split_observations
from sewer_jax.segment import data, metrics
from sewer_jax.segment.objects import ObjectRule, class_objects, clean_mask, report_rules
from sewer_jax.synth.wall.spec import CLASS_NAMES

ROOT, CRACK = CLASS_NAMES.index("root"), CLASS_NAMES.index("crack")


def test_rule_from_the_report_settings():
    cfg = ReportConfig(opening_px=3, closing_px=5, group_distance_m=0.02,
                       shaft_group_distance_m=0.3, min_area_cm2=1.0)
    root = ObjectRule.for_class("root", cfg, mm_per_px=2.0)
    assert (root.opening_px, root.closing_px, root.group_px) == (3, 5, 5)  # 10 mm each way
    assert root.min_area_px == pytest.approx(25.0)                         # 100 mm² / 4 mm²
    assert root.min_confidence == ReportConfig().min_confidence == 0.5
    assert ObjectRule.for_class("shaft", ReportConfig(), 2.0).min_confidence == 0.0  # landmark
    assert ObjectRule.for_class("crack", cfg, 2.0).opening_px == 1         # thin: never opened
    assert ObjectRule.for_class("shaft", cfg, 2.0).group_px == 75
    assert report_rules(cfg, 2.0)[ROOT] == root and len(report_rules(cfg, 2.0)) == 9
    assert root.without_clean_up() == ObjectRule(1, 1, 5, 25.0)
    with pytest.raises(ValueError, match="odd"):
        ObjectRule(opening_px=4)


def test_class_objects_clean_group_and_size():
    mask = np.zeros((40, 60), bool)
    mask[5:15, 2:8] = mask[5:15, 12:18] = True   # two pieces 4 px apart: one object
    mask[30:34, 40:44] = True                    # 16 px: below the minimum area
    mask[25, 25] = True                          # a speck: opened away
    mask[24:34, 57:60] = mask[24:34, 0:3] = True  # across the seam: one object
    rule = ObjectRule(opening_px=3, closing_px=3, group_px=3, min_area_px=20)
    ids, count = class_objects(mask, rule)
    assert count == 2 and ids.dtype == np.int32
    assert len(np.unique(ids[5:15, 2:18][mask[5:15, 2:18]])) == 1
    assert ids[25, 25] == 0 and (ids[30:34, 40:44] == 0).all()
    assert ids[24, 59] == ids[24, 0] != 0
    assert (ids[~mask] == 0).all()                # objects keep their own pixels only
    # Without grouping the two pieces are two objects; without a minimum the square stays.
    assert class_objects(mask, ObjectRule(3, 3, 0, 20))[1] == 3
    assert class_objects(mask, ObjectRule(3, 3, 3, 0))[1] == 3
    # Confidence: the mean over an object's own pixels decides.
    confidence = np.full(mask.shape, 0.9)
    confidence[5:15, 2:8] = 0.2                  # the pair's mean: 0.55
    unsure = dataclasses.replace(rule, min_confidence=0.6)
    ids, count = class_objects(mask, unsure, confidence)
    assert count == 1 and ids[24, 0] != 0 and (ids[5:15] == 0).all()
    assert class_objects(mask, dataclasses.replace(rule, min_confidence=0.5), confidence)[1] == 2
    assert class_objects(mask, unsure)[1] == 2    # unknown confidence: nothing is unsure


@pytest.mark.parametrize("opening, closing", [(3, 3), (5, 3), (1, 5), (5, 5)])
def test_clean_up_wraps_around_the_pipe(opening, closing):
    """The clean-up equals the same opening and closing of the wall repeated around the pipe
    (three turns, the middle one kept): the seam is no border. Small dense random masks are
    where a too narrow wrap shows (a handful of 2 000 at 3 / 3)."""
    def reference(mask):
        turns = np.pad(np.tile(mask, 3).astype(np.uint8), ((20, 20), (0, 0)))
        for operation, size in ((cv2.MORPH_OPEN, opening), (cv2.MORPH_CLOSE, closing)):
            if size > 1:
                turns = cv2.morphologyEx(turns, operation, np.ones((size, size), np.uint8))
        return turns[20:-20, mask.shape[1]:2 * mask.shape[1]].astype(bool)

    rng = np.random.default_rng(opening * 10 + closing)
    for _ in range(2000):
        mask = rng.random((6, 12)) < 0.6
        np.testing.assert_array_equal(
            clean_mask(mask, opening_px=opening, closing_px=closing), reference(mask))


def strands(rows: int, cols: int, broken: bool) -> np.ndarray:
    """Five root strands 4 px apart (one root); ``broken``: each cut in two."""
    label = np.zeros((rows, cols), np.uint8)
    for k in range(5):
        label[10:50, 20 + 6 * k:22 + 6 * k] = ROOT
        if broken:
            label[29:31, 20 + 6 * k:22 + 6 * k] = 0
    return label


def test_object_rates_of_a_root_in_strands():
    """Counted as components, five true strands predicted in ten pieces are five detections
    and half the predictions false; as the report forms objects, one root found once."""
    truth, pred = strands(60, 80, broken=False), strands(60, 80, broken=True)
    pieces = metrics.object_scores(pred, truth)
    assert (pieces.truth[ROOT], pieces.predicted[ROOT], pieces.matched[ROOT]) == (5, 10, 5)
    rules = report_rules(ReportConfig(opening_px=1, group_distance_m=0.01, min_area_cm2=0.1),
                         mm_per_px=1.0)
    grouped = metrics.object_scores(pred, truth, rules=rules)
    assert (grouped.truth[ROOT], grouped.predicted[ROOT], grouped.matched[ROOT]) == (1, 1, 1)
    assert grouped.false_positive_rate[ROOT] == 0.0


@pytest.mark.parametrize("seed", range(3))
def test_the_evaluation_counts_the_objects_the_report_lists(seed):
    """One rule serves both: per class, as many predicted objects as observations."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((120, 150), np.uint8)
    for _ in range(25):
        r, c = rng.integers(0, 110), rng.integers(0, 150)
        h, w = rng.integers(1, 12, 2)
        labels[r:r + h, c:c + w] = rng.choice([ROOT, CRACK, CLASS_NAMES.index("residue")])
    labels = np.roll(labels, 7, axis=1)  # some objects cross the seam
    confidence = rng.uniform(0.3, 0.9, (12, 15)).repeat(10, axis=0).repeat(10, axis=1)
    grid = WallGrid.for_pipe(300.0, rows=120, cols=150)
    cfg = ReportConfig(min_area_cm2=0.5, min_confidence=0.6)
    observations = extract_observations(labels, confidence, grid, config=cfg)
    assert min(o.confidence for o in observations) >= 0.6
    assert len(observations) < len(extract_observations(labels, None, grid, config=cfg))
    scores = metrics.object_scores(labels, labels, rules=report_rules(cfg, grid.mm_per_px),
                                   confidence=confidence)
    for c in (ROOT, CRACK, CLASS_NAMES.index("residue")):
        listed = sum(o.class_name == CLASS_NAMES[c] for o in observations)
        assert scores.predicted[c] == listed


def test_evaluate_applies_each_images_rules_across_batches():
    """Rules per image index, batches smaller than the set: the counts of object_scores."""
    truth, pred = strands(60, 80, broken=False), strands(60, 80, broken=True)
    images = np.zeros((60, 80, 3), np.uint8)
    cfg = ReportConfig(opening_px=1, group_distance_m=0.01, min_area_cm2=0.1)
    by_image = [report_rules(cfg, 1.0), report_rules(cfg, 100.0), report_rules(cfg, 1.0)]
    result = metrics.evaluate([(images, truth)] * 3, lambda batch: np.stack([pred] * len(batch)),
                              batch=2, object_rules=by_image.__getitem__)
    expected = sum((metrics.object_scores(pred, truth, rules=rules) for rules in by_image),
                   metrics.ObjectScores.zeros())
    assert result["objects"] == expected.summary() and result["object_rule"] == "report"
    assert result["objects"]["root"]["truth_objects"] == 1 + 5 + 1  # 100 mm/px: no grouping
    with pytest.raises(ValueError, match="always joined across the seam"):
        metrics.object_scores(pred, truth, rules=by_image[0], wrap=False)


def test_listed_and_unsure_share_every_object():
    """Each object is in exactly one list, the one at the threshold listed."""
    labels = np.zeros((200, 150), np.uint8)
    confidence = np.zeros((200, 150), np.float32)
    for k, sure in enumerate((0.3, 0.5, 0.7)):
        labels[20 + 60 * k:50 + 60 * k, 10:60] = ROOT
        confidence[20 + 60 * k:50 + 60 * k, 10:60] = sure
    grid = WallGrid.for_pipe(300.0, rows=200, cols=150)
    cfg = ReportConfig(min_confidence=0.5)
    listed, unsure = split_observations(labels, confidence, grid, config=cfg)
    assert [o.confidence for o in listed] == pytest.approx([0.5, 0.7])
    assert [o.confidence for o in unsure] == pytest.approx([0.3])
    assert [o.id for o in listed] == [1, 2] and [o.id for o in unsure] == [1]
    every = metrics.object_scores(labels, labels, rules=report_rules(cfg, grid.mm_per_px),
                                  confidence=confidence)
    assert every.predicted[ROOT] == len(listed) and every.truth[ROOT] == 3


def write_chunks(root, walls, top_level=None):
    for k in range(4):
        io.write_image(root / "val" / "images" / f"{k:06d}.png", np.zeros((8, 16, 3), np.uint8))
        io.write_image(root / "val" / "labels" / f"{k:06d}.png", np.zeros((8, 16), np.uint8))
    io.atomic_write_json(root / "dataset.json", {
        "format": data.FORMAT, "classes": list(CLASS_NAMES), "chunk": [8, 16],
        "mm_per_px": top_level, "walls": {"val": walls}})
    return data.SegmentationDataset(root, "val")


def test_each_chunk_has_its_walls_scale(tmp_path):
    dataset = write_chunks(tmp_path / "a", [{"mm_per_px": 0.5, "chunks": [0, 3]},
                                            {"mm_per_px": 1.5, "chunks": [3, 4]}])
    assert [dataset.mm_per_px(i) for i in range(4)] == [0.5, 0.5, 0.5, 1.5]
    one_scale = write_chunks(tmp_path / "b", [], top_level=math.pi / 4)
    assert one_scale.mm_per_px(2) == pytest.approx(math.pi / 4)
    unknown = write_chunks(tmp_path / "c", [{"mm_per_px": 0.5, "chunks": [0, 2]}])
    with pytest.raises(InputError, match="no wall scale for val/images/000003.png") as err:
        unknown.mm_per_px(3)
    assert err.value.key == "mm_per_px" and err.value.file.endswith("dataset.json")
    assert "segment.objects=components" in str(err.value)
    broken = write_chunks(tmp_path / "d", [{"mm_per_px": -1, "chunks": [0, 4]}])
    with pytest.raises(InputError) as err:
        broken.mm_per_px(0)
    assert err.value.key == "walls.val[0].mm_per_px"


@pytest.mark.parametrize("threshold", [0.53, 0.56])
def test_long_maps_are_cleaned_in_row_blocks_as_in_one_piece(monkeypatch, threshold):
    """The morphology runs on blocks of rows with their reach of context (bounded memory on
    a 100 m map): the objects are those of the map in one piece, across the seam too."""
    from sewer_jax.segment import objects

    rng = np.random.default_rng(0)
    mask = cv2.GaussianBlur(rng.random((1500, 200)).astype(np.float32), (0, 0), 3) > threshold
    rule = ObjectRule(opening_px=3, closing_px=5, group_px=6, min_area_px=10)
    whole, count = class_objects(mask, rule)
    monkeypatch.setattr(objects, "_BLOCK_ROWS", 97)
    blocked, blocked_count = class_objects(mask, rule)
    assert count > 20 and blocked_count == count
    np.testing.assert_array_equal(blocked, whole)
