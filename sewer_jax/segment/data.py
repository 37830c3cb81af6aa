"""The segmentation input pipeline: dataset chunks → network input, the same in training and
inference.

**Scale.** The paper trains on 600 × 1200 wall chunks (rows along the pipe × the whole
circumference) downscaled to 256 × 512 — the same factor (75/32) on both axes, so pixels stay
square. Images are shrunk with area averaging (``cv2.INTER_AREA``, what a coarser camera would
see), labels with centred nearest neighbour (``cv2.INTER_NEAREST_EXACT``: every network pixel
takes the class under its centre; plain ``INTER_NEAREST`` is biased by half a source pixel).

**Colour and contrast.** :func:`preprocess` converts RGB to YCbCr (ITU-R BT.601 full range, as
in JPEG, scaled to 0..1) and normalises every channel *locally*: each pixel has the mean of a
``window × window`` box around it subtracted and is divided by that box's standard deviation
(floored at ``min_std``, so flat regions — the chroma of a clean pipe — are not blown up into
noise). The paper does this "to compensate for the varying materials and colour and bright
reflections due to wet surfaces": a global brightness or contrast change of the wall, or a slow
change along it (the flash falls off), leaves the result unchanged. The box wraps around the
columns (column ``W − 1`` neighbours column 0, SPEC §2) and is cut at the first and last row
(the mean and deviation are taken over the pixels inside the image). The default window, 63
network pixels, is 1/8 of the circumference (≈ 12 cm in DN300): wider than a joint or a crack,
so those keep their contrast, narrow enough to follow the flash fall-off.

**Augmentation.** The paper flips each training image vertically *or* horizontally, each with
probability 1/3 (and leaves it as it is with 1/3). Vertical = along the pipe (rows reversed: the
robot drove the other way), horizontal = around it (columns reversed: the mirror image). Both
keep the column wrap.

**Determinism.** :func:`batches` draws the order and the flips from ``(seed, epoch)`` only, so an
epoch is reproducible and independent of how many were run before; a background thread reads,
resizes and preprocesses the next batches while the caller trains on the current one.
"""

from __future__ import annotations

import functools
import math
import queue
import threading
from os import PathLike
from pathlib import Path
from typing import Callable, Iterator, Sequence

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax import io
from sewer_jax.errors import InputError
from sewer_jax.io._common import read_json_object
from sewer_jax.synth.wall.spec import CLASS_NAMES

FORMAT = "sewer-jax/dataset@1"
SPLITS = ("train", "val", "test")
IGNORE_INDEX = 255
#: The paper's chunk (rows, cols) and the network input it is shrunk to.
CHUNK_SIZE = (600, 1200)
NET_SIZE = (256, 512)
#: Local contrast normalisation: box side in network pixels, and the floor of the deviation.
DEFAULT_WINDOW = 63
DEFAULT_MIN_STD = 0.04
#: Flip codes drawn by :func:`batches`.
NO_FLIP, FLIP_ALONG, FLIP_AROUND = 0, 1, 2
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")

# BT.601 full range (JPEG): rows give Y, Cb, Cr from R, G, B in 0..1; Cb and Cr get +0.5.
_YCBCR = np.array([[0.299, 0.587, 0.114],
                   [-0.168736, -0.331264, 0.5],
                   [0.5, -0.418688, -0.081312]], np.float32)


# ---------------------------------------------------------------------- preprocessing
def rgb_to_ycbcr(rgb: jax.Array) -> jax.Array:
    """``uint8`` (or 0..255 float) RGB ``[..., 3]`` → YCbCr in 0..1 (BT.601 full range)."""
    x = jnp.asarray(rgb, jnp.float32) / 255.0
    return x @ jnp.asarray(_YCBCR).T + jnp.array([0.0, 0.5, 0.5], jnp.float32)


def _box_sum_wrapped(x: jax.Array, half: int, axis: int) -> jax.Array:
    """Sum over ``2·half + 1`` neighbours along ``axis``, which wraps (the circumference)."""
    n = x.shape[axis]
    padded = jnp.concatenate([jax.lax.slice_in_dim(x, n - half, n, axis=axis), x,
                              jax.lax.slice_in_dim(x, 0, half, axis=axis)], axis=axis)
    return _window_differences(padded, 2 * half + 1, n, axis)


def _box_sum_cut(x: jax.Array, half: int, axis: int) -> jax.Array:
    """Sum over the neighbours within ``half`` along ``axis`` that lie inside the array."""
    n = x.shape[axis]
    widths = [(0, 0)] * x.ndim
    widths[axis] = (half, half)
    return _window_differences(jnp.pad(x, widths), 2 * half + 1, n, axis)


def _window_differences(padded: jax.Array, width: int, n: int, axis: int) -> jax.Array:
    # A running sum turns every box sum into one difference: O(n), independent of the width.
    widths = [(0, 0)] * padded.ndim
    widths[axis] = (1, 0)
    running = jnp.cumsum(jnp.pad(padded, widths), axis=axis)
    return (jax.lax.slice_in_dim(running, width, width + n, axis=axis)
            - jax.lax.slice_in_dim(running, 0, n, axis=axis))


def _rows_in_window(rows: int, half: int) -> np.ndarray:
    """How many rows of the image each row's box covers (fewer near the first and last row)."""
    i = np.arange(rows)
    return (np.minimum(i + half, rows - 1) - np.maximum(i - half, 0) + 1).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("window", "min_std"))
def _preprocess(rgb: jax.Array, window: int, min_std: float) -> jax.Array:
    x = rgb_to_ycbcr(rgb)                              # [..., H, W, 3]
    # Centred first: the running sums and E[x²] − E[x]² then lose far fewer float32 digits.
    x = x - jnp.mean(x, axis=(-3, -2), keepdims=True)
    rows, cols = x.shape[-3], x.shape[-2]
    row_half = min(window // 2, rows - 1)
    col_half = min(window // 2, (cols - 1) // 2)       # the box must not meet itself round the pipe
    count = (_rows_in_window(rows, row_half)[:, None, None] * (2 * col_half + 1))

    def local_mean(values):
        summed = _box_sum_wrapped(_box_sum_cut(values, row_half, axis=-3), col_half, axis=-2)
        return summed / count

    mean = local_mean(x)
    variance = jnp.maximum(local_mean(x * x) - mean * mean, 0.0)
    return (x - mean) / jnp.maximum(jnp.sqrt(variance), min_std)


def preprocess(rgb, window: int = DEFAULT_WINDOW, min_std: float = DEFAULT_MIN_STD) -> jax.Array:
    """Network input from ``uint8`` RGB ``[..., H, W, 3]`` → ``float32 [..., H, W, 3]`` (jitted).

    YCbCr (0..1), then per channel ``(x − local mean) / max(local std, min_std)`` over a
    ``window × window`` box (network pixels; wraps around the columns, cut at the first and
    last row). See the module docstring for why. Apply it to the resized image
    (:func:`resize_image`), as training and inference both do.
    """
    rgb = jnp.asarray(rgb)
    if rgb.ndim < 3 or rgb.shape[-1] != 3:
        raise ValueError(f"expected RGB images [..., H, W, 3], got shape {rgb.shape}")
    if window < 1 or window % 2 == 0:  # a box centred on its pixel
        raise ValueError(f"window must be an odd number of pixels, got {window}")
    if not min_std > 0:
        raise ValueError(f"min_std must be positive, got {min_std}")
    return _preprocess(rgb, window=int(window), min_std=float(min_std))


def resize_image(rgb: np.ndarray, size: Sequence[int]) -> np.ndarray:
    """Area-averaged resize of an ``[H, W(, 3)]`` image to ``size = (rows, cols)``."""
    rows, cols = size
    if rgb.shape[:2] == (rows, cols):
        return rgb
    return cv2.resize(rgb, (cols, rows), interpolation=cv2.INTER_AREA)


def resize_labels(labels: np.ndarray, size: Sequence[int]) -> np.ndarray:
    """Centred nearest-neighbour resize of a label map to ``size = (rows, cols)``."""
    rows, cols = size
    if labels.shape[:2] == (rows, cols):
        return labels
    return cv2.resize(labels, (cols, rows), interpolation=cv2.INTER_NEAREST_EXACT)


def apply_flip(array: np.ndarray, flip: int) -> np.ndarray:
    """Reverse the rows (``FLIP_ALONG``), the columns (``FLIP_AROUND``) or nothing."""
    if flip == FLIP_ALONG:
        return array[::-1]
    if flip == FLIP_AROUND:
        return array[:, ::-1]
    return array


# ---------------------------------------------------------------------- the dataset
def _positive(value, file: Path, key: str) -> float:
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if not (number and math.isfinite(value) and value > 0):
        raise InputError(f"expected the wall's scale in mm per pixel (a positive number), got "
                         f"{value!r}", file=file, key=key)
    return float(value)


class SegmentationDataset:
    """The chunks of one split of a SPEC §7 dataset folder (``split="all"``: every split).

    ``dataset[i]`` → ``(image uint8 [H, W, 3] RGB, label uint8 [H, W])``. The folder is checked
    on construction (``dataset.json``, its format and classes, every image having its label);
    each chunk is checked when read. Problems raise :class:`InputError` naming the file.
    """

    def __init__(self, root: str | PathLike, split: str = "train"):
        self.root = Path(root)
        self.split = split
        manifest = self.root / "dataset.json"
        if not self.root.is_dir():
            raise InputError("dataset folder not found", file=self.root)
        if not manifest.is_file():
            raise InputError("not a dataset folder (SPEC §7): dataset.json is missing",
                             file=manifest)
        self.meta = read_json_object(manifest)
        if self.meta.get("format") != FORMAT:
            raise InputError(f"expected {FORMAT!r}, got {self.meta.get('format')!r}",
                             file=manifest, key="format")
        if list(self.meta.get("classes", [])) != list(CLASS_NAMES):
            raise InputError(f"expected the nine SPEC §5 classes {list(CLASS_NAMES)}, got "
                             f"{self.meta.get('classes')!r}", file=manifest, key="classes")
        if split not in (*SPLITS, "all"):
            raise InputError(f"unknown split {split!r}; use one of {', '.join(SPLITS)}, all",
                             key="split")
        self.items: list[tuple[Path, Path]] = []
        self._origins: list[tuple[str, int]] = []  # (split, position in it) of each item
        for name in (SPLITS if split == "all" else (split,)):
            found = self._split_items(name, required=split != "all")
            self.items += found
            self._origins += [(name, position) for position in range(len(found))]
        if not self.items:
            raise InputError(f"no images in split {split!r}", file=self.root, key="split")

    def _split_items(self, split: str, *, required: bool) -> list[tuple[Path, Path]]:
        images = self.root / split / "images"
        if not images.is_dir():
            if required:
                raise InputError("folder not found", file=images, key="split")
            return []
        items = []
        for image in sorted(p for p in images.iterdir() if p.suffix.lower() in _IMAGE_SUFFIXES):
            label = self.root / split / "labels" / f"{image.stem}.png"
            if not label.is_file():
                raise InputError(f"no label map for {image.name}", file=label)
            items.append((image, label))
        return items

    def __len__(self) -> int:
        return len(self.items)

    def mm_per_px(self, index: int) -> float:
        """The wall's scale in chunk ``index`` (mm per pixel, SPEC §2): from its wall's entry
        in ``dataset.json`` (``walls.SPLIT[k]``, whose ``chunks: [first, end)`` are positions
        in the split's sorted images, as ``synth-dataset`` writes them), else the dataset's
        own ``mm_per_px`` (null where the walls' diameters differ)."""
        split, position = self._origins[index]
        manifest = self.root / "dataset.json"
        walls = self.meta.get("walls")
        entries = walls.get(split, []) if isinstance(walls, dict) else []
        for k, wall in enumerate(entries if isinstance(entries, list) else []):
            chunks = wall.get("chunks") if isinstance(wall, dict) else None
            if (isinstance(chunks, list) and len(chunks) == 2
                    and all(isinstance(v, int) for v in chunks)
                    and chunks[0] <= position < chunks[1]):
                return _positive(wall.get("mm_per_px"), manifest, f"walls.{split}[{k}].mm_per_px")
        value = self.meta.get("mm_per_px")
        if value is None:
            raise InputError(
                f"no wall scale for {split}/images/{self.items[index][0].name}: no "
                f"walls.{split}[k].chunks range holds its position {position} and the "
                f"dataset's mm_per_px is null; give one (mm per pixel, SPEC §2), or count "
                f"objects without it (--set segment.objects=components)",
                file=manifest, key="mm_per_px")
        return _positive(value, manifest, "mm_per_px")

    def image_path(self, index: int) -> Path:
        """The file chunk ``index`` is read from (for messages about it)."""
        return self.items[index][0]

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        image_path, label_path = self.items[index]
        image = io.read_image(image_path)
        label = self.label(index)
        if label.shape != image.shape[:2]:
            raise InputError(f"label map is {label.shape[0]}x{label.shape[1]} but its image "
                             f"is {image.shape[0]}x{image.shape[1]}", file=label_path)
        return image, label

    def label(self, index: int) -> np.ndarray:
        """The label map alone (``uint8 [H, W]``), checked as ``dataset[index]`` checks it."""
        label_path = self.items[index][1]
        label = io.read_image(label_path, unchanged=True)
        if label.ndim != 2 or label.dtype != np.uint8:
            raise InputError(f"expected a single-channel 8-bit label map, got shape "
                             f"{label.shape} {label.dtype}", file=label_path)
        unknown = np.setdiff1d(np.unique(label), [*range(len(CLASS_NAMES)), IGNORE_INDEX])
        if unknown.size:
            raise InputError(f"label values must be class indices 0..{len(CLASS_NAMES) - 1} or "
                             f"{IGNORE_INDEX} (not annotated), found {unknown.tolist()}",
                             file=label_path)
        return label


class DatasetUnion:
    """One split of several dataset folders, read as one: their chunks in the order given.

    Training on more walls than one folder holds (a second synthetic seed, real inspections
    beside synthetic ones) needs no merged copy on disk. Indexing, ``label`` and
    ``mm_per_px`` are those of the folder a chunk comes from.
    """

    def __init__(self, parts: Sequence[SegmentationDataset]):
        if not parts:
            raise ValueError("a union needs at least one dataset")
        self.parts = tuple(parts)
        self._ends = np.cumsum([len(part) for part in self.parts])

    def __len__(self) -> int:
        return int(self._ends[-1])

    def _locate(self, index: int) -> tuple[SegmentationDataset, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"chunk {index} of {len(self)}")
        k = int(np.searchsorted(self._ends, index, side="right"))
        return self.parts[k], index - (int(self._ends[k - 1]) if k else 0)

    def __getitem__(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        part, local = self._locate(index)
        return part[local]

    def label(self, index: int) -> np.ndarray:
        part, local = self._locate(index)
        return part.label(local)

    def image_path(self, index: int) -> Path:
        part, local = self._locate(index)
        return part.image_path(local)

    def mm_per_px(self, index: int) -> float:
        part, local = self._locate(index)
        return part.mm_per_px(local)


def open_split(roots: str | PathLike | Sequence[str | PathLike], split: str
               ) -> SegmentationDataset | DatasetUnion:
    """``split`` of one dataset folder, or of several read as one (:class:`DatasetUnion`)."""
    if isinstance(roots, (str, PathLike)):
        return SegmentationDataset(roots, split)
    seen: set[Path] = set()
    for root in roots:
        resolved = Path(root).resolve()
        if resolved in seen:  # its chunks would count twice, in training and in the scores
            raise InputError("dataset folder listed twice", file=root)
        seen.add(resolved)
    parts = [SegmentationDataset(root, split) for root in roots]
    return parts[0] if len(parts) == 1 else DatasetUnion(parts)


# ---------------------------------------------------------------------- rare classes
def class_presence(dataset) -> np.ndarray:
    """``bool [N, classes]``: which classes each chunk's label map contains."""
    presence = np.zeros((len(dataset), len(CLASS_NAMES)), bool)
    for index in range(len(dataset)):
        counts = np.bincount(dataset.label(index).ravel(), minlength=256)
        presence[index] = counts[:len(CLASS_NAMES)] > 0
    return presence


def repeat_factors(presence: np.ndarray, threshold: float) -> tuple[np.ndarray, np.ndarray]:
    """Repeat-factor sampling (Gupta et al., LVIS 2019): ``(per chunk, per class)`` factors.

    A class in a fraction ``f`` of the chunks gets ``max(1, sqrt(threshold / f))``; a chunk,
    the largest factor of the classes it contains. So a chunk with a class rarer than
    ``threshold`` is drawn more often, and ``threshold = 0`` draws every chunk alike. Absent
    classes get factor 1 (nothing to repeat).
    """
    presence = np.asarray(presence, bool)
    if not 0.0 <= threshold <= 1.0:
        raise ValueError(f"threshold must lie in [0, 1], got {threshold}")
    fraction = presence.mean(axis=0)
    per_class = np.ones(presence.shape[1])
    seen = fraction > 0
    per_class[seen] = np.maximum(1.0, np.sqrt(threshold / fraction[seen]))
    per_chunk = np.where(presence, per_class, 1.0).max(axis=1, initial=1.0)
    return per_chunk, per_class


# ---------------------------------------------------------------------- batches
def epoch_plan(count: int, batch_size: int, *, augment: bool, seed: int, epoch: int,
               shuffle: bool, drop_last: bool, weights: np.ndarray | None = None
               ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(indices, flips)`` per batch for one epoch, drawn from ``(seed, epoch)`` alone.

    An epoch is ``count`` draws: a permutation, or with ``weights`` (:func:`repeat_factors`)
    ``count`` draws with replacement, chunk ``i`` with probability ``weights[i] / sum``, each
    draw with its own flip.
    """
    rng = np.random.default_rng([seed, epoch])
    if weights is None:
        order = rng.permutation(count) if shuffle else np.arange(count)
        # Unflipped, along or around: the paper's 1/3 each.
        flips = (rng.integers(0, 3, count) if augment else np.full(count, NO_FLIP))[order]
    else:
        weights = np.asarray(weights, float)
        if weights.shape != (count,) or not np.all(weights > 0):
            raise ValueError(f"weights must be {count} positive numbers, got {weights.shape}")
        order = rng.choice(count, size=count, p=weights / weights.sum())
        flips = rng.integers(0, 3, count) if augment else np.full(count, NO_FLIP)
    stop = count - count % batch_size if drop_last else count
    return [(order[i:i + batch_size], flips[i:i + batch_size])
            for i in range(0, stop, batch_size)]


#: how much a chunk may be stretched along the pipe on its way to the network input
MAX_STRETCH = 0.03


def check_chunk_shape(shape: Sequence[int], size: Sequence[int], file=None,
                      key: str | None = None) -> None:
    """Raise :class:`InputError` unless a chunk of ``shape`` (rows, cols) resizes to the
    network input ``size`` with its pixels kept square (within :data:`MAX_STRETCH`).
    Inference scales a mosaic's rows like its columns, so a network trained or scored on
    stretched chunks would see the wall at another scale there."""
    rows, cols = int(shape[0]), int(shape[1])
    stretch = size[0] * cols / (size[1] * rows) - 1.0
    if abs(stretch) > MAX_STRETCH:
        raise InputError(f"a {rows} x {cols} chunk does not keep its shape in the network "
                         f"input {list(size)} (rows would be stretched by {stretch:+.0%}); "
                         f"give the input rows = cols x {rows / cols:g}, or chunks of "
                         f"{size[0]} x {size[1]}'s shape", file=file, key=key)


def load_batch(dataset, indices: Sequence[int], flips: Sequence[int], size: Sequence[int]
               ) -> tuple[np.ndarray, np.ndarray]:
    """Resized, flipped ``uint8`` images ``[B, H, W, 3]`` and labels ``[B, H, W]``; a chunk
    whose shape the resize would stretch raises :class:`InputError` (:func:`check_chunk_shape`)."""
    images, labels = [], []
    named = getattr(dataset, "image_path", None)  # any sequence of chunks will do
    for index, flip in zip(indices, flips):
        image, label = dataset[int(index)]
        check_chunk_shape(image.shape, size, file=named(int(index)) if named else None)
        images.append(apply_flip(resize_image(image, size), int(flip)))
        labels.append(apply_flip(resize_labels(label, size), int(flip)))
    return np.stack(images), np.stack(labels)


def batches(dataset, batch_size: int, *, size: Sequence[int] = NET_SIZE, augment: bool,
            seed: int, epoch: int, shuffle: bool | None = None, drop_last: bool | None = None,
            window: int = DEFAULT_WINDOW, min_std: float = DEFAULT_MIN_STD, prefetch: int = 2
            ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """One epoch of ``(float32 [B, H, W, 3] preprocessed, uint8 [B, H, W] labels)`` batches.

    Chunks are resized to ``size`` (area for images, nearest for labels), flipped when
    ``augment`` (along or around the pipe, each p = 1/3), and preprocessed
    (:func:`preprocess` with ``window``, ``min_std``). ``shuffle`` and ``drop_last`` default
    to ``augment`` (training wants both: a new order each epoch, one static batch shape). The
    same ``(seed, epoch)`` gives the same batches; ``prefetch`` batches are prepared ahead in
    a background thread.
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be at least 1, got {batch_size}")
    if prefetch < 1:
        raise ValueError(f"prefetch must be at least 1, got {prefetch}")
    plan = epoch_plan(len(dataset), batch_size, augment=augment, seed=seed, epoch=epoch,
                      shuffle=augment if shuffle is None else shuffle,
                      drop_last=augment if drop_last is None else drop_last)

    def produce():
        for indices, flips in plan:
            images, labels = load_batch(dataset, indices, flips, size)
            yield np.asarray(preprocess(images, window, min_std)), labels

    return prefetched(produce, depth=prefetch)


def prefetched(make_items: Callable[[], Iterator], depth: int) -> Iterator:
    """Iterate ``make_items()`` in a background thread, ``depth`` items ahead of the caller.

    An exception in the thread is raised in the caller; closing the iterator early (``break``)
    stops the thread.
    """
    slots: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    finished = object()

    def put(item) -> bool:
        while not stop.is_set():
            try:
                slots.put(item, timeout=0.05)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for item in make_items():
                if not put((item, None)):
                    return
            put((finished, None))
        except BaseException as err:  # noqa: BLE001 - handed to the consumer, re-raised there
            put((finished, err))

    def consume():
        thread = threading.Thread(target=work, name="sewer-jax-prefetch", daemon=True)
        thread.start()
        try:
            while True:
                item, error = slots.get()
                if error is not None:
                    raise error
                if item is finished:
                    return
                yield item
        finally:
            stop.set()
            thread.join()

    return consume()
