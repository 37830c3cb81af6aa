"""``poses.csv`` (SPEC §4): one camera-to-world pose per frame, position and unit quaternion.

Numbers are written with ``repr(float(x))`` (the shortest string that parses back to the same
double), so writing and reading loses nothing. Reading is strict about structure (header,
columns, frame order) and returns float64 NumPy arrays whatever JAX's default precision is.
"""

from __future__ import annotations

import csv
import io
import math
import re
from os import PathLike
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax.errors import InputError
from sewer_jax.geometry.pose import Pose, matrix_to_quaternion, quaternion_to_matrix
from sewer_jax.io._common import read_bytes, read_json_object
from sewer_jax.io.atomic import atomic_write_text
from sewer_jax.validate import is_finite_number

POSES_HEADER = "frame,x_m,y_m,z_m,qw,qx,qy,qz"
_COLUMNS = tuple(POSES_HEADER.split(","))
# A stored quaternion may be off unit length by rounding; more than this means a broken file.
_NORM_TOLERANCE = 1e-3


def _as_float64(poses: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Rotations as quaternions and the positions, in float64 whatever the input precision."""
    with jax.enable_x64(True):
        R = jnp.asarray(np.asarray(poses.R, np.float64))
        q = np.asarray(matrix_to_quaternion(R))
    return q, np.asarray(poses.t, np.float64)


def write_poses_csv(path: str | PathLike, poses: Pose) -> Path:
    """Write a batched ``Pose`` ``[K]`` as ``poses.csv`` atomically (quaternions with qw ≥ 0)."""
    if len(poses.batch_shape) != 1 or poses.batch_shape[0] == 0:
        raise ValueError(f"expected a Pose batched over frames [K], got batch shape "
                         f"{poses.batch_shape}")
    q, t = _as_float64(poses)
    bad = np.flatnonzero(~(np.isfinite(t).all(axis=1) & np.isfinite(q).all(axis=1)))
    if bad.size:
        raise ValueError(f"pose of frame {bad[0]} is not finite ({bad.size} frames in all): "
                         "poses.csv would not read back")
    lines = [POSES_HEADER]
    for k in range(len(t)):
        lines.append(",".join([str(k), *(repr(float(v)) for v in (*t[k], *q[k]))]))
    return atomic_write_text(path, "\n".join(lines) + "\n")


# A plain decimal number: float() would also take '0_004' (4.0) and non-ASCII digits.
_DECIMAL = re.compile(r"\s*[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?\s*", re.ASCII)


def _parse_number(text: str, column: str, *, file: Path, key: str) -> float:
    try:
        value = float(text) if _DECIMAL.fullmatch(text) else None
    except ValueError:
        value = None
    if value is None or not math.isfinite(value):
        raise InputError(f"{column}: expected a finite number, got {text!r}", file=file, key=key)
    return value


def _parse_row(cells: list[str], expected_frame: int, *, file: Path) -> list[float]:
    """Data row ``expected_frame + 1`` → ``[x, y, z, qw, qx, qy, qz]``, quaternion normalised."""
    key = f"row {expected_frame + 1}"
    if len(cells) != len(_COLUMNS):
        raise InputError(f"expected {len(_COLUMNS)} columns ({POSES_HEADER}), got {len(cells)}",
                         file=file, key=key)
    cells = [c.strip() for c in cells]
    try:
        frame = int(cells[0])
    except ValueError:
        raise InputError(f"frame: expected an integer, got {cells[0]!r}", file=file,
                         key=key) from None
    if frame != expected_frame:
        raise InputError(f"frame: expected {expected_frame}, got {frame} (frames must be "
                         f"numbered 0, 1, 2, ... in order)", file=file, key=key)
    values = [_parse_number(text, column, file=file, key=key)
              for text, column in zip(cells[1:], _COLUMNS[1:])]
    norm = math.sqrt(sum(v * v for v in values[3:]))
    if abs(norm - 1.0) > _NORM_TOLERANCE:
        raise InputError(f"quaternion (qw, qx, qy, qz) has norm {norm:.6g}; expected a unit "
                         "quaternion", file=file, key=key)
    return values[:3] + [v / norm for v in values[3:]]


def _data_rows(text: str, file: Path) -> list[list[str]]:
    """Check the header; return the cells of each non-blank data row."""
    try:
        rows = [cells for cells in csv.reader(io.StringIO(text)) if any(c.strip() for c in cells)]
    except csv.Error as err:
        raise InputError(f"not a readable CSV file: {err}", file=file) from None
    if not rows:
        raise InputError(f"no header; expected {POSES_HEADER!r}", file=file, key="header")
    header = ",".join(c.strip() for c in rows[0])
    if header != POSES_HEADER:
        raise InputError(f"expected the header {POSES_HEADER!r}, got {header!r}", file=file,
                         key="header")
    return rows[1:]


def read_poses_csv(path: str | PathLike, expected_count: int | None = None) -> Pose:
    """Read ``poses.csv`` → a batched float64 ``Pose`` ``[K]`` of NumPy arrays.

    Errors name the file and ``row N``: data rows count from 1 after the header (blank lines
    skipped), so row N holds frame N − 1. A quaternion with ``qw < 0`` is accepted (it is the same
    rotation); one whose norm is off by more than 1e-3 is not. ``expected_count`` (the
    inspection's ``frames.count``) must match the number of rows.
    """
    file = Path(path)
    try:
        text = read_bytes(file).decode("utf-8-sig")
    except UnicodeDecodeError as err:
        raise InputError(f"not UTF-8 text ({err.reason} at byte {err.start})", file=file) from None
    rows = _data_rows(text, file)
    if not rows:
        raise InputError("no poses: the file has a header but no rows", file=file)
    values = np.array([_parse_row(cells, k, file=file) for k, cells in enumerate(rows)],
                      np.float64)
    if expected_count is not None and len(values) != expected_count:
        raise InputError(f"{len(values)} rows, expected {expected_count}: one per frame",
                         file=file)
    with jax.enable_x64(True):
        R = np.asarray(quaternion_to_matrix(jnp.asarray(values[:, 3:])))
    return Pose(R=R, t=values[:, :3].copy())


def read_truth_sections(path: str | PathLike) -> list[dict]:
    """The pipe sections of a synthetic truth (``truth/sections.json``, written by
    ``sewer_jax.synth``): ``{"z0_m", "z1_m", "axis_offset_mm": [x, y]}`` in order along the
    pipe, for :func:`sewer_jax.tracking.evaluate.local_axis_truth`."""
    path = Path(path)
    sections = read_json_object(path).get("sections")
    if not isinstance(sections, list) or not sections:
        raise InputError("expected a non-empty list of sections", file=path, key="sections")
    for index, section in enumerate(sections):
        offset = section.get("axis_offset_mm") if isinstance(section, dict) else None
        ends = [section.get(k, "missing") if isinstance(section, dict) else "missing"
                for k in ("z0_m", "z1_m")]
        if not (isinstance(offset, list) and len(offset) == 2
                and all(map(is_finite_number, offset))
                and all(end is None or is_finite_number(end) for end in ends)):
            raise InputError("expected {z0_m, z1_m, axis_offset_mm: [x, y]} (z0_m/z1_m null "
                             "at an open end)", file=path, key=f"sections[{index}]")
        if None not in ends and not ends[0] < ends[1]:
            raise InputError(f"z0_m {ends[0]} is not before z1_m {ends[1]}", file=path,
                             key=f"sections[{index}]")
        previous_end = sections[index - 1]["z1_m"] if index else None
        if index and (previous_end is None or ends[0] is None or ends[0] < previous_end):
            raise InputError(f"starts at z0_m {ends[0]}, before the section ahead of it ends "
                             f"({previous_end}): sections go in order along the pipe, open "
                             "(null) only at the pipe's two ends", file=path,
                             key=f"sections[{index}].z0_m")
    return sections
