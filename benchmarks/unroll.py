"""Unroll speed: the jitted JAX back-projection against numpy-built maps + cv2.remap.

One 1024×1024 fisheye frame into a 1200-column band of 200 rows (2–17.7 cm ahead of the
camera, DN300), a different pose per frame, so both routes must compute the sampling map for
every frame (that is what a moving camera needs). Also: the same for a batch of 64 frames
(JAX vmap vs an OpenCV loop), and cv2.remap alone with a precomputed map (only possible under
the axis assumption, where every frame has the same map), for scale.

    python benchmarks/unroll.py [--repeat N] [--json FILE]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import cv2
import jax.numpy as jnp
import numpy as np
from common import timed, write_results

from sewer_jax.geometry import Pose, rot_x, rot_y
from sewer_jax.synth import default_camera
from sewer_jax.unroll import UnrollGrid, unroll, unroll_batch

DIAMETER_MM = 300.0
RADIUS_M = DIAMETER_MM / 2000.0
BATCH = 64


def numpy_maps(camera, R: np.ndarray, t: np.ndarray, grid: UnrollGrid):
    """The OpenCV route's per-frame work: the same geometry in NumPy float32 (as the JAX
    route computes it) → remap maps."""
    R, t = np.asarray(R, np.float32), np.asarray(t, np.float32)
    theta = (math.radians(grid.theta0_deg)
             + np.arange(grid.cols, dtype=np.float32) * np.float32(2 * math.pi / grid.cols))
    z = t[2] + np.float32(grid.z_near_m) \
        + np.arange(grid.rows, dtype=np.float32) * np.float32(grid.mm_per_px / 1000.0)
    wall = np.empty((grid.rows, grid.cols, 3), np.float32)
    wall[..., 0] = RADIUS_M * np.sin(theta)
    wall[..., 1] = -RADIUS_M * np.cos(theta)
    wall[..., 2] = z[:, None]
    p = (wall - t) @ R  # Rᵀ (p − t) for row vectors
    r = np.hypot(p[..., 0], p[..., 1])
    scale = np.arctan2(r, p[..., 2]) / np.maximum(r, 1e-12)
    map_u = (camera.cx + camera.fx * scale * p[..., 0]).astype(np.float32)
    map_v = (camera.cy + camera.fy * scale * p[..., 1]).astype(np.float32)
    return map_u, map_v


def opencv_unroll(image, camera, R, t, grid):
    map_u, map_v = numpy_maps(camera, R, t, grid)
    return cv2.remap(image, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)

    camera = default_camera(1024)
    grid = UnrollGrid.for_pipe(DIAMETER_MM, z_near_m=0.02, z_far_m=0.02 + 200 * math.pi * DIAMETER_MM / 1200 / 1000,
                               cols=1200)
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (BATCH, 1024, 1024, 3), dtype=np.uint8)
    R = np.asarray(rot_y(jnp.asarray(rng.uniform(-0.05, 0.05, BATCH)))
                   @ rot_x(jnp.asarray(rng.uniform(-0.05, 0.05, BATCH))), np.float64)
    t = np.stack([rng.uniform(-0.02, 0.02, BATCH), rng.uniform(-0.02, 0.02, BATCH),
                  np.arange(BATCH) * 0.05], -1)
    poses = Pose(jnp.asarray(R, jnp.float32), jnp.asarray(t, jnp.float32))
    device_images = jnp.asarray(images)
    one_image = device_images[0]

    # Agreement first: both routes must produce the same band.
    ours = np.asarray(unroll(one_image, camera, poses[0], grid, RADIUS_M)[0])
    ref = opencv_unroll(images[0], camera, R[0], t[0], grid).astype(np.float32)
    agreement = float(np.abs(ours - ref).mean())

    results = {
        "frame": "1024x1024x3 uint8", "band": f"{grid.rows}x{grid.cols}", "batch": BATCH,
        "mean_abs_difference_grey_levels": agreement,
        "jax_ms_per_frame": timed(
            lambda: unroll(one_image, camera, poses[0], grid, RADIUS_M)[0].block_until_ready(),
            args.repeat),
        "opencv_ms_per_frame": timed(lambda: opencv_unroll(images[0], camera, R[0], t[0], grid),
                                     args.repeat),
        "jax_batch_ms_per_frame": timed(
            lambda: unroll_batch(device_images, camera, poses, grid, RADIUS_M)[0].block_until_ready(),
            max(3, args.repeat // 5)) / BATCH,
        "opencv_batch_ms_per_frame": timed(
            lambda: [opencv_unroll(images[k], camera, R[k], t[k], grid) for k in range(BATCH)],
            max(3, args.repeat // 5)) / BATCH,
    }
    fixed_u, fixed_v = numpy_maps(camera, R[0], t[0], grid)
    results["opencv_remap_only_ms_per_frame"] = timed(
        lambda: cv2.remap(images[0], fixed_u, fixed_v, cv2.INTER_LINEAR), args.repeat)
    results["ratio_opencv_over_jax"] = results["opencv_ms_per_frame"] / results["jax_ms_per_frame"]
    results["ratio_batch_opencv_over_jax"] = (results["opencv_batch_ms_per_frame"]
                                              / results["jax_batch_ms_per_frame"])

    print(f"unroll of one {results['frame']} frame into a {results['band']} band "
          f"(routes agree to {agreement:.2f} grey levels on average)")
    print(f"{'route':44s} {'ms/frame':>9s}")
    rows = [("JAX jit (map + bilinear sampling)", "jax_ms_per_frame"),
            ("numpy maps + cv2.remap", "opencv_ms_per_frame"),
            (f"JAX vmap, batch of {BATCH}", "jax_batch_ms_per_frame"),
            (f"numpy maps + cv2.remap, loop of {BATCH}", "opencv_batch_ms_per_frame"),
            ("cv2.remap alone, precomputed map (axis only)", "opencv_remap_only_ms_per_frame")]
    for label, key in rows:
        print(f"{label:44s} {results[key]:9.2f}")
    print(f"OpenCV route / JAX: single {results['ratio_opencv_over_jax']:.2f}x, "
          f"batch {results['ratio_batch_opencv_over_jax']:.2f}x")
    write_results(args.json, results)
    return results


if __name__ == "__main__":
    main()
