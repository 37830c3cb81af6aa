"""Atomic file writes (SPEC §4): an interrupted run never leaves a truncated, finished-looking file.

Data goes to a hidden temporary file in the target's own folder (a rename is atomic only within
one file system), is flushed and fsync'ed, and is then renamed over the target with
:func:`os.replace`. On any failure the temporary file is removed and the old target, if any,
is left untouched.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import tempfile
from os import PathLike
from pathlib import Path
from typing import Any, Iterator

from sewer_jax.errors import InputError


def _current_umask() -> int:
    # os.umask can only be read by setting it; do it once, at import, before threads exist.
    mask = os.umask(0)
    os.umask(mask)
    return mask


# NamedTemporaryFile creates files with mode 0600; finished files get the usual 0666 & ~umask.
_FILE_MODE = 0o666 & ~_current_umask()


def _fsync_folder(folder: Path) -> None:
    """Make the rename itself durable (best effort: not every platform can open folders)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def make_folder(path: str | PathLike) -> Path:
    """Create the folder ``path`` (and its parents) unless it exists; a file in its place
    raises ``NotADirectoryError`` naming it, not a bare "File exists"."""
    path = Path(path)
    for folder in (path, *path.parents):
        if folder.exists() and not folder.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, "expected a folder (or none, to create it), "
                                                    "found a file", str(folder))
        if folder.is_dir():
            break
    path.mkdir(parents=True, exist_ok=True)
    return path


def atomic_write_bytes(path: str | PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, creating missing parent folders; returns the path.
    A failure (no room, a read-only disk, a folder in the way) raises ``OSError`` naming
    ``path``, not the temporary file."""
    path = Path(path)
    make_folder(path.parent)

    def naming_path(err: OSError) -> OSError:
        return OSError(err.errno, f"cannot write: {err.strerror or err}", str(path))

    try:
        tmp = tempfile.NamedTemporaryFile(dir=path.parent, delete=False,
                                          prefix=f".{path.name}.", suffix=".tmp")
    except OSError as err:
        raise naming_path(err) from err
    try:
        with tmp:
            tmp.write(data)
            tmp.flush()
            os.fsync(tmp.fileno())
        os.chmod(tmp.name, _FILE_MODE)
        os.replace(tmp.name, path)
    except BaseException as err:
        with contextlib.suppress(OSError):
            os.unlink(tmp.name)
        if isinstance(err, OSError):
            raise naming_path(err) from err
        raise
    _fsync_folder(path.parent)
    return path


_TEMPORARY_NAME = re.compile(r"\..+\.[a-z0-9_]{8}\.tmp")  # atomic_write_bytes' own names


LOCK_NAME = ".sewer-jax.lock"


@contextlib.contextmanager
def folder_lock(folder: str | PathLike) -> Iterator[Path]:
    """Hold ``folder`` for this process (an advisory lock on ``.sewer-jax.lock`` in it): a
    second run into the same folder would remove the first one's temporary files and both
    would rewrite its records. The operating system drops the lock when the process ends,
    however it ends, so a killed run leaves nothing to clean up; the empty file stays.
    Where ``fcntl`` is missing (Windows) nothing is locked."""
    path = Path(folder) / LOCK_NAME
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield path
        return
    with open(path, "a+b") as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise InputError("another sewer-jax process is writing into this folder; wait "
                             "for it or give another folder", file=folder) from None
        try:
            yield path
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def remove_interrupted_writes(folder: str | PathLike) -> list[Path]:
    """Remove the temporary files that writes into ``folder`` killed before their rename left
    behind (a SIGKILL or a power cut runs no clean-up); returns them. Call it only where no
    other process is writing into ``folder``."""
    removed = []
    for path in Path(folder).glob(".*.tmp"):
        if _TEMPORARY_NAME.fullmatch(path.name) and path.is_file():
            with contextlib.suppress(OSError):
                path.unlink()
                removed.append(path)
    return removed


def atomic_write_text(path: str | PathLike, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def _json_default(obj: Any) -> Any:
    """Serialise NumPy/JAX scalars and arrays and paths, which sidecars often carry."""
    if isinstance(obj, PathLike):
        return os.fspath(obj)
    if hasattr(obj, "tolist"):  # numpy / jax scalars and arrays
        return obj.tolist()
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def json_text(obj: Any) -> str:
    """``obj`` as the JSON text :func:`atomic_write_json` writes (indent 2, trailing newline);
    NaN and infinity raise ValueError: they are not JSON and other tools would reject them."""
    return json.dumps(obj, indent=2, allow_nan=False, default=_json_default) + "\n"


def atomic_write_json(path: str | PathLike, obj: Any) -> Path:
    """Write ``obj`` as JSON (:func:`json_text`) atomically."""
    return atomic_write_text(path, json_text(obj))
