"""Segmenting a whole mosaic: overlapping chunks along the pipe, at the scale the model learnt.

**Scale.** The model was trained on 600 × 1200 chunks shrunk to 256 × 512 (the whole
circumference is 512 network columns). A mosaic of any length is therefore cut along the pipe
into tiles of ``tile_rows`` (600) rows × all columns, and every tile goes through exactly the
training pipeline (:mod:`sewer_jax.segment.data`): area resize to ``net_cols`` (512) columns and
``tile_rows · net_cols / cols`` rows (256; rounded to a multiple of the model's total stride),
YCbCr + local contrast normalisation, the network. The logits are then interpolated back to
the mosaic grid (bilinear; the column interpolation wraps round the pipe), and the label is
their argmax; the **confidence** is the winning class's softmax probability. A checkpoint
calibrated by :mod:`sewer_jax.segment.calibrate` adds its per-class ``logit_offsets`` (the
class priors) to the logits first.

**Along the pipe** tiles overlap by ``overlap_rows`` (150): each keeps only its centre
``tile_rows − overlap_rows`` rows, so every kept pixel has at least ``overlap_rows / 2`` rows
(32 network rows — as much as the normalisation window reaches) of real context on both
sides, and no pixel is decided at a tile edge. The mosaic's first and last rows get that
context mirrored (as ``numpy.pad(mode='symmetric')`` would; each tile gathers its own rows, so
a 100 m mosaic is never copied whole), and the last tile is padded the same way, so any length
works. **Around the pipe** there is no tiling at all: a tile is the whole
circumference, and the model's circular padding, the wrapped normalisation window and the
wrapped interpolation make column 0 and column ``cols − 1`` neighbours everywhere.

**Speed.** Tiles are batched (``batch`` per call, the last batch padded to the same static
shape); one jitted function runs normalisation, network, interpolation, softmax and argmax; a
background thread cuts and resizes the next batch meanwhile. A Flax NNX model is split into
its graph and weights, so the weights are arguments of the compiled function (not constants
folded into it), and evaluated in eval mode: with running batch-norm statistics, or with each
tile's own for a model trained with ``per_image_statistics`` (a tile is then segmented alike
whatever else is in its batch).

**Files** (:func:`segment_run`, SPEC §4–5): ``labels.png`` (class index per mosaic pixel) and
``overlay.png`` (the mosaic with the classes in their SPEC §5 colours, ``overlay_alpha`` over
each labelled pixel; background untouched) and ``confidence.png`` (``round(255 · confidence)``,
uint8, for the report), each with a SPEC §2 sidecar and in the mosaic's sections. A
sectioned mosaic is segmented **one section at a time** (two decoded at once: a tile at a
section's edge reaches into the next), each section's maps written once final and the
indexes last, so a 100 m pipe takes the memory of a 25 m one
(``benchmarks/segment_memory.py``); the clean-up streams too
(:class:`~sewer_jax.segment.cleanup.StreamedCleanup`; only a region of absorbable classes
still open at a section's end holds its rows back, so a defect running the whole pipe's
length is held whole), and the result is the whole mosaic's bit for bit.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import threading
import time
from collections import OrderedDict
from os import PathLike
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax import io
from sewer_jax.errors import InputError
from sewer_jax.geometry import WallGrid
from sewer_jax.segment.cleanup import OpeningCleanup, StreamedCleanup
from sewer_jax.segment.data import (DEFAULT_MIN_STD, DEFAULT_WINDOW, NET_SIZE, preprocess,
                                    prefetched, resize_image)
from sewer_jax.synth.wall.spec import CLASS_COLOURS, CLASS_NAMES

DEFAULT_TILE_ROWS = 600
DEFAULT_OVERLAP_ROWS = 150
DEFAULT_BATCH = 4
DEFAULT_OVERLAY_ALPHA = 0.6
_OVERLAY_BLOCK_ROWS = 4096


# ---------------------------------------------------------------------- the compiled stage
def _split_model(model) -> tuple[Any, Any]:
    """``(static part, weights)``: an NNX module's graph and state, or a callable and None.

    The static part is hashable and equal for models of one architecture, so every Segmenter
    of that architecture shares one compiled program per shape.
    """
    from flax import nnx

    if isinstance(model, nnx.Module):
        return nnx.split(model)
    return model, None


def _apply(static, weights, x: jax.Array) -> jax.Array:
    if weights is None:
        return static(x)
    from flax import nnx

    module = nnx.merge(static, weights)
    module.eval()  # inference statistics, whatever mode the caller left it in
    return module(x)


def _interpolation(out_len: int, in_len: int, start: int, count: int, *, wrap: bool
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bilinear taps ``(i0, i1, w1)`` for outputs ``start..start+count`` of an ``out_len``
    axis resampled from ``in_len`` samples (pixel centres aligned, as cv2.resize does)."""
    x = (np.arange(start, start + count) + 0.5) * (in_len / out_len) - 0.5
    if not wrap:
        x = np.clip(x, 0, in_len - 1)
    i0 = np.floor(x).astype(np.int32)
    w1 = (x - i0).astype(np.float32)
    i1 = i0 + 1
    if wrap:
        i0, i1 = i0 % in_len, i1 % in_len
    else:
        i1 = np.minimum(i1, in_len - 1)
    return i0, i1, w1


def _resample(values: jax.Array, taps, axis: int) -> jax.Array:
    i0, i1, w1 = (jnp.asarray(t) for t in taps)
    shape = [1] * values.ndim
    shape[axis] = -1
    w1 = w1.reshape(shape)
    return jnp.take(values, i0, axis=axis) * (1 - w1) + jnp.take(values, i1, axis=axis) * w1


@functools.partial(jax.jit, static_argnames=("static", "window", "min_std"))
def _network_logits(static, weights, tiles, *, window, min_std):
    return _apply(static, weights, preprocess(tiles, window, min_std)).astype(jnp.float32)


@functools.partial(jax.jit, static_argnames=("static", "window", "min_std", "out_size", "keep"))
def _segment_tiles(static, weights, offsets, tiles, *, window, min_std, out_size, keep):
    """Normalise, run the model, shift the class priors (``offsets``), interpolate the kept
    rows' logits to ``out_size``, decide."""
    logits = _network_logits(static, weights, tiles, window=window, min_std=min_std) + offsets
    net_rows, net_cols = logits.shape[1:3]
    rows = _interpolation(out_size[0], net_rows, keep[0], keep[1], wrap=False)
    cols = _interpolation(out_size[1], net_cols, 0, out_size[1], wrap=True)
    logits = _resample(_resample(logits, rows, axis=1), cols, axis=2)
    probabilities = jax.nn.softmax(logits, axis=-1)
    return jnp.argmax(logits, axis=-1).astype(jnp.uint8), jnp.max(probabilities, axis=-1)


class Segmenter:
    """A model with the segmentation pipeline compiled around it (reuse it across calls).

    ``model`` maps preprocessed ``float32 [B, H, W, 3]`` to logits ``[B, H, W, classes]``
    (an :class:`~sewer_jax.segment.frrn.FRRN` or any callable); ``total_stride`` (the model's
    attribute if it has one) is what network rows and columns must be multiples of. An NNX
    model's weights are taken when the Segmenter is made: make a new one after training more.
    ``logit_offsets`` (one per class) are added to the logits before the decision: the class
    priors of :mod:`sewer_jax.segment.calibrate` (None: no change).
    """

    def __init__(self, model, *, window: int = DEFAULT_WINDOW, min_std: float = DEFAULT_MIN_STD,
                 net_cols: int = NET_SIZE[1], logit_offsets: Sequence[float] | None = None):
        self.model = model
        self.total_stride = int(getattr(model, "total_stride", 1))
        if net_cols % self.total_stride:
            raise ValueError(f"net_cols={net_cols} is not a multiple of the model's total "
                             f"stride {self.total_stride}")
        self.net_cols = net_cols
        self.window, self.min_std = window, min_std
        self.logit_offsets = (None if logit_offsets is None
                              else np.asarray(logit_offsets, np.float32))
        self._static, self._weights = _split_model(model)

    def net_rows(self, rows: int, cols: int) -> int:
        """Network rows of a ``rows × cols`` tile: the training scale, stride-aligned."""
        s = self.total_stride
        return max(s, round(rows * self.net_cols / cols / s) * s)

    def segment_tiles(self, tiles: np.ndarray, out_size: Sequence[int],
                      keep: Sequence[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Network-sized ``uint8 [B, h, w, 3]`` tiles → labels and confidence on an
        ``out_size = (rows, cols)`` grid, rows ``keep = (start, count)`` of it only."""
        keep = (0, out_size[0]) if keep is None else keep
        offsets = 0.0 if self.logit_offsets is None else jnp.asarray(self.logit_offsets)
        labels, confidence = _segment_tiles(
            self._static, self._weights, offsets, jnp.asarray(tiles), window=self.window,
            min_std=self.min_std, out_size=tuple(map(int, out_size)), keep=tuple(map(int, keep)))
        return np.asarray(labels), np.asarray(confidence)

    def network_logits(self, tiles: np.ndarray) -> np.ndarray:
        """The model's own logits ``float32 [B, h, w, classes]`` of network-sized ``uint8``
        tiles (preprocessed as always; no ``logit_offsets``)."""
        return np.asarray(_network_logits(self._static, self._weights, jnp.asarray(tiles),
                                          window=self.window, min_std=self.min_std))

    def predict_chunks(self, images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whole chunks ``uint8 [B, H, W, 3]`` (e.g. a dataset's 600 × 1200) → labels
        ``uint8 [B, H, W]`` and confidence ``float32 [B, H, W]``, like training saw them."""
        rows, cols = images.shape[1:3]
        size = (self.net_rows(rows, cols), self.net_cols)
        tiles = np.stack([resize_image(image, size) for image in images])
        return self.segment_tiles(tiles, (rows, cols))


def as_segmenter(model, **options) -> Segmenter:
    """``model`` itself if it is a :class:`Segmenter`, otherwise one built around it."""
    return model if isinstance(model, Segmenter) else Segmenter(model, **options)


def load_segmenter(checkpoint: str | PathLike | None = None) -> tuple[Segmenter, dict, Path]:
    """The model of ``checkpoint`` (default: the shipped one) with the input size and
    preprocessing it was trained with (its metadata) → ``(segmenter, meta, path)``."""
    from sewer_jax.segment.checkpoint import load_model, shipped_checkpoint

    path = Path(checkpoint) if checkpoint is not None else shipped_checkpoint()
    model, meta = load_model(path)
    settings = meta.get("preprocessing") or {}
    net_cols = int((meta.get("input_size") or NET_SIZE)[1])
    segmenter = Segmenter(model, window=int(settings.get("window", DEFAULT_WINDOW)),
                          min_std=float(settings.get("min_std", DEFAULT_MIN_STD)),
                          net_cols=net_cols, logit_offsets=recorded_offsets(meta, path))
    return segmenter, meta, path


def recorded_offsets(meta: dict, path: Path) -> np.ndarray | None:
    """A checkpoint's calibrated class priors (``meta["logit_offsets"]``), checked."""
    offsets = meta.get("logit_offsets")
    if offsets is None:
        return None
    classes = int(meta.get("model", {}).get("num_classes", len(CLASS_NAMES)))
    try:
        values = np.asarray(offsets, np.float64)
    except (TypeError, ValueError):
        values = np.zeros(0)
    if values.shape != (classes,) or not np.all(np.isfinite(values)):
        raise InputError(f"expected {classes} finite numbers (one per class), got {offsets!r}",
                         file=path, key="meta.logit_offsets")
    return values


def evaluate_dataset(model, dataset, *, batch: int = DEFAULT_BATCH, seam_px: int = 32,
                     iou_threshold: float = 0.3, cleanup: OpeningCleanup | None = None,
                     report=None, progress: Callable[[int, int], None] | None = None) -> dict:
    """:func:`sewer_jax.segment.metrics.evaluate` of ``model`` (or a Segmenter) on every chunk
    of ``dataset`` (a :class:`~sewer_jax.segment.data.SegmentationDataset`), each chunk
    segmented whole at the training scale, then ``cleanup`` applied to its labels (as
    :func:`segment_run` does); chunks are read ahead in a background thread.

    With ``report`` (a :class:`~sewer_jax.config.ReportConfig`) the objects are formed by its
    rules at each chunk's scale (:func:`sewer_jax.segment.objects.report_rules`), as the
    inspection report forms its observations; without it they are connected components."""
    from sewer_jax.segment.metrics import evaluate
    from sewer_jax.segment.objects import report_rules

    segmenter = as_segmenter(model)
    total = len(dataset)
    clean = cleanup or OpeningCleanup(border_fraction=0.0)
    rules = None
    if report is not None:
        scales = [dataset.mm_per_px(i) for i in range(total)]  # checked before segmenting
        by_scale = {scale: report_rules(report, scale) for scale in set(scales)}
        rules = [by_scale[scale] for scale in scales].__getitem__

    def predict(images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        labels, confidence = segmenter.predict_chunks(images)
        return clean(labels), confidence

    return evaluate(prefetched(lambda: (dataset[i] for i in range(total)), depth=2 * batch),
                    predict, batch=batch,
                    seam_px=seam_px, iou_threshold=iou_threshold, object_rules=rules,
                    progress=None if progress is None else (lambda done: progress(done, total)))


# ---------------------------------------------------------------------- tiles along the pipe
@dataclasses.dataclass(frozen=True)
class TilePlan:
    """Where the tiles of a ``rows``-row mosaic lie: tile ``k`` covers the rows
    ``[k·stride − margin, k·stride − margin + tile_rows)`` and keeps ``[k·stride,
    (k+1)·stride)``."""

    rows: int
    tile_rows: int
    overlap_rows: int

    @property
    def stride(self) -> int:
        return self.tile_rows - self.overlap_rows

    @property
    def margin(self) -> int:
        return self.overlap_rows // 2

    @property
    def count(self) -> int:
        return max(1, math.ceil(self.rows / self.stride))

    @property
    def padding(self) -> tuple[int, int]:
        """Mirrored rows before the first and after the last mosaic row."""
        return self.margin, self.count * self.stride + self.tile_rows - self.stride \
            - self.margin - self.rows

    def tile_row_indices(self, k: int) -> np.ndarray:
        """Mosaic rows of tile ``k``, mirrored at both ends (``numpy.pad``'s 'symmetric')."""
        rows = np.arange(self.tile_rows) + (k * self.stride - self.margin)
        rows = np.mod(rows, 2 * self.rows)
        return np.where(rows < self.rows, rows, 2 * self.rows - 1 - rows)


def plan_tiles(rows: int, tile_rows: int, overlap_rows: int) -> TilePlan:
    if rows < 1:
        raise ValueError(f"the mosaic has no rows ({rows})")
    if not 0 <= overlap_rows < tile_rows:
        raise ValueError(f"overlap_rows must lie in 0..tile_rows-1, got {overlap_rows} with "
                         f"tile_rows={tile_rows}")
    return TilePlan(rows, tile_rows, overlap_rows)


def _tile_batches(segmenter: Segmenter, rows_of: Callable[[np.ndarray], np.ndarray],
                  plan: TilePlan, cols: int, tiles: Sequence[int], batch: int
                  ) -> Iterator[tuple[list[int], np.ndarray, np.ndarray]]:
    """``(tile numbers, labels [n, stride, cols], confidence [n, stride, cols])`` per batch of
    the ``tiles`` given, in order: each tile's kept rows. ``rows_of`` gathers mosaic rows (an
    array's indexing, or a stored mosaic's sections); a background thread cuts and resizes
    the next batch while the network runs."""
    net_size = (segmenter.net_rows(plan.tile_rows, cols), segmenter.net_cols)
    tiles = list(tiles)

    def inputs():
        for first in range(0, len(tiles), batch):
            ks = tiles[first:first + batch]
            cut = [resize_image(rows_of(plan.tile_row_indices(k)), net_size) for k in ks]
            cut += cut[-1:] * (batch - len(ks))  # one static shape for the last batch too
            yield ks, np.stack(cut)

    for ks, cut in prefetched(inputs, depth=2):
        labels, confidence = segmenter.segment_tiles(cut, (plan.tile_rows, cols),
                                                     keep=(plan.margin, plan.stride))
        yield ks, labels[:len(ks)], confidence[:len(ks)]


def _check_batch(batch: int) -> None:
    if batch < 1:
        raise ValueError(f"batch must be at least 1, got {batch}")


def segment_mosaic(model, mosaic_rgb: np.ndarray, *, tile_rows: int = DEFAULT_TILE_ROWS,
                   overlap_rows: int = DEFAULT_OVERLAP_ROWS, batch: int = DEFAULT_BATCH,
                   window: int = DEFAULT_WINDOW, min_std: float = DEFAULT_MIN_STD,
                   net_cols: int = NET_SIZE[1], progress: Callable[[int, int], None] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Labels ``uint8 [R, C]`` and confidence ``float32 [R, C]`` of a ``uint8 [R, C, 3]`` mosaic.

    ``model``: a model (see :class:`Segmenter`) or a Segmenter (compiled once, reused).
    ``tile_rows``/``overlap_rows`` are mosaic rows; ``batch`` tiles go through the network at
    once. ``window``/``min_std``/``net_cols`` must be what the model was trained with.
    (:func:`segment_run` does the same for a stored mosaic, one section in memory at a time.)
    """
    mosaic_rgb = np.asarray(mosaic_rgb)
    if mosaic_rgb.ndim != 3 or mosaic_rgb.shape[2] != 3 or mosaic_rgb.dtype != np.uint8:
        raise ValueError(f"expected a uint8 RGB mosaic [R, C, 3], got {mosaic_rgb.shape} "
                         f"{mosaic_rgb.dtype}")
    _check_batch(batch)
    segmenter = as_segmenter(model, window=window, min_std=min_std, net_cols=net_cols)
    rows, cols = mosaic_rgb.shape[:2]
    plan = plan_tiles(rows, tile_rows, overlap_rows)
    labels = np.empty((plan.count * plan.stride, cols), np.uint8)
    confidence = np.empty((plan.count * plan.stride, cols), np.float32)
    for ks, tile_labels, tile_confidence in _tile_batches(
            segmenter, mosaic_rgb.__getitem__, plan, cols, range(plan.count), batch):
        for i, k in enumerate(ks):
            labels[k * plan.stride:(k + 1) * plan.stride] = tile_labels[i]
            confidence[k * plan.stride:(k + 1) * plan.stride] = tile_confidence[i]
        if progress is not None:
            progress(ks[-1] + 1, plan.count)
    return labels[:rows], confidence[:rows]


# ---------------------------------------------------------------------- a run folder
def overlay(mosaic_rgb: np.ndarray, labels: np.ndarray, alpha: float = DEFAULT_OVERLAY_ALPHA
            ) -> np.ndarray:
    """The mosaic with every non-background pixel tinted ``alpha`` towards its class colour."""
    out = np.empty_like(mosaic_rgb)
    for row0 in range(0, len(labels), _OVERLAY_BLOCK_ROWS):  # bounded float temporaries
        block = slice(row0, row0 + _OVERLAY_BLOCK_ROWS)
        part = labels[block]
        colours = CLASS_COLOURS[np.minimum(part, len(CLASS_COLOURS) - 1)].astype(np.float32)
        tint = ((part > 0) & (part < len(CLASS_COLOURS)))[..., None] * np.float32(alpha)
        mixed = mosaic_rgb[block].astype(np.float32) * (1 - tint) + colours * tint
        out[block] = np.round(mixed).astype(np.uint8)
    return out


@dataclasses.dataclass(frozen=True)
class SegmentResult:
    grid: WallGrid              # the mosaic's (and the maps') grid
    class_pixels: np.ndarray    # int64 [classes]: pixels written with each label
    mean_confidence: float      # the network's, over every pixel
    files: list[Path]
    checkpoint: Path | None     # None: a model was passed in
    seconds: float              # segmentation, the sections' decoding included (no writing)


def model_summary(checkpoint: Path | None, meta: dict, seconds: float) -> dict:
    """``labels.json``'s ``model``: what report.html shows about the segmentation (flat)."""
    training = meta.get("training") or {}
    summary = {"network": "FRRN", "checkpoint": checkpoint.name if checkpoint else "(given)",
               **{key: value for key, value in (meta.get("model") or {}).items()},
               "input_size": "x".join(map(str, meta.get("input_size") or NET_SIZE)),
               "training_steps": training.get("steps"), "segmentation_s": round(seconds, 1)}
    return {key: value for key, value in summary.items() if value is not None}


OUTPUT_STEMS = ("labels", "overlay", "confidence")  # what segment_run writes


class _RowQueue:
    """Row blocks in, blocks of any row count out, in order, without copying what stays."""

    def __init__(self):
        self._blocks: list[np.ndarray] = []
        self._rows = 0

    def put(self, block: np.ndarray) -> None:
        if len(block):
            self._blocks.append(block)
            self._rows += len(block)

    def take(self, rows: int) -> np.ndarray | None:
        """The next ``rows`` rows, or None while fewer are queued."""
        if self._rows < rows:
            return None
        parts = []
        while rows:
            block = self._blocks[0]
            part, rest = block[:rows], block[rows:]
            parts.append(part)
            rows -= len(part)
            self._rows -= len(part)
            if len(rest):
                self._blocks[0] = rest
            else:
                self._blocks.pop(0)
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


class _SectionRows:
    """Rows of a stored mosaic by index, its sections decoded when first asked for and the
    ``keep`` most recent held: a tile at a section's edge reaches into its neighbour, and
    the overlay of a section is drawn once its labels are final."""

    def __init__(self, layout: io.MosaicLayout, keep: int = 2):
        self.layout, self.keep = layout, keep
        self._starts = np.array([row0 for row0, _ in layout.pieces])
        self._held: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()  # the tile thread and the overlay both read

    def section(self, k: int) -> np.ndarray:
        with self._lock:
            if k not in self._held:
                self._held[k] = self.layout.read(k)
                while len(self._held) > self.keep:
                    self._held.popitem(last=False)
            self._held.move_to_end(k)
            return self._held[k]

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows)
        owner = np.searchsorted(self._starts, rows, side="right") - 1
        out = np.empty((rows.size, self.layout.grid.cols, 3), np.uint8)
        for k in np.unique(owner):
            here = owner == k
            out[here] = self.section(int(k))[rows[here] - self._starts[k]]
        return out


def segment_run(run_dir: str | PathLike, checkpoint: str | PathLike | None = None, *,
                model=None, tile_rows: int = DEFAULT_TILE_ROWS,
                overlap_rows: int = DEFAULT_OVERLAP_ROWS, batch: int = DEFAULT_BATCH,
                overlay_alpha: float = DEFAULT_OVERLAY_ALPHA, cleanup: OpeningCleanup | None = None,
                progress: Callable[[int, int], None] | None = None) -> SegmentResult:
    """Segment ``run_dir/mosaic.json`` (any layout) and write labels, overlay and confidence
    beside it, in the mosaic's sections.

    The model is ``model`` if given (a model or :class:`Segmenter`), else loaded from
    ``checkpoint``, else the shipped checkpoint. ``cleanup``
    (:class:`~sewer_jax.segment.cleanup.OpeningCleanup`) turns the network's labels into the
    written ones; the confidence stays the network's, for the class it chose.

    A sectioned mosaic is segmented one section at a time, so memory holds two sections, not
    the pipe: the tiles and their batches are :func:`segment_mosaic`'s (a tile across a
    section boundary is computed once), and so are the labels, overlay and confidence, bit
    for bit. Each section's maps are written as soon as they are final; the three indexes
    come last. (The clean-up holds back the rows of a region that is still open: a defect
    running along the whole pipe holds its rows until it ends.)
    """
    run_dir = Path(run_dir)
    _check_batch(batch)
    layout = io.mosaic_layout(run_dir)
    layout.check_files()  # a bad section is found before the last run's maps are replaced
    made_from = io.mosaic_digest(run_dir)  # report.html checks its labels are of this mosaic
    grid, meta = layout.grid, layout.meta
    if model is None:
        model, model_meta, checkpoint = load_segmenter(checkpoint)
    else:
        model_meta, checkpoint = {}, None
    segmenter = as_segmenter(model)
    plan = plan_tiles(grid.rows, tile_rows, overlap_rows)
    rows_of = _SectionRows(layout)
    about = {"classes": list(CLASS_NAMES), "colours": CLASS_COLOURS.tolist(),
             "checkpoint": None if checkpoint is None else str(checkpoint),
             "cleanup": None if cleanup is None else cleanup.as_record(),
             "mosaic_sha256": made_from}
    # The three are one result: a run cut short must not leave new maps beside the last run's
    # others, so every old index goes before the first new file, and the new ones come last.
    for stem in OUTPUT_STEMS:
        (run_dir / f"{stem}.json").unlink(missing_ok=True)
    notes = {"labels": {}, "overlay": {"overlay_alpha": overlay_alpha},
             "confidence": {"confidence": "softmax probability of the network's own label "
                                          "(before the clean-up; labels.json's cleanup) = "
                                          "value / 255"}}
    writers = {stem: io.MosaicWriter(run_dir, grid, float(meta["diameter_mm"]), stem=stem,
                                     section_rows=layout.section_rows,
                                     extra={**about, **notes[stem]})
               for stem in OUTPUT_STEMS}
    clean = StreamedCleanup(cleanup)
    class_pixels = np.zeros(len(CLASS_NAMES), np.int64)
    waiting = _RowQueue()  # cleaned label rows not yet written
    seconds, confidence_sum, tiles_done = 0.0, 0.0, 0
    computed: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # tiles a later section needs too

    def write_ready() -> None:
        while writers["labels"].done < len(layout.pieces):
            k = writers["labels"].done
            labels = waiting.take(layout.pieces[k][1])
            if labels is None:
                return
            class_pixels[:] += np.bincount(labels.ravel(), minlength=256)[:len(CLASS_NAMES)]
            writers["labels"].write(labels)
            writers["overlay"].write(overlay(rows_of.section(k), labels, overlay_alpha))

    for row0, rows in layout.pieces:
        started = time.perf_counter()
        first, last = row0 // plan.stride, (row0 + rows - 1) // plan.stride
        # Whole batches of segment_mosaic's (tile k in batch k // batch, at the same place in
        # it), so every tile is computed exactly as there, however the sections fall.
        batches = sorted({k // batch for k in range(first, last + 1) if k not in computed})
        todo = [k for b in batches for k in range(b * batch, min((b + 1) * batch, plan.count))]
        for ks, tile_labels, tile_confidence in _tile_batches(segmenter, rows_of, plan,
                                                              grid.cols, todo, batch):
            computed.update({k: (tile_labels[i], tile_confidence[i]) for i, k in enumerate(ks)})
            tiles_done += len(ks)
            if progress is not None:
                progress(tiles_done, plan.count)
        labels = np.empty((rows, grid.cols), np.uint8)
        confidence = np.empty((rows, grid.cols), np.uint8)
        for k in range(first, last + 1):
            tile_labels, tile_confidence = computed[k]
            start, stop = max(k * plan.stride, row0), min((k + 1) * plan.stride, row0 + rows)
            own = slice(start - k * plan.stride, stop - k * plan.stride)
            labels[start - row0:stop - row0] = tile_labels[own]
            confidence[start - row0:stop - row0] = np.round(tile_confidence[own] * 255)
            confidence_sum += float(tile_confidence[own].sum(dtype=np.float64))
        computed = {k: tile for k, tile in computed.items()
                    if (k + 1) * plan.stride > row0 + rows}  # reaches into the next section
        waiting.put(clean.push(labels))
        seconds += time.perf_counter() - started
        writers["confidence"].write(confidence)
        write_ready()
    started = time.perf_counter()
    waiting.put(clean.finish())
    seconds += time.perf_counter() - started
    write_ready()
    files = []
    for stem in OUTPUT_STEMS:
        files += writers[stem].finish(model=model_summary(checkpoint, model_meta, seconds))
    return SegmentResult(grid, class_pixels, confidence_sum / (grid.rows * grid.cols), files,
                         checkpoint, seconds)
