"""Images and mosaics on disk (SPEC §2, §4).

Inside the project every image is a NumPy ``uint8`` array, RGB ``H×W×3`` or single-channel
``H×W``; OpenCV's BGR order exists only in this module. Every write is atomic, and a JSON
sidecar (same stem) is written *after* its image, so a sidecar marks a finished image.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
from os import PathLike
from pathlib import Path
from typing import Any, Mapping, Sequence

import cv2
import numpy as np

from sewer_jax.errors import InputError
from sewer_jax.geometry.cylinder import WallGrid
from sewer_jax.io._common import read_bytes, read_json_object
from sewer_jax.validate import require_int, require_number
from sewer_jax.io.atomic import atomic_write_bytes, atomic_write_json

_FORMATS = {".png": ".png", ".jpg": ".jpg", ".jpeg": ".jpg"}
# Keys the mosaic writer owns; ``extra`` must not silently override them.
_RESERVED_SIDECAR_KEYS = frozenset(
    {"mm_per_px", "z0_m", "theta0_deg", "rows", "cols", "diameter_mm", "sections", "section",
     "row0"})


# ---------------------------------------------------------------------- single images
def sidecar_path(image_path: str | PathLike) -> Path:
    """``wall.png`` → ``wall.json``."""
    return Path(image_path).with_suffix(".json")


def _check_array(array: np.ndarray, ext: str) -> None:
    """Raise ValueError unless ``array`` can be written as ``ext`` (``.png`` or ``.jpg``)."""
    allowed = (np.uint8, np.uint16) if ext == ".png" else (np.uint8,)
    if array.dtype not in allowed:
        names = " or ".join(np.dtype(d).name for d in allowed)
        raise ValueError(f"{ext} images must be {names}, got {array.dtype}")
    channels_ok = array.ndim == 2 or (array.ndim == 3 and array.shape[2] in (1, 3))
    if not channels_ok:
        raise ValueError(f"expected an image of shape HxW, HxWx1 or HxWx3, got {array.shape}")
    if array.size == 0:
        raise ValueError(f"cannot write an empty image of shape {array.shape}")


def _format_of(suffix: str) -> str:
    ext = _FORMATS.get(suffix.lower())
    if ext is None:
        raise ValueError(f"cannot write {suffix!r} images; use one of {', '.join(_FORMATS)}")
    return ext


def encode_image(array: np.ndarray, suffix: str, *, quality: int = 95) -> bytes:
    """Encode an RGB or grey ``uint8`` (``uint16`` for PNG) array as PNG or JPEG bytes."""
    array = np.asarray(array)
    ext = _format_of(suffix)
    _check_array(array, ext)
    if array.ndim == 3:  # HxWx1 → grey; RGB → OpenCV's BGR
        array = array[..., 0] if array.shape[2] == 1 else array[..., ::-1]
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == ".jpg" else []
    ok, buffer = cv2.imencode(ext, np.ascontiguousarray(array), params)
    if not ok:  # pragma: no cover - OpenCV refuses only inputs rejected above
        raise ValueError(f"OpenCV could not encode a {array.shape} {array.dtype} image as {ext}")
    return buffer.tobytes()


def write_image(path: str | PathLike, array: np.ndarray, sidecar: Mapping[str, Any] | None = None,
                *, quality: int = 95) -> Path:
    """Write an image (format from the extension: png, jpg) atomically; returns its path.

    With ``sidecar``, ``<stem>.json`` is written after the image. A stale sidecar from an
    earlier run is removed first, so an interruption never pairs an old sidecar with a new
    image. ``quality`` is the JPEG quality (ignored for PNG). Bad dtype/shape → ValueError.
    """
    path = Path(path)
    data = encode_image(array, path.suffix, quality=quality)
    if sidecar is not None:
        sidecar_path(path).unlink(missing_ok=True)
    atomic_write_bytes(path, data)
    if sidecar is not None:
        atomic_write_json(sidecar_path(path), dict(sidecar))
    return path


def read_image(path: str | PathLike, *, grayscale: bool = False, unchanged: bool = False
               ) -> np.ndarray:
    """Read an image as ``uint8`` RGB ``H×W×3``; any failure is an InputError naming the file.

    ``grayscale=True`` gives ``H×W``; ``unchanged=True`` keeps what is stored (channels and
    bit depth, e.g. a single-channel label map; colour is still returned as RGB/RGBA).
    """
    if grayscale and unchanged:
        raise ValueError("grayscale and unchanged are mutually exclusive")
    path = Path(path)
    data = read_bytes(path)
    # The pixels as stored, never turned by an EXIF orientation tag: a fisheye frame's
    # pixels are its calibration, and a turned frame would unroll a quarter turn off.
    flag = (cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION if grayscale else
            cv2.IMREAD_UNCHANGED if unchanged else
            cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    except cv2.error:
        image = None
    if image is None:
        raise InputError("cannot decode image (corrupt or unsupported format)", file=path)
    if image.ndim == 3 and image.shape[2] == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGBA)
    return image


def read_sidecar(image_path: str | PathLike) -> dict[str, Any]:
    """The JSON sidecar of an image (``<stem>.json``); InputError naming it if missing/invalid."""
    return read_json_object(sidecar_path(image_path))


# ---------------------------------------------------------------------- mosaics
def rows_per_section(grid: WallGrid, section_m: float) -> int:
    """Rows of one mosaic section ``section_m`` long (``stitch.section_m``, SPEC §4)."""
    if not section_m > 0:
        raise ValueError(f"section_m must be positive, got {section_m!r}")
    return max(1, round(section_m / grid.m_per_px))


def _section_name(stem: str, index: int, suffix: str = ".png") -> str:
    return f"{stem}-{index:03d}{suffix}"


def _remove_stale(out_dir: Path, stem: str, *, keep_single: bool, keep_sections: int) -> None:
    """Remove files of ``stem`` that the new layout will not write, so layouts never mix.

    The index ``stem.json`` goes first: while the new files are written, no index points to a
    half-replaced set.
    """
    (out_dir / f"{stem}.json").unlink(missing_ok=True)
    if not keep_single:
        (out_dir / f"{stem}.png").unlink(missing_ok=True)
    pattern = re.compile(rf"{re.escape(stem)}-(\d{{3,}})\.(png|json)")
    for path in out_dir.glob(f"{stem}-*"):
        match = pattern.fullmatch(path.name)
        if match and int(match.group(1)) >= keep_sections:
            path.unlink(missing_ok=True)


def _section_grid(grid: WallGrid, row0: int, rows: int) -> WallGrid:
    return WallGrid(rows=rows, cols=grid.cols, mm_per_px=grid.mm_per_px,
                    z0_m=float(grid.z0_m) + row0 * grid.m_per_px, theta0_deg=grid.theta0_deg)


class MosaicWriter:
    """Writes a map on a mosaic's grid (the mosaic itself, labels, an overlay) piece by piece
    in the SPEC §4 layout, so a caller that makes it row by row holds one section at a time.

    The pieces are ``section_rows``'s (see :func:`write_mosaic`); :meth:`write` takes them in
    order, :meth:`finish` writes the ``stem.json`` index last. Made, it removes the files of
    the other layout with the same stem and the old index: while the pieces are written no
    index points to a half-replaced set. In the single-image layout the image and its sidecar
    (which is the index) are written by :meth:`finish`.
    """

    def __init__(self, out_dir: str | PathLike, grid: WallGrid, diameter_mm: float, *,
                 stem: str = "mosaic", section_rows: int | Sequence[int] | None = None,
                 extra: Mapping[str, Any] | None = None):
        self.out_dir, self.grid, self.stem = Path(out_dir), grid, stem
        self.diameter_mm = diameter_mm
        self.extra = dict(extra or {})
        if clash := _RESERVED_SIDECAR_KEYS & self.extra.keys():
            raise ValueError(f"extra must not set {', '.join(sorted(clash))}")
        counts = _section_counts(section_rows, grid.rows)
        self.sectioned = counts is not None
        counts = counts or [grid.rows]
        self.pieces = list(zip(np.cumsum([0, *counts[:-1]]).tolist(), counts))  # (row0, rows)
        self.written: list[Path] = []
        self._sections: list[dict] = []
        self._single: np.ndarray | None = None
        _remove_stale(self.out_dir, stem, keep_single=not self.sectioned,
                      keep_sections=len(counts) if self.sectioned else 0)

    @property
    def done(self) -> int:
        """How many pieces have been written."""
        return len(self._sections) + (self._single is not None)

    def write(self, array: np.ndarray, **own: Any) -> None:
        """The next piece's rows; ``own`` goes to its sidecar only (over ``extra``)."""
        if self.done == len(self.pieces):
            raise ValueError(f"all {len(self.pieces)} pieces of {self.stem} are written")
        row0, rows = self.pieces[self.done]
        array = np.asarray(array)
        _check_array(array, ".png")
        if array.shape[:2] != (rows, self.grid.cols):
            raise ValueError(f"piece {self.done} of {self.stem} must be {rows} x "
                             f"{self.grid.cols}, got {array.shape}")
        if not self.sectioned:
            self._single = array
            return
        k = len(self._sections)
        part = _section_grid(self.grid, row0, rows)
        image = self.out_dir / _section_name(self.stem, k)
        meta = part.to_sidecar(self.diameter_mm, **{**self.extra, **own}, section=k, row0=row0)
        self.written += [write_image(image, array, sidecar=meta), sidecar_path(image)]
        self._sections.append({"file": image.name, "z0_m": float(part.z0_m), "rows": rows})

    def finish(self, **index_extra: Any) -> list[Path]:
        """Write the index (with ``index_extra`` too) → every file written, the index last."""
        if self.done != len(self.pieces):
            raise ValueError(f"{self.stem}: {self.done} of {len(self.pieces)} pieces written")
        index = self.grid.to_sidecar(self.diameter_mm, **self.extra, **index_extra)
        single = self.out_dir / f"{self.stem}.png"
        if self.sectioned:
            self.written.append(atomic_write_json(sidecar_path(single),
                                                  {**index, "sections": self._sections}))
        else:
            self.written += [write_image(single, self._single, sidecar=index),
                             sidecar_path(single)]
        return self.written


def write_mosaic(out_dir: str | PathLike, array: np.ndarray, grid: WallGrid, diameter_mm: float,
                 *, stem: str = "mosaic", section_rows: int | Sequence[int] | None = None,
                 extra: Mapping[str, Any] | None = None) -> list[Path]:
    """Write a mosaic (or a label map / overlay on the same grid) in the SPEC §4 layout.

    One ``stem.png`` + ``stem.json`` when the mosaic has at most ``section_rows`` rows (or
    ``section_rows`` is None); otherwise ``stem-000.png``, ``stem-001.png``, … each with its
    own sidecar (its ``z0_m``, ``rows`` and ``row0``, its first row in the whole mosaic), and
    ``stem.json`` lists them under ``"sections"``. ``section_rows`` may also list every
    section's rows (another mosaic's sections, followed exactly). Files of the other layout
    with the same stem are removed first, and the ``stem.json`` index is written last.
    Returns every file written, in order (the index last). (:class:`MosaicWriter` writes
    one section at a time.)
    """
    array = np.asarray(array)
    _check_array(array, ".png")  # before any old file is removed
    if array.shape[:2] != (grid.rows, grid.cols):
        raise ValueError(f"array of shape {array.shape} does not match the grid "
                         f"({grid.rows} rows x {grid.cols} cols)")
    writer = MosaicWriter(out_dir, grid, diameter_mm, stem=stem, section_rows=section_rows,
                          extra=extra)
    for row0, rows in writer.pieces:
        writer.write(array[row0:row0 + rows])
    return writer.finish()


def _section_counts(section_rows: int | Sequence[int] | None, rows: int) -> list[int] | None:
    """The rows of each section :func:`write_mosaic` writes; None: one image."""
    if section_rows is None:
        return None
    if isinstance(section_rows, (int, np.integer)) and not isinstance(section_rows, bool):
        if section_rows <= 0:
            raise ValueError(f"section_rows must be a positive int, got {section_rows!r}")
        if rows <= section_rows:
            return None
        count = math.ceil(rows / section_rows)
        return [section_rows] * (count - 1) + [rows - (count - 1) * section_rows]
    if isinstance(section_rows, (str, bool)) or not isinstance(section_rows, Sequence):
        raise ValueError(f"section_rows must be a positive int or a list of them, got "
                         f"{section_rows!r}")
    counts = [int(n) for n in section_rows]
    if not counts or min(counts) <= 0 or sum(counts) != rows:
        raise ValueError(f"the sections' rows {counts} must be positive and add up to the "
                         f"mosaic's {rows}")
    return counts


def _index_path(path_or_dir: str | PathLike, stem: str) -> Path:
    """A folder → ``folder/stem.json``; ``mosaic.png`` or ``mosaic.json`` → ``mosaic.json``."""
    path = Path(path_or_dir)
    if path.is_dir():
        return path / f"{stem}.json"
    if path.exists() or path.suffix:
        return sidecar_path(path)
    raise InputError("folder not found", file=path)


def _check_shape(shape: Sequence[int], grid: WallGrid, *, file: Path, meta_file: Path) -> None:
    """An image of ``shape`` (rows, cols, ...) holds ``grid``; InputError naming it if not."""
    for key, actual, expected in (("rows", shape[0], grid.rows), ("cols", shape[1], grid.cols)):
        if actual != expected:
            raise InputError(f"image has {actual} {key} but {meta_file.name} says {expected}",
                             file=file, key=key)


@dataclasses.dataclass(frozen=True)
class MosaicLayout:
    """Where a stored mosaic's pixels are, checked but not decoded (:func:`mosaic_layout`):
    its grid and index, and per stored image (one, or each section) the file and the rows."""

    index_file: Path
    grid: WallGrid
    meta: dict
    files: tuple[Path, ...]
    pieces: tuple[tuple[int, int], ...]  # (row0, rows) of each file in the whole mosaic
    sectioned: bool

    @property
    def section_rows(self) -> list[int] | None:
        """Each section's rows (what maps made from it follow), or None: one image."""
        return [rows for _, rows in self.pieces] if self.sectioned else None

    def check_files(self) -> None:
        """Every stored image is there with the rows and columns the index gives (a PNG's
        header is read, any other format decoded); InputError naming the file otherwise. A
        caller about to replace what was made from the mosaic finds a bad section first."""
        for k, (file, (row0, rows)) in enumerate(zip(self.files, self.pieces)):
            size = _png_size(file)
            if size is None:
                self.read(k)
            else:
                _check_shape((size[1], size[0]), _section_grid(self.grid, row0, rows),
                             file=file, meta_file=self.index_file)

    def read(self, k: int, *, unchanged: bool = False) -> np.ndarray:
        """The rows of stored image ``k`` (see :func:`read_mosaic` for ``unchanged``)."""
        row0, rows = self.pieces[k]
        image = read_image(self.files[k], unchanged=unchanged)
        _check_shape(image.shape, _section_grid(self.grid, row0, rows), file=self.files[k],
                     meta_file=self.index_file)
        return image


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` from a PNG's header, None if the file is no PNG."""
    try:
        with open(path, "rb") as file:
            head = file.read(24)
    except FileNotFoundError:
        raise InputError("file not found", file=path) from None
    except OSError as err:
        raise InputError(f"cannot read: {err.strerror or err}", file=path) from None
    if head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def mosaic_layout(path_or_dir: str | PathLike, stem: str = "mosaic") -> MosaicLayout:
    """The layout of a mosaic written by :func:`write_mosaic` (either), its index checked;
    InputError naming the file and key where it is malformed. Nothing is decoded."""
    index_file = _index_path(path_or_dir, stem)
    meta = read_json_object(index_file)
    grid = WallGrid.from_sidecar(meta, file=index_file)
    require_number(meta, "diameter_mm", file=index_file)
    if "sections" not in meta:
        return MosaicLayout(index_file, grid, meta, (index_file.with_suffix(".png"),),
                            ((0, grid.rows),), False)
    sections = meta["sections"]
    if not isinstance(sections, list) or not sections:
        raise InputError("expected a non-empty list of sections", file=index_file,
                         key="sections")
    files, pieces = [], []
    row0 = 0
    for k, entry in enumerate(sections):
        key = f"sections[{k}]"
        if not isinstance(entry, Mapping) or not isinstance(entry.get("file"), str):
            raise InputError('expected an object with a "file" name', file=index_file, key=key)
        rows = require_int(entry, "rows", file=index_file, prefix=key)
        z0_m = require_number(entry, "z0_m", file=index_file, prefix=key, positive=False)
        expected_z0 = float(grid.z0_m) + row0 * grid.m_per_px
        if not math.isclose(z0_m, expected_z0, rel_tol=0.0, abs_tol=1e-6):
            if files:  # the section before may hold other rows than listed: name its file
                _check_shape(read_image(files[-1]).shape, _section_grid(grid, *pieces[-1]),
                             file=files[-1], meta_file=index_file)
            raise InputError(f"section starts at z0_m={z0_m!r}, but the sections "
                             f"before it end at {expected_z0!r}", file=index_file,
                             key=f"{key}.z0_m")
        files.append(index_file.parent / entry["file"])
        pieces.append((row0, rows))
        row0 += rows
    if row0 != grid.rows:
        raise InputError(f"sections have {row0} rows in all, but rows is {grid.rows}",
                         file=index_file, key="rows")
    return MosaicLayout(index_file, grid, meta, tuple(files), tuple(pieces), True)


def mosaic_files(out_dir: str | PathLike, stem: str = "mosaic") -> list[Path] | None:
    """Every file of ``stem``'s mosaic in ``out_dir``, as its index names them: the index
    (``stem.json``, the single image's sidecar) and ``stem.png``, or the index and each
    section's image and sidecar. None where the index does not read or names no images."""
    index_file = Path(out_dir) / f"{stem}.json"
    try:
        sections = read_json_object(index_file).get("sections")
    except InputError:
        return None
    if sections is None:
        return [index_file, index_file.with_suffix(".png")]
    if not isinstance(sections, list) or not sections:
        return None
    files = [index_file]
    for entry in sections:
        if not isinstance(entry, Mapping) or not isinstance(entry.get("file"), str):
            return None
        image = index_file.parent / entry["file"]
        files += [image, sidecar_path(image)]
    return files


def _whole_mosaic_files(out_dir: str | PathLike, stem: str) -> list[Path] | None:
    """:func:`mosaic_files`, or None unless every one of them is there."""
    files = mosaic_files(out_dir, stem)
    return files if files is not None and all(path.is_file() for path in files) else None


def mosaic_digest(out_dir: str | PathLike, stem: str = "mosaic") -> str | None:
    """sha256 of every file of ``stem``'s mosaic (:func:`mosaic_files`: names and bytes), or
    None where one is missing: what a map made from the mosaic records of it."""
    files = _whole_mosaic_files(out_dir, stem)
    if files is None:
        return None
    digest = hashlib.sha256()
    for path in files:
        digest.update(path.name.encode() + b"\0" + read_bytes(path) + b"\0")
    return digest.hexdigest()


def mosaic_is_whole(out_dir: str | PathLike, stem: str = "mosaic") -> bool:
    """Whether ``stem``'s index in ``out_dir`` reads and every image it names is there with its
    sidecar (cheap: nothing is decoded) — a finished mosaic that nobody has deleted from."""
    return _whole_mosaic_files(out_dir, stem) is not None


def read_mosaic(path_or_dir: str | PathLike, stem: str = "mosaic", *, unchanged: bool = False
                ) -> tuple[np.ndarray, WallGrid, dict[str, Any]]:
    """Read a mosaic written by :func:`write_mosaic` (either layout) → ``(array, grid, meta)``.

    ``path_or_dir`` is the output folder (then ``stem`` picks the file), ``stem.png`` or
    ``stem.json``. Sections are concatenated (:func:`mosaic_layout` reads them one by one).
    ``unchanged=True`` keeps the stored channels (use it for single-channel label maps);
    otherwise the result is RGB ``H×W×3``.
    """
    layout = mosaic_layout(path_or_dir, stem)
    array = layout.read(0, unchanged=unchanged)
    if len(layout.files) > 1:  # filled section by section: one whole copy, not two
        first = array
        array = np.empty((layout.grid.rows, *first.shape[1:]), first.dtype)
        array[:len(first)] = first
        del first
        for k in range(1, len(layout.files)):
            part = layout.read(k, unchanged=unchanged)
            if part.shape[1:] != array.shape[1:] or part.dtype != array.dtype:
                raise InputError(f"section holds {part.dtype} {part.shape[1:]} pixels, the "
                                 f"first {array.dtype} {array.shape[1:]}",
                                 file=layout.files[k])
            row0, rows = layout.pieces[k]
            array[row0:row0 + rows] = part
    return array, layout.grid, layout.meta
