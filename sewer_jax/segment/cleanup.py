"""Label clean-up after the network: patches inside an opening belong to the opening.

A connection's opening (the branch's rim and its dark inside) and a shaft are labelled whole
in the truth (SPEC §5; :func:`sewer_jax.synth.wall.objects.paint_connection` labels every
pixel within the rim). The network sees the inside as dark, rough texture and labels patches
of it as obstacle, spalling, residue or root, and every such patch then becomes an
observation of its own in the report: in the session-19 demo, 7 of its 21 observations were
patches inside its two connections and 2 roots inside the end shaft.

:func:`absorb_into_openings` relabels them. It takes the regions formed by the pixels of the
*absorbable* classes (8-connected, wrapping round the pipe; neighbouring patches of different
absorbable classes are one region, so a patch nested in another goes with it) and looks at
each region's border, the pixels just outside it: where at least ``border_fraction`` of them
belong to one opening class, the region becomes that class. A region that touches plain wall
on most of its border (a root growing at a connection's rim, deposits below it) keeps its
labels. Joints are not absorbable by default (a ring does not lie inside anything), and the
openings themselves never are.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

import numpy as np

from sewer_jax.config import SegmentConfig
from sewer_jax.segment.objects import connected_objects
from sewer_jax.synth.wall.spec import CLASS_NAMES

OPENING_CLASSES = ("connection", "shaft")
# The defaults live with the config options (segment.absorb_*), so that the two cannot part.
_DEFAULTS = SegmentConfig()
ABSORBABLE_CLASSES = tuple(_DEFAULTS.absorb_classes)
DEFAULT_BORDER_FRACTION = float(_DEFAULTS.absorb_border_fraction)


def row_bands(present: np.ndarray, margin: int) -> list[tuple[int, int]]:
    """Row ranges ``[r0, r1)`` covering every ``present`` row with ``margin`` rows around it;
    runs closer than that are one band. Pixels in different bands never meet, not even after
    a clean-up whose elements are at most ``margin`` rows tall, so bands are independent."""
    rows = np.flatnonzero(present)
    if rows.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(rows) > 2 * margin)
    starts = np.concatenate([rows[:1], rows[breaks + 1]])
    ends = np.concatenate([rows[breaks], rows[-1:]])
    return [(max(0, int(a) - margin), min(present.size, int(b) + margin + 1))
            for a, b in zip(starts, ends)]


def _class_ids(names: Sequence[str], what: str) -> np.ndarray:
    unknown = [name for name in names if name not in CLASS_NAMES]
    if unknown:
        raise ValueError(f"unknown {what} class(es) {unknown}; the classes are {CLASS_NAMES}")
    return np.array([CLASS_NAMES.index(name) for name in names], np.int64)


def _border_counts(ids: np.ndarray, count: int, labels: np.ndarray) -> np.ndarray:
    """``int [count + 1, 256]``: per region, how many pixels just outside it (8-neighbours,
    wrapping round the pipe; each outside pixel once per region) carry each label."""
    rows, cols = ids.shape
    padded = np.pad(ids, ((1, 1), (0, 0)))
    keys = []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            neighbour = np.roll(padded[1 + dr:1 + dr + rows], -dc, axis=1)
            outside = (ids == 0) & (neighbour > 0)
            pixel = np.flatnonzero(outside)
            keys.append(neighbour.ravel()[pixel].astype(np.int64) * ids.size + pixel)
    keys = np.unique(np.concatenate(keys))
    region, pixel = np.divmod(keys, ids.size)
    counts = np.zeros((count + 1, 256), np.int64)
    np.add.at(counts, (region, labels.ravel()[pixel]), 1)
    return counts


def _absorb_band(labels: np.ndarray, absorbable: np.ndarray, openings: np.ndarray,
                 border_fraction: float) -> np.ndarray:
    mask = np.isin(labels, absorbable)
    ids, count = connected_objects(mask, wrap=True)
    if count == 0:
        return labels
    counts = _border_counts(ids, count, labels)
    total = counts[:, :len(CLASS_NAMES)].sum(axis=1)
    share = counts[:, openings] / np.maximum(total, 1)[:, None]  # [count + 1, openings]
    best = np.argmax(share, axis=1)
    target = np.where(share[np.arange(count + 1), best] >= border_fraction, openings[best], -1)
    target[0] = -1
    new = target[ids]
    absorbed = new >= 0
    if not absorbed.any():
        return labels
    out = labels.copy()
    out[absorbed] = new[absorbed]
    return out


def absorb_into_openings(labels: np.ndarray, *, border_fraction: float = DEFAULT_BORDER_FRACTION,
                         openings: Sequence[str] = OPENING_CLASSES,
                         absorbable: Sequence[str] = ABSORBABLE_CLASSES) -> np.ndarray:
    """``labels`` (``uint8 [rows, cols]``, SPEC §5 indices, or a batch ``[B, rows, cols]``)
    with every region of ``absorbable`` classes whose border is at least ``border_fraction``
    one opening class relabelled as that class (see the module). ``border_fraction`` 0 or
    above 1 leaves the labels as they are; the input is never changed in place."""
    labels = np.asarray(labels)
    if labels.ndim == 3:
        return np.stack([absorb_into_openings(item, border_fraction=border_fraction,
                                              openings=openings, absorbable=absorbable)
                         for item in labels]) if len(labels) else labels.copy()
    if labels.ndim != 2 or labels.dtype != np.uint8:
        raise ValueError(f"labels must be a uint8 [rows, cols] map, got {labels.dtype} "
                         f"{labels.shape}")
    if not 0 < border_fraction <= 1:
        return labels.copy()
    absorbable_ids = _class_ids(absorbable, "absorbable")
    opening_ids = _class_ids(openings, "opening")
    out = labels.copy()
    present = np.isin(labels, absorbable_ids).any(axis=1)
    for r0, r1 in row_bands(present, margin=1):
        out[r0:r1] = _absorb_band(labels[r0:r1], absorbable_ids, opening_ids, border_fraction)
    return out


@dataclasses.dataclass(frozen=True)
class OpeningCleanup:
    """:func:`absorb_into_openings` with its settings, as one callable step
    (``border_fraction`` 0 = off): ``segment`` and ``evaluate-segmentation`` apply the same."""

    border_fraction: float = DEFAULT_BORDER_FRACTION
    absorbable: tuple[str, ...] = ABSORBABLE_CLASSES
    openings: tuple[str, ...] = OPENING_CLASSES

    def __post_init__(self):
        if not 0 <= self.border_fraction <= 1:
            raise ValueError(f"border_fraction must be within [0, 1], got {self.border_fraction}")
        _class_ids(self.absorbable, "absorbable")
        _class_ids(self.openings, "opening")

    @classmethod
    def from_config(cls, cfg: Any) -> "OpeningCleanup":
        """From the ``segment`` config section (``absorb_border_fraction``, ``absorb_classes``)."""
        return cls(float(cfg.absorb_border_fraction), tuple(cfg.absorb_classes))

    @property
    def enabled(self) -> bool:
        return self.border_fraction > 0

    def __call__(self, labels: np.ndarray) -> np.ndarray:
        if not self.enabled:
            return np.asarray(labels)
        return absorb_into_openings(labels, border_fraction=self.border_fraction,
                                    openings=self.openings, absorbable=self.absorbable)

    def settled_rows(self, labels: np.ndarray) -> int:
        """How many leading rows of ``labels`` (a map whose rows go on below) are cleaned up
        as they will be whatever rows follow: those above the first region that reaches the
        last row (it may grow), moved up to a row boundary no region crosses (a region is
        decided on the whole of it). A region's border is never absorbable, so it does not
        change either."""
        labels = np.asarray(labels)
        rows = len(labels)
        ids, count = connected_objects(np.isin(labels, _class_ids(self.absorbable,
                                                                  "absorbable")), wrap=True)
        if count == 0:
            return rows
        at_row, at_col = np.nonzero(ids)
        region = ids[at_row, at_col]
        top = np.full(count + 1, rows)
        bottom = np.full(count + 1, -1)
        np.minimum.at(top, region, at_row)
        np.maximum.at(bottom, region, at_row)
        top, bottom = top[1:], bottom[1:]
        growing = bottom == rows - 1
        limit = int(top[growing].min()) if growing.any() else rows
        # boundary b lies between rows b - 1 and b; a region crosses it if top < b <= bottom
        spans = np.zeros(rows + 2, np.int64)
        np.add.at(spans, top + 1, 1)
        np.add.at(spans, bottom + 1, -1)
        crossed = np.cumsum(spans)[:rows + 1] > 0
        return int(np.flatnonzero(~crossed[:limit + 1])[-1])

    def as_record(self) -> dict:
        """What labels.json records of the step."""
        return {"absorb_border_fraction": self.border_fraction,
                "absorb_classes": list(self.absorbable), "openings": list(self.openings)}


class StreamedCleanup:
    """A clean-up (:class:`OpeningCleanup`, or None: none) of a label map that arrives in row
    blocks, handed on in row blocks: rows are held back until
    :meth:`OpeningCleanup.settled_rows` says no later row can change them, so the pieces put
    together are the whole map's clean-up. What is held is the rows of the regions still
    open at the end (and one row above them), not the map."""

    def __init__(self, cleanup: OpeningCleanup | None):
        self.cleanup = cleanup if cleanup is not None and cleanup.enabled else None
        self._held: np.ndarray | None = None
        self._context = 0  # leading held rows already handed on (the border above)
        self._cols = 0

    def push(self, labels: np.ndarray) -> np.ndarray:
        """The next rows in → the rows now final (maybe none), in order."""
        labels = np.asarray(labels)
        if labels.ndim == 2:
            self._cols = labels.shape[1]
        if self.cleanup is None or len(labels) == 0:
            return labels
        held = labels if self._held is None else np.concatenate([self._held, labels])
        settled = self.cleanup.settled_rows(held)
        if settled <= self._context:
            self._held = held
            return held[:0]
        done = self.cleanup(held)[self._context:settled]
        self._held, self._context = held[settled - 1:], 1
        return done

    def finish(self) -> np.ndarray:
        """The rows still held, cleaned (the map has ended)."""
        held, self._held = self._held, None
        if held is None:
            return np.zeros((0, self._cols), np.uint8)
        return self.cleanup(held)[self._context:]
