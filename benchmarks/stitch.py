"""Stitching speed and memory: the streamed mosaic of a long (100 m) synthetic inspection.

Frames are 1024×1024 renders of the paper preset. Rendering 2000 of them would take the
renderer ≈ 5 minutes and say nothing about stitching, so a pool of rendered frames (with their
true poses) is repeated down the pipe: frame ``k`` is pool frame ``k mod P`` with its pose moved
``(k div P)`` pool lengths along the axis. The stream sees a 100 m drive (2000 frames at 5 cm)
with the geometry, the overlaps and the shapes of a real one.

Measured: ms per frame of each step on one batch (unroll of the window, lighting, seam,
Poisson), and the whole stream for several lengths, each in its own process so that its peak
memory (``ru_maxrss``) is its own: assembled into one mosaic array, or with ``--write`` written
section by section as the stream fills them (what ``sewer-jax unroll`` does).

    python benchmarks/stitch.py [--lengths 250,2000] [--pool 16] [--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from common import run_child, timed, write_results

from sewer_jax import io
from sewer_jax.config import StitchConfig
from sewer_jax.geometry import Pose, WallGrid
from sewer_jax.stitch.lighting import correct_lighting_batch
from sewer_jax.stitch.mosaic import plan_mosaic, stream_mosaic, write_mosaic_stream
from sewer_jax.stitch.poisson import blend_seam
from sewer_jax.stitch.seam import optimal_seam, seam_difference
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.unroll import sample_wall_batch

BATCH = 8


class RepeatedFrames:
    """``count`` frames cycling through ``pool`` (an indexable of frames)."""

    def __init__(self, pool: list[np.ndarray], count: int):
        self.pool, self.count = pool, count

    def __len__(self) -> int:
        return self.count

    def __getitem__(self, index: int) -> np.ndarray:
        return self.pool[index % len(self.pool)]


def repeated_poses(poses: Pose, count: int, spacing_m: float) -> Pose:
    """Pool poses repeated down the pipe, each repetition one pool length further."""
    t = np.asarray(poses.t, np.float64)
    R = np.asarray(poses.R, np.float64)
    pool = len(t)
    k = np.arange(count)
    period = t[-1, 2] - t[0, 2] + spacing_m
    shifted = t[k % pool] + np.stack([np.zeros(count), np.zeros(count),
                                      (k // pool) * period], -1)
    return Pose(R[k % pool], shifted)


def make_pool(folder: Path, size: int) -> io.Inspection:
    if not (folder / "inspection.json").is_file():
        write_synthetic_inspection(folder, SynthSpec(frames=size, seed=11, preset="paper"))
    return io.load_inspection(folder)


def load_pool(inspection: io.Inspection) -> tuple[list[np.ndarray], Pose]:
    frames = [np.asarray(inspection.frames[k]) for k in range(inspection.frame_count)]
    return frames, io.read_poses_csv(inspection.truth_dir / "poses.csv")


def step_timings(inspection: io.Inspection, repeat: int) -> dict:
    """ms per frame of each stitching step, on one batch of pool frames."""
    frames, poses = load_pool(inspection)
    settings = StitchConfig()
    t = np.asarray(poses.t, np.float64)
    plan = plan_mosaic(t[:, 2], inspection.diameter_mm, cols=1200, lookahead_m=0.05,
                       last_band_m=0.05, overlap_px=settings.overlap_px)
    h = plan.overlap
    index = plan.frames[:BATCH]
    images = jnp.asarray(np.stack([frames[k] for k in index]))
    z0 = float(plan.grid.z0_m) + (plan.bounds[:BATCH] - h) * plan.grid.m_per_px
    grid = WallGrid(rows=plan.window_rows, cols=1200, mm_per_px=plan.grid.mm_per_px,
                    z0_m=jnp.asarray(z0, jnp.float32))
    batch = Pose(jnp.asarray(poses.R[index], jnp.float32), jnp.asarray(t[index], jnp.float32))
    radius = inspection.radius_m

    def unroll():
        return sample_wall_batch(images, inspection.camera, batch, grid, radius)

    values, valid = unroll()
    lighting = jax.jit(lambda v, m: correct_lighting_batch(v, m))
    corrected = lighting(values, valid)
    offsets = np.diff(plan.bounds[:BATCH + 1])
    previous = jnp.stack([corrected[i, o:o + 2 * h] for i, o in enumerate(offsets[:-1])])
    previous_valid = jnp.stack([valid[i, o:o + 2 * h] for i, o in enumerate(offsets[:-1])])
    current, current_valid = corrected[1:, :2 * h], valid[1:, :2 * h]
    seams = jax.jit(jax.vmap(lambda a, av, b, bv: optimal_seam(
        seam_difference(a, b, av, bv), settings.seam_alpha, settings.seam_beta)))
    found = seams(previous, previous_valid, current, current_valid)
    blend = jax.jit(jax.vmap(lambda a, b, s: blend_seam(a, b, s, settings.poisson_band_px,
                                                        settings.poisson_iterations)))
    pairs = BATCH - 1
    return {
        "window": f"{plan.window_rows}x1200 (band + 2 x {h} overlap rows)",
        "unroll_ms_per_frame": timed(lambda: unroll()[0].block_until_ready(), repeat) / BATCH,
        "lighting_ms_per_frame": timed(lambda: lighting(values, valid).block_until_ready(),
                                       repeat) / BATCH,
        "seam_ms_per_frame": timed(lambda: seams(previous, previous_valid, current,
                                                 current_valid).block_until_ready(),
                                   repeat) / pairs,
        "poisson_ms_per_frame": timed(lambda: blend(previous, current, found)
                                      .block_until_ready(), repeat) / pairs,
    }


def stream(inspection: io.Inspection, count: int, write_dir: Path | None) -> dict:
    """Stitch ``count`` frames (the pool repeated) into the mosaic array; time and memory."""
    frames, poses = load_pool(inspection)
    spacing = inspection.spacing_mm / 1000.0
    poses = repeated_poses(poses, count, spacing)
    source = RepeatedFrames(frames, count)
    settings = StitchConfig()
    plan = plan_mosaic(np.asarray(poses.t)[:, 2], inspection.diameter_mm, cols=1200,
                       lookahead_m=0.05, last_band_m=spacing, overlap_px=settings.overlap_px)
    # Compile outside the timing: one batch of the same shapes.
    warm = dataclasses.replace(
        plan_mosaic(np.asarray(poses.t)[:BATCH, 2], inspection.diameter_mm, cols=1200,
                    lookahead_m=0.05, last_band_m=spacing, overlap_px=settings.overlap_px),
        window_rows=plan.window_rows)
    for _ in stream_mosaic(RepeatedFrames(frames, BATCH), inspection.camera, poses[:BATCH],
                           inspection.diameter_mm, warm, settings, batch_frames=BATCH):
        pass
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    blocks = stream_mosaic(source, inspection.camera, poses, inspection.diameter_mm, plan,
                           settings, batch_frames=BATCH)
    started = time.perf_counter()
    if write_dir is None:  # assembled in memory, the whole mosaic at once
        mosaic = np.zeros((plan.grid.rows, 1200, 3), np.uint8)
        for block in blocks:
            mosaic[block.row0:block.row0 + block.rgb.shape[0]] = block.rgb
        files = []
    else:  # what `sewer-jax unroll` does: sections written as the stream fills them
        files, _ = write_mosaic_stream(blocks, write_dir, plan.grid, inspection.diameter_mm,
                                       section_rows=io.rows_per_section(plan.grid, 25.0))
    seconds = time.perf_counter() - started
    result = {"frames": count, "frames_used": int(plan.frames.size),
              "length_m": plan.grid.rows * plan.grid.m_per_px, "mosaic_rows": plan.grid.rows,
              "seconds": seconds, "ms_per_frame": 1000 * seconds / count,
              "peak_rss_mb_before_stream": rss_before, "written_files": len(files)}
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return result


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lengths", default="250,2000", help="frame counts to stream")
    parser.add_argument("--pool", type=int, default=16, help="distinct rendered frames")
    parser.add_argument("--pool-dir", type=Path, help="where the pool inspection is kept")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--write", action="store_true",
                        help="write the sections as the stream fills them (as sewer-jax unroll "
                             "does) instead of assembling the mosaic in memory")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)  # child: stream N frames
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    pool_dir = args.pool_dir or Path(tempfile.gettempdir()) / f"sewer-jax-stitch-pool{args.pool}"
    inspection = make_pool(pool_dir, args.pool)

    if args.one is not None:
        with tempfile.TemporaryDirectory() as out:
            print(json.dumps(stream(inspection, args.one, Path(out) if args.write else None)))
        return {}

    results = {"frame": "1024x1024x3 (paper preset, JPEG q30)", "batch": BATCH,
               "pool_frames": args.pool, **step_timings(inspection, args.repeat)}
    runs = []
    for count in (int(c) for c in args.lengths.split(",")):
        child = [sys.executable, __file__, "--one", str(count), "--pool", str(args.pool),
                 "--pool-dir", str(pool_dir)] + (["--write"] if args.write else [])
        runs.append(json.loads(run_child(child).strip().splitlines()[-1]))
    results["streams"] = runs

    print(f"stitching steps on a {results['window']} window, batches of {BATCH}")
    print(f"{'step':12s} {'ms/frame':>9s}")
    for step in ("unroll", "lighting", "seam", "poisson"):
        print(f"{step:12s} {results[step + '_ms_per_frame']:9.2f}")
    print(f"\n{'frames':>7s} {'metres':>7s} {'seconds':>8s} {'ms/frame':>9s} {'peak MB':>8s}"
          + ("  (sections written while streaming)" if args.write else "  (in memory)"))
    for run in runs:
        line = (f"{run['frames']:7d} {run['length_m']:7.1f} {run['seconds']:8.1f} "
                f"{run['ms_per_frame']:9.1f} {run['peak_rss_mb']:8.0f}")
        print(line)
    if len(runs) > 1:
        by_length = sorted(runs, key=lambda run: run["frames"])
        ratio = by_length[-1]["ms_per_frame"] / by_length[0]["ms_per_frame"]
        results["ms_per_frame_ratio_longest_over_shortest"] = ratio
        print(f"ms/frame, longest / shortest: {ratio:.2f} (1.0 = time linear in length)")
    write_results(args.json, results)
    return results


if __name__ == "__main__":
    main()
