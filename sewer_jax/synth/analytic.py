"""The analytic test pipe: a wall pattern given in closed form, a wavy camera path, a writer.

Small and exact: tests render it, unroll it and compare with the formula; the demo shows what
the axis assumption does to it. (The full synthetic pipe world — materials, defects, flash,
JPEG — builds on the same renderer.)
"""

from __future__ import annotations

import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax.geometry import FisheyeCamera, Pose, WallGrid, rot_x, rot_y, rot_z
from sewer_jax.synth.render import render_wall

JOINT_SPACING_M = 0.6
_JOINT_HALF_WIDTH_M = 0.006
_LINE_HALF_WIDTH_RAD = math.radians(0.6)
_EDGE_M = 0.002


def _colour(grey: jax.Array, theta: jax.Array) -> jax.Array:
    """A gently clock-dependent tint, so the orientation of an unroll is visible."""
    tint = jnp.stack([jnp.cos(theta), jnp.cos(theta - 2.1), jnp.cos(theta + 2.1)], axis=-1)
    return jnp.clip(grey[..., None] * (1.0 + 0.15 * tint), 0.0, 255.0)


def smooth_wall(theta: jax.Array, z: jax.Array) -> jax.Array:
    """Band-limited sinusoids only: bilinear interpolation reproduces it to a fraction of a
    grey level, so an unroll can be compared with it pixel by pixel."""
    grey = (128.0 + 50.0 * jnp.sin(6.0 * theta + 2.0 * math.pi * z / 0.12)
            + 30.0 * jnp.cos(3.0 * theta) * jnp.sin(2.0 * math.pi * z / 0.31))
    return _colour(grey, theta)


def _band(distance: jax.Array, half_width: float, edge: float) -> jax.Array:
    """1 inside ``|distance| < half_width``, 0 outside, with a smooth edge of width ``edge``."""
    return jnp.clip((half_width + edge / 2 - jnp.abs(distance)) / edge, 0.0, 1.0)


def joint_mask(theta: jax.Array, z: jax.Array) -> jax.Array:
    """Coverage (0..1) of the joint rings, every :data:`JOINT_SPACING_M` from z = 0."""
    to_joint = z - JOINT_SPACING_M * jnp.round(z / JOINT_SPACING_M)
    return _band(to_joint, _JOINT_HALF_WIDTH_M, _EDGE_M) + 0.0 * theta


def demo_wall(theta: jax.Array, z: jax.Array) -> jax.Array:
    """The smooth wall plus what shows motion artefacts: dark joint rings (straight circles
    on a correct unroll), a line at every clock hour (straight along the pipe) with a red one
    at the crown, and a helix (a straight diagonal)."""
    base = smooth_wall(theta, z) * 0.6 + 60.0
    hour_offset = theta - (math.pi / 6) * jnp.round(theta / (math.pi / 6))
    lines = _band(hour_offset, _LINE_HALF_WIDTH_RAD, math.radians(0.5))
    helix_phase = theta - 2.0 * math.pi * z / 0.8
    helix = _band(jnp.sin(helix_phase / 2.0) * 2.0, _LINE_HALF_WIDTH_RAD * 2, 0.01)
    dark = jnp.maximum(jnp.maximum(joint_mask(theta, z), lines), helix)
    crown = _band(jnp.mod(theta + math.pi, 2 * math.pi) - math.pi, 1.5 * _LINE_HALF_WIDTH_RAD,
                  math.radians(0.5))
    image = base * (1.0 - 0.8 * dark[..., None])
    red = jnp.array([230.0, 30.0, 30.0])
    return image * (1.0 - crown[..., None]) + red * crown[..., None]


def wavy_trajectory(count: int, spacing_m: float, radius_m: float) -> Pose:
    """A deterministic, smooth robot path: camera below the axis, wandering sideways by up to
    ~10 % of the radius, tilting by up to 3°, rolling by up to 2°, odometry off by a few mm."""
    k = jnp.arange(count, dtype=jnp.float64 if jax.config.jax_enable_x64 else jnp.float32)
    amp = 0.1 * radius_m
    x = 0.8 * amp * jnp.sin(2 * math.pi * k / 23.0)
    y = 0.5 * amp + 0.5 * amp * jnp.sin(2 * math.pi * k / 17.0 + 1.0)
    z = k * spacing_m + 0.004 * jnp.sin(2 * math.pi * k / 11.0)
    z = z - z[0]  # gauge: frame 0 at z = 0 (SPEC §1)
    yaw = math.radians(3.0) * jnp.sin(2 * math.pi * k / 19.0)
    pitch = math.radians(2.5) * jnp.sin(2 * math.pi * k / 13.0 + 0.5)
    roll = math.radians(2.0) * jnp.sin(2 * math.pi * k / 29.0)
    roll = roll - roll[0]  # gauge: frame 0 has roll 0
    R = rot_z(roll) @ rot_y(yaw) @ rot_x(pitch)
    return Pose(R, jnp.stack([x, y, z], axis=-1))


def render_frames(camera: FisheyeCamera, poses: Pose, radius_m: float, wall=demo_wall,
                  supersample: int = 2) -> np.ndarray:
    """Render every pose's frame → uint8 ``[K, H, W, 3]`` (one compiled renderer for all)."""
    frames = [np.asarray(jnp.round(render_wall(camera, poses[k], radius_m, wall, supersample)))
              for k in range(len(poses))]
    return np.stack(frames).astype(np.uint8)


def render_truth_wall(grid: WallGrid, wall=demo_wall) -> np.ndarray:
    """The wall pattern itself on a wall grid → uint8 ``[rows, cols, 3]``."""
    theta, z = jnp.meshgrid(grid.theta(), grid.z())
    return np.asarray(jnp.round(wall(theta, z))).astype(np.uint8)


def default_camera(size: int = 1024) -> FisheyeCamera:
    """The SPEC §3 example lens scaled to ``size × size`` pixels (185°, circle 97.7 % of size)."""
    centre = (size - 1) / 2.0
    return FisheyeCamera.equidistant(size, size, centre, centre, size * 1000.0 / 1024.0, 185.0)


def write_analytic_inspection(out: str | Path, *, frames: int = 40, size: int = 1024,
                              diameter_mm: float = 300.0, spacing_mm: float = 50.0,
                              jpeg_quality: int = 95) -> Path:
    """Write the analytic test pipe as an inspection folder (SPEC §3) with ``truth/``.

    Returns the folder. ``truth/labels.png`` marks the joint rings (class 1); the analytic
    wall has no other classes.
    """
    from sewer_jax import io

    if frames < 1 or size < 64:
        raise ValueError(f"need at least 1 frame of at least 64 px, got {frames} of {size} px")
    if not (diameter_mm > 0 and spacing_mm > 0):
        raise ValueError(f"diameter_mm and spacing_mm must be positive, got {diameter_mm}, "
                         f"{spacing_mm}")
    out = Path(out)
    camera = default_camera(size)
    radius_m = diameter_mm / 2000.0
    poses = wavy_trajectory(frames, spacing_mm / 1000.0, radius_m)
    images = render_frames(camera, poses, radius_m)
    for k, image in enumerate(images):
        io.write_image(out / "frames" / f"{k:05d}.jpg", image, quality=jpeg_quality)
    io.write_poses_csv(out / "truth" / "poses.csv", poses)
    z_end = float(poses.t[-1, 2]) + 0.3
    grid = WallGrid.spanning(diameter_mm, -0.1, z_end)
    io.write_image(out / "truth" / "wall.png", render_truth_wall(grid),
                   sidecar=grid.to_sidecar(diameter_mm, source="analytic demo_wall"))
    theta, z = jnp.meshgrid(grid.theta(), grid.z())
    labels = (np.asarray(joint_mask(theta, z)) >= 0.5).astype(np.uint8)
    io.write_image(out / "truth" / "labels.png", labels,
                   sidecar=grid.to_sidecar(diameter_mm, classes="SPEC §5"))
    io.write_inspection_json(out, camera, diameter_mm, frames, spacing_mm,
                             extra={"synthetic": {"kind": "analytic", "wall": "demo_wall"}})
    return out
