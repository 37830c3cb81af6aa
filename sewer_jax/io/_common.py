"""Shared checks for user files: existence, JSON parsing and typed values from JSON blocks.

Every helper raises :class:`InputError` naming the file and the dotted key, so readers of
``inspection.json``, sidecars and mosaics report problems the same way.
"""

from __future__ import annotations

import json
import math
from os import PathLike
from pathlib import Path
from typing import Any, Mapping

from sewer_jax.errors import InputError

_MISSING = object()


def dotted(prefix: str | None, key: str) -> str:
    """``"pipe", "diameter_mm"`` → ``"pipe.diameter_mm"`` (just ``key`` without a prefix)."""
    return f"{prefix}.{key}" if prefix else key


def check_file(path: str | PathLike, *, key: str | None = None, what: str = "file") -> Path:
    """Return ``path`` as a Path if it is an existing, non-empty regular file."""
    path = Path(path)
    try:
        stat = path.stat()
    except FileNotFoundError:
        raise InputError(f"{what} not found", file=path, key=key) from None
    except OSError as err:
        raise InputError(f"cannot read {what}: {err.strerror}", file=path, key=key) from None
    if path.is_dir():
        raise InputError(f"expected a {what}, found a folder", file=path, key=key)
    if stat.st_size == 0:
        raise InputError("empty file", file=path, key=key)
    return path


def read_bytes(path: str | PathLike, *, key: str | None = None, what: str = "file") -> bytes:
    """The contents of a non-empty file, or an InputError (never a raw OSError)."""
    path = check_file(path, key=key, what=what)
    try:
        return path.read_bytes()
    except OSError as err:
        raise InputError(f"cannot read {what}: {err.strerror}", file=path, key=key) from None


def read_json_object(path: str | PathLike) -> dict[str, Any]:
    """Parse a JSON file whose top level must be an object; errors give line and column."""
    path = Path(path)
    data = read_bytes(path)
    try:
        obj = json.loads(data.decode("utf-8-sig"))
    except UnicodeDecodeError as err:
        raise InputError(f"not UTF-8 text ({err.reason} at byte {err.start})", file=path) from None
    except json.JSONDecodeError as err:
        raise InputError(f"invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}",
                         file=path) from None
    if not isinstance(obj, dict):
        raise InputError(f"expected a JSON object at the top level, got {_json_type(obj)}",
                         file=path)
    return obj


def _json_type(value: Any) -> str:
    names = {dict: "an object", list: "an array", str: "a string", bool: "a boolean",
             int: "a number", float: "a number", type(None): "null"}
    return names.get(type(value), type(value).__name__)


def _get(block: Mapping[str, Any], key: str, *, file, prefix: str | None, default=_MISSING):
    if key in block:
        return block[key]
    if default is not _MISSING:
        return default
    raise InputError("missing required key", file=file, key=dotted(prefix, key))


def require_object(block: Mapping[str, Any], key: str, *, file, prefix: str | None = None
                   ) -> Mapping[str, Any]:
    """``block[key]``, which must be a JSON object."""
    value = _get(block, key, file=file, prefix=prefix)
    if not isinstance(value, Mapping):
        raise InputError(f"expected an object, got {_json_type(value)}", file=file,
                         key=dotted(prefix, key))
    return value


def require_number(block: Mapping[str, Any], key: str, *, file, prefix: str | None = None,
                   positive: bool = True) -> float:
    """``block[key]`` as a finite float (``> 0`` unless ``positive=False``); bools rejected."""
    value = _get(block, key, file=file, prefix=prefix)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"expected a number, got {value!r}", file=file, key=dotted(prefix, key))
    if positive and value <= 0:
        raise InputError(f"must be positive, got {value!r}", file=file, key=dotted(prefix, key))
    return float(value)


def require_int(block: Mapping[str, Any], key: str, *, file, prefix: str | None = None,
                positive: bool = True) -> int:
    """``block[key]`` as an int (``> 0`` unless ``positive=False``); bools and 3.0 rejected."""
    value = _get(block, key, file=file, prefix=prefix)
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(f"expected an integer, got {value!r}", file=file,
                         key=dotted(prefix, key))
    if positive and value <= 0:
        raise InputError(f"must be a positive integer, got {value!r}", file=file,
                         key=dotted(prefix, key))
    return value


def optional_str(block: Mapping[str, Any], key: str, *, file, prefix: str | None = None,
                 nonempty: bool = False) -> str | None:
    """``block[key]`` as a string, or None when the key is absent or null."""
    value = _get(block, key, file=file, prefix=prefix, default=None)
    if value is None:
        return None
    if not isinstance(value, str) or (nonempty and not value.strip()):
        expected = "a non-empty string" if nonempty else "a string"
        raise InputError(f"expected {expected}, got {value!r}", file=file,
                         key=dotted(prefix, key))
    return value
