"""Shared checks for user files: existence and JSON parsing (typed values: sewer_jax.validate).

Every helper raises :class:`InputError` naming the file and the dotted key, so readers of
``inspection.json``, sidecars and mosaics report problems the same way.
"""

from __future__ import annotations

import json
from os import PathLike
from pathlib import Path
from typing import Any

from sewer_jax.errors import InputError
from sewer_jax.validate import json_type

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


class _DuplicateKey(Exception):
    pass


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object that names a key twice is refused: which of the two was meant?"""
    obj = dict(pairs)
    if len(obj) != len(pairs):
        seen = set()
        raise _DuplicateKey(next(k for k, _ in pairs if k in seen or seen.add(k)))
    return obj


def read_json_object(path: str | PathLike) -> dict[str, Any]:
    """Parse a JSON file whose top level must be an object; errors give line and column."""
    path = Path(path)
    data = read_bytes(path)
    try:
        obj = json.loads(data.decode("utf-8-sig"), object_pairs_hook=_unique_keys)
    except _DuplicateKey as err:
        raise InputError("the key appears twice in one object", file=path, key=str(err)) from None
    except RecursionError:
        raise InputError("JSON nested too deeply", file=path) from None
    except UnicodeDecodeError as err:
        raise InputError(f"not UTF-8 text ({err.reason} at byte {err.start})", file=path) from None
    except json.JSONDecodeError as err:
        raise InputError(f"invalid JSON at line {err.lineno}, column {err.colno}: {err.msg}",
                         file=path) from None
    except ValueError as err:  # e.g. an integer of more digits than Python converts
        raise InputError(f"invalid JSON: {err}", file=path) from None
    if not isinstance(obj, dict):
        raise InputError(f"expected a JSON object at the top level, got {json_type(obj)}",
                         file=path)
    return obj
