"""Errors that reach the user as one clear line (the CLI prints them and exits with 2).

Anything the user can fix — a bad inspection folder, a malformed poses.csv, an unknown config
key — raises one of these, naming the file and the key, instead of a traceback from deep
inside NumPy, OpenCV or JAX.
"""

from __future__ import annotations

from os import PathLike


class SewerJaxError(Exception):
    """Base class of every error the CLI reports as one line with exit code 2."""


class InputError(SewerJaxError):
    """A user-supplied file or value is missing, malformed or inconsistent.

    ``str(err)`` reads ``"<file>: <key>: <message>"`` with the parts that are known.
    """

    def __init__(self, message: str, *, file: str | PathLike | None = None, key: str | None = None):
        self.message = message
        self.file = None if file is None else str(file)
        self.key = key
        super().__init__(str(self))

    def __str__(self) -> str:
        parts = [p for p in (self.file, self.key) if p]
        return ": ".join([*parts, self.message])


class ConfigError(InputError):
    """A configuration file or a ``--set`` override is invalid. ``related``: the other keys
    of a check across several (the file that set one of them is named when ``key`` kept its
    default)."""

    def __init__(self, message: str, *, file: str | PathLike | None = None,
                 key: str | None = None, related: tuple[str, ...] = ()):
        self.related = tuple(related)
        super().__init__(message, file=file, key=key)
