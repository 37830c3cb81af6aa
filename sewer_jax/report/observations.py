"""Observations: the objects of a label map as an inspection engineer records them (SPEC §6).

A label map (SPEC §5 class per mosaic pixel, 255 = not annotated) becomes one
:class:`Observation` per connected object of a class. Steps 1 and 2 are
:func:`sewer_jax.segment.objects.class_objects` with the report's
:class:`~sewer_jax.segment.objects.ObjectRule`, which ``evaluate-segmentation``'s object rates
count with too:

1. **Clean-up, per class.** A square *opening* (``report.opening_px``) removes specks a
   segmentation leaves; cracks are thinner than any useful element, so they are only *closed*.
   A square *closing* (``report.closing_px``) joins fragments a pixel or two apart. Both run on
   the map padded by wrap-around along the columns, so the seam at the crown is no edge.
2. **Wrap-aware connected components** (8-connected, ``cv2.connectedComponents``);
   components touching column 0 and column ``cols − 1`` in neighbouring rows are one object
   (union–find over the few labels on the seam). Pixels of one class closer than
   ``report.group_distance_m`` are one object (components of the mask dilated by half that
   distance; the object keeps only its own pixels): a connection's opening cut in two by a
   root, the strands of one root, the pieces of a crack; shaft pixels within
   ``report.shaft_group_distance_m`` (0.3 m), since a manhole is one node however the
   network breaks up the edge of its opening. Objects below
   ``report.min_area_cm2`` go. Defects (``report.confidence_classes``) whose mean
   confidence is below ``report.min_confidence`` (where the label map comes with its
   confidence) are not listed but kept apart as *unsure* (:func:`split_observations`).
   A long mosaic read with :func:`sewer_jax.io.read_mosaic` is one array, so an object across
   a section boundary is one object.
3. **Measures**, with the grid of SPEC §2 (:class:`sewer_jax.geometry.WallGrid`): row ``i``
   covers ``z0 + (i ± ½) · mm_per_px``, so ``z_start_m``/``z_end_m`` are the outer edges of
   the object's first and last rows and ``length_m = z_end_m − z_start_m``. The clock arc is
   the shortest clockwise arc holding every occupied column (the complement of the largest
   circular gap), so an object over the crown reads 11 → 1, never 1 → 11; its ends are the
   clock angles of the first and last occupied column (``clock_from_deg``/``clock_to_deg``,
   exact), and ``clock_from``/``clock_to`` are those rounded to the **nearest whole hour**
   (1–12, 12 for 0), as engineers record them; 11:40 is 12. An object all around (a joint)
   reads 12 → 12. ``area_cm2`` is the pixel count times the square pixel's area (the wall is
   unrolled without distortion). ``continuous`` marks a defect (not a joint, connection or
   shaft: those are landmarks) with ``length_m > report.continuous_m``;
   ``at_joint`` marks an observation whose z-range comes within ``report.joint_distance_m``
   of a joint's; ``confidence`` is the mean segmentation confidence over the object.
4. **Codes** from the class and the geometry: :mod:`sewer_jax.report.codes`.

The morphology and labelling are OpenCV on NumPy (connected components are a sequential graph
problem with no good array formulation); everything per pixel is vectorised. Each class is
processed only in the row bands it occupies (a long pipe is mostly background for every
class; bands further apart than the clean-up and grouping reach are independent), so Python
loops run over bands and objects, never over pixels. A crack's width is its area over its
skeleton length (``skimage.morphology.skeletonize``). A band can be the whole pipe (specks of
a class everywhere), so the morphology runs in blocks of rows with their reach of context, the
component ids are relabelled and counted block by block, and a stored confidence map stays
8-bit until an object's pixels are gathered: whole-map int64 and float copies of a 100 m map
are gigabytes (``benchmarks/segment_memory.py``).
"""

from __future__ import annotations

import csv
import dataclasses
import io as _text_io
import math
from os import PathLike
from pathlib import Path
from typing import Any, Sequence

import jax
import numpy as np

from sewer_jax.config import DEFECT_CLASSES, Config, ReportConfig
from sewer_jax.geometry import WallGrid
from sewer_jax.io import atomic_write_text, json_text
from sewer_jax.report.codes import Geometry, assign_codes
from sewer_jax.segment.cleanup import row_bands
from sewer_jax.segment.objects import (THIN_CLASSES, ObjectRule, class_objects, connected_objects,
                                      sure_enough)
from sewer_jax.synth.wall.spec import CLASS_NAMES

NOT_ANNOTATED = 255

#: SPEC §6 columns, in order, then the extras this module adds.
SPEC_COLUMNS = ("id", "class", "code_en13508", "code_pacp", "z_start_m", "z_end_m", "length_m",
                "clock_from", "clock_to", "area_cm2", "continuous", "confidence")
EXTRA_COLUMNS = ("at_joint", "clock_from_deg", "clock_to_deg", "description", "crack_width_mm",
                 "row_start", "row_end", "col_start", "col_span")
OBSERVATIONS_FORMAT = "sewer-jax/observations@1"


@dataclasses.dataclass(frozen=True)
class Observation:
    """One object of one class (SPEC §6); pixel fields locate it in the mosaic.

    ``row_start..row_end`` (inclusive) are its mosaic rows; its columns are ``col_start``,
    ``col_start + 1``, … ``col_span`` of them, modulo ``cols`` (the span may run over the seam).
    """

    id: int
    class_name: str
    code_en13508: str
    code_pacp: str
    z_start_m: float
    z_end_m: float
    length_m: float
    clock_from: int
    clock_to: int
    area_cm2: float
    continuous: bool
    confidence: float | None
    at_joint: bool
    clock_from_deg: float
    clock_to_deg: float
    description: str
    crack_width_mm: float | None
    row_start: int
    row_end: int
    col_start: int
    col_span: int

    def as_record(self) -> dict[str, Any]:
        """The SPEC §6 columns (``class`` for ``class_name``) followed by the extras."""
        record = dataclasses.asdict(self)
        record["class"] = record.pop("class_name")
        return {key: record[key] for key in (*SPEC_COLUMNS, *EXTRA_COLUMNS)}


# ---------------------------------------------------------------------- clean-up, components
def wrap_components(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected components of a bool map whose column ``cols−1`` neighbours column 0.

    Returns ``(ids int32 [R, C], n)``: 0 = background, objects ``1..n``
    (:func:`sewer_jax.segment.objects.connected_objects`).
    """
    return connected_objects(mask, wrap=True)


# ---------------------------------------------------------------------- measuring one object
def occupied_arc(columns: np.ndarray, cols: int) -> tuple[int, int]:
    """``(start column, span)`` of the shortest clockwise arc holding every column given.

    The arc is the complement of the largest circular gap; ``span == cols`` when none.
    """
    occupied = np.zeros(cols, bool)
    occupied[columns] = True
    taken = np.flatnonzero(occupied)
    if taken.size == cols:
        return 0, cols
    gaps = np.diff(np.concatenate([taken, taken[:1] + cols])) - 1  # gap after each taken col
    widest = int(np.argmax(gaps))
    start = int(taken[(widest + 1) % taken.size])
    return start, cols - int(gaps[widest])


def _skeleton_length_px(crop: np.ndarray) -> float:
    """Length of the skeleton of ``crop`` in pixels: its links, a diagonal one √2 long (a
    pixel count would make a crack at 45° look √2 times wider), plus the pixel it ends in."""
    from skimage.morphology import skeletonize

    s = skeletonize(crop)
    straight = np.count_nonzero(s[:, 1:] & s[:, :-1]) + np.count_nonzero(s[1:] & s[:-1])
    # A diagonal neighbour joined through an orthogonal one as well is no link of its own.
    diagonal = (np.count_nonzero(s[1:, 1:] & s[:-1, :-1] & ~s[1:, :-1] & ~s[:-1, 1:])
                + np.count_nonzero(s[1:, :-1] & s[:-1, 1:] & ~s[1:, 1:] & ~s[:-1, :-1]))
    return max(1.0, straight + math.sqrt(2.0) * diagonal + 1.0)


def clock_hours(theta_rad: np.ndarray) -> np.ndarray:
    """Nearest whole clock hour, 1–12 (SPEC §1; 12 for 0); a half hour rounds clockwise.

    In NumPy float64, and the hours rounded to 1e-9 first: a column at an exact half hour
    comes out a hair below it in float32 (5:30 read 5) and sometimes in float64 too."""
    hours = np.round(np.mod(np.degrees(np.asarray(theta_rad, np.float64)), 360.0) / 30.0, 9)
    hours = np.floor(hours + 0.5) % 12
    return np.where(hours == 0, 12, hours).astype(int)


@dataclasses.dataclass(frozen=True)
class _Measured:
    class_name: str
    row_start: int
    row_end: int
    col_start: int
    col_span: int
    area_px: int
    confidence: float | None
    z_arc_correlation: float
    crack_width_mm: float | None
    sure: bool = True  # reaches its class's minimum confidence (or it is not known)


def _measure(class_name: str, rows: np.ndarray, cols_: np.ndarray, conf: np.ndarray | None,
             grid: WallGrid) -> _Measured:
    start, span = occupied_arc(cols_, grid.cols)
    along = (cols_ - start) % grid.cols  # column offset within the arc: unwrapped
    row_start, row_end = int(rows.min()), int(rows.max())
    correlation = 0.0
    if np.ptp(rows) > 0 and np.ptp(along) > 0:
        correlation = float(np.corrcoef(rows, along)[0, 1])
    width_mm = None
    if class_name in THIN_CLASSES:
        crop = np.zeros((row_end - row_start + 1, span), bool)
        crop[rows - row_start, along] = True
        width_mm = rows.size / _skeleton_length_px(crop) * grid.mm_per_px
    return _Measured(class_name=class_name, row_start=row_start, row_end=row_end,
                     col_start=start, col_span=span, area_px=int(rows.size),
                     confidence=None if conf is None else float(conf.mean()),
                     z_arc_correlation=correlation, crack_width_mm=width_mm)


def _objects_of_class(class_index: int, labels: np.ndarray, confidence: np.ndarray | None,
                      grid: WallGrid, cfg: ReportConfig) -> list[_Measured]:
    """Clean-up, components and measures of one class, band by band (only rows it occupies:
    a long pipe is mostly background for every class)."""
    name = CLASS_NAMES[class_index]
    mask = labels == class_index
    rule = ObjectRule.for_class(name, cfg, grid.mm_per_px)
    every = dataclasses.replace(rule, min_confidence=0.0)  # the unsure are split off after
    measured = []
    for r0, r1 in row_bands(mask.any(axis=1), rule.reach_px):
        ids, count = class_objects(mask[r0:r1], every)
        rows, cols_ = np.nonzero(ids)
        object_of = ids[rows, cols_]
        order = np.argsort(object_of, kind="stable")
        rows, cols_, object_of = rows[order] + r0, cols_[order], object_of[order]
        bounds = np.searchsorted(object_of, np.arange(1, count + 2))
        conf = None if confidence is None else as_probability(confidence[rows, cols_])
        for k in range(count):
            lo, hi = bounds[k], bounds[k + 1]
            object_conf = None if conf is None else conf[lo:hi]
            sure = object_conf is None or bool(sure_enough(
                np.sum(object_conf, dtype=np.float64), hi - lo, rule.min_confidence))
            measured.append(dataclasses.replace(
                _measure(name, rows[lo:hi], cols_[lo:hi], object_conf, grid), sure=sure))
    return measured


# ---------------------------------------------------------------------- observations
def report_config(config: Config | ReportConfig | None) -> ReportConfig:
    """The ``report`` section from a whole Config, the section itself, or the defaults."""
    if config is None:
        return ReportConfig()
    return config.report if isinstance(config, Config) else config


def is_stored_map(confidence: np.ndarray) -> bool:
    """Whether ``confidence`` is a stored map (``confidence.png``: unsigned integers, value
    over the type's largest) rather than probabilities."""
    return np.issubdtype(np.asarray(confidence).dtype, np.unsignedinteger)


def as_probability(confidence: np.ndarray) -> np.ndarray:
    """Float32 confidence in [0, 1]: a stored map's integers (:func:`is_stored_map`) scaled,
    anything else as float32."""
    confidence = np.asarray(confidence)
    if is_stored_map(confidence):
        return confidence.astype(np.float32) / np.float32(np.iinfo(confidence.dtype).max)
    return confidence.astype(np.float32, copy=False)


def _check_inputs(labels: np.ndarray, confidence: np.ndarray | None, grid: WallGrid) -> None:
    if labels.ndim != 2 or labels.dtype != np.uint8:
        raise ValueError(f"labels must be a uint8 [rows, cols] map, got {labels.dtype} "
                         f"{labels.shape}")
    if labels.shape != (grid.rows, grid.cols):
        raise ValueError(f"labels of shape {labels.shape} do not match the grid "
                         f"({grid.rows} x {grid.cols})")
    if confidence is not None and confidence.shape != labels.shape:
        raise ValueError(f"confidence of shape {confidence.shape} does not match the labels "
                         f"{labels.shape}")
    if confidence is not None and is_stored_map(confidence):
        return  # in range by its type
    if confidence is not None and not np.all((confidence >= 0.0) & (confidence <= 1.0)):
        raise ValueError("confidence must be a probability in [0, 1] at every pixel (no NaN); "
                         f"got values from {np.nanmin(confidence)!r} to "
                         f"{np.nanmax(confidence)!r}" + (", and NaN" if np.isnan(confidence).any()
                                                          else ""))


def _wall_positions(measured: Sequence[_Measured], grid: WallGrid
                    ) -> tuple[np.ndarray, np.ndarray]:
    """``z [n, 2]`` (outer edges of the first and last rows, m) and ``theta [n, 2]`` (clock
    angles of the first and last columns, rad; 0 for a full ring) of every object, from the
    grid in one vectorised call each, in float64: float32 is off by micrometres 100 m down the
    pipe and puts a column at an exact half hour a hair anticlockwise of it."""
    rows = np.array([(m.row_start - 0.5, m.row_end + 0.5) for m in measured], np.float64)
    cols = np.array([(m.col_start, m.col_start + m.col_span - 1) for m in measured], np.float64)
    with jax.enable_x64(True):
        _, z = grid.coords_of(rows, np.zeros_like(rows))
        theta, _ = grid.coords_of(np.zeros_like(cols), cols)
        z, theta = np.asarray(z, np.float64), np.asarray(theta, np.float64)
    full_ring = np.array([m.col_span == grid.cols for m in measured])
    theta = np.where(full_ring[:, None], 0.0, theta)
    return z.reshape(-1, 2), theta.reshape(-1, 2)


def is_continuous_defect(class_name: str, length_m: float, cfg: ReportConfig) -> bool:
    """SPEC §6: a defect longer than ``cfg.continuous_m`` along the pipe is continuous; a long
    landmark (a manhole's opening, a connection met at a slant) is still one landmark."""
    return class_name in DEFECT_CLASSES and length_m > cfg.continuous_m


def _near_joint(z: np.ndarray, is_joint: np.ndarray, distance_m: float) -> np.ndarray:
    """Objects (not joints) whose z-range comes within ``distance_m`` of a joint's."""
    joints = z[is_joint]
    if joints.size == 0:
        return np.zeros(len(z), bool)
    gap = np.maximum(z[:, None, 0], joints[None, :, 0]) - np.minimum(z[:, None, 1],
                                                                     joints[None, :, 1])
    return (gap <= distance_m).any(axis=1) & ~is_joint


def extract_observations(labels: np.ndarray, confidence: np.ndarray | None, grid: WallGrid, *,
                         config: Config | ReportConfig | None = None) -> list[Observation]:
    """Every object of every class in ``labels`` (SPEC §5 indices), sorted along the pipe;
    not the defects left out for their confidence (:func:`split_observations`).

    Args:
        labels: ``uint8 [rows, cols]`` class per pixel on ``grid`` (255 = not annotated).
        confidence: ``float [rows, cols]`` segmentation confidence in ``[0, 1]``, or the
            stored ``uint8``/``uint16`` map (value over the type's largest), or None.
        grid: the label map's wall grid (e.g. from :func:`sewer_jax.io.read_mosaic`).
        config: the ``report`` section (or the whole :class:`~sewer_jax.config.Config`).

    Ids run 1, 2, … in order of ``z_start_m`` (then clock position).
    """
    return split_observations(labels, confidence, grid, config=config)[0]


def unsure_observations(labels: np.ndarray, confidence: np.ndarray | None, grid: WallGrid, *,
                        config: Config | ReportConfig | None = None) -> list[Observation]:
    """The defects :func:`extract_observations` leaves out (mean confidence below
    ``report.min_confidence``, of ``report.confidence_classes``): candidates an engineer may
    still want to look at (:func:`split_observations`)."""
    return split_observations(labels, confidence, grid, config=config)[1]


def split_observations(labels: np.ndarray, confidence: np.ndarray | None, grid: WallGrid, *,
                       config: Config | ReportConfig | None = None
                       ) -> tuple[list[Observation], list[Observation]]:
    """``(listed, unsure)``: every object measured once, then split by its class's minimum
    confidence, so each object is in exactly one list; each list is numbered 1, 2, … along
    the pipe. Without ``confidence`` nothing is unsure. Flags such as ``at_joint`` are read
    against every object, the unsure ones included."""
    labels = np.asarray(labels)
    if confidence is not None:
        confidence = np.asarray(confidence)
        if not is_stored_map(confidence):
            confidence = confidence.astype(np.float32, copy=False)
    _check_inputs(labels, confidence, grid)
    cfg = report_config(config)
    measured = [m for index in range(1, len(CLASS_NAMES))
                for m in _objects_of_class(index, labels, confidence, grid, cfg)]
    if not measured:
        return [], []
    z, theta = _wall_positions(measured, grid)
    hours = clock_hours(theta)
    degrees = np.round(np.degrees(theta), 3) % 360.0  # rounded first: 359.9999 is 0, not 360
    at_joint = _near_joint(z, np.array([m.class_name == "joint" for m in measured]),
                           cfg.joint_distance_m)
    # The inspected length's ends: outer edges of the map's first and last rows.
    z_first = float(grid.z0_m) - grid.m_per_px / 2
    z_last = z_first + grid.rows * grid.m_per_px
    drafts = []
    for k, m in enumerate(measured):
        z_start, z_end = float(z[k, 0]), float(z[k, 1])
        area_cm2 = m.area_px * grid.mm_per_px ** 2 / 100.0
        geometry = Geometry(
            length_m=z_end - z_start, arc_m=m.col_span * grid.mm_per_px / 1000.0,
            arc_from_deg=float(degrees[k, 0]), arc_to_deg=float(degrees[k, 1]),
            full_ring=m.col_span == grid.cols, area_cm2=area_cm2, at_joint=bool(at_joint[k]),
            nearer_start=(z_start + z_end) / 2 - z_first < z_last - (z_start + z_end) / 2,
            z_arc_correlation=m.z_arc_correlation, crack_width_mm=m.crack_width_mm)
        codes = assign_codes(m.class_name, geometry)
        drafts.append(dict(
            class_name=m.class_name, code_en13508=codes.en13508, code_pacp=codes.pacp,
            z_start_m=z_start, z_end_m=z_end, length_m=z_end - z_start,
            clock_from=int(hours[k, 0]), clock_to=int(hours[k, 1]), area_cm2=area_cm2,
            continuous=is_continuous_defect(m.class_name, z_end - z_start, cfg),
            confidence=m.confidence,
            at_joint=bool(at_joint[k]), clock_from_deg=float(degrees[k, 0]),
            clock_to_deg=float(degrees[k, 1]), description=codes.description,
            crack_width_mm=m.crack_width_mm, row_start=m.row_start, row_end=m.row_end,
            col_start=m.col_start, col_span=m.col_span))

    def numbered(chosen: list[dict]) -> list[Observation]:
        chosen.sort(key=lambda d: (d["z_start_m"], d["clock_from_deg"], d["class_name"]))
        return [Observation(id=k + 1, **d) for k, d in enumerate(chosen)]

    return (numbered([d for d, m in zip(drafts, measured) if m.sure]),
            numbered([d for d, m in zip(drafts, measured) if not m.sure]))


# ---------------------------------------------------------------------- writing
def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.4f}"
    return str(value)


def observations_csv(observations: Sequence[Observation]) -> str:
    """The CSV text: SPEC §6 columns first, then the extras; empty cells for unknowns."""
    buffer = _text_io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow((*SPEC_COLUMNS, *EXTRA_COLUMNS))
    for obs in observations:
        writer.writerow(_csv_value(v) for v in obs.as_record().values())
    return buffer.getvalue()


def write_observations(out_dir: str | PathLike, observations: Sequence[Observation], *,
                       grid: WallGrid | None = None,
                       unsure: Sequence[Observation] | None = None,
                       min_confidence: float | None = None) -> tuple[Path, Path]:
    """Write ``observations.csv`` and ``observations.json`` (atomically) to ``out_dir``.

    The JSON holds ``{"format", "columns", "grid"?, "observations": [...], "unsure"?,
    "min_confidence"?}`` with the same records as the CSV (null for unknowns); ``grid`` (the
    label map's sidecar keys) is recorded when given, so the pixel fields can be read back
    against the mosaic; ``unsure`` (:func:`split_observations`: numbered on their own) when
    given, with the threshold that left them out.
    """
    out_dir = Path(out_dir)
    document: dict[str, Any] = {"format": OBSERVATIONS_FORMAT,
                                "columns": [*SPEC_COLUMNS, *EXTRA_COLUMNS]}
    if grid is not None:
        document["grid"] = grid.to_sidecar(grid.diameter_mm)
    document["observations"] = [obs.as_record() for obs in observations]
    if unsure is not None:
        document["unsure"] = [obs.as_record() for obs in unsure]
        document["min_confidence"] = min_confidence
    # Both texts first: a value JSON refuses must not leave a new CSV beside an old JSON.
    csv_text, document_text = observations_csv(observations), json_text(document)
    csv_path = atomic_write_text(out_dir / "observations.csv", csv_text)
    json_path = atomic_write_text(out_dir / "observations.json", document_text)
    return csv_path, json_path
