"""The plain mosaic: each frame fills the rows between its own and the next frame's position.

Frame ``k`` contributes the wall band ``[z_k + a, z_{k+1} + a)``, taken a look-ahead ``a`` in
front of the camera where the wall is imaged sharpest; bands are cut straight, with no
lighting correction or blending. It is what commercial software does (with axis poses) and the
baseline the stitching stage is compared against.
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import jax.numpy as jnp
import numpy as np

from sewer_jax.geometry import FisheyeCamera, Pose, WallGrid
from sewer_jax.unroll import sample_wall_batch

_ROW_BUCKET = 8  # band heights are rounded up to this, so similar inspections share a compile


def frame_bands(camera_z: np.ndarray, lookahead_m: float, last_band_m: float,
                m_per_px: float) -> tuple[float, np.ndarray]:
    """Row boundaries of the frames' bands in the mosaic.

    Returns ``(z0_m, bounds[K + 1])``: the mosaic's first row lies at ``z0_m`` and frame ``k``
    fills rows ``bounds[k]:bounds[k + 1]``. A frame that does not advance beyond the frames
    before it (a stop, a duplicate, a step back) gets an empty band.
    """
    camera_z = np.asarray(camera_z, np.float64)
    if camera_z.ndim != 1 or camera_z.size == 0:
        raise ValueError("camera_z must be a non-empty 1-D array")
    starts = np.maximum.accumulate(camera_z) + lookahead_m
    ends = np.append(starts[1:], starts[-1] + last_band_m)
    z0 = float(starts[0])
    bounds = np.rint((np.append(starts, ends[-1]) - z0) / m_per_px).astype(np.int64)
    return z0, bounds


def plain_mosaic(frames: Sequence[np.ndarray], camera: FisheyeCamera, poses: Pose,
                 diameter_mm: float, *, cols: int = 1200, lookahead_m: float = 0.05,
                 last_band_m: float | None = None, theta0_deg: float = 0.0,
                 batch_frames: int = 8, margin_px: float = 1.0,
                 progress: Callable[[int, int], None] | None = None,
                 ) -> tuple[np.ndarray, np.ndarray, WallGrid]:
    """Unroll and abut every frame's band → ``(mosaic uint8 [rows, cols, 3], seen mask, grid)``.

    ``frames`` is anything indexable with a length (a list of arrays, an inspection's frame
    source); frames are read ``batch_frames`` at a time, so memory holds one batch plus the
    mosaic. ``last_band_m`` (the last frame's band) defaults to the median frame spacing.
    """
    count = len(frames)
    t = np.asarray(poses.t, np.float64)
    R = np.asarray(poses.R, np.float64)
    if t.shape != (count, 3):
        raise ValueError(f"{count} frames but poses of shape {t.shape}")
    m_per_px = math.pi * diameter_mm / cols / 1000.0
    if last_band_m is None:
        steps = np.diff(t[:, 2])
        last_band_m = float(np.median(steps)) if steps.size else 0.05
    z0, bounds = frame_bands(t[:, 2], lookahead_m, max(last_band_m, m_per_px), m_per_px)
    rows = int(bounds[-1])
    band_rows = int(max(1, np.max(np.diff(bounds))))
    band_rows = _ROW_BUCKET * math.ceil(band_rows / _ROW_BUCKET)
    grid = WallGrid(rows=rows, cols=cols, mm_per_px=m_per_px * 1000.0, z0_m=z0,
                    theta0_deg=theta0_deg)
    mosaic = np.zeros((rows, cols, 3), np.uint8)
    seen = np.zeros((rows, cols), bool)
    radius = diameter_mm / 2000.0

    for first in range(0, count, batch_frames):
        real = [np.asarray(frames[k]) for k in range(first, min(first + batch_frames, count))]
        images = np.stack(real + [real[-1]] * (batch_frames - len(real)))  # pad: static shape
        index = np.minimum(np.arange(first, first + batch_frames), count - 1)
        # Work relative to the batch's first camera so float32 keeps sub-micrometre precision
        # however far down the pipe the robot is.
        reference_z = t[index[0], 2]
        t_rel = t[index] - np.array([0.0, 0.0, reference_z])
        band_z0 = z0 + bounds[index] * m_per_px - reference_z
        band_grid = WallGrid(rows=band_rows, cols=cols, mm_per_px=m_per_px * 1000.0,
                             z0_m=jnp.asarray(band_z0, jnp.float32), theta0_deg=theta0_deg)
        batch_poses = Pose(jnp.asarray(R[index], jnp.float32), jnp.asarray(t_rel, jnp.float32))
        values, valid = sample_wall_batch(jnp.asarray(images), camera, batch_poses, band_grid,
                                          radius, margin_px)
        values = np.asarray(jnp.clip(jnp.round(values), 0, 255).astype(jnp.uint8))
        valid = np.asarray(valid)
        for slot, k in enumerate(range(first, first + len(real))):
            start, stop = int(bounds[k]), int(bounds[k + 1])
            mosaic[start:stop] = values[slot, : stop - start]
            seen[start:stop] = valid[slot, : stop - start]
        if progress is not None:
            progress(min(first + batch_frames, count), count)
    return mosaic, seen, grid
