"""Frame sources: the images of an inspection, read one at a time as ``uint8`` RGB ``H×W×3``.

A source behaves like a read-only sequence (``len``, ``source[k]``, iteration), so the
stages take either a list of arrays or a source. Every frame read is checked against the
camera's size, and every failure is an :class:`InputError` naming the frame.
"""

from __future__ import annotations

import abc
import os
import threading
from os import PathLike
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from sewer_jax.errors import InputError
from sewer_jax.io._common import check_file
from sewer_jax.io.images import read_image

_FORMAT_ERRORS = (KeyError, ValueError, IndexError, AttributeError, TypeError, MemoryError,
                  OverflowError)  # the last two: a field width of a billion digits


class FrameSource(abc.ABC):
    """``count`` frames of size ``expected_size = (height, width)``, read on demand."""

    #: Whether reading frames out of order costs no more than in order (files: yes; a video
    #: decodes every frame between, from its start to go back).
    cheap_random_access = True

    def __init__(self, count: int, expected_size: tuple[int, int]):
        if isinstance(count, bool) or not isinstance(count, int) or count <= 0:
            raise ValueError(f"count must be a positive int, got {count!r}")
        self.count = count
        self.expected_size = (int(expected_size[0]), int(expected_size[1]))

    # -------------------------------------------------------------- to implement
    @abc.abstractmethod
    def _read(self, index: int) -> np.ndarray:
        """Frame ``index`` (already range-checked) as an RGB array, not yet size-checked."""

    @abc.abstractmethod
    def name(self, index: int) -> str:
        """How error messages refer to frame ``index`` (a path, or ``video.mp4#17``)."""

    @abc.abstractmethod
    def files(self) -> list[Path]:
        """The files the frames are read from (for telling whether they changed)."""

    # -------------------------------------------------------------- sequence protocol
    def __len__(self) -> int:
        return self.count

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` as ``uint8`` RGB ``(height, width, 3)``; negative indices count back."""
        index = self._normalise(index)
        frame = self._read(index)
        self._check_size(index, frame)
        return frame

    def __getitem__(self, index: int) -> np.ndarray:
        return self.read(index)

    def __iter__(self) -> Iterator[np.ndarray]:
        for index in range(self.count):
            yield self.read(index)

    def check(self, *, thorough: bool = False) -> None:
        """Cheap up-front checks (files present, enough frames); InputError on the first problem.
        ``thorough``: also what takes a pass over the source (a video's frames counted)."""

    def close(self) -> None:
        """Release open files; the source reopens them if read again."""

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    # -------------------------------------------------------------- helpers
    def _normalise(self, index: int) -> int:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise TypeError(f"frame index must be an int, got {type(index).__name__}")
        k = int(index) + self.count if index < 0 else int(index)
        if not 0 <= k < self.count:
            raise IndexError(f"frame {index} out of range for {self.count} frames")
        return k

    def _check_size(self, index: int, frame: np.ndarray) -> None:
        height, width = self.expected_size
        if frame.shape == (height, width, 3):
            return
        if frame.ndim < 2:
            got = f"an array of shape {frame.shape}"
        else:
            channels = frame.shape[2] if frame.ndim == 3 else 1
            got = f"{frame.shape[1]}x{frame.shape[0]} pixels" + (
                f" with {channels} channels" if channels != 3 else "")
        raise InputError(f"frame is {got} (width x height); the camera expects {width}x{height} "
                         "(camera.width x camera.height)", file=self.name(index))


class PatternFrames(FrameSource):
    """Image files named by ``pattern.format(index=k)``, relative to the inspection folder."""

    def __init__(self, root: str | PathLike, pattern: str, count: int,
                 expected_size: tuple[int, int]):
        super().__init__(count, expected_size)
        self.root = Path(root)
        self.pattern = pattern
        first = self._format(0)
        # A pattern without {index} names one file for every frame: certainly a mistake.
        if count > 1 and self._format(1) == first:
            raise InputError(f"pattern {pattern!r} gives the same file for every frame; it "
                             "must contain {index} (e.g. frames/{index:05d}.jpg)",
                             key="frames.pattern")

    def _format(self, index: int) -> str:
        try:
            return self.pattern.format(index=index)
        except _FORMAT_ERRORS as err:
            raise InputError(f"cannot format pattern {self.pattern!r} with index={index} "
                             f"({type(err).__name__}: {err}); expected e.g. "
                             "frames/{index:05d}.jpg", key="frames.pattern") from None

    def path(self, index: int) -> Path:
        """The file of frame ``index``."""
        return self.root / self._format(self._normalise(index))

    def name(self, index: int) -> str:
        return str(self.path(index))

    def files(self) -> list[Path]:
        return [self.path(index) for index in range(self.count)]

    def check(self, *, thorough: bool = False) -> None:
        """Every frame file exists and is non-empty (decoding is left to :meth:`read`; a
        thorough check has nothing to add)."""
        for index in range(self.count):
            path = self.path(index)
            try:
                stat = os.stat(path)
            except (OSError, ValueError):  # ValueError: a NUL byte in the pattern
                raise InputError(f"frame {index} of {self.count} is missing", file=path,
                                 key="frames.pattern") from None
            if not os.path.isfile(path) or stat.st_size == 0:
                what = "not a file" if not os.path.isfile(path) else "an empty file"
                raise InputError(f"frame {index} of {self.count} is {what}", file=path,
                                 key="frames.pattern")

    def _read(self, index: int) -> np.ndarray:
        try:
            return read_image(self.path(index))
        except InputError as err:
            raise InputError(f"frame {index} of {self.count}: {err.message}", file=err.file,
                             key="frames.pattern") from None

    def __repr__(self) -> str:
        return f"PatternFrames({str(self.root)!r}, {self.pattern!r}, count={self.count})"


def open_capture(path: Path) -> cv2.VideoCapture:
    """An OpenCV capture of ``path`` whose FFmpeg decoder keeps quiet: a damaged file's
    warnings would otherwise precede the one-line error that names it (a user's own
    ``OPENCV_FFMPEG_LOGLEVEL`` is kept; FFmpeg reads it when the first capture opens)."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # AV_LOG_QUIET
    return cv2.VideoCapture(str(path))


class VideoFrames(FrameSource):
    """The first ``count`` frames of a video file, decoded with OpenCV.

    The capture stays open between reads, so reading in order decodes each frame once.
    Frames are only ever reached by decoding forward: a skip grabs the frames between, a read
    backwards reopens the file and grabs from its start. OpenCV's seek
    (``CAP_PROP_POS_FRAMES``) is not used: for MPEG-2 transport streams and raw MJPEG it
    reports success and lands on another frame. The last frame read is kept, so reading it
    again costs nothing. Reads are serialised by a lock (one decoder). Use it as a context
    manager or call :meth:`close`.
    """

    cheap_random_access = False

    def __init__(self, path: str | PathLike, count: int, expected_size: tuple[int, int]):
        super().__init__(count, expected_size)
        self.path = check_file(path, key="frames.video", what="video")
        self._capture: cv2.VideoCapture | None = None
        self._next = 0  # index of the frame the open capture returns next
        self._last: tuple[int, np.ndarray] | None = None  # (index, RGB frame) last decoded
        self._lock = threading.Lock()
        self._open()

    def _open(self) -> cv2.VideoCapture:
        if self._capture is None:
            capture = open_capture(self.path)
            if not capture.isOpened():
                capture.release()
                raise InputError("cannot open video (corrupt or unsupported format)",
                                 file=self.path, key="frames.video")
            self._capture, self._next = capture, 0
        return self._capture

    def name(self, index: int) -> str:
        return f"{self.path}#{index}"

    def files(self) -> list[Path]:
        return [self.path]

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
        self._next = 0

    def __del__(self) -> None:
        if getattr(self, "_capture", None) is not None:
            self.close()

    def __getstate__(self) -> dict:
        # An OpenCV capture cannot be pickled; a copy reopens the file when it first reads.
        state = {**self.__dict__, "_capture": None, "_next": 0, "_last": None}
        del state["_lock"]
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def count_frames(self) -> int:
        """Frames actually decodable, counted by grabbing them all (slow: error paths only)."""
        capture = open_capture(self.path)
        try:
            n = 0
            while capture.grab():
                n += 1
            return n
        finally:
            capture.release()

    def _too_short(self, available: int) -> InputError:
        return InputError(f"video has only {available} frames, frames.count says {self.count}",
                          file=self.path, key="frames.count")

    def check(self, *, thorough: bool = False) -> None:
        """Fail early if the container says it holds fewer than ``count`` frames (or, with
        ``thorough``, if fewer can be grabbed: a truncated file keeps its header's count).

        The container's count is only an estimate for some formats, so a shortfall is
        confirmed by counting before it is reported.
        """
        reported = int(self._open().get(cv2.CAP_PROP_FRAME_COUNT))
        if thorough or 0 < reported < self.count:
            available = self.count_frames()
            if available < self.count:
                raise self._too_short(available)

    def _read(self, index: int) -> np.ndarray:
        with self._lock:
            if self._last is not None and self._last[0] == index:
                return self._last[1].copy()
            if index < self._next:
                self.close()  # back to the start: the only exact way backwards
            capture = self._open()
            ok = True
            while ok and self._next < index:
                ok = capture.grab()
                self._next += 1
            frame = capture.read()[1] if ok else None
            if frame is None:
                self.close()  # the capture's position is unknown now
                available = self.count_frames()
                if available <= index:
                    raise self._too_short(available)
                raise InputError("cannot decode this video frame", file=self.name(index),
                                 key="frames.video")
            self._next = index + 1
            code = cv2.COLOR_GRAY2RGB if frame.ndim == 2 else cv2.COLOR_BGR2RGB
            self._last = (index, cv2.cvtColor(frame, code))
            return self._last[1].copy()

    def __repr__(self) -> str:
        return f"VideoFrames({str(self.path)!r}, count={self.count})"
