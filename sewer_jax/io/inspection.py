"""The inspection folder (SPEC §3): ``inspection.json``, the frames and, if synthetic, ``truth/``.

:func:`load_inspection` validates everything a run needs before any work starts, so a typo
in ``inspection.json`` or a missing frame is one clear error naming the file and the key.
"""

from __future__ import annotations

import contextlib
import dataclasses
from os import PathLike
from pathlib import Path
from typing import Any, Iterator, Mapping

from sewer_jax.errors import InputError
from sewer_jax.geometry.camera import FisheyeCamera
from sewer_jax.io._common import read_json_object
from sewer_jax.io.atomic import atomic_write_json
from sewer_jax.io.frames import FrameSource, PatternFrames, VideoFrames
from sewer_jax.validate import optional_str, require_int, require_number, require_object

FORMAT = "sewer-jax/inspection@1"
INSPECTION_JSON = "inspection.json"
#: what a sewer pipe's nominal diameter and an inspection's frame spacing can be, mm: beyond
#: them a typing slip (metres for mm, a lost digit) would only fail far downstream
DIAMETER_RANGE_MM = (50.0, 6000.0)
SPACING_RANGE_MM = (0.1, 5000.0)


@dataclasses.dataclass(frozen=True)
class Inspection:
    """A validated inspection folder.

    Attributes:
        root: the inspection folder (frame paths are relative to it).
        camera: the lens (``camera`` block).
        diameter_mm, material: the pipe (``pipe`` block; material may be None).
        frame_count, spacing_mm: ``frames.count`` and the nominal (odometer) frame spacing.
        frames: the frame source (``frames.pattern`` or ``frames.video``).
        raw: the whole parsed ``inspection.json``, unknown keys included.
    """

    root: Path
    camera: FisheyeCamera
    diameter_mm: float
    material: str | None
    frame_count: int
    spacing_mm: float
    frames: FrameSource = dataclasses.field(compare=False, repr=False)
    raw: dict[str, Any] = dataclasses.field(repr=False)

    @property
    def radius_m(self) -> float:
        """Pipe radius in metres (SPEC §1: ``r = diameter_mm / 2000``)."""
        return self.diameter_mm / 2000.0

    @property
    def truth_dir(self) -> Path | None:
        """``root/truth`` for a synthetic inspection, else None."""
        truth = self.root / "truth"
        return truth if truth.is_dir() else None

    @property
    def json_path(self) -> Path:
        return self.root / INSPECTION_JSON


@contextlib.contextmanager
def _in_file(file: Path) -> Iterator[None]:
    """Attach ``file`` to InputErrors raised without one (e.g. by FisheyeCamera.from_dict)."""
    try:
        yield
    except InputError as err:
        if err.file is not None:
            raise
        raise InputError(err.message, file=file, key=err.key) from None


def _locate(path: str | PathLike) -> tuple[Path, Path]:
    """``path`` (folder or inspection.json) → ``(root folder, inspection.json)``."""
    path = Path(path)
    if path.is_dir():
        json_path = path / INSPECTION_JSON
        if not json_path.is_file():
            raise InputError(f"no {INSPECTION_JSON} in the inspection folder", file=json_path)
        return path, json_path
    if not path.exists():
        what = "inspection file" if path.suffix else "inspection folder"
        raise InputError(f"{what} not found", file=path)
    return path.parent, path


def _check_format(raw: Mapping[str, Any], file: Path) -> None:
    if "format" not in raw:
        raise InputError(f"missing required key; expected \"format\": \"{FORMAT}\"", file=file,
                         key="format")
    if raw["format"] != FORMAT:
        raise InputError(f"unsupported format {raw['format']!r}; expected {FORMAT!r}",
                         file=file, key="format")


def _frame_source(root: Path, block: Mapping[str, Any], count: int, camera: FisheyeCamera,
                  file: Path) -> FrameSource:
    """The source named by exactly one of ``frames.pattern`` / ``frames.video``."""
    pattern = optional_str(block, "pattern", file=file, prefix="frames", nonempty=True)
    video = optional_str(block, "video", file=file, prefix="frames", nonempty=True)
    if (pattern is None) == (video is None):
        problem = "both are given" if pattern is not None else "missing required key"
        raise InputError(f"{problem}; give exactly one of frames.pattern and frames.video",
                         file=file, key="frames.pattern")
    size = (camera.height, camera.width)
    with _in_file(file):
        if pattern is not None:
            source: FrameSource = PatternFrames(root, pattern, count, size)
        else:
            source = VideoFrames(root / video, count, size)
        source.check()
    return source


def load_inspection(path: str | PathLike) -> Inspection:
    """Read and validate an inspection folder (or its ``inspection.json``), SPEC §3.

    Checks the format tag, the camera, the pipe and the frames block, and that every frame
    file exists (pattern) or that the video opens and is long enough. Frames are decoded only
    when read. Every problem is an :class:`InputError` naming the file and the dotted key.
    """
    root, file = _locate(path)
    raw = read_json_object(file)
    _check_format(raw, file)
    with _in_file(file):
        if "camera" not in raw:
            raise InputError("missing required key", key="camera")
        camera = FisheyeCamera.from_dict(raw["camera"], prefix="camera")
    pipe = require_object(raw, "pipe", file=file)
    diameter_mm = require_number(pipe, "diameter_mm", file=file, prefix="pipe",
                                 within=DIAMETER_RANGE_MM)
    material = optional_str(pipe, "material", file=file, prefix="pipe")
    frames = require_object(raw, "frames", file=file)
    count = require_int(frames, "count", file=file, prefix="frames")
    spacing_mm = require_number(frames, "spacing_mm", file=file, prefix="frames",
                                within=SPACING_RANGE_MM)
    source = _frame_source(root, frames, count, camera, file)
    return Inspection(root=root, camera=camera, diameter_mm=diameter_mm, material=material,
                      frame_count=count, spacing_mm=spacing_mm, frames=source, raw=raw)


def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated with ``extra``; nested objects are merged, not replaced."""
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _merge(dict(out[key]), value)
        else:
            out[key] = value
    return out


def write_inspection_json(root: str | PathLike, camera: FisheyeCamera, diameter_mm: float,
                          frame_count: int, spacing_mm: float,
                          pattern: str = "frames/{index:05d}.jpg", material: str | None = None,
                          extra: Mapping[str, Any] | None = None, *, video: str | None = None
                          ) -> Path:
    """Write a SPEC §3 ``inspection.json`` into ``root`` atomically; returns its path.

    ``video`` (a path relative to ``root``) replaces ``pattern``. ``extra`` adds keys (e.g.
    ``{"synthetic": {...}}``); nested objects merge into the standard blocks, but ``format``
    cannot be changed.
    """
    extra = dict(extra or {})
    if "format" in extra:
        raise ValueError("extra must not change the format tag")
    pipe: dict[str, Any] = {"diameter_mm": float(diameter_mm)}
    if material is not None:
        pipe["material"] = material
    frames: dict[str, Any] = {"video": video} if video is not None else {"pattern": pattern}
    frames.update({"count": int(frame_count), "spacing_mm": float(spacing_mm)})
    doc = {"format": FORMAT, "camera": camera.to_dict(), "pipe": pipe, "frames": frames}
    return atomic_write_json(Path(root) / INSPECTION_JSON, _merge(doc, extra))
