"""Feature matching quality against the truth: SIFT vs ORB, plain ratio test vs iterative.

For each preset ('paper', 'hard') a synthetic inspection is rendered (or reused) and every
consecutive pair is matched. A match is correct when its two rays, intersected with the wall
under the TRUE poses, land within 2 mm of each other (before any RANSAC). Reports matches per
pair (after padding to ``max_matches``), the fraction correct, the median error, detection time
per frame and matching time per pair.

    python benchmarks/features.py [--frames N] [--size PX] [--data DIR] [--json FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from common import write_results

from sewer_jax import io
from sewer_jax.geometry import Pose
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.tracking.features import (
    FeatureConfig,
    detect_all,
    evaluate_matches,
    match_features,
    plain_config,
)

PRESETS = ("paper", "hard")
DETECTORS = ("sift", "orb")


def inspection(data: Path, preset: str, frames: int, size: int, seed: int) -> Path:
    """The synthetic inspection for ``preset``, rendered once and reused."""
    folder = data / f"features-{preset}-{frames}-{size}-{seed}"
    if not (folder / "truth" / "poses.csv").exists():
        write_synthetic_inspection(folder, SynthSpec(frames=frames, seed=seed, preset=preset,
                                                     size_px=size))
    return folder


def measure(folder: Path) -> list[dict]:
    """Rows of the table for one inspection: every detector × matching mode."""
    ins = io.load_inspection(folder)
    truth = io.read_poses_csv(ins.truth_dir / "poses.csv", ins.frame_count)
    truth = Pose(truth.R, truth.t)
    rows = []
    for detector in DETECTORS:
        config = FeatureConfig(detector=detector)
        features, detect_ms = detect_all(ins.frames, ins.camera, ins.diameter_mm, config)
        for mode, cfg in (("plain", plain_config(config)), ("iterative", config)):
            matches = match_features(features, ins.camera, ins.diameter_mm, cfg)
            stats = evaluate_matches(matches, truth, ins.radius_m)
            rows.append({"detector": detector, "mode": mode, "detect_ms": detect_ms,
                         "match_ms": matches.match_ms, **stats})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--data", type=Path, default=Path("/tmp/sewer-jax-bench"))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    results = {"frames": args.frames, "size_px": args.size, "seed": args.seed,
               "config": dataclasses.asdict(FeatureConfig()), "rows": []}
    print(f"{'preset':6} {'detector':8} {'mode':9} {'match/pair':>10} {'min':>5} {'correct':>8} "
          f"{'med mm':>7} {'det ms':>7} {'match ms':>8}")
    for preset in PRESETS:
        folder = inspection(args.data, preset, args.frames, args.size, args.seed)
        for row in measure(folder):
            row["preset"] = preset
            results["rows"].append(row)
            print(f"{preset:6} {row['detector']:8} {row['mode']:9} {row['matches_per_pair']:10.1f} "
                  f"{row['min_matches']:5d} {100 * row['correct_fraction']:7.1f}% "
                  f"{row['median_error_mm']:7.2f} {row['detect_ms']:7.0f} {row['match_ms']:8.0f}",
                  flush=True)
    write_results(args.json, results)


if __name__ == "__main__":
    main()
