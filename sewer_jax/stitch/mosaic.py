"""From poses and frames to the stitched pipe mosaic (SPEC §2, §4), as a stream.

Each frame contributes its sharpest band, the wall a look-ahead in front of the camera up to
the next frame's band (:func:`sewer_jax.stitch.plain.frame_bands`, the same rows as the plain
mosaic). To stitch, every frame is unrolled over its band plus ``overlap_px`` rows on either
side, so consecutive frames share ``2 · overlap_px`` rows around each hand-over row. Then, per
the paper:

1. lighting: each unrolled window loses its own falloff (:mod:`sewer_jax.stitch.lighting`);
2. seam: in the shared rows, the closed optimal seam through the frames' grey difference
   (:mod:`sewer_jax.stitch.seam`);
3. blending: a thin band around the seam is Poisson-blended (:mod:`sewer_jax.stitch.poisson`).

Frames are processed ``batch_frames`` at a time in one jitted step (unroll, lighting, seams and
blends all vmapped over the batch); only the previous batch's last window is carried over, so
memory holds one batch of frames and windows, whatever the length of the pipe. The mosaic
comes out as a stream of finished row blocks (:func:`stream_mosaic`) that
:func:`stitched_mosaic` collects. Frames that advance less than the shared rows (a stop, a
duplicate) are skipped, so every band is at least ``2 · overlap_px`` rows long.

Each step can be switched off (``StitchConfig.lighting``, ``seam``, ``poisson``): without the
seam the hand-over is a straight cut at the band boundary; with all three off the result is
the plain mosaic's straight cut through the frames kept (frames closer together than
``2 · overlap_px + 1`` rows, e.g. a video's, are still skipped: set ``overlap_px`` lower to
keep them).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax import io
from sewer_jax.config import StitchConfig
from sewer_jax.geometry import FisheyeCamera, Pose, WallGrid
from sewer_jax.stitch.lighting import correct_lighting
from sewer_jax.stitch.plain import frame_bands
from sewer_jax.stitch.poisson import blend_seam, cut
from sewer_jax.stitch.seam import optimal_seam, seam_difference, straight_seam
from sewer_jax.unroll import sample_wall_batch, wall_to_pixels

_ROW_BUCKET = 8  # window heights are rounded up to this, so similar inspections share a compile


@dataclasses.dataclass(frozen=True)
class MosaicPlan:
    """Which frames are used and where their bands lie in the mosaic.

    ``frames[j]`` (an index into the inspection) fills mosaic rows ``bounds[j]:bounds[j + 1]``;
    its unrolled window covers rows ``bounds[j] − overlap`` to ``bounds[j] − overlap +
    window_rows``.
    """

    frames: np.ndarray
    bounds: np.ndarray
    grid: WallGrid
    overlap: int
    window_rows: int


def select_frames(camera_z: np.ndarray, min_advance_m: float) -> np.ndarray:
    """Indices of the frames that each advance at least ``min_advance_m`` beyond the last one
    kept (frame 0 always); the others would contribute a band too short to stitch."""
    kept = [0]
    reach = float(camera_z[0])
    for k in range(1, len(camera_z)):
        if camera_z[k] >= reach + min_advance_m:
            kept.append(k)
            reach = float(camera_z[k])
    return np.asarray(kept, np.int64)


#: how ring_lookahead_m looks: clock positions, the farthest wall ahead, frames sampled
_RING_COLS, _RING_REACH_M, _RING_FRAMES = 180, 0.6, 64


@functools.partial(jax.jit, static_argnames=("grid", "margin_px"))
def _ring_seen(camera: FisheyeCamera, poses: Pose, grid: WallGrid, radius, margin_px: float):
    """Per sampled frame, whether each row ahead of it (``grid``, camera-relative) is seen
    all round."""
    def one(pose):
        local = Pose(pose.R, pose.t.at[2].set(0.0))
        return wall_to_pixels(camera, local, grid, radius, margin_px)[1].all(axis=1)
    return jax.vmap(one)(poses)


def ring_lookahead_m(camera: FisheyeCamera, poses: Pose, diameter_mm: float,
                     margin_px: float = 1.0) -> float | None:
    """How far ahead of its camera every frame (up to 64 of them, spread over the drive) sees
    the wall all round, in metres; None where some frame never does within 0.6 m.

    A sensor that crops the image circle (16:9) misses the crown and invert near the camera:
    a band nearer than this leaves them black in the mosaic, though the frames further back
    saw them. A whole circle sees the ring from the camera on (0)."""
    # Always _RING_FRAMES of them (repeated on short drives): one compile per camera.
    chosen = np.linspace(0, len(poses) - 1, _RING_FRAMES).round().astype(int)
    sampled = Pose(jnp.asarray(np.asarray(poses.R)[chosen], jnp.float32),
                   jnp.asarray(np.asarray(poses.t)[chosen], jnp.float32))
    grid = WallGrid.for_pipe(diameter_mm, rows=0, cols=_RING_COLS)
    grid = dataclasses.replace(grid, rows=int(_RING_REACH_M * 1000.0 / grid.mm_per_px) + 1)
    seen = np.asarray(_ring_seen(camera, sampled, grid, jnp.float32(diameter_mm / 2000.0),
                                 margin_px))
    # The first row from which the ring stays seen to the end of the reach, per frame.
    unseen_after = np.flip(np.cumsum(np.flip(~seen, axis=1), axis=1), axis=1)
    from_row = np.argmax(unseen_after == 0, axis=1)
    if not (unseen_after[:, -1] == 0).all():
        return None
    return float(from_row.max() * grid.mm_per_px / 1000.0)


def plan_mosaic(camera_z: np.ndarray, diameter_mm: float, *, cols: int, lookahead_m: float,
                last_band_m: float, overlap_px: int, theta0_deg: float = 0.0) -> MosaicPlan:
    """The frames, bands and grid of a stitched mosaic for cameras at ``camera_z``."""
    camera_z = np.asarray(camera_z, np.float64)
    if camera_z.ndim != 1 or not len(camera_z) or not np.isfinite(camera_z).all():
        raise ValueError(f"expected the cameras' finite z positions [K ≥ 1], got "
                         f"{camera_z.shape} with {np.count_nonzero(~np.isfinite(camera_z))} "
                         "not finite")
    m_per_px = math.pi * diameter_mm / cols / 1000.0
    shortest = (2 * overlap_px + 1) * m_per_px
    frames = select_frames(camera_z, shortest)
    z0, bounds = frame_bands(camera_z[frames], lookahead_m, max(last_band_m, shortest),
                             m_per_px)
    band_rows = _ROW_BUCKET * math.ceil(int(np.max(np.diff(bounds))) / _ROW_BUCKET)
    grid = WallGrid(rows=int(bounds[-1]), cols=cols, mm_per_px=m_per_px * 1000.0, z0_m=z0,
                    theta0_deg=theta0_deg)
    return MosaicPlan(frames=frames, bounds=bounds, grid=grid, overlap=overlap_px,
                      window_rows=band_rows + 2 * overlap_px)


@dataclasses.dataclass(frozen=True)
class MosaicBlock:
    """Finished mosaic rows ``row0 : row0 + len(rgb)``: colour (uint8) and the seen mask."""

    row0: int
    rgb: np.ndarray
    seen: np.ndarray


def _to_uint8(values: jax.Array) -> jax.Array:
    return jnp.clip(jnp.round(values), 0, 255).astype(jnp.uint8)


def _hand_over(previous, previous_valid, current, current_valid, offset, overlap: int,
               settings: StitchConfig):
    """Seam and blend of one pair: the shared rows of ``previous`` start at ``offset``, those
    of ``current`` at 0."""
    rows = 2 * overlap
    start = (offset, 0, 0)
    prev = jax.lax.dynamic_slice(previous, start, (rows,) + previous.shape[1:])
    prev_valid = jax.lax.dynamic_slice(previous_valid, start[:2], (rows, previous.shape[1]))
    cur, cur_valid = current[:rows], current_valid[:rows]
    # A pixel one frame did not see takes the other's value, so neither the cut nor the
    # blend's gradients take an unseen pixel's zero for the wall.
    prev, cur = (jnp.where(prev_valid[..., None], prev, cur),
                 jnp.where(cur_valid[..., None], cur, prev))
    if settings.seam:
        # The blend fixes the overlap's first and last rows: a seam nearer them than its band
        # would leave its step outside what the blend may change (a seam at row 0 cuts right
        # below the earlier frame's last row, unblended).
        margin = settings.poisson_band_px + 1 if settings.poisson else 0
        seam = optimal_seam(seam_difference(prev, cur, prev_valid, cur_valid),
                            settings.seam_alpha, settings.seam_beta, margin=margin)
    else:
        seam = straight_seam(rows, previous.shape[1])
    if settings.poisson:
        blended = blend_seam(prev, cur, seam, settings.poisson_band_px,
                             settings.poisson_iterations)
        blended = jnp.where((prev_valid & cur_valid)[..., None], blended, cut(prev, cur, seam))
    else:
        blended = cut(prev, cur, seam)
    return _to_uint8(blended), prev_valid | cur_valid, seam


@functools.partial(jax.jit, static_argnames=("settings", "margin_px"))
def unroll_windows(images: jax.Array, camera: FisheyeCamera, poses: Pose, grids: WallGrid,
                   radius, *, settings: StitchConfig, margin_px: float = 1.0):
    """Unroll ``images[B]`` on their windows ``grids``, lighting-corrected if enabled →
    ``(values float32 [B, W, cols, 3], valid [B, W, cols])``."""
    values, valid = sample_wall_batch(images, camera, poses, grids, radius, margin_px)
    if settings.lighting:
        values = jax.vmap(lambda image, mask: correct_lighting(
            image, mask, sigma=settings.light_sigma_px, keep=settings.light_keep,
            iterations=settings.light_iterations, degree=settings.light_degree))(values, valid)
    return values, valid


@functools.partial(jax.jit, static_argnames=("settings", "overlap"))
def hand_over_batch(values: jax.Array, valid: jax.Array, carried: jax.Array,
                    carried_valid: jax.Array, offsets: jax.Array, *, settings: StitchConfig,
                    overlap: int):
    """Hand over from each window to the next, starting with the ``carried`` window of the
    previous step. ``offsets[i]`` is the first shared row in the earlier window of pair ``i``.

    Returns ``(windows uint8 [B, W, cols, 3], blended uint8 [B, 2 overlap, cols, 3],
    blended_valid, seams int32 [B, cols])``.
    """
    earlier = jnp.concatenate([carried[None], values[:-1]])
    earlier_valid = jnp.concatenate([carried_valid[None], valid[:-1]])
    blended, blended_valid, seams = jax.vmap(
        lambda a, av, b, bv, o: _hand_over(a, av, b, bv, o, overlap, settings)
    )(earlier, earlier_valid, values, valid, offsets)
    return _to_uint8(values), blended, blended_valid, seams


def stitch_batch(images: jax.Array, camera: FisheyeCamera, poses: Pose, grids: WallGrid, radius,
                 carried: jax.Array, carried_valid: jax.Array, offsets: jax.Array, *,
                 settings: StitchConfig, overlap: int, margin_px: float = 1.0):
    """One stream step: :func:`unroll_windows`, then :func:`hand_over_batch`.

    Two compiled programs rather than one: fused, XLA:CPU ran the step about 2x slower.
    Returns ``(windows uint8, valid, blended uint8, blended_valid, seams, corrected float32)``.
    """
    values, valid = unroll_windows(images, camera, poses, grids, radius, settings=settings,
                                   margin_px=margin_px)
    windows, blended, blended_valid, seams = hand_over_batch(
        values, valid, carried, carried_valid, offsets, settings=settings, overlap=overlap)
    return windows, valid, blended, blended_valid, seams, values


def stream_mosaic(frames: Sequence[np.ndarray], camera: FisheyeCamera, poses: Pose,
                  diameter_mm: float, plan: MosaicPlan, settings: StitchConfig, *,
                  batch_frames: int = 8, margin_px: float = 1.0,
                  seams_out: list | None = None,
                  progress: Callable[[int, int], None] | None = None) -> Iterator[MosaicBlock]:
    """The stitched mosaic of ``plan`` as finished row blocks, in order.

    ``frames`` is indexable (an inspection's frame source, a list); only the planned frames are
    read, ``batch_frames`` at a time. With ``seams_out``, each hand-over's seam (absolute
    mosaic rows, ``[cols]``) is appended to it.
    """
    t = np.asarray(poses.t, np.float64)
    R = np.asarray(poses.R, np.float64)
    if t.shape != (len(frames), 3):
        raise ValueError(f"{len(frames)} frames but poses of shape {t.shape}")
    # The settings are a static argument of the jitted step: keys that do not change its
    # numbers must not force a new compile.
    settings = dataclasses.replace(settings, section_m=StitchConfig().section_m)
    grid, bounds, used, h = plan.grid, plan.bounds, plan.frames, plan.overlap
    m_per_px, cols = grid.m_per_px, grid.cols
    count = len(used)
    radius = diameter_mm / 2000.0
    carried = carried_valid = None  # the previous step's last window (corrected, float32)
    previous_window = None  # ... and as uint8, with its mask, on the host

    for first in range(0, count, batch_frames):
        slots = np.minimum(np.arange(first, first + batch_frames), count - 1)  # pad: static shape
        real = min(batch_frames, count - first)
        index = used[slots]
        # The padding repeats the last frame read, not reads it again: a video would decode
        # from its start to go back a frame.
        read = [np.asarray(frames[int(k)]) for k in index[:real]]
        images = np.stack(read + read[-1:] * (batch_frames - real))
        # Relative to the batch's first camera, so float32 keeps sub-micrometre precision
        # however far down the pipe the robot is.
        reference_z = t[index[0], 2]
        window_z0 = float(grid.z0_m) + (bounds[slots] - h) * m_per_px - reference_z
        window_grid = WallGrid(rows=plan.window_rows, cols=cols, mm_per_px=grid.mm_per_px,
                               z0_m=jnp.asarray(window_z0, jnp.float32),
                               theta0_deg=grid.theta0_deg)
        batch_poses = Pose(jnp.asarray(R[index], jnp.float32),
                           jnp.asarray(t[index] - [0.0, 0.0, reference_z], jnp.float32))
        # Pair i hands over from window slots[i] − 1 to slots[i]; its shared rows start at the
        # boundary bounds[slot], i.e. row bounds[slot] − bounds[slot − 1] of the earlier window.
        offsets = np.where(slots > 0, bounds[slots] - bounds[np.maximum(slots - 1, 0)], 0)
        if carried is None:
            carried = jnp.zeros((plan.window_rows, cols, 3), jnp.float32)
            carried_valid = jnp.zeros((plan.window_rows, cols), bool)
        windows, valid, blended, blended_valid, seams, corrected = stitch_batch(
            jnp.asarray(images), camera, batch_poses, window_grid, radius, carried,
            carried_valid, jnp.asarray(offsets, jnp.int32), settings=settings, overlap=h,
            margin_px=margin_px)
        windows, valid = np.asarray(windows), np.asarray(valid)
        blended, blended_valid = np.asarray(blended), np.asarray(blended_valid)
        for i in range(real):
            j = first + i
            if j == 0:  # the first frame's head: no frame before it
                yield MosaicBlock(int(bounds[0]), windows[i, h:2 * h], valid[i, h:2 * h])
            else:
                middle = int(bounds[j] - bounds[j - 1])
                yield MosaicBlock(int(bounds[j - 1]) + h, previous_window[0][2 * h:middle],
                                  previous_window[1][2 * h:middle])
                yield MosaicBlock(int(bounds[j]) - h, blended[i], blended_valid[i])
                if seams_out is not None:
                    seams_out.append(np.asarray(seams[i]) + int(bounds[j]) - h)
            previous_window = (windows[i], valid[i])
        carried, carried_valid = corrected[real - 1], jnp.asarray(valid[real - 1])
        if progress is not None:
            progress(min(first + batch_frames, count), count)
    last = int(bounds[count] - bounds[count - 1]) + h
    yield MosaicBlock(int(bounds[count - 1]) + h, previous_window[0][2 * h:last],
                      previous_window[1][2 * h:last])


def stitched_mosaic(frames: Sequence[np.ndarray], camera: FisheyeCamera, poses: Pose,
                    diameter_mm: float, settings: StitchConfig | None = None, *,
                    cols: int = 1200, lookahead_m: float = 0.05,
                    last_band_m: float | None = None, theta0_deg: float = 0.0,
                    batch_frames: int = 8, margin_px: float = 1.0,
                    progress: Callable[[int, int], None] | None = None,
                    ) -> tuple[np.ndarray, np.ndarray, MosaicPlan, list[np.ndarray]]:
    """The whole stitched mosaic → ``(mosaic uint8 [rows, cols, 3], seen mask, plan, seams)``.

    ``last_band_m`` (the last frame's band) defaults to the median frame spacing. ``seams``
    holds each hand-over's seam in absolute mosaic rows.
    """
    settings = settings or StitchConfig()
    t = np.asarray(poses.t, np.float64)
    if last_band_m is None:
        steps = np.diff(t[:, 2])
        last_band_m = float(np.median(steps)) if steps.size else 0.05
    plan = plan_mosaic(t[:, 2], diameter_mm, cols=cols, lookahead_m=lookahead_m,
                       last_band_m=last_band_m, overlap_px=settings.overlap_px,
                       theta0_deg=theta0_deg)
    mosaic = np.zeros((plan.grid.rows, cols, 3), np.uint8)
    seen = np.zeros((plan.grid.rows, cols), bool)
    seams: list[np.ndarray] = []
    for block in stream_mosaic(frames, camera, poses, diameter_mm, plan, settings,
                               batch_frames=batch_frames, margin_px=margin_px,
                               seams_out=seams, progress=progress):
        stop = block.row0 + block.rgb.shape[0]
        mosaic[block.row0:stop] = block.rgb
        seen[block.row0:stop] = block.seen
    return mosaic, seen, plan, seams


def write_mosaic_stream(blocks: Iterable[MosaicBlock], out_dir: str | Path, grid: WallGrid,
                        diameter_mm: float, *, section_rows: int, stem: str = "mosaic",
                        extra: Mapping[str, Any] | None = None,
                        frame_rows: Sequence[int] | None = None) -> tuple[list[Path], float]:
    """Write a stream of finished row blocks in the SPEC §4 layout, section by section as the
    sections fill up, so memory holds one section, not the pipe → ``(files, seen fraction)``.

    The layout is :func:`sewer_jax.io.write_mosaic`'s: one ``stem.png`` up to
    ``section_rows`` rows (assembled, then written by it), else ``stem-000.png``, … each with
    its sidecar (``section``, ``row0``) and the ``stem.json`` index last (with
    ``seen_fraction``, known only at the end). ``frame_rows`` (the hand-over rows, if given)
    go to the index in mosaic rows and to each section in its own rows, those it holds.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    extra = dict(extra or {})
    hand_overs = None if frame_rows is None else np.asarray(frame_rows, np.int64)
    if hand_overs is not None:
        extra["frame_rows"] = hand_overs.tolist()
    rows, cols = grid.rows, grid.cols
    writer = io.MosaicWriter(out_dir, grid, diameter_mm, stem=stem, section_rows=section_rows,
                             extra=extra)
    seen_pixels = 0
    if not writer.sectioned:
        mosaic = np.zeros((rows, cols, 3), np.uint8)
        for block in blocks:
            mosaic[block.row0:block.row0 + block.rgb.shape[0]] = block.rgb
            seen_pixels += int(block.seen.sum())
        seen = seen_pixels / (rows * cols)
        writer.write(mosaic)
        return writer.finish(seen_fraction=seen), seen

    buffer = np.zeros((section_rows, cols, 3), np.uint8)

    def flush() -> None:
        row0, part_rows = writer.pieces[writer.done]
        own = {}
        if hand_overs is not None:  # this section's, counted from its first row
            inside = (hand_overs >= row0) & (hand_overs < row0 + part_rows)
            own["frame_rows"] = (hand_overs[inside] - row0).tolist()
        writer.write(buffer[:part_rows], **own)
        buffer[:] = 0

    for block in blocks:
        seen_pixels += int(block.seen.sum())
        row, data = block.row0, block.rgb
        while data.shape[0]:
            k = row // section_rows
            while writer.done < k:  # sections the stream passed without rows (none in practice)
                flush()
            offset = row - k * section_rows
            take = min(data.shape[0], section_rows - offset)
            buffer[offset:offset + take] = data[:take]
            row, data = row + take, data[take:]
            if offset + take == section_rows:
                flush()
    while writer.done < len(writer.pieces):
        flush()
    seen = seen_pixels / (rows * cols)
    return writer.finish(seen_fraction=seen), seen
