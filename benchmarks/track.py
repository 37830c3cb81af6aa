"""Whole tracking throughput: features + matching + pairs + chain on 1024 × 1024 frames.

A synthetic 'paper' inspection is rendered once (or reused from ``--data``), then
:func:`sewer_jax.tracking.estimate.estimate_poses` runs on it twice (the first run compiles);
the second is timed stage by stage. The issue's goal is ≥ 5 frames/s on this CPU, the rate a
scanning robot takes images at. Reported: seconds per stage, frames per second overall and
per stage, the CPU time of all threads (over the wall time: how busy the cores were) and the
pose errors of that run against the truth.

    python benchmarks/track.py [--frames N] [--size PX] [--data DIR] [--out FILE] [--json]
"""

from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

from common import write_results

from sewer_jax import io
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.tracking.estimate import estimate_poses
from sewer_jax.tracking.evaluate import pose_errors

GOAL_FPS = 5.0


def inspection(data: Path, frames: int, size: int, seed: int) -> Path:
    folder = data / f"track-paper-{frames}-{size}-{seed}"
    if not (folder / "truth" / "poses.csv").exists():
        write_synthetic_inspection(folder, SynthSpec(frames=frames, seed=seed, preset="paper",
                                                     size_px=size))
    return folder


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--data", type=Path, default=Path("/tmp/sewer-jax-bench"))
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    parser.add_argument("--json", action="store_true", help="print them as the last line")
    args = parser.parse_args(argv)

    ins = io.load_inspection(inspection(args.data, args.frames, args.size, args.seed))
    truth = io.read_poses_csv(ins.truth_dir / "poses.csv", ins.frame_count)
    frames = [ins.frames[k] for k in range(ins.frame_count)]  # decoded once: not tracking's cost
    estimate_poses(frames, ins.camera, ins.diameter_mm, ins.spacing_mm)  # compile
    start, cpu_start = time.perf_counter(), time.process_time()
    estimate = estimate_poses(frames, ins.camera, ins.diameter_mm, ins.spacing_mm)
    total = time.perf_counter() - start
    # All threads' CPU time over the wall time says whether the cores were kept busy; it moves
    # from run to run as much as the wall time does on this machine (its speed drifts).
    cpu = time.process_time() - cpu_start
    count = ins.frame_count
    stages = {name: seconds for name, seconds in estimate.seconds.items()}
    result = {
        "frames": count, "size_px": args.size, "seconds": total, "frames_per_second": count / total,
        "goal_frames_per_second": GOAL_FPS, "cpu_seconds": cpu,
        "cpu_ms_per_frame": 1000 * cpu / count,
        "stage_seconds": stages,
        "stage_frames_per_second": {name: count / max(s, 1e-9) for name, s in stages.items()},
        "errors": pose_errors(estimate.poses, truth).summary(),
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
    }
    print(f"{count} frames of {args.size} px: {total:.1f} s, {result['frames_per_second']:.2f} "
          f"frames/s (goal {GOAL_FPS:g}); CPU {cpu:.1f} s, {1000 * cpu / count:.0f} ms a frame "
          f"(all threads)")
    for name, seconds in stages.items():
        print(f"  {name:9s} {seconds:7.2f} s  {1000 * seconds / count:7.0f} ms/frame")
    errors = result["errors"]
    print(f"  errors vs truth (nominal axis, gauge-aligned medians): lateral "
          f"{errors['lateral_mm_median']:.2f} mm, rotation {errors['rotation_deg_median']:.3f} deg, "
          f"axial max {errors['axial_percent_of_distance_max']:.2f} % of the distance")
    write_results(args.out, {"benchmark": "track", **result})
    if args.json:
        print(json.dumps(result))


if __name__ == "__main__":
    main()
