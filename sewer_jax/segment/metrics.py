"""Segmentation scores: the paper's pixel table and the per-object rates of its outlook.

**Pixels.** One confusion matrix ``cm[truth, predicted]`` (int64) is accumulated over every
scored image; label 255 (not annotated) is skipped. From it: per-class IoU
``tp / (truth + predicted − tp)`` (nan when a class is neither in the truth nor predicted),
mean IoU over the classes that have one, pixel accuracy, and the confusion normalised per row
(each true class's pixels spread over the predictions, in % in the table) — the paper's
Table 2. The paper averages IoU "over all images"; pooling the pixels of all images first (as
here, and as Cityscapes and PASCAL VOC do) keeps images that barely show a class from
dominating it; :func:`evaluate` reports the per-image average too.

**Seam.** Column ``W − 1`` neighbours column 0 (SPEC §2). A network that does not wrap sees the
two sides of the seam only as image borders; :func:`seam_columns` picks the columns within
``seam_px`` of either edge so they can be scored apart from the rest (the wrap vs no-wrap
ablation).

**Objects** (the paper's outlook: "detection rate and false positive rate are perhaps the most
interesting measures"). Per class, the truth and the prediction are cut into objects, joined
across the seam (a crack crossing the crown is one crack): either as the inspection report
forms its observations (:mod:`sewer_jax.segment.objects`: the prediction cleaned of specks,
pieces closer than the group distance joined, objects below the minimum area and defects
below the minimum confidence dropped; the truth grouped and sized alike), so the rates are
those of what an engineer reads, or as plain
8-connected components, where one root's strands or a crack's pieces each count. A true object
and a predicted object *match* when their IoU is at least ``iou_threshold`` (0.3); matching is
one-to-one, greedily by decreasing IoU. Then, per class:

- **detection rate** = matched true objects / true objects (recall of objects);
- **false-positive rate** = unmatched predicted objects / predicted objects (the false
  discovery rate: the share of the reported objects an engineer would find to be nothing).

Predictions on unannotated pixels are dropped before the components are cut. Background is
not an object class. Counts are summed over images before the rates are taken.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from sewer_jax.segment.data import IGNORE_INDEX
from sewer_jax.segment.objects import ObjectRule, class_objects, connected_objects
from sewer_jax.synth.wall.spec import CLASS_NAMES

NUM_CLASSES = len(CLASS_NAMES)
DEFAULT_IOU_THRESHOLD = 0.3


# ---------------------------------------------------------------------- pixels
def confusion_matrix(pred, label, num_classes: int = NUM_CLASSES,
                     ignore_index: int = IGNORE_INDEX) -> np.ndarray:
    """``int64 [C, C]`` counts of (true class = row, predicted class = column) pixels."""
    pred = np.asarray(pred)
    label = np.asarray(label)
    if pred.shape != label.shape:
        raise ValueError(f"prediction {pred.shape} and label {label.shape} differ in shape")
    annotated = label != ignore_index
    truth = label[annotated].astype(np.int64)
    guess = pred[annotated].astype(np.int64)
    for name, values in (("label", truth), ("prediction", guess)):
        if values.size and (values.min() < 0 or values.max() >= num_classes):
            raise ValueError(f"{name} values must lie in 0..{num_classes - 1} (or be "
                             f"{ignore_index}), found {values.min()}..{values.max()}")
    counts = np.bincount(truth * num_classes + guess, minlength=num_classes * num_classes)
    return counts.reshape(num_classes, num_classes)


def iou_from_confusion(cm: np.ndarray) -> np.ndarray:
    """Per-class IoU ``tp / (row + column − tp)``; nan where the class is nowhere."""
    cm = np.asarray(cm, np.float64)
    tp = np.diag(cm)
    union = cm.sum(0) + cm.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, tp / union, np.nan)


def row_normalised(cm: np.ndarray) -> np.ndarray:
    """Each row divided by its sum (the true class's pixels); nan rows for absent classes."""
    cm = np.asarray(cm, np.float64)
    totals = cm.sum(1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(totals > 0, cm / totals, np.nan)


def finite_or_none(value: float) -> float | None:
    """``value`` as a float, or None where it is nan or infinite (JSON has neither)."""
    return None if not math.isfinite(value) else float(value)


def segmentation_scores(cm: np.ndarray, class_names: Sequence[str] = CLASS_NAMES) -> dict:
    """Pixel scores of a confusion matrix, as plain JSON values (``None`` where undefined).

    Keys: ``mean_iou``, ``per_class_iou`` (name → IoU), ``pixel_accuracy``, ``pixels``,
    ``class_pixels`` (name → true pixels), ``confusion`` (counts) and
    ``confusion_row_normalised`` (fractions; rows = truth).
    """
    cm = np.asarray(cm, np.int64)
    iou = iou_from_confusion(cm)
    total = int(cm.sum())
    defined = iou[np.isfinite(iou)]
    return {
        "mean_iou": float(defined.mean()) if defined.size else None,
        "per_class_iou": {name: finite_or_none(v) for name, v in zip(class_names, iou)},
        "pixel_accuracy": float(np.trace(cm) / total) if total else None,
        "pixels": total,
        "class_pixels": {name: int(n) for name, n in zip(class_names, cm.sum(1))},
        "confusion": cm.tolist(),
        "confusion_row_normalised": [[finite_or_none(v) for v in row]
                                     for row in row_normalised(cm)],
    }


def seam_columns(cols: int, seam_px: int) -> np.ndarray:
    """``bool [cols]``: the columns within ``seam_px`` of column 0 or column ``cols − 1``."""
    if seam_px < 0:
        raise ValueError(f"seam_px must not be negative, got {seam_px}")
    j = np.arange(cols)
    return (j < seam_px) | (j >= cols - seam_px)


# ---------------------------------------------------------------------- objects
def match_objects(truth_ids: np.ndarray, truth_count: int, pred_ids: np.ndarray,
                  pred_count: int, iou_threshold: float = DEFAULT_IOU_THRESHOLD
                  ) -> list[tuple[int, int, float]]:
    """One-to-one ``(truth id, predicted id, IoU)`` matches with IoU ≥ ``iou_threshold``,
    chosen greedily by decreasing IoU."""
    if truth_count == 0 or pred_count == 0:
        return []
    # Only overlapping pairs matter: count them sparsely (a noisy prediction can have tens of
    # thousands of specks; a dense truth × prediction table would not fit).
    both = (truth_ids > 0) & (pred_ids > 0)
    width = np.int64(pred_count + 1)
    pairs, overlap = np.unique(truth_ids[both].astype(np.int64) * width + pred_ids[both],
                               return_counts=True)
    t, p = np.divmod(pairs, width)
    truth_area = np.bincount(truth_ids.ravel(), minlength=truth_count + 1)
    pred_area = np.bincount(pred_ids.ravel(), minlength=pred_count + 1)
    iou = overlap / (truth_area[t] + pred_area[p] - overlap)
    candidates = np.nonzero(iou >= iou_threshold)[0]
    order = candidates[np.argsort(-iou[candidates], kind="stable")]
    used_truth, used_pred, matches = set(), set(), []
    for k in order:
        a, b = int(t[k]), int(p[k])
        if a not in used_truth and b not in used_pred:
            used_truth.add(a)
            used_pred.add(b)
            matches.append((a, b, float(iou[k])))
    return matches


@dataclasses.dataclass(frozen=True)
class ObjectScores:
    """Object counts per class (arrays ``[C]``); add them over images, then read the rates."""

    truth: np.ndarray
    predicted: np.ndarray
    matched: np.ndarray
    class_names: tuple[str, ...] = CLASS_NAMES
    classes: tuple[int, ...] = tuple(range(1, NUM_CLASSES))

    @classmethod
    def zeros(cls, num_classes: int = NUM_CLASSES, classes: Sequence[int] | None = None
              ) -> "ObjectScores":
        zero = np.zeros(num_classes, np.int64)
        return cls(zero, zero, zero, CLASS_NAMES[:num_classes],
                   tuple(range(1, num_classes)) if classes is None else tuple(classes))

    def __add__(self, other: "ObjectScores") -> "ObjectScores":
        return dataclasses.replace(self, truth=self.truth + other.truth,
                                   predicted=self.predicted + other.predicted,
                                   matched=self.matched + other.matched)

    @property
    def detection_rate(self) -> np.ndarray:
        """Matched true objects / true objects, per class (nan without true objects)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.truth > 0, self.matched / self.truth, np.nan)

    @property
    def false_positive_rate(self) -> np.ndarray:
        """Unmatched predicted objects / predicted objects (nan without predicted objects)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.predicted > 0, (self.predicted - self.matched) / self.predicted,
                            np.nan)

    def summary(self) -> dict:
        """``{class name: {truth_objects, predicted_objects, detected, false_positives,
        detection_rate, false_positive_rate}}`` for the object classes (JSON values)."""
        detection, false_positive = self.detection_rate, self.false_positive_rate
        return {self.class_names[c]: {
            "truth_objects": int(self.truth[c]), "predicted_objects": int(self.predicted[c]),
            "detected": int(self.matched[c]),
            "false_positives": int(self.predicted[c] - self.matched[c]),
            "detection_rate": finite_or_none(detection[c]),
            "false_positive_rate": finite_or_none(false_positive[c])} for c in self.classes}


def object_scores(pred, label, *, num_classes: int = NUM_CLASSES,
                  iou_threshold: float = DEFAULT_IOU_THRESHOLD,
                  ignore_index: int = IGNORE_INDEX, wrap: bool = True,
                  classes: Iterable[int] | None = None,
                  rules: Sequence[ObjectRule] | None = None,
                  confidence: np.ndarray | None = None) -> ObjectScores:
    """Object counts of one label map (see the module docstring): ``pred``, ``label [H, W]``.

    ``classes`` defaults to every class but background; ``wrap`` joins objects across the seam.
    ``rules`` (one :class:`~sewer_jax.segment.objects.ObjectRule` per class, e.g.
    :func:`~sewer_jax.segment.objects.report_rules`) forms the objects as the inspection
    report does: the prediction cleaned, grouped and sized by its class's rule, the truth
    grouped and sized alike but not cleaned (an annotation has no specks); always across the
    seam; ``confidence [H, W]``, the prediction's, lets the rules drop unsure objects (the mean
    over the object's annotated pixels, as the network gave it; the report reads the
    8-bit ``confidence.png``). Without rules every 8-connected component is an object.
    """
    pred = np.asarray(pred)
    label = np.asarray(label)
    if pred.shape != label.shape or pred.ndim != 2:
        raise ValueError(f"expected two label maps [H, W] of one shape, got {pred.shape} and "
                         f"{label.shape}")
    if rules is not None and not wrap:
        raise ValueError("objects formed by rules are always joined across the seam; "
                         "wrap=False counts plain components (rules=None)")
    classes = tuple(range(1, num_classes)) if classes is None else tuple(classes)
    annotated = label != ignore_index
    truth, predicted, matched = (np.zeros(num_classes, np.int64) for _ in range(3))
    for c in classes:
        truth_mask, pred_mask = label == c, (pred == c) & annotated
        if rules is None:
            truth_ids, truth[c] = connected_objects(truth_mask, wrap=wrap)
            pred_ids, predicted[c] = connected_objects(pred_mask, wrap=wrap)
        else:
            truth_ids, truth[c] = class_objects(truth_mask, rules[c].without_clean_up())
            pred_ids, predicted[c] = class_objects(pred_mask, rules[c], confidence)
        matched[c] = len(match_objects(truth_ids, int(truth[c]), pred_ids, int(predicted[c]),
                                       iou_threshold))
    return ObjectScores(truth, predicted, matched, CLASS_NAMES[:num_classes], classes)


# ---------------------------------------------------------------------- a whole dataset
Predict = Callable[[np.ndarray], np.ndarray | tuple[np.ndarray, np.ndarray]]


def evaluate(pairs: Iterable[tuple[np.ndarray, np.ndarray]], predict: Predict, *,
             batch: int = 4, seam_px: int = 32, num_classes: int = NUM_CLASSES,
             iou_threshold: float = DEFAULT_IOU_THRESHOLD, wrap: bool = True,
             object_rules: Callable[[int], Sequence[ObjectRule]] | None = None,
             progress: Callable[[int], None] | None = None) -> dict:
    """Score ``predict`` (``uint8 [B, H, W, 3]`` images → ``[B, H, W]`` labels, or labels
    and their confidence ``float [B, H, W]``) on ``(image, label)`` pairs of one size.

    Consecutive pairs of one image size are predicted together, up to ``batch`` at a time.
    Returns :func:`segmentation_scores` of all pixels, plus ``"seam"`` and ``"interior"``
    (the columns within ``seam_px`` of the seam and the rest), ``"objects"``
    (:meth:`ObjectScores.summary`), ``"per_class_iou_image_mean"`` and
    ``"mean_iou_image_mean"`` (each image's IoU averaged over the images where the class is
    present or predicted: the paper's Table 2 convention), ``"images"``, ``"seam_px"``,
    ``"iou_threshold"`` and ``"object_rule"``. ``object_rules(i)`` gives the ``i``-th image's
    :func:`object_scores` rules (``"object_rule": "report"``); without it objects are
    connected components (``"components"``).
    """
    cm = np.zeros((num_classes, num_classes), np.int64)
    cm_seam = cm.copy()
    image_iou_sum = np.zeros(num_classes)
    image_iou_count = np.zeros(num_classes, np.int64)
    objects = ObjectScores.zeros(num_classes)
    images = 0
    for chunk in _chunks(pairs, batch):
        batch_images = np.stack([image for image, _ in chunk])
        labels = np.stack([label for _, label in chunk])
        predicted = predict(batch_images)
        predicted, confidence = (predicted if isinstance(predicted, tuple)
                                 else (predicted, [None] * len(chunk)))
        predicted = np.asarray(predicted)
        seam = seam_columns(labels.shape[2], seam_px)
        cm_seam += confusion_matrix(predicted[:, :, seam], labels[:, :, seam], num_classes)
        for index, (pred_map, label_map, sure) in enumerate(zip(predicted, labels, confidence),
                                                            images):
            image_cm = confusion_matrix(pred_map, label_map, num_classes)
            cm += image_cm
            iou = iou_from_confusion(image_cm)
            image_iou_sum += np.nan_to_num(iou)
            image_iou_count += np.isfinite(iou)
            rules = None if object_rules is None else object_rules(index)
            objects = objects + object_scores(pred_map, label_map, num_classes=num_classes,
                                              iou_threshold=iou_threshold, wrap=wrap,
                                              rules=rules, confidence=sure)
        images += len(chunk)
        if progress is not None:
            progress(images)
    with np.errstate(invalid="ignore", divide="ignore"):
        image_mean = np.where(image_iou_count > 0, image_iou_sum / image_iou_count, np.nan)
    defined = image_mean[np.isfinite(image_mean)]
    return {**segmentation_scores(cm), "images": images, "seam_px": seam_px,
            "iou_threshold": iou_threshold,
            "object_rule": "components" if object_rules is None else "report",
            "seam": segmentation_scores(cm_seam),
            "interior": segmentation_scores(cm - cm_seam), "objects": objects.summary(),
            "per_class_iou_image_mean": {name: finite_or_none(v) for name, v
                                         in zip(CLASS_NAMES[:num_classes], image_mean)},
            "mean_iou_image_mean": float(defined.mean()) if defined.size else None}


def _chunks(items: Iterable[tuple[np.ndarray, np.ndarray]], size: int):
    """Lists of up to ``size`` consecutive pairs whose images have one shape (a batch)."""
    chunk: list = []
    for item in items:
        if chunk and item[0].shape != chunk[0][0].shape:
            yield chunk
            chunk = []
        chunk.append(item)
        if len(chunk) == size:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


# ---------------------------------------------------------------------- tables
def _cell(value: float | None, fmt: str, width: int) -> str:
    return f"{'-':>{width}s}" if value is None else f"{value:{width}{fmt}}"


def format_confusion_table(scores: Mapping, class_names: Sequence[str] = CLASS_NAMES) -> str:
    """The paper's Table 2: the row-normalised confusion in %, then each class's IoU."""
    abbreviations = [name[:6] for name in class_names]
    lines = [f"{'class':12s}" + "".join(f"{a:>8s}" for a in abbreviations) + f"{'IoU':>8s}"]
    for name, row in zip(class_names, scores["confusion_row_normalised"]):
        cells = "".join(_cell(None if v is None else 100 * v, ".2f", 8) for v in row)
        lines.append(f"{name:12s}{cells}{_cell(scores['per_class_iou'][name], '.3f', 8)}")
    accuracy = scores["pixel_accuracy"]
    lines.append(f"mean IoU {_cell(scores['mean_iou'], '.3f', 0)}, pixel accuracy "
                 f"{_cell(None if accuracy is None else 100 * accuracy, '.2f', 0)} % over "
                 f"{scores['pixels']} annotated pixels")
    return "\n".join(lines)


def format_object_table(objects: Mapping[str, Mapping]) -> str:
    """Per class: true and predicted objects, detection rate and false-positive rate (%)."""
    lines = [f"{'class':12s}{'true':>7s}{'found':>7s}{'predicted':>11s}{'detection %':>13s}"
             f"{'false pos. %':>14s}"]
    def percent(value: float | None, width: int) -> str:
        return _cell(None if value is None else 100 * value, ".1f", width)

    for name, row in objects.items():
        lines.append(f"{name:12s}{row['truth_objects']:7d}{row['detected']:7d}"
                     f"{row['predicted_objects']:11d}{percent(row['detection_rate'], 13)}"
                     f"{percent(row['false_positive_rate'], 14)}")
    return "\n".join(lines)
