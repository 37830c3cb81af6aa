"""Segmentation metrics on hand-made label maps: confusion, IoU, the seam split, objects."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from sewer_jax.segment import metrics

#: truth (rows) against prediction; 255 = not annotated.
TRUTH = np.array([[0, 0, 1, 1],
                  [0, 2, 2, 1],
                  [255, 2, 2, 0]], np.uint8)
PRED = np.array([[0, 1, 1, 1],
                 [0, 2, 0, 1],
                 [2, 2, 2, 0]], np.uint8)


def test_confusion_matrix_counts_annotated_pixels_by_truth_row():
    cm = metrics.confusion_matrix(PRED, TRUTH, num_classes=3)
    np.testing.assert_array_equal(cm, [[3, 1, 0],     # background: 3 right, 1 called joint
                                       [0, 3, 0],     # joint: all 3 right
                                       [1, 0, 3]])    # class 2: one called background
    assert cm.dtype == np.int64 and cm.sum() == 11     # the 255 pixel is skipped
    with pytest.raises(ValueError, match="prediction values must lie in 0..2"):
        metrics.confusion_matrix(np.full((2, 2), 3), np.zeros((2, 2)), num_classes=3)
    with pytest.raises(ValueError, match="label values"):
        metrics.confusion_matrix(np.zeros((2, 2)), np.full((2, 2), 7), num_classes=3)


def test_iou_and_scores_by_hand():
    cm = metrics.confusion_matrix(PRED, TRUTH, num_classes=4)  # class 3: nowhere
    iou = metrics.iou_from_confusion(cm)
    np.testing.assert_allclose(iou[:3], [3 / 5, 3 / 4, 3 / 4])  # tp / (truth + pred - tp)
    assert math.isnan(iou[3])
    scores = metrics.segmentation_scores(cm, class_names=("bg", "joint", "conn", "res"))
    assert scores["mean_iou"] == pytest.approx((3 / 5 + 3 / 4 + 3 / 4) / 3)
    assert scores["per_class_iou"] == pytest.approx({"bg": 0.6, "joint": 0.75, "conn": 0.75,
                                                     "res": None})
    assert scores["pixel_accuracy"] == pytest.approx(9 / 11)
    rows = scores["confusion_row_normalised"]
    assert rows[0] == pytest.approx([0.75, 0.25, 0.0, 0.0]) and rows[3] == [None] * 4
    assert scores["class_pixels"] == {"bg": 4, "joint": 3, "conn": 4, "res": 0}


def test_a_class_only_predicted_has_iou_zero_not_nan():
    cm = metrics.confusion_matrix(np.array([[0, 4]]), np.array([[0, 0]]))
    iou = metrics.iou_from_confusion(cm)
    assert iou[4] == 0.0 and iou[0] == 0.5 and np.isnan(iou[1])


def test_seam_columns():
    np.testing.assert_array_equal(metrics.seam_columns(8, 2),
                                  [1, 1, 0, 0, 0, 0, 1, 1])
    assert not metrics.seam_columns(8, 0).any()


def torus_components(mask: np.ndarray) -> int:
    """Reference: components of the mask's pixels, 8-neighbours, columns wrapped."""
    rows, cols = mask.shape
    index = np.arange(mask.size).reshape(mask.shape)
    a, b = [], []
    for dr, dc in ((0, 1), (1, -1), (1, 0), (1, 1)):
        for r in range(rows - dr):
            for c in range(cols):
                c2 = (c + dc) % cols
                if mask[r, c] and mask[r + dr, c2]:
                    a.append(index[r, c])
                    b.append(index[r + dr, c2])
    graph = coo_matrix((np.ones(len(a)), (a, b)), shape=(mask.size, mask.size))
    _, labels = connected_components(graph, directed=False)
    return len(np.unique(labels[mask.ravel()]))


@pytest.mark.parametrize("seed", range(4))
def test_objects_join_across_the_seam_like_a_torus(seed):
    mask = np.random.default_rng(seed).random((16, 24)) < 0.3
    ids, count = metrics.connected_objects(mask)
    assert count == torus_components(mask)
    assert ids.dtype == np.int32 and set(np.unique(ids[mask])) == set(range(1, count + 1))
    assert (ids[~mask] == 0).all()


def test_seam_join_by_hand():
    mask = np.zeros((5, 10), bool)
    mask[1, 9] = mask[2, 0] = True   # diagonal across the seam
    mask[4, 4] = True
    assert metrics.connected_objects(mask)[1] == 2
    assert metrics.connected_objects(mask, wrap=False)[1] == 3


def test_object_detection_and_false_positive_rates_by_hand():
    label = np.zeros((20, 40), np.uint8)
    label[2:4, 2:12] = 4           # crack A: 20 px
    label[8:10, 2:12] = 4          # crack B
    label[14:16, 2:12] = 4         # crack C
    label[2:6, 30:40] = label[2:6, 0:2] = 1  # one joint across the seam
    pred = np.zeros_like(label)
    pred[2:4, 2:8] = 4             # A: IoU 12/20 = 0.6 -> found
    pred[8:10, 10:16] = 4          # B: overlap 4, union 28 -> IoU 0.14, a false positive
    pred[18:20, 20:30] = 4         # nothing there: a false positive
    pred[2:6, 32:40] = pred[2:6, 0:2] = 1   # joint, IoU 40/48 across the seam
    scores = metrics.object_scores(pred, label)
    crack, joint = scores.summary()["crack"], scores.summary()["joint"]
    assert crack == {"truth_objects": 3, "predicted_objects": 3, "detected": 1,
                     "false_positives": 2, "detection_rate": pytest.approx(1 / 3),
                     "false_positive_rate": pytest.approx(2 / 3)}
    assert joint["truth_objects"] == joint["predicted_objects"] == joint["detected"] == 1
    assert scores.summary()["root"]["detection_rate"] is None
    no_wrap = metrics.object_scores(pred, label, wrap=False).summary()["joint"]
    assert no_wrap["truth_objects"] == 2 and no_wrap["detected"] == 2


def test_matching_is_one_to_one_and_ignores_unannotated_pixels():
    label = np.zeros((10, 30), np.uint8)
    label[2:6, 2:8] = 3
    label[2:6, 9:15] = 3
    label[:, 20:] = 255               # not annotated
    pred = np.zeros_like(label)
    pred[2:6, 2:15] = 3               # one blob over both: IoU 24/52 with each
    pred[3:7, 22:28] = 3              # on unannotated pixels: not an object
    scores = metrics.object_scores(pred, label).summary()["residue"]
    assert scores["truth_objects"] == 2 and scores["predicted_objects"] == 1
    assert scores["detected"] == 1 and scores["false_positives"] == 0


def test_scores_add_over_images():
    label = np.zeros((6, 12), np.uint8)
    label[1:3, 1:4] = 5
    found = metrics.object_scores(label, label)
    missed = metrics.object_scores(np.zeros_like(label), label)
    total = found + missed
    assert total.detection_rate[5] == 0.5 and total.false_positive_rate[5] == 0.0


def test_evaluate_scores_the_seam_apart():
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 3, (5, 8, 30)).astype(np.uint8)
    images = np.zeros((5, 8, 30, 3), np.uint8)

    def wrong_at_the_seam(batch_images):  # a perfect model except on the outermost columns
        index = [int(i) for i in batch_images[:, 0, 0, 0]]
        out = labels[index].copy()
        out[:, :, [0, 1, -2, -1]] = (out[:, :, [0, 1, -2, -1]] + 1) % 3
        return out

    for k in range(5):
        images[k, 0, 0, 0] = k
    result = metrics.evaluate(zip(images, labels), wrong_at_the_seam, batch=2, seam_px=2,
                              num_classes=3)
    assert result["images"] == 5 and result["pixels"] == 5 * 8 * 30
    assert result["interior"]["mean_iou"] == 1.0
    assert result["seam"]["pixel_accuracy"] == 0.0
    assert result["pixel_accuracy"] == pytest.approx(26 / 30)
    assert set(result["objects"]) == {"joint", "connection"}


def test_evaluate_averages_iou_per_image_like_the_paper():
    # Image 0: class 1 perfect on a tiny patch; image 1: class 1 large and half missed.
    labels = np.zeros((2, 10, 20), np.uint8)
    labels[0, 0, 0] = 1
    labels[1, :, :10] = 1
    predicted = labels.copy()
    predicted[1, :, 5:10] = 0
    images = np.arange(2, dtype=np.uint8)[:, None, None, None] * np.ones((1, 10, 20, 3),
                                                                         np.uint8)
    result = metrics.evaluate(zip(images, labels), lambda b: predicted[b[:, 0, 0, 0]],
                              num_classes=2, seam_px=0)
    assert result["per_class_iou_image_mean"]["joint"] == pytest.approx((1.0 + 0.5) / 2)
    assert result["per_class_iou"]["joint"] == pytest.approx(51 / 101)  # pooled pixels
    background = ((199 / 199) + 100 / 150) / 2
    assert result["per_class_iou_image_mean"]["background"] == pytest.approx(background)
    assert result["mean_iou_image_mean"] == pytest.approx((background + 0.75) / 2)


def test_tables_read_like_the_paper():
    cm = metrics.confusion_matrix(PRED, TRUTH)
    scores = metrics.segmentation_scores(cm)
    table = metrics.format_confusion_table(scores)
    lines = table.splitlines()
    assert lines[1].split() == ["background", "75.00", "25.00"] + ["0.00"] * 7 + ["0.600"]
    assert lines[4].split()[1:] == ["-"] * 10            # residue: no truth, no prediction
    assert "mean IoU 0.700" in table and "81.82 %" in table
    objects = metrics.format_object_table(metrics.object_scores(PRED, TRUTH).summary())
    assert objects.splitlines()[1].split() == ["joint", "1", "1", "1", "100.0", "0.0"]


def test_matches_are_one_to_one_with_the_true_iou():
    rng = np.random.default_rng(7)
    truth = rng.random((40, 60)) < 0.25
    pred = truth ^ (rng.random((40, 60)) < 0.1)
    truth_ids, nt = metrics.connected_objects(truth)
    pred_ids, npred = metrics.connected_objects(pred)
    matches = metrics.match_objects(truth_ids, nt, pred_ids, npred, 0.3)
    assert matches and len({a for a, _, _ in matches}) == len({b for _, b, _ in matches}) \
        == len(matches)
    for a, b, iou in matches:
        t, p = truth_ids == a, pred_ids == b
        assert iou == pytest.approx((t & p).sum() / (t | p).sum()) and iou >= 0.3
