"""Objects of one class in a label map, formed the way the inspection report forms them.

A segmentation leaves specks and breaks one defect into pieces: a root intrusion is many
strands, a connection's opening is cut in two by a root across it, a crack breaks where it
thins. An engineer records each of them once. Per class, the report (SPEC §6,
:mod:`sewer_jax.report.observations`) and the evaluation's object rates
(:func:`sewer_jax.segment.metrics.object_scores`) both form objects with one
:class:`ObjectRule`:

1. **clean-up**: a square opening (removes specks; never for the thin classes, which it
   would erase) then a square closing (joins pieces a pixel or two apart);
2. **grouping**: pixels closer than the group distance are one object (components of the
   mask dilated by half that distance; each object keeps only its own pixels);
3. **size**: objects below the minimum area go;
4. **confidence**: where the segmentation's confidence is known, defects whose mean
   confidence is below the minimum go (many of the report's false observations are such: on
   both val splits a minimum of 0.5 for the defect classes drops 16 of the 91 false objects
   and 1 of 126 true ones, benchmarks/RESULTS.md, session 21). Joints, connections and
   shafts stay whatever their confidence: the report places defects by them, and the
   calibrated model is least sure of true shafts.

Every morphological step runs on the map padded by wrap-around along the columns, so the seam
at the crown is no edge, and components are joined across it.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import cv2
import numpy as np

from sewer_jax.synth.wall.spec import CLASS_NAMES

#: Classes thinner than a morphological opening would keep: closed, never opened.
THIN_CLASSES = frozenset({"crack"})


@dataclasses.dataclass(frozen=True)
class ObjectRule:
    """How one class's pixels become objects, in pixels of the map they apply to."""

    opening_px: int = 1    # square opening (1 = none)
    closing_px: int = 1    # square closing (1 = none)
    group_px: int = 0      # dilation radius that joins nearby pieces (0 = none)
    min_area_px: float = 0.0
    min_confidence: float = 0.0  # mean confidence an object needs (where it is known)

    def __post_init__(self) -> None:
        for name in ("opening_px", "closing_px"):  # cv2 anchors an even square off-centre,
            size = getattr(self, name)             # which would move every object
            if size < 1 or size % 2 == 0:
                raise ValueError(f"{name} must be a positive odd size, got {size}")

    @classmethod
    def for_class(cls, class_name: str, report_cfg, mm_per_px: float) -> "ObjectRule":
        """The report's rule (``report_cfg``: a :class:`~sewer_jax.config.ReportConfig`) for
        ``class_name`` on a map of ``mm_per_px``: shaft pixels group over the longer
        ``shaft_group_distance_m``, thin classes are not opened."""
        group_m = (report_cfg.shaft_group_distance_m if class_name == "shaft"
                   else report_cfg.group_distance_m)
        return cls(opening_px=1 if class_name in THIN_CLASSES else report_cfg.opening_px,
                   closing_px=report_cfg.closing_px,
                   group_px=int(round(group_m * 1000.0 / 2 / mm_per_px)),
                   min_area_px=report_cfg.min_area_cm2 * 100.0 / mm_per_px ** 2,
                   min_confidence=(report_cfg.min_confidence
                                   if class_name in report_cfg.confidence_classes else 0.0))

    @property
    def reach_px(self) -> int:
        """How far one pixel's outcome depends on others: bands of a map further apart than
        this are independent."""
        return max(self.opening_px, self.closing_px, 2 * self.group_px) + 1

    def without_clean_up(self) -> "ObjectRule":
        """The rule for an exact (annotated) map: grouping and size, no opening or closing
        and no confidence."""
        return dataclasses.replace(self, opening_px=1, closing_px=1, min_confidence=0.0)


#: the report.* options an ObjectRule is made of (evaluate-segmentation records them)
REPORT_OPTIONS = ("opening_px", "closing_px", "group_distance_m", "shaft_group_distance_m",
                  "min_area_cm2", "min_confidence", "confidence_classes")


def report_rules(report_cfg, mm_per_px: float) -> tuple[ObjectRule, ...]:
    """:meth:`ObjectRule.for_class` of every SPEC §5 class, in class order."""
    return tuple(ObjectRule.for_class(name, report_cfg, mm_per_px) for name in CLASS_NAMES)


def _square(size: int) -> np.ndarray:
    return np.ones((size, size), np.uint8)


# Rows a whole-map step takes at once (a morphology step plus its reach above and below):
# one pass over a 100 m map would make whole-map temporaries of several hundred MB each.
_BLOCK_ROWS = 8192


def _wrap_padded(mask: np.ndarray, pad: int,
                 operation: Callable[[np.ndarray], np.ndarray]) -> np.ndarray:
    """``operation`` on ``mask`` padded by ``pad`` columns of wrap-around and ``pad`` rows of
    background (nothing lies beyond the map's ends), cropped back. ``operation`` reaches at
    most ``pad`` rows, so it runs on blocks of rows with that much real context (a 100 m map
    in one piece would take several whole-map copies)."""
    rows = len(mask)
    out = np.empty(mask.shape, bool)
    for row0 in range(0, rows, _BLOCK_ROWS):
        row1 = min(rows, row0 + _BLOCK_ROWS)
        above, below = min(pad, row0), min(pad, rows - row1)
        block = mask[row0 - above:row1 + below].astype(np.uint8)
        block = np.pad(block, ((0, 0), (pad, pad)), mode="wrap")
        block = np.pad(block, ((pad - above, pad - below), (0, 0)))
        out[row0:row1] = operation(block)[pad:pad + row1 - row0, pad:-pad]
    return out


def clean_mask(mask: np.ndarray, *, opening_px: int, closing_px: int) -> np.ndarray:
    """Opening then closing with square elements, wrapping around the columns (bool map)."""
    if max(opening_px, closing_px) <= 1:
        return mask.astype(bool)

    def open_close(image: np.ndarray) -> np.ndarray:
        if opening_px > 1:
            image = cv2.morphologyEx(image, cv2.MORPH_OPEN, _square(opening_px))
        if closing_px > 1:
            image = cv2.morphologyEx(image, cv2.MORPH_CLOSE, _square(closing_px))
        return image

    # Each of the four erosions and dilations looks (size − 1) / 2 columns further: the
    # opening and closing together see (opening_px − 1) + (closing_px − 1) across the seam.
    return _wrap_padded(mask, opening_px + closing_px, open_close)


def grouping_mask(mask: np.ndarray, group_px: int) -> np.ndarray:
    """``mask`` dilated by ``group_px`` (wrap-aware): pixels whose dilations touch, i.e. closer
    than about ``2 · group_px``, fall into one component and so into one object."""
    if group_px <= 0:
        return mask.astype(bool)
    element = _square(2 * group_px + 1)
    return _wrap_padded(mask, group_px + 1, lambda image: cv2.dilate(image, element))


def relabel(ids: np.ndarray, table: np.ndarray) -> np.ndarray:
    """``table[ids]`` written into ``ids`` (int32) block by block: on a 100 m map one gather
    would make an int64 copy of 1.2 GB."""
    table = np.asarray(table).astype(np.int32)
    for row0 in range(0, len(ids), _BLOCK_ROWS):
        block = ids[row0:row0 + _BLOCK_ROWS]
        block[...] = table[block]
    return ids


def object_areas(ids: np.ndarray, count: int, weights: np.ndarray | None = None) -> np.ndarray:
    """``bincount`` of ``ids`` (``[0..count]``), block by block: NumPy's takes an int64 copy
    of its input, 1.2 GB for a 100 m map. With ``weights`` (same shape), their sums."""
    total = np.zeros(count + 1, np.int64 if weights is None else np.float64)
    for row0 in range(0, len(ids), _BLOCK_ROWS):
        block = ids[row0:row0 + _BLOCK_ROWS].ravel()
        extra = None if weights is None else np.asarray(
            weights[row0:row0 + _BLOCK_ROWS], np.float64).ravel()
        total += np.bincount(block, weights=extra, minlength=count + 1)
    return total


def connected_objects(mask: np.ndarray, *, wrap: bool = True) -> tuple[np.ndarray, int]:
    """8-connected components of ``mask [H, W]`` → (``int32`` ids, 0 = none; count).

    With ``wrap``, components touching across the seam (column ``W − 1`` next to column 0,
    diagonals included) are one object. Ids are ``1..count``.
    """
    mask = np.ascontiguousarray(mask, np.uint8)
    count, ids = cv2.connectedComponents(mask, connectivity=8, ltype=cv2.CV_32S)
    count -= 1
    if not wrap or count < 2 or mask.shape[1] < 2:
        return ids, count
    right, left = ids[:, -1], ids[:, 0]
    pairs = [np.stack([right[max(0, -d):len(right) - max(0, d)],
                       left[max(0, d):len(left) - max(0, -d)]], 1) for d in (-1, 0, 1)]
    pairs = np.concatenate(pairs)
    pairs = np.unique(pairs[(pairs[:, 0] > 0) & (pairs[:, 1] > 0)], axis=0)
    if not len(pairs):
        return ids, count
    parent = np.arange(count + 1)

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for a, b in pairs:
        ra, rb = root(int(a)), root(int(b))
        if ra != rb:
            parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([root(i) for i in range(count + 1)])
    _, compact = np.unique(roots, return_inverse=True)  # root 0 (none) stays 0
    return relabel(ids, compact), int(compact.max())


def sure_enough(total, area, minimum: float):
    """Whether objects whose confidences sum to ``total`` over ``area`` pixels reach a mean
    of ``minimum`` (arrays or numbers; the one test the report and the evaluation share)."""
    return np.asarray(total) >= minimum * np.asarray(area)


def class_objects(mask: np.ndarray, rule: ObjectRule, confidence: np.ndarray | None = None
                  ) -> tuple[np.ndarray, int]:
    """The objects of one class's bool map ``[R, C]`` under ``rule``: ``(ids int32 [R, C],
    n)``, 0 where no object is (background, cleaned away, too small, too unsure), objects
    ``1..n``. ``confidence [R, C]`` (the segmentation's, per pixel) applies
    ``rule.min_confidence`` to each object's mean; without it no object is too unsure."""
    kept = clean_mask(mask, opening_px=rule.opening_px, closing_px=rule.closing_px)
    ids, count = connected_objects(grouping_mask(kept, rule.group_px), wrap=True)
    ids[~kept] = 0  # the grouping's dilation is not the object
    area = object_areas(ids, count)
    chosen = (area >= max(rule.min_area_px, 1)) & (np.arange(count + 1) > 0)
    if confidence is not None and rule.min_confidence > 0:
        total = object_areas(ids, count, weights=confidence)
        chosen &= sure_enough(total, area, rule.min_confidence)
    renumber = np.zeros(count + 1, np.int32)
    renumber[chosen] = np.arange(1, int(chosen.sum()) + 1)
    return relabel(ids, renumber), int(chosen.sum())
