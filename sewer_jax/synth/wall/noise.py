"""Hashed value noise: texture as a pure function of (key, absolute pixel position).

Why hashing and not a random generator: a 100 m wall is painted section by section and a
renderer paints only the rows one frame sees, yet every pixel must come out identical whichever
region asked for it. So a lattice value is a hash of (key, lattice row, lattice column), and
the lattice column index is wrapped modulo the number of cells per turn, so the texture is
periodic around the pipe (column ``cols − 1`` neighbours column 0, SPEC §2).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from typing import Iterable, Sequence

import numpy as np

_MASK32 = 0xFFFFFFFF
_MASK64 = (1 << 64) - 1
_GOLDEN32 = np.uint32(0x9E3779B9)
_INV_2_24 = np.float32(1.0 / (1 << 24))


def _splitmix64(x: int) -> int:
    x = (x + 0x9E3779B97F4A7C15) & _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def derive_key(*parts: int | str) -> int:
    """A 32-bit key from a seed and tags. Strings go through CRC-32 (stable between runs,
    unlike ``hash()``), so the same spec gives the same wall in every process."""
    h = 0x243F6A8885A308D3
    for part in parts:
        value = zlib.crc32(part.encode()) if isinstance(part, str) else int(part) & _MASK64
        h = _splitmix64(h ^ value)
    return h & _MASK32


#: seeds the synthetic world accepts: 0 ≤ seed < SEED_LIMIT (seed_words keeps 32 bits of an
#: int, so a larger seed would place the same objects as its lower 32 bits)
SEED_LIMIT = 2 ** 32


def check_seed(seed: int, name: str = "seed") -> None:
    """Raise ``ValueError`` naming ``name`` unless ``0 ≤ seed < SEED_LIMIT``."""
    if not 0 <= seed < SEED_LIMIT:
        raise ValueError(f"{name} must be in 0..{SEED_LIMIT - 1}, got {seed}")


def seed_words(*parts: int | str) -> list[int]:
    """Non-negative words for ``np.random.default_rng`` (per-object layout generators)."""
    return [zlib.crc32(p.encode()) if isinstance(p, str) else int(p) & _MASK32 for p in parts]


def _mix32(h: np.ndarray) -> np.ndarray:
    """The 'lowbias32' finaliser: full avalanche on uint32 arrays (wrapping arithmetic)."""
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(0x7FEB352D)
    h = h ^ (h >> np.uint32(15))
    h = h * np.uint32(0x846CA68B)
    return h ^ (h >> np.uint32(16))


def _as_u32(x: np.ndarray | int) -> np.ndarray:
    return (np.atleast_1d(np.asarray(x, dtype=np.int64)) & _MASK32).astype(np.uint32)


def hash_u32(key: int, a: np.ndarray | int, b: np.ndarray | int | None = None) -> np.ndarray:
    """Hash of ``(key, a[, b])``; ``a`` and ``b`` broadcast (pass ``a[:, None], b[None, :]``
    for a grid: the inner mixes then run on the 1-D inputs only)."""
    h = _mix32(_as_u32(a) ^ np.uint32(key & _MASK32))
    if b is not None:
        h = _mix32(h ^ _mix32(_as_u32(b) + _GOLDEN32))
    return h


def hash_uniform(key: int, a: np.ndarray | int, b: np.ndarray | int | None = None) -> np.ndarray:
    """Uniform in ``[0, 1)`` (float32, 24 bits) from :func:`hash_u32`."""
    return (hash_u32(key, a, b) >> np.uint32(8)).astype(np.float32) * _INV_2_24


def hash_signed(key: int, a: np.ndarray | int, b: np.ndarray | int | None = None) -> np.ndarray:
    """Uniform in ``[-1, 1)`` (float32)."""
    return hash_uniform(key, a, b) * np.float32(2.0) - np.float32(1.0)


def smoothstep(t: np.ndarray) -> np.ndarray:
    """``3t² − 2t³``: the interpolation weight that hides the lattice (C¹ value noise)."""
    return t * t * (3.0 - 2.0 * t)


@dataclasses.dataclass(frozen=True)
class NoiseLayer:
    """One octave of 2-D value noise on the wall lattice.

    ``cells_around`` lattice cells per turn (so the layer is periodic around the pipe),
    ``cell_rows`` pixels per cell along the pipe (``cols / cells_around`` for square cells),
    ``amp`` the amplitude (values in ``[-amp, amp]``); the shifts keep octaves from sharing
    lattice lines.
    """

    key: int
    cells_around: int
    cell_rows: float
    amp: float
    row_shift: float
    col_shift: float


def make_layer(key: int, cell_mm: float, amp: float, circumference_mm: float, cols: int,
               aniso: float = 1.0) -> NoiseLayer:
    """A layer of ``cell_mm`` cells around the pipe (``aniso`` times longer along it)."""
    cells = int(min(max(1, round(circumference_mm / cell_mm)), max(1, cols // 1.25)))
    shifts = hash_uniform(key, np.array([1, 2]))
    return NoiseLayer(key=key, cells_around=cells, cell_rows=cols / cells * aniso, amp=amp,
                      row_shift=float(shifts[0]), col_shift=float(shifts[1]))


def make_layers(seed_key: int, name: str, octaves: Iterable[tuple[float, float]],
                circumference_mm: float, cols: int, aniso: float = 1.0) -> tuple[NoiseLayer, ...]:
    """Layers for ``(cell_mm, amplitude)`` octaves, each with its own key."""
    return tuple(make_layer(derive_key(seed_key, name, k), cell, amp, circumference_mm, cols,
                            aniso) for k, (cell, amp) in enumerate(octaves))


@functools.lru_cache(maxsize=512)
def _full_col_weights(cells: int, shift: float, total_cols: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return _col_weights(cells, shift, total_cols, np.arange(total_cols))


def _col_weights(cells: int, shift: float, total_cols: int, cols: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u = np.mod(np.asarray(cols, np.int64), total_cols) * (cells / total_cols) + shift
    j0 = np.floor(u)
    t = smoothstep((u - j0).astype(np.float32))
    j0 = j0.astype(np.int64)
    return np.mod(j0, cells), np.mod(j0 + 1, cells), t


def value_noise(layer: NoiseLayer, rows: np.ndarray, cols: np.ndarray | None,
                total_cols: int) -> np.ndarray:
    """The layer at absolute wall rows ``rows[R]`` × columns ``cols[C]`` → float32 ``[R, C]``.

    ``cols=None`` means all ``total_cols`` columns (cached weights). Separable: the lattice is
    interpolated around the pipe first (small), then along it, so the cost per pixel is a
    gather and a multiply-add.
    """
    rows = np.asarray(rows, np.int64)
    if cols is None:
        j0, j1, tu = _full_col_weights(layer.cells_around, layer.col_shift, total_cols)
    else:
        j0, j1, tu = _col_weights(layer.cells_around, layer.col_shift, total_cols, cols)
    v = rows / layer.cell_rows + layer.row_shift
    i0 = np.floor(v)
    tv = smoothstep((v - i0).astype(np.float32))
    i0 = i0.astype(np.int64)
    first = int(i0.min())
    lattice_rows = np.arange(first, int(i0.max()) + 2)
    lattice = hash_signed(layer.key, lattice_rows[:, None], np.arange(layer.cells_around)[None, :])
    lattice *= np.float32(layer.amp)
    around = lattice[:, j0]
    around += (lattice[:, j1] - around) * tu
    step = around[1:] - around[:-1]
    k = i0 - first
    out = around[k]
    out += step[k] * tv[:, None]
    return out


def fbm(layers: Sequence[NoiseLayer], rows: np.ndarray, cols: np.ndarray | None,
        total_cols: int) -> np.ndarray:
    """Sum of the layers (fractal value noise), float32 ``[R, C]``."""
    total = value_noise(layers[0], rows, cols, total_cols)
    for layer in layers[1:]:
        total += value_noise(layer, rows, cols, total_cols)
    return total


def white_noise(key: int, rows: np.ndarray, cols: np.ndarray | None, total_cols: int
                ) -> np.ndarray:
    """Independent uniform ``[-1, 1)`` per pixel (grain below the lattice scales)."""
    cols = np.arange(total_cols) if cols is None else np.mod(np.asarray(cols, np.int64), total_cols)
    return hash_signed(key, np.asarray(rows, np.int64)[:, None], cols[None, :])


def noise_1d(key: int, x: np.ndarray, period: int | None = None) -> np.ndarray:
    """Smooth 1-D value noise at lattice coordinates ``x`` (float), in ``[-1, 1]``;
    periodic with ``period`` cells when given (for functions of the clock angle)."""
    x = np.asarray(x, np.float64)
    i0 = np.floor(x)
    t = smoothstep((x - i0).astype(np.float32))
    i0 = i0.astype(np.int64)
    i1 = i0 + 1
    if period is not None:
        i0, i1 = np.mod(i0, period), np.mod(i1, period)
    a = hash_signed(key, i0)
    b = hash_signed(key, i1)
    return (a + (b - a) * t).reshape(x.shape)


def fbm_1d(key: int, x_mm: np.ndarray, octaves: Iterable[tuple[float, float]],
           period_mm: float | None = None) -> np.ndarray:
    """Sum of 1-D octaves ``(cell_mm, amplitude)`` at positions ``x_mm``; with ``period_mm``
    each octave has a whole number of cells per period (wraps exactly)."""
    x_mm = np.asarray(x_mm, np.float64)
    total = np.zeros(x_mm.shape, np.float32)
    for k, (cell, amp) in enumerate(octaves):
        sub = derive_key(key, k)
        shift = float(hash_uniform(sub, 0)[0])
        if period_mm is None:
            total += np.float32(amp) * noise_1d(sub, x_mm / cell + shift)
        else:
            cells = max(1, int(round(period_mm / cell)))
            total += np.float32(amp) * noise_1d(sub, x_mm * (cells / period_mm) + shift, cells)
    return total


def angle_wrap(a: np.ndarray | float) -> np.ndarray | float:
    """Angle difference wrapped into ``(-π, π]``."""
    return np.mod(np.asarray(a) + math.pi, 2 * math.pi) - math.pi
