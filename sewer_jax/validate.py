"""Typed values from parsed JSON/YAML blocks, checked with errors that name the key.

Shared by every reader of user data — the camera block, inspection.json, sidecars — so they
all report a bad value the same way: ``<file>: <section.key>: <what was expected>``.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

from sewer_jax.errors import InputError

_MISSING = object()


def dotted(prefix: str | None, key: str) -> str:
    """``"pipe", "diameter_mm"`` → ``"pipe.diameter_mm"`` (just ``key`` without a prefix)."""
    return f"{prefix}.{key}" if prefix else key


def json_type(value: Any) -> str:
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
        raise InputError(f"expected an object, got {json_type(value)}", file=file,
                         key=dotted(prefix, key))
    return value


def is_finite_number(value: Any) -> bool:
    """Whether a parsed JSON value is a finite number (a boolean is not one; nor is an int
    beyond any float)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def require_number(block: Mapping[str, Any], key: str, *, file, prefix: str | None = None,
                   positive: bool = True, within: tuple[float, float] | None = None) -> float:
    """``block[key]`` as a finite float (``> 0`` unless ``positive=False``; inside the closed
    interval ``within`` if given); bools rejected."""
    value = _get(block, key, file=file, prefix=prefix)
    if not is_finite_number(value):
        shown = repr(value)
        if len(shown) > 40:
            shown = f"{shown[:20]}... ({len(shown)} characters)"
        raise InputError(f"expected a finite number, got {shown}", file=file,
                         key=dotted(prefix, key))
    if positive and value <= 0:
        raise InputError(f"must be positive, got {value!r}", file=file, key=dotted(prefix, key))
    if within is not None and not within[0] <= value <= within[1]:
        raise InputError(f"expected {within[0]:g} to {within[1]:g}, got {value!r}", file=file,
                         key=dotted(prefix, key))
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
