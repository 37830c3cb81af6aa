"""Synthetic-world speed: rendering 1024×1024 robot frames, and painting a 100 m wall.

Rendering is timed for the jitted JAX renderer (ray–cylinder with height-field relief, flash,
vignetting, noise; batches of 8 frames) and, side by side, for the route a user would
otherwise write: the same ray–cylinder geometry in NumPy with the wall looked up by
``cv2.remap`` (no relief, same flash and noise). JPEG encoding (quality 30) is timed apart.

    python benchmarks/synth.py [--frames N] [--wall-m 100] [--json FILE]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from common import write_results

from sewer_jax.geometry import Pose, WallGrid
from sewer_jax.synth import default_camera
from sewer_jax.synth.render import RenderSettings, SensorRays, WallTexture, render_photos
from sewer_jax.synth.trajectory import TrajectorySpec, robot_trajectory
from sewer_jax.synth.wall import WallSpec, iter_wall_sections, make_layout, paint_region

DIAMETER_MM = 300.0
RADIUS = DIAMETER_MM / 2000.0
BATCH = 8


def numpy_render(camera, rays_cam, index, R, t, wall_rgb, grid: WallGrid, settings, rng):
    """The NumPy + cv2.remap baseline: flat cylinder, flash falloff, noise."""
    d = rays_cam @ R.T
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    half_b = t[0] * d[:, 0] + t[1] * d[:, 1]
    c = t[0] ** 2 + t[1] ** 2 - RADIUS ** 2
    lam = (np.sqrt(half_b ** 2 - a * c) - half_b) / np.maximum(a, 1e-12)
    hit = t + lam[:, None] * d
    theta = np.mod(np.arctan2(hit[:, 0], -hit[:, 1]), 2 * np.pi)
    col = (theta * grid.cols / (2 * np.pi)).astype(np.float32)
    row = ((hit[:, 2] - grid.z0_m) / grid.m_per_px).astype(np.float32)
    # cv2.remap maps must be < 32767 on a side: lay the rays out as rows of 1024.
    pad = (-col.size) % 1024
    maps = [np.pad(m, (0, pad)).reshape(-1, 1024) for m in (col, row)]
    albedo = cv2.remap(wall_rgb, maps[0], maps[1], cv2.INTER_LINEAR,
                       borderMode=cv2.BORDER_CONSTANT).reshape(-1, 3)[:col.size]
    albedo = albedo.astype(np.float32) / 255
    cos_inc = np.clip(-(d[:, 0] * hit[:, 0] + d[:, 1] * hit[:, 1]) / RADIUS, 0, 1)
    value = albedo * (cos_inc * (RADIUS / lam) ** 2 * settings.exposure * 255)[:, None]
    value += rng.normal(0, settings.read_noise, value.shape)
    frame = np.zeros((camera.height * camera.width, 3), np.uint8)
    frame[index] = np.clip(value, 0, 255).astype(np.uint8)
    return frame.reshape(camera.height, camera.width, 3)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32, help="frames to time (multiple of 8)")
    parser.add_argument("--wall-m", type=float, default=100.0, help="wall length to paint")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    frames = max(BATCH, args.frames // BATCH * BATCH)

    camera = default_camera(1024)
    sensor = SensorRays.of(camera)
    settings = RenderSettings()
    layout = make_layout(WallSpec(length_m=6.0, diameter_mm=DIAMETER_MM, seed=1))
    region = paint_region(layout, -0.5, WallGrid.spanning(DIAMETER_MM, -0.5, 3.0).rows)
    texture = WallTexture.from_region(region)
    poses = robot_trajectory(TrajectorySpec(count=frames, seed=1))
    batches = [Pose(jnp.asarray(poses.R[k:k + BATCH], jnp.float32),
                    jnp.asarray(poses.t[k:k + BATCH], jnp.float32)) for k in range(0, frames, BATCH)]
    keys = jax.random.split(jax.random.PRNGKey(0), BATCH)
    render_photos(batches[0], sensor, texture, RADIUS, keys, settings).block_until_ready()
    start = time.perf_counter()
    for batch in batches:
        out = np.asarray(render_photos(batch, sensor, texture, RADIUS, keys, settings))
    jax_seconds = (time.perf_counter() - start) / frames

    rng = np.random.default_rng(0)
    index, rays = np.asarray(sensor.index), np.asarray(sensor.rays, np.float64)
    start = time.perf_counter()
    for k in range(frames):
        numpy_render(camera, rays, index, np.asarray(poses.R[k]), np.asarray(poses.t[k]),
                                region.rgb, region.grid, settings, rng)
    numpy_seconds = (time.perf_counter() - start) / frames

    start = time.perf_counter()
    for k in range(BATCH):
        cv2.imencode(".jpg", out[k], [cv2.IMWRITE_JPEG_QUALITY, 30])
    jpeg_seconds = (time.perf_counter() - start) / BATCH

    layout = make_layout(WallSpec(length_m=args.wall_m, diameter_mm=DIAMETER_MM, seed=2))
    section_rows = WallGrid.spanning(DIAMETER_MM, 0.0, 5.0).rows
    start = time.perf_counter()
    rows = 0
    counts = np.zeros(9, np.int64)
    for section in iter_wall_sections(layout, section_rows):
        rows += section.grid.rows
        counts += np.bincount(section.labels.ravel(), minlength=9)[:9]
    wall_seconds = time.perf_counter() - start

    results = {
        "frame": "1024x1024x3", "batch": BATCH, "frames_timed": frames,
        "jax_ms_per_frame": jax_seconds * 1000, "jax_frames_per_s": 1 / jax_seconds,
        "numpy_remap_ms_per_frame": numpy_seconds * 1000,
        "numpy_remap_frames_per_s": 1 / numpy_seconds,
        "jpeg_q30_ms_per_frame": jpeg_seconds * 1000,
        "wall_m": args.wall_m, "wall_rows": rows, "wall_cols": 1200,
        "wall_seconds": wall_seconds, "wall_m_per_s": args.wall_m / wall_seconds,
        "wall_class_fractions": (counts / counts.sum()).tolist(),
    }
    print(f"{'step':52s} {'ms/frame':>9s} {'frames/s':>9s}")
    print(f"{'JAX render (relief, flash, vignetting, noise)':52s} {results['jax_ms_per_frame']:9.1f} "
          f"{results['jax_frames_per_s']:9.2f}")
    print(f"{'NumPy geometry + cv2.remap (flat wall, flash, noise)':52s} "
          f"{results['numpy_remap_ms_per_frame']:9.1f} {results['numpy_remap_frames_per_s']:9.2f}")
    print(f"{'JPEG encode, quality 30':52s} {results['jpeg_q30_ms_per_frame']:9.1f}")
    print(f"painting a {args.wall_m:g} m DN300 wall ({rows} x 1200 px, in 5 m sections): "
          f"{wall_seconds:.1f} s ({results['wall_m_per_s']:.1f} m/s)")
    write_results(args.json, results)
    return results


if __name__ == "__main__":
    main()
