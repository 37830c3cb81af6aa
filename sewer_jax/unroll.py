"""Back-projection of fisheye frames onto the pipe wall (the paper's §2.1).

The wall is sampled on a regular (z, theta) grid; each sample is projected into the fisheye
frame through the camera pose and the frame is interpolated bilinearly there. The result is an
unrolled image (rows along the pipe, columns around it, SPEC §2) and a mask of the samples the
camera actually saw. Everything is jitted; :func:`unroll_batch` vmaps over frames.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp

from sewer_jax.geometry import FisheyeCamera, Pose, WallGrid, wall_point


@dataclasses.dataclass(frozen=True)
class UnrollGrid:
    """The per-frame unroll grid, axially relative to the camera.

    Row ``i`` lies at ``camera_z + z_near_m + i · mm_per_px / 1000``, column ``j`` at clock
    angle ``theta0_deg + j · 360 / cols``. Hashable, so it is a static argument under ``jit``.
    """

    cols: int
    mm_per_px: float
    z_near_m: float
    rows: int
    theta0_deg: float = 0.0

    @classmethod
    def for_pipe(cls, diameter_mm: float, z_near_m: float = 0.0, z_far_m: float = 0.16,
                 cols: int = 1200, theta0_deg: float = 0.0) -> "UnrollGrid":
        """Square pixels (``mm_per_px = π · diameter / cols``) covering ``[z_near, z_far)``."""
        if z_far_m <= z_near_m:
            raise ValueError(f"z_far_m ({z_far_m}) must exceed z_near_m ({z_near_m})")
        mm_per_px = math.pi * diameter_mm / cols
        rows = max(1, math.ceil((z_far_m - z_near_m) * 1000.0 / mm_per_px))
        return cls(cols=int(cols), mm_per_px=mm_per_px, z_near_m=float(z_near_m), rows=rows,
                   theta0_deg=float(theta0_deg))

    def at(self, camera_z) -> WallGrid:
        """The absolute wall grid of this unroll for a camera at axial position ``camera_z``."""
        return WallGrid(rows=self.rows, cols=self.cols, mm_per_px=self.mm_per_px,
                        z0_m=camera_z + self.z_near_m, theta0_deg=self.theta0_deg)


def bilinear_sample(image: jax.Array, uv: jax.Array) -> jax.Array:
    """Sample ``image[H, W, C]`` at fractional pixels ``uv[..., 2]`` (x, y) → ``[..., C]`` float32.

    Pixel centres are at integers; coordinates outside the image are clamped to the border
    (callers mask them).
    """
    height, width = image.shape[0], image.shape[1]
    flat = image.reshape(height * width, -1)  # gather in the stored dtype, convert 4 taps only
    u = jnp.clip(uv[..., 0].astype(jnp.float32), 0.0, width - 1.0)
    v = jnp.clip(uv[..., 1].astype(jnp.float32), 0.0, height - 1.0)
    u0 = jnp.minimum(jnp.floor(u), width - 2.0)
    v0 = jnp.minimum(jnp.floor(v), height - 2.0)
    du, dv = (u - u0)[..., None], (v - v0)[..., None]
    # In integers: float32 holds flat indices exactly only up to 2^24 pixels (16.8 MP).
    top_left = v0.astype(jnp.int32) * width + u0.astype(jnp.int32)
    p00, p01, p10, p11 = (flat[top_left + offset].astype(jnp.float32)
                          for offset in (0, 1, width, width + 1))
    top = p00 + du * (p01 - p00)
    bottom = p10 + du * (p11 - p10)
    return top + dv * (bottom - top)


def wall_to_pixels(camera: FisheyeCamera, pose: Pose, grid: WallGrid, radius,
                   margin_px: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """Where each wall-grid sample lands in the frame: ``uv[rows, cols, 2]`` and a mask.

    The mask is true where the sample lies inside the field of view and at least
    ``margin_px`` inside the image circle and the sensor (so interpolation stays on valid
    pixels).
    """
    # p_cam = Rᵀ(p − t) is separable: a term per column (x, y of the wall) plus one per row
    # (its z), so the trigonometry and most arithmetic run on cols + rows values, not on all.
    around = wall_point(grid.theta(), 0.0, radius) - pose.t  # [cols, 3]
    along = grid.z()[:, None] * pose.R[2, :]  # [rows, 3]: (z e_z)ᵀ R = z · R[2, :]
    p_cam = (around @ pose.R)[None, :, :] + along[:, None, :]
    uv = camera.project(p_cam)
    valid = camera.sees(p_cam) & camera.in_image(uv, margin_px)
    return uv, valid


def sample_wall(image: jax.Array, camera: FisheyeCamera, pose: Pose, grid: WallGrid, radius,
                margin_px: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """Unrolled image ``[rows, cols, C]`` (float32, 0 where unseen) and mask ``[rows, cols]``.

    ``image`` is ``[H, W]`` or ``[H, W, C]`` (any dtype); ``grid`` is absolute (world z).
    """
    squeeze = image.ndim == 2
    if squeeze:
        image = image[..., None]
    uv, valid = wall_to_pixels(camera, pose, grid, radius, margin_px)
    values = jnp.where(valid[..., None], bilinear_sample(image, uv), 0.0)
    return (values[..., 0] if squeeze else values), valid


def _unroll_one(image, camera, pose, grid: UnrollGrid, radius, margin_px):
    # The grid is camera-relative, so the camera's own z can go: far down the pipe (1 km)
    # float32 would otherwise lose a quarter pixel to two large terms that cancel.
    local = Pose(pose.R, pose.t.at[..., 2].set(0.0))
    return sample_wall(image, camera, local, grid.at(0.0), radius, margin_px)


@functools.partial(jax.jit, static_argnames=("grid", "margin_px"))
def unroll(image: jax.Array, camera: FisheyeCamera, pose: Pose, grid: UnrollGrid, radius,
           margin_px: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """Unroll one fisheye frame on the grid ``grid`` (axially relative to the camera).

    Returns ``(unrolled[rows, cols(, C)] float32, mask[rows, cols] bool)``.
    """
    return _unroll_one(image, camera, pose, grid, radius, margin_px)


@functools.partial(jax.jit, static_argnames=("grid", "margin_px"))
def unroll_batch(images: jax.Array, camera: FisheyeCamera, poses: Pose, grid: UnrollGrid, radius,
                 margin_px: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """:func:`unroll` vmapped over frames: ``images[B, H, W(, C)]``, ``poses`` batched ``[B]``."""
    return jax.vmap(lambda image, pose: _unroll_one(image, camera, pose, grid, radius, margin_px)
                    )(images, poses)


@functools.partial(jax.jit, static_argnames=("margin_px",))
def sample_wall_batch(images: jax.Array, camera: FisheyeCamera, poses: Pose, grids: WallGrid,
                      radius, margin_px: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """:func:`sample_wall` vmapped over frames, each with its own absolute grid
    (``grids.z0_m`` batched ``[B]``; rows and cols shared)."""
    return jax.vmap(lambda image, pose, grid: sample_wall(image, camera, pose, grid, radius,
                                                          margin_px))(images, poses, grids)
