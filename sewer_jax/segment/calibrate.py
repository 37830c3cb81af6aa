"""Class-prior calibration: per-class logit offsets fitted on labelled chunks (a val split).

**Why.** A segmentation network trained briefly, or on walls whose class frequencies differ
from the pipes it is used on, decides rare classes too seldom: its posteriors carry the wrong
class priors. Adding an offset ``b_c`` to every pixel's class-``c`` logit is exactly a change
of priors (``p(c | x) ∝ p(x | c) p(c)``: the prior enters the logit additively; the "logit
adjustment" of Menon et al., ICLR 2021), so it cannot learn anything about the pixels
themselves — only how readily each class is chosen. Here ``b`` is chosen to maximise the mean
IoU of labelled chunks, the score the paper reports, on a split the network did not train on.

**The fit.** Coordinate ascent: one class at a time, the others' offsets fixed. With them
fixed, a pixel becomes class ``c`` exactly when ``b_c`` exceeds ``u = max_{k≠c}(z_k + b_k) −
z_c``, and otherwise keeps the winner among the other classes. One pass over the pixels
histograms ``(truth, other winner)`` by where ``u`` falls on the grid of candidate offsets;
cumulative sums over the grid then give the confusion matrix, and so the mean IoU, of every
candidate at once — on the grid, not sampled (exact but for a logit gap that falls exactly
on a grid value, where the tie may go either way). Background is one of the coordinates too
(moving it is moving every other class at once, which the ascent needs to converge), and after
each round all offsets are shifted so that background's is 0: the decision depends on their
differences only. A class with no true pixel in the calibration data keeps its offset: the
score would only ask for it never to be predicted, which the data cannot justify.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from sewer_jax.segment.data import IGNORE_INDEX, load_batch
from sewer_jax.segment.metrics import iou_from_confusion

DEFAULT_LIMIT = 4.0
DEFAULT_STEP = 0.05
DEFAULT_ROUNDS = 20
DEFAULT_PIXEL_STRIDE = 2


@dataclasses.dataclass(frozen=True)
class Calibration:
    """Fitted ``offsets [C]`` and the calibration data's per-class IoU before and after."""

    offsets: np.ndarray
    iou_before: np.ndarray
    iou_after: np.ndarray
    fitted: tuple[int, ...]  # the classes whose offset was fitted (true pixels present)
    pixels: int

    @property
    def mean_iou_before(self) -> float:
        return _mean(self.iou_before)

    @property
    def mean_iou_after(self) -> float:
        return _mean(self.iou_after)


def _mean(iou: np.ndarray) -> float:
    return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan")


def confusion_of(logits: np.ndarray, labels: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """``int64 [C, C]`` confusion of ``argmax(logits + offsets)`` against ``labels``."""
    classes = logits.shape[-1]
    predicted = np.argmax(logits + np.asarray(offsets, logits.dtype), axis=-1)
    return np.bincount(labels.astype(np.int64) * classes + predicted,
                       minlength=classes * classes).reshape(classes, classes)


def candidate_confusions(logits: np.ndarray, labels: np.ndarray, offsets: np.ndarray,
                         cls: int, grid: np.ndarray) -> np.ndarray:
    """``int64 [G, C, C]``: the confusion with ``offsets[cls]`` set to each value of ``grid``
    (ascending, evenly spaced), every other offset as given; exact (module docstring)."""
    classes = logits.shape[-1]
    step = grid[1] - grid[0]
    if not np.allclose(np.diff(grid), step):
        raise ValueError("the candidate offsets must be evenly spaced")
    adjusted = logits + np.asarray(offsets, logits.dtype)
    adjusted[:, cls] = -np.inf
    others = np.argmax(adjusted, axis=-1)
    # Class cls wins at grid[j] exactly when grid[j] > u, i.e. for j >= first[pixel].
    u = np.take_along_axis(adjusted, others[:, None], axis=-1)[:, 0] - logits[:, cls]
    first = np.clip(np.floor((u - grid[0]) / step).astype(np.int64) + 1, 0, len(grid))
    counts = np.bincount((first * classes + labels.astype(np.int64)) * classes + others,
                         minlength=(len(grid) + 1) * classes * classes)
    counts = counts.reshape(len(grid) + 1, classes, classes)
    switched = np.cumsum(counts, axis=0)[:len(grid)]  # [G, truth, other winner]: now cls
    confusions = counts.sum(axis=0) - switched
    confusions[:, :, cls] += switched.sum(axis=2)
    return confusions


def fit_offsets(logits: np.ndarray, labels: np.ndarray, *, start: np.ndarray | None = None,
                limit: float = DEFAULT_LIMIT, step: float = DEFAULT_STEP,
                rounds: int = DEFAULT_ROUNDS) -> Calibration:
    """Offsets maximising the mean IoU of ``argmax(logits + offsets)`` on ``float [P, C]``
    logits and their ``[P]`` labels; class 0's offset is 0, the others within ``±limit`` of
    it, on a grid of ``step``.

    Pixels labelled 255 (not annotated) are left out. ``start`` (default zeros; clipped into
    ``±limit`` of background) is where the ascent begins and what an unfitted class keeps; a
    round that changes nothing ends it. Every step taken raises the mean IoU, so the result
    never scores below the start.
    """
    logits = np.asarray(logits, np.float32)
    labels = np.asarray(labels)
    if logits.ndim != 2 or labels.shape != logits.shape[:1]:
        raise ValueError(f"expected logits [P, C] and labels [P], got {logits.shape} and "
                         f"{labels.shape}")
    annotated = labels != IGNORE_INDEX
    logits, labels = logits[annotated], labels[annotated]
    classes = logits.shape[1]
    offsets = np.zeros(classes) if start is None else np.array(start, float)
    offsets -= offsets[0]
    # Within ±limit of background, background's candidates form one even grid around 0.
    offsets[1:] = np.clip(offsets[1:], -limit, limit)
    steps = np.arange(-round(limit / step), round(limit / step) + 1)
    before = iou_from_confusion(confusion_of(logits, labels, offsets))
    current = _mean(before)  # the score of the offsets as they stand
    present = [c for c in range(classes) if np.any(labels == c)]
    absent = [c for c in range(classes) if c not in present]
    for _ in range(rounds):
        changed = False
        for cls in present:
            # Candidates keep every class within ±limit of background, whichever moves.
            grid = offsets[0] + steps * step
            if cls == 0:  # offsets[0] is 0 here: each round begins with it
                grid = grid[np.all(np.abs(offsets[1:, None] - grid) <= limit + 1e-9, axis=0)
                            | (grid == 0)]
                if len(grid) < 2:
                    continue
            scores = np.array([_mean(iou_from_confusion(cm)) for cm in
                               candidate_confusions(logits, labels, offsets, cls, grid)])
            scores = np.where(np.isnan(scores), -np.inf, scores)
            best = scores.max()
            # Of equally good offsets keep the one nearest the current (no drift on a plateau).
            ties = np.flatnonzero(scores >= best - 1e-12)
            choice = grid[ties[np.argmin(np.abs(grid[ties] - offsets[cls]))]]
            if best > current + 1e-9 and choice != offsets[cls]:
                proposal = offsets.copy()
                proposal[cls] = choice
                score = best
                if cls == 0 and absent:  # they keep their offset relative to background
                    # ... which the candidates' scores did not include: score it as it is.
                    proposal[absent] += choice
                    score = _mean(iou_from_confusion(confusion_of(logits, labels, proposal)))
                if score > current + 1e-9:
                    offsets, current, changed = proposal, score, True
        offsets -= offsets[0]
        if not changed:
            break
    after = iou_from_confusion(confusion_of(logits, labels, offsets))
    fitted = tuple(c for c in present if c)
    return Calibration(np.round(offsets, 6), before, after, fitted, int(labels.size))


def collect_logits(segmenter, dataset, *, pixel_stride: int = DEFAULT_PIXEL_STRIDE,
                   batch: int = 4, progress: Callable[[int, int], None] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Network logits ``float32 [P, C]`` and labels ``uint8 [P]`` of every chunk of
    ``dataset`` at the training scale (every ``pixel_stride``-th network row and column),
    computed as inference computes them, without the segmenter's own offsets."""
    size = (segmenter.net_rows(*dataset[0][0].shape[:2]), segmenter.net_cols)
    logits, labels = [], []
    total = len(dataset)
    for start in range(0, total, batch):
        indices = list(range(start, min(start + batch, total)))
        images, truth = load_batch(dataset, indices, [0] * len(indices), size)
        chunk_logits = segmenter.network_logits(images)[:, ::pixel_stride, ::pixel_stride]
        logits.append(chunk_logits.reshape(-1, chunk_logits.shape[-1]))
        labels.append(truth[:, ::pixel_stride, ::pixel_stride].reshape(-1))
        if progress is not None:
            progress(indices[-1] + 1, total)
    return np.concatenate(logits), np.concatenate(labels)
