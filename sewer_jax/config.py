"""Typed, frozen configuration: one dataclass per stage section, one root :class:`Config`.

Values come from the defaults, then a YAML file (``configs/default.yaml`` documents every key),
then ``--set section.key=value`` overrides. Types and constraints are declared once, on the
dataclass fields (annotations plus :func:`option` metadata); validation is generic, so adding
a stage is adding a :class:`Section` subclass and a field of :class:`Config` — nothing else.

Every problem is a :class:`ConfigError` naming the file (or ``--set``) and ``section.key``.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import math
import re
import types
import typing
from os import PathLike
from pathlib import Path
from typing import Any, Literal, Mapping, Sequence, Union

import yaml

from sewer_jax.errors import ConfigError

OVERRIDE_SOURCE = "--set"


# ---------------------------------------------------------------------- declaring options
def option(default: Any, doc: str, *, gt: float | None = None, ge: float | None = None,
           lt: float | None = None, le: float | None = None, odd: bool = False) -> Any:
    """A config field: its default, a one-line doc (with units) and optional numeric bounds
    (``odd``: an integer that must be odd, e.g. a square element centred on its pixel).

    Bounds apply to numbers and to each number of a tuple; ``None`` values are not checked.
    """
    bounds = {name: v for name, v in (("gt", gt), ("ge", ge), ("lt", lt), ("le", le))
              if v is not None}
    return dataclasses.field(default=default, metadata={"doc": doc, "bounds": bounds,
                                                        "odd": odd})


_BOUND_CHECKS = {"gt": (lambda v, b: v > b, ">"), "ge": (lambda v, b: v >= b, ">="),
                 "lt": (lambda v, b: v < b, "<"), "le": (lambda v, b: v <= b, "<=")}


class _Invalid(Exception):
    """A value does not fit a field; the message is completed with the key by the caller."""


def _describe(tp: Any) -> str:
    """A readable name for an annotation: ``int``, ``tuple[float, float]``, ``one of 'a', 'b'``."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin in (Union, types.UnionType):
        return " or ".join("null" if a is type(None) else _describe(a) for a in args)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)} ({', '.join(_describe(a) for a in args)})"
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any) -> Any:
    """``value`` checked against annotation ``tp`` and normalised (int → float, list → tuple)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):
            return value
    elif origin in (Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        for arm in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arm)
            except _Invalid:
                pass
    elif origin is tuple:
        if isinstance(value, (list, tuple)):
            arms = [args[0]] * len(value) if args[1:] == (Ellipsis,) else list(args)
            if len(arms) == len(value):
                try:
                    return tuple(_coerce(v, a) for v, a in zip(value, arms))
                except _Invalid:
                    pass  # report the whole value against the whole type
    elif tp is bool:
        if isinstance(value, bool):
            return value
    elif tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool) \
                and math.isfinite(value):
            return float(value)
    elif tp is str:
        if isinstance(value, str):
            return value
    else:
        raise TypeError(f"config fields cannot have type {tp!r}")
    raise _Invalid(f"expected {_describe(tp)}, got {type(value).__name__} {value!r}")


def _check_bounds(value: Any, bounds: Mapping[str, float]) -> None:
    numbers = value if isinstance(value, tuple) else (value,)
    for number in numbers:
        if isinstance(number, bool) or not isinstance(number, (int, float)):
            continue
        for name, bound in bounds.items():
            check, symbol = _BOUND_CHECKS[name]
            if not check(number, bound):
                raise _Invalid(f"must be {symbol} {bound!r}, got {value!r}")


@functools.cache
def _field_types(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


class Section:
    """Base of every config section: validates and normalises its fields on construction.

    A bad value raises :class:`ConfigError` with ``key`` = the field name; :func:`load_config`
    prefixes the section and adds the file.
    """

    def __post_init__(self) -> None:
        types_ = _field_types(type(self))
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            try:
                value = _coerce(getattr(self, f.name), types_[f.name])
                _check_bounds(value, f.metadata.get("bounds", {}))
                if f.metadata.get("odd") and value % 2 == 0:
                    raise _Invalid(f"must be odd (a square centred on its pixel), got {value!r}")
            except _Invalid as err:
                raise ConfigError(str(err), key=f.name) from None
            object.__setattr__(self, f.name, value)
        self._check_together()

    def _check_together(self) -> None:
        """Checks that involve several fields (ConfigError with the key to blame)."""


# ---------------------------------------------------------------------- the sections
@dataclasses.dataclass(frozen=True)
class UnrollConfig(Section):
    """Unrolling fisheye frames onto the pipe wall (SPEC §2)."""

    cols: int = option(1200, "columns around the circumference (pixels are square: "
                             "mm_per_px = pi * diameter_mm / cols; at most 20000, beyond "
                             "what any fisheye resolves)", gt=0, le=20000)
    lookahead_m: float = option(0.05, "metres ahead of the camera where each frame's band of "
                                      "the plain mosaic starts (where the wall is sharpest)",
                                ge=0)
    lookahead_auto: bool = option(True, "move the bands further ahead where the sensor crops "
                                         "the image circle (16:9), to where every frame sees "
                                         "the wall all round, so the crown and invert are not "
                                         "left black")
    theta0_deg: float = option(0.0, "clock angle of column 0 in degrees (0 = crown, clockwise "
                                    "looking along the pipe)")
    batch_frames: int = option(8, "frames unrolled per jitted vmap batch (memory vs speed; "
                                  "at most 256)", gt=0, le=256)
    interpolation_margin_px: float = option(1.0, "pixels at the edge of the image circle "
                                                 "treated as invalid (bilinear interpolation "
                                                 "needs a neighbour)", ge=0)


@dataclasses.dataclass(frozen=True)
class StitchConfig(Section):
    """Stitching frames into the pipe mosaic (SPEC §4)."""

    section_m: float = option(25.0, "mosaics longer than this many metres are written in "
                                    "sections (mosaic-000.png, ...)", gt=0)
    lighting: bool = option(True, "remove each frame's lighting falloff before stitching "
                                  "(per-column robust linear fit, the paper's step 1)")
    seam: bool = option(True, "cut consecutive frames along the optimal (dynamic programming) "
                              "seam instead of a straight row")
    poisson: bool = option(True, "Poisson-blend a thin band around each seam")
    overlap_px: int = option(12, "rows each frame extends beyond its band on either side; "
                                 "the seam is searched in these 2 * overlap_px rows", gt=1)
    light_sigma_px: float = option(8.0, "Gaussian low-pass (pixels) before the lighting fit; "
                                        "strong, so spots and joints barely move the fit", gt=0)
    light_keep: float = option(0.7, "fraction of each column's pixels (smallest residuals) "
                                    "kept by every refit of the robust lighting line",
                               gt=0, le=1)
    light_iterations: int = option(3, "refits of the lighting line, trimming the largest "
                                      "residuals each time", gt=0)
    light_degree: int = option(1, "degree of the per-column lighting fit along the pipe "
                                  "(1 = the paper's line; 2 also takes the falloff's "
                                  "curvature)", ge=1, le=3)
    seam_alpha: float = option(1.0, "seam cost weight of the grey difference |I_n - I_n+1|/255",
                               ge=0)
    seam_beta: float = option(0.5, "seam cost weight of the squared row jump between "
                                   "neighbouring columns (divided by the overlap height)", ge=0)
    poisson_band_px: int = option(4, "rows on each side of the seam solved by Poisson blending",
                                  gt=0)
    poisson_iterations: int = option(25, "conjugate-gradient iterations of the Poisson solve "
                                            "(25: within 0.05 grey levels of converged for "
                                            "a 30-level step along a smooth seam; a jagged "
                                            "seam or a larger step needs more)",
                                     gt=0)

    def _check_together(self) -> None:
        if self.poisson and self.poisson_band_px + 1 > self.overlap_px:
            raise ConfigError(f"must be below overlap_px ({self.overlap_px}): the blended band "
                              f"on either side of the seam must fit inside the "
                              f"{2 * self.overlap_px} overlap rows, got {self.poisson_band_px}",
                              key="poisson_band_px", related=("overlap_px", "poisson"))


@dataclasses.dataclass(frozen=True)
class TrackingConfig(Section):
    """Camera pose estimation: features, pairwise poses with RANSAC, the global chain."""

    detector: Literal["orb", "sift"] = option("orb", "keypoint detector on the provisional "
                                                     "unroll (chosen by benchmarks/features.py)")
    max_features: int = option(3000, "keypoints kept per frame (strongest first)", gt=0)
    max_matches: int = option(400, "match slots per frame pair (static shape of the solvers)",
                              gt=0)
    pair_inlier_mm: float = option(1.5, "RANSAC: a match fits a pair's poses when its two wall "
                                        "points are this close (mm on the wall)", gt=0)
    ransac_hypotheses: int = option(128, "RANSAC: minimal subsets fitted per pair", gt=0)
    pair_second_opinion: bool = option(
        True, "RANSAC: a winner that puts min_inliers matches behind the wall has taken a "
              "body in front of it (a root) for the wall; those matches are refitted alone and "
              "the refit kept if it needs no hole and fits the odometer's step better")
    pair_second_opinion_margin: float = option(
        0.1, "RANSAC: ... better by more than this fraction of the odometer's step (a true step "
             "strays by a few per cent; a body taken for the wall is off by far more)", ge=0)
    pair_start_tilt_deg: float = option(3.0, "pair fits: weak pull of both cameras' tilts "
                                             "towards the axis (deg; 0 = none)", ge=0)
    pair_start_lateral: float = option(0.1, "pair fits: weak pull of the lateral position "
                                            "towards the axis (fraction of the radius; 0 = "
                                            "none)", ge=0)
    robust_scale_mm: float = option(1.0, "global chain: scale of the Cauchy loss in its last "
                                         "round (mm; 2-3x an inlier's residual noise)", gt=0)
    min_inliers: int = option(12, "pairs with fewer inlier matches are weak: their frames are "
                                  "bridged from the neighbours and flagged (at least RANSAC's "
                                  "8-match subset: fewer cannot pin a pair's 10 unknowns)",
                              ge=8)  # PairConfig.sample_size (tests/test_config.py checks)
    chain_rounds: int = option(4, "global chain: robust reweighting rounds", gt=0)
    weak_prior_weight: float = option(1.0, "global chain: how firmly a weak pair (fewer than "
                                           "min_inliers) keeps its starting relative pose (1: "
                                           "a millimetre of wall motion costs as much as a "
                                           "millimetre of match residual)", ge=0)
    still_prior_weight: float = option(100.0, "global chain: how firmly a still pair (the "
                                              "robot stood, a duplicate frame) keeps its two "
                                              "frames at one pose, as weak_prior_weight", ge=0)
    bridge_sigma_mm: float = option(10.0, "global chain: the uncertainty reported for a "
                                          "weak pair's relative pose, which the odometer's "
                                          "guess bridges (mm of wall motion per component: "
                                          "how far a slip may put it off)", gt=0)
    min_shift_px: float = option(3.0, "matching: motions below this many detection-unroll "
                                      "pixels are fixed patterns, not the wall (3 px = 4.7 mm "
                                      "for DN300 at a 1000-px circle, 7.5 mm at 640 px: "
                                      "scale_to_camera; keep it below a wheel slip)", gt=0)
    still_grey: float = option(3.0, "frame pairs whose unrolls differ by less than this median "
                                    "grey level are still (a stop, a duplicate): no motion",
                               ge=0)
    guided_px: float = option(4.0, "matching: search radius of the pose-guided round, which "
                                   "looks for the features of sparsely matched clock sectors "
                                   "where the pair's pose puts them (detection-unroll pixels; "
                                   "0 = off)", ge=0)
    prior_px: float = option(8.0, "matching: search radius around where the axis and the "
                                  "odometer's spacing put a pair's features, for pairs whose "
                                  "own matches are too few for its pose or fewer than 48 "
                                  "(detection-unroll pixels; 0 = off)", ge=0)
    glint_incidence_deg: float = option(20.0, "matching: where the flash meets the wall "
                                              "within this angle of its normal, keypoints do "
                                              "not vote for the motion and matches stay out of "
                                              "the pose solves (its highlights on glossy walls "
                                              "move with the camera; 20 = 55 mm for DN300; "
                                              "0 = off)", ge=0, lt=90)
    plane_polish_px: float = option(1.0, "matching: each accepted match is correlated once "
                                         "more within this radius with a brightness plane "
                                         "taken out of both patches of the log-brightness "
                                         "unrolls, so the flash falloff's tilt does not "
                                         "pull it (detection-unroll pixels; 0 = off)", ge=0)
    polish_blur_px: float = option(1.0, "matching: Gaussian sigma of the frame before the "
                                        "polish's log unroll, less than the rounds' 1.5: "
                                        "the polish moves a match by a pixel at most and a "
                                        "sharper patch locates it better (fisheye pixels "
                                        "of a 1000-px circle, see scale_to_camera; 0 = not "
                                        "blurred)", ge=0)
    scale_to_camera: bool = option(True, "matching: the detection unroll's columns and the "
                                         "blurs follow the camera's resolution (tuned on a "
                                         "1000-px image circle over 185 deg: a smaller one "
                                         "unrolls coarser, so each column spans as many "
                                         "fisheye pixels; a larger one keeps the columns and "
                                         "blurs more); false: as for that circle")
    smooth_lateral_mm: float = option(0.1, "global chain: motion prior, the sigma of the "
                                           "second difference of the camera's lateral "
                                           "position over three frames (mm at 5 cm "
                                           "spacing, scaled by the spacing squared; weighed "
                                           "against the matches' own noise; 0 = off)", ge=0)
    smooth_tilt_deg: float = option(0.04, "global chain: motion prior on the viewing "
                                          "direction, as smooth_lateral_mm (degrees)", ge=0)
    smooth_roll_deg: float = option(0.02, "global chain: motion prior on the roll, as "
                                          "smooth_lateral_mm (degrees)", ge=0)
    smooth_outlier_sigma: float = option(3.0, "global chain: a second difference beyond about "
                                              "this many sigma is a jolt (a bump, a joint's "
                                              "step) that the motion prior lets go (Cauchy)",
                                         gt=0)
    calibrate_noise: bool = option(True, "global chain: weigh the matches by their effective "
                                         "noise, from how each frame's two pairs disagree on "
                                         "its tilts and lateral position (errors a pair's "
                                         "matches share do not average out); scales the "
                                         "motion prior's say and the reported uncertainties")
    odometry_tolerance: float = option(0.5, "flag a frame whose estimated step differs from "
                                            "the odometer's spacing by more than this fraction "
                                            "of it (slip, skipped frame)", gt=0)

    def _check_together(self) -> None:
        if self.max_matches < self.min_inliers:
            raise ConfigError(f"must be at least min_inliers ({self.min_inliers}): a pair "
                              f"holds at most max_matches matches, so with fewer slots every "
                              f"pair would be weak, got {self.max_matches}", key="max_matches",
                              related=("min_inliers",))


#: the classes an opening may absorb (sewer_jax.segment.cleanup): not the openings themselves
AbsorbableClass = Literal["residue", "crack", "root", "obstacle", "spalling", "joint"]
#: the classes that form objects (every class but background)
ObjectClass = Literal["joint", "connection", "residue", "crack", "root", "obstacle", "spalling",
                      "shaft"]
#: the defect classes (the rest of the object classes are structures: joint, connection, shaft)
DEFECT_CLASSES = ("residue", "crack", "root", "obstacle", "spalling")


@dataclasses.dataclass(frozen=True)
class ReportConfig(Section):
    """Observations (objects in the label map) and the HTML inspection report (SPEC §6)."""

    opening_px: int = option(3, "square opening (erode, then dilate) applied to each area "
                                "class before objects are counted, removing specks (px, odd; "
                                "1 = off; cracks are thinner than it and are only closed)",
                             ge=1, odd=True)
    closing_px: int = option(3, "square closing applied to every class, joining fragments of "
                                "one object a pixel or two apart (px, odd; 1 = off)",
                             ge=1, odd=True)
    min_area_cm2: float = option(1.0, "objects smaller than this wall area are dropped (cm2)",
                                 ge=0)
    min_confidence: float = option(
        0.5, "objects of confidence_classes whose mean segmentation confidence is below this "
             "are not listed (0 = every object; a label map without its confidence: every "
             "object)", ge=0, le=1)
    confidence_classes: tuple[ObjectClass, ...] = option(
        DEFECT_CLASSES, "the classes min_confidence applies to (default: the defects; joints, "
                        "connections and shafts are the landmarks the report places defects by)")
    group_distance_m: float = option(0.02, "pixels of one class closer than this are one "
                                           "object (m; pieces of a connection cut by a root, "
                                           "strands of one root, a broken crack)", ge=0)
    shaft_group_distance_m: float = option(
        0.30, "shaft pixels closer than this are one object (m): a manhole is one start or "
              "end node however the network breaks up the edge of its opening", ge=0)
    continuous_m: float = option(0.30, "a defect longer than this along the pipe is a "
                                       "continuous defect (m; German practice: 0.30)", gt=0)
    joint_distance_m: float = option(0.05, "an observation this close to a joint along the "
                                           "pipe is flagged at_joint (m)", ge=0)
    thumbnail_px: int = option(160, "size of the longer side of each observation's "
                                    "thumbnail in report.html (px)", gt=0)
    thumbnail_margin_m: float = option(0.05, "wall shown around an observation in its "
                                             "thumbnail (m)", ge=0)
    mosaic_cols: int = option(400, "columns of the mosaic as shown in report.html (the "
                                   "mosaic is shrunk by a whole factor to about this)", gt=0)
    tile_rows: int = option(1024, "report.html embeds the mosaic as tiles of this many "
                                  "displayed rows (long pipes load and scroll smoothly)", gt=0)
    jpeg_quality: int = option(80, "JPEG quality of the mosaic tiles and thumbnails", ge=1,
                               le=100)


@dataclasses.dataclass(frozen=True)
class TrainConfig(Section):
    """Training the segmentation network (FRRN) on a SPEC §7 dataset: sewer-jax train."""

    dataset: str | tuple[str, ...] = option(
        "", "dataset folder (SPEC §7), or a list of them read as one; trains on their train/, "
            "evaluates on their val/")
    out: str = option("runs/frrn", "run folder: checkpoints/, metrics.jsonl, model.frrn")
    steps: int = option(20000, "optimiser steps in all (a resumed run continues to this)",
                        gt=0)
    batch_size: int = option(2, "images per step", gt=0)
    learning_rate: float = option(1e-4, "Adam learning rate (the paper's)", gt=0)
    warmup_steps: int = option(
        0, "the learning rate ramps linearly from learning_rate / warmup_steps to "
           "learning_rate over a run's first steps (fine-tuning: fresh Adam moments make every "
           "first step full-size, whatever the gradient's scale; 0 = no ramp)", ge=0)
    decay_steps: int = option(
        0, "over a run's last steps the learning rate falls along a cosine to decay_to times "
           "itself (a final phase of small steps settles the weights the constant rate keeps "
           "moving; 0 = constant to the end)", ge=0)
    decay_to: float = option(0.1, "the learning rate at a run's last step, as a fraction of "
                                  "learning_rate (with decay_steps)", ge=0, le=1)
    loss: Literal["bootstrapped", "cross_entropy"] = option(
        "bootstrapped", "bootstrapped: mean cross-entropy of each image's hardest pixels")
    bootstrap_fraction: float = option(0.10, "fraction of pixels per image the bootstrapped "
                                             "loss keeps (the paper's 10 %)", gt=0, le=1)
    size: tuple[int, int] = option((256, 512), "network input rows, cols (multiples of 16, "
                                               "rows = cols / 2 like the 600 × 1200 chunks, "
                                               "which are resized to this)", gt=0)
    wrap: bool = option(True, "circular padding around the pipe in every convolution")
    per_image_statistics: bool = option(
        True, "batch norm normalises each image by its own statistics, in training and "
              "inference (false: by the batch's, and by running averages in inference)")
    base_filters: int = option(24, "FRRN filters at the first level of the pooling stream",
                               gt=0)
    residual_filters: int = option(16, "FRRN channels of the full-resolution residual "
                                       "stream", gt=0)
    frrus_per_level: int = option(3, "FRRUs per resolution level", gt=0)
    repeat_threshold: float = option(
        0.0, "repeat-factor sampling: chunks holding a class found in fewer than this fraction "
             "of the train chunks are drawn sqrt(threshold / fraction) times as often "
             "(0 = every chunk alike)", ge=0, le=1)
    seed: int = option(0, "seed of the initial weights and of the data order and flips",
                       ge=0)
    init_from: str = option("", "start from this model.frrn's weights instead of random ones "
                                "(fine-tuning; 'shipped' = the bundled model); its architecture "
                                "must match; a run with checkpoints resumes from them instead")
    log_every: int = option(10, "steps per metrics.jsonl record and progress line", gt=0)
    checkpoint_every: int = option(200, "steps between checkpoints (and one at the end)",
                                   gt=0)
    keep_checkpoints: int = option(2, "newest checkpoints kept", gt=0)
    eval_every: int = option(1000, "steps between evaluations on the val split (0 = only "
                                   "at the last step)", ge=0)
    tensorboard: bool = option(False, "also write the metrics as TensorBoard scalars to "
                                      "OUT/tensorboard/ (pip install 'sewer-jax[tensorboard]')")

    @property
    def datasets(self) -> tuple[str, ...]:
        """The dataset folders, one or several (empty: none given)."""
        folders = (self.dataset,) if isinstance(self.dataset, str) else self.dataset
        return tuple(f for f in folders if f)


@dataclasses.dataclass(frozen=True)
class SegmentConfig(Section):
    """Segmenting mosaics with the trained FRRN (sewer-jax segment, evaluate-segmentation)."""

    chunk_rows: int = option(600, "mosaic rows per inference tile along the pipe (the "
                                  "training chunk's 600; a tile is the whole circumference)",
                             gt=0)
    overlap_rows: int = option(150, "rows shared by neighbouring tiles; each keeps its centre, "
                                    "so every pixel has overlap_rows/2 rows of context", ge=0)
    tiles_per_batch: int = option(4, "tiles (or dataset chunks) per jitted network call",
                                  gt=0)
    overlay_alpha: float = option(0.6, "opacity of the class colours in overlay.png", ge=0, le=1)
    seam_px: int = option(32, "evaluate-segmentation also scores the columns this close to the "
                              "seam (column 0 / cols-1) on their own (px; 0 = off)", ge=0)
    iou_threshold: float = option(0.3, "evaluate-segmentation: a predicted object detects a "
                                       "true one when their IoU is at least this", gt=0, le=1)
    objects: Literal["report", "components"] = option(
        "report", "evaluate-segmentation's objects: as the report forms its observations "
                  "(report.opening_px, closing_px, group_distance_m, shaft_group_distance_m, "
                  "min_area_cm2, min_confidence, confidence_classes; the truth grouped and "
                  "sized alike) or every 8-connected component")
    absorb_border_fraction: float = option(
        0.5, "a region of absorb_classes whose border is at least this fraction one opening "
             "class (connection, shaft) becomes that class (patches the network labels inside "
             "an opening; 0 = off)", ge=0, le=1)
    absorb_classes: tuple[AbsorbableClass, ...] = option(
        DEFECT_CLASSES, "the classes whose regions an opening may absorb")

    def _check_together(self) -> None:
        if self.overlap_rows >= self.chunk_rows:
            raise ConfigError(f"must be below chunk_rows ({self.chunk_rows}): tiles that share "
                              f"all their rows never advance, got {self.overlap_rows}",
                              key="overlap_rows", related=("chunk_rows",))


@dataclasses.dataclass(frozen=True)
class Config:
    """The whole configuration: one field per stage section."""

    unroll: UnrollConfig = dataclasses.field(default_factory=UnrollConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    stitch: StitchConfig = dataclasses.field(default_factory=StitchConfig)
    report: ReportConfig = dataclasses.field(default_factory=ReportConfig)
    segment: SegmentConfig = dataclasses.field(default_factory=SegmentConfig)
    train: TrainConfig = dataclasses.field(default_factory=TrainConfig)


def _sections() -> dict[str, type]:
    types_ = _field_types(Config)
    return {f.name: types_[f.name] for f in dataclasses.fields(Config)}


# ---------------------------------------------------------------------- loading
def _unknown(kind: str, name: str, known: Sequence[str]) -> str:
    message = f"unknown {kind} {name!r}; known: {', '.join(sorted(known))}"
    close = difflib.get_close_matches(name, known, n=1)
    return message + (f" (did you mean {close[0]!r}?)" if close else "")


class _Values:
    """Raw values per section, remembering where each came from (for error messages)."""

    def __init__(self) -> None:
        self.sections = _sections()
        self.values: dict[str, dict[str, Any]] = {name: {} for name in self.sections}
        self.sources: dict[tuple[str, str], str] = {}

    def check_section(self, section: str, source: str) -> None:
        if section not in self.sections:
            raise ConfigError(_unknown("section", section, list(self.sections)), file=source,
                              key=section)

    def set(self, section: str, key: str, value: Any, source: str) -> None:
        self.check_section(section, source)
        known = [f.name for f in dataclasses.fields(self.sections[section])]
        if key not in known:
            raise ConfigError(_unknown(f"key in section {section!r}:", key, known),
                              file=source, key=f"{section}.{key}")
        self.values[section][key] = value
        self.sources[(section, key)] = source

    def build(self) -> Config:
        built = {}
        for name, cls in self.sections.items():
            try:
                built[name] = cls(**self.values[name])
            except ConfigError as err:
                named = next((self.sources[(name, key)] for key in (err.key, *err.related)
                              if (name, key) in self.sources), None)
                raise ConfigError(err.message, file=named, key=f"{name}.{err.key}") from None
        return Config(**built)


class _Loader(yaml.SafeLoader):
    """YAML 1.1 reads ``1e-3`` (no dot) as a string; this loader reads it as a float. A key
    given twice in one mapping is an error (YAML would keep the last in silence)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            self.flatten_mapping(node)  # merge keys (<<) first, as SafeLoader does
        seen: set = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if not isinstance(key, (str, int, float, bool)):
                continue  # an unhashable key is the base class's own error
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    None, None, f"{key!r} is given twice", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?[0-9][0-9_]*(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789"))


def _parse_yaml(text: str) -> Any:
    return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass


def _read_yaml(path: Path) -> Mapping[str, Any]:
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("config file not found", file=source) from None
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read config file: {err}", file=source) from None
    try:
        data = _parse_yaml(text)
    except yaml.YAMLError as err:
        raise ConfigError(_yaml_problem(err), file=source) from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"expected a mapping of sections at the top level, got "
                          f"{type(data).__name__}", file=source)
    return data


def _yaml_problem(err: yaml.YAMLError) -> str:
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or str(err)
    if mark is None:
        return f"invalid YAML: {problem}"
    return f"invalid YAML at line {mark.line + 1}, column {mark.column + 1}: {problem}"


def _apply_file(values: _Values, path: Path) -> None:
    source = str(path)
    for section, block in _read_yaml(path).items():
        if block is None:  # "unroll:" with nothing under it
            block = {}
        values.check_section(str(section), source)
        if not isinstance(block, Mapping):
            raise ConfigError(f"expected a mapping of keys, got {type(block).__name__} "
                              f"{block!r}", file=source, key=str(section))
        for key, value in block.items():
            values.set(str(section), str(key), value, source)


def _apply_override(values: _Values, override: str) -> None:
    name, sep, text = override.partition("=")
    section, dot, key = name.strip().partition(".")
    if not sep or not dot or not section or not key:
        raise ConfigError(f"expected section.key=value, got {override!r}",
                          file=OVERRIDE_SOURCE)
    try:
        value = _parse_yaml(text)
    except yaml.YAMLError as err:
        raise ConfigError(_yaml_problem(err), file=OVERRIDE_SOURCE, key=name.strip()) from None
    values.set(section, key.strip(), value, OVERRIDE_SOURCE)


def load_config(path: str | PathLike | None = None, overrides: Sequence[str] = ()) -> Config:
    """Defaults, then the YAML file at ``path`` (if any), then ``section.key=value`` overrides.

    Override values are parsed as YAML (``unroll.cols=600`` is an int). A section or key may
    be omitted anywhere; an empty file is the defaults.
    """
    values = _Values()
    if path is not None:
        _apply_file(values, Path(path))
    if isinstance(overrides, str):
        overrides = [overrides]
    for override in overrides:
        _apply_override(values, override)
    return values.build()


# ---------------------------------------------------------------------- recording
def _plain(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """``{section: {key: value}}`` with plain YAML/JSON types (tuples become lists)."""
    return {f.name: {g.name: _plain(getattr(getattr(cfg, f.name), g.name))
                     for g in dataclasses.fields(getattr(cfg, f.name))}
            for f in dataclasses.fields(cfg)}


def _yaml_scalar(value: Any) -> str:
    """``value`` as one line of flow-style YAML (dumped inside a list, then unwrapped)."""
    text = yaml.safe_dump([value], default_flow_style=True, width=1 << 30).strip()
    return text[1:-1]


def _first_line(text: str | None) -> str:
    return (text or "").strip().splitlines()[0] if (text or "").strip() else ""


def dump_config_yaml(cfg: Config, *, comments: bool = True) -> str:
    """The configuration as YAML that :func:`load_config` reads back to ``cfg``.

    With ``comments``, each section and key is preceded by its one-line doc.
    """
    lines: list[str] = []
    for f in dataclasses.fields(cfg):
        section = getattr(cfg, f.name)
        if comments:
            lines.append(f"# {_first_line(type(section).__doc__)}")
        lines.append(f"{f.name}:")
        for g in dataclasses.fields(section):
            if comments and g.metadata.get("doc"):
                lines.append(f"  # {g.metadata['doc']}")
            lines.append(f"  {g.name}: {_yaml_scalar(_plain(getattr(section, g.name)))}")
        lines.append("")
    return "\n".join(lines)
