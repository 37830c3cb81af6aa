"""What limits the pose accuracy: the solvers, or the matches' errors and how they are laid out?

A diagnosis for issue 4 on synthetic inspections. The shipped tracking runs once on each; then
the pair and chain solvers (``estimate.solve_matches``) run again on the same matches (same
slots, same frames, same masks) with each match's error under the true poses replaced:

- ``exact + noise``: every match made exact under the true poses, plus isotropic noise of
  ``--noise-mm`` on the wall (what the solvers do with unbiased, independent errors);
- ``shuffled``: the measured errors (axial and circumferential, on the wall) dealt out again
  at random over all matches of the drive (their distribution kept, their layout lost);
- ``shuffled in pair``: the same within each pair (each pair keeps its own errors).

It also prints how the measured errors of one pair correlate with each other by their
separation on the wall. The exact matches lie on the nominal cylinder, so errors are against
the nominal axis (``world``) as well as against the local axis of the displaced pipe
sections (``local``, what ``poses.py`` reports). ``--jpeg-quality`` renders the drives at
another JPEG quality (into their own folders) to see what the compression costs.

    python benchmarks/pose_limits.py [--only NAME ...] [--jpeg-quality Q] [--noise-mm S]
        [--out FILE] [--json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from common import write_results
from poses import inspection

from sewer_jax import io
from sewer_jax.config import load_config
from sewer_jax.geometry import Pose
from sewer_jax.tracking.estimate import estimate_poses, solve_matches, stage_configs
from sewer_jax.tracking.evaluate import local_axis_truth, pose_errors
from sewer_jax.tracking.residuals import wall_hits

SEPARATIONS_MM = (0, 3, 6, 12, 25, 50, 100, 200)
GOOD_MM = 1.5  # measured errors within this are the ones correlated (the rest: outliers)


def wall_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clock angles ``[M]`` of wall points and their circumferential unit vectors ``[M, 3]``."""
    theta = np.arctan2(points[:, 0], -points[:, 1])
    return theta, np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], -1)


def true_hits(matches, truth: Pose, radius: float) -> tuple[list, list]:
    """Wall points of every pair's rays under the true poses: ``(a [K−1][M, 3], b ...)``."""
    with jax.enable_x64(True):
        def hits(k: int, rays: np.ndarray) -> np.ndarray:
            pose = Pose(jnp.asarray(truth.R[k]), jnp.asarray(truth.t[k]))
            return np.asarray(wall_hits(pose, jnp.asarray(rays, jnp.float64), radius))

        pairs = range(len(matches.counts))
        return ([hits(k, matches.rays_a[k]) for k in pairs],
                [hits(k + 1, matches.rays_b[k]) for k in pairs])


def measured_errors(hits_a: list, hits_b: list) -> list[np.ndarray]:
    """Each match's error on the wall, ``[M, 2]`` mm (axial, circumferential)."""
    errors = []
    for a, b in zip(hits_a, hits_b):
        _, around = wall_frame(b)
        difference = 1000.0 * (b - a)
        errors.append(np.stack([difference[:, 2], np.sum(difference * around, -1)], -1))
    return errors


def rays_with_errors(matches, truth: Pose, hits_a: list, errors: list[np.ndarray]) -> np.ndarray:
    """Frame k+1's rays of every pair moved so that each match has the given wall error."""
    rays_b = np.array(matches.rays_b, np.float64)
    for k, (a, error) in enumerate(zip(hits_a, errors)):
        _, around = wall_frame(a)
        target = a + (error[:, :1] * np.array([0.0, 0.0, 1.0]) + error[:, 1:] * around) / 1000.0
        local = (target - np.asarray(truth.t[k + 1])) @ np.asarray(truth.R[k + 1])
        local /= np.linalg.norm(local, axis=-1, keepdims=True)
        mask = matches.mask[k]
        rays_b[k, mask] = local[mask]
    return rays_b


def error_correlations(matches, hits_b: list, errors: list[np.ndarray], radius: float) -> dict:
    """Correlation of the errors of two matches of one pair by their separation on the wall."""
    sums = {bin_: [[], []] for bin_ in range(len(SEPARATIONS_MM))}
    for k, (b, error) in enumerate(zip(hits_b, errors)):
        good = matches.mask[k] & (np.hypot(*error.T) < GOOD_MM)
        if good.sum() < 3:
            continue
        theta, _ = wall_frame(b[good])
        z = 1000.0 * b[good, 2]
        e = error[good] - np.median(error[good], axis=0)
        first, second = np.triu_indices(int(good.sum()), 1)
        around = np.angle(np.exp(1j * (theta[first] - theta[second]))) * radius * 1000.0
        separation = np.hypot(z[first] - z[second], around)
        bins = np.digitize(separation, SEPARATIONS_MM) - 1
        for bin_ in range(len(SEPARATIONS_MM)):
            chosen = bins == bin_
            for component in (0, 1):
                sums[bin_][component].append(
                    np.stack([e[first[chosen], component], e[second[chosen], component]], -1))
    table = {}
    for bin_, (axial, around) in sums.items():
        axial, around = np.concatenate(axial), np.concatenate(around)
        upper = SEPARATIONS_MM[bin_ + 1] if bin_ + 1 < len(SEPARATIONS_MM) else None
        table[f"{SEPARATIONS_MM[bin_]}-{upper or ''}"] = {
            "pairs": int(axial.shape[0]), "axial": float(np.corrcoef(axial.T)[0, 1]),
            "circumferential": float(np.corrcoef(around.T)[0, 1])}
    return table


def limits(folder: Path, noise_mm: float, seed: int = 0) -> dict:
    """Errors of the shipped tracking and of its matches with their errors replaced."""
    config = load_config(None, [])
    ins = io.load_inspection(folder)
    truth = io.read_poses_csv(ins.truth_dir / "poses.csv", ins.frame_count)
    local = local_axis_truth(truth, io.read_truth_sections(ins.truth_dir / "sections.json"))
    features, pair, chain = stage_configs(config.tracking, ins.spacing_mm)
    estimate = estimate_poses([ins.frames[k] for k in range(ins.frame_count)], ins.camera,
                              ins.diameter_mm, ins.spacing_mm, features=features, pair=pair,
                              chain=chain)
    matches, radius, spacing_m = estimate.matches, ins.radius_m, ins.spacing_mm / 1000.0
    hits_a, hits_b = true_hits(matches, truth, radius)
    measured = measured_errors(hits_a, hits_b)
    rng = np.random.default_rng(seed)
    valid = [matches.mask[k] for k in range(len(measured))]
    cuts = np.cumsum([0] + [int(v.sum()) for v in valid])
    pooled = np.concatenate([e[v] for e, v in zip(measured, valid)])[rng.permutation(cuts[-1])]
    variants = {
        "exact + noise": [rng.normal(0.0, noise_mm, e.shape) for e in measured],
        "shuffled": [np.zeros_like(e) for e in measured],
        "shuffled in pair": [np.zeros_like(e) for e in measured],
    }
    for k, v in enumerate(valid):
        variants["shuffled"][k][v] = pooled[cuts[k]:cuts[k + 1]]
        variants["shuffled in pair"][k][v] = measured[k][v][rng.permutation(int(v.sum()))]

    def summary(poses: Pose) -> dict:
        world, near = pose_errors(poses, truth).summary(), pose_errors(poses, local).summary()
        return {"lateral_mm": world["lateral_mm_median"], "rotation_deg":
                world["rotation_deg_median"], "local_lateral_mm": near["lateral_mm_median"],
                "axial_percent_max": near["axial_percent_of_distance_max"]}

    rows = {"shipped": summary(estimate.poses)}
    for label, errors in variants.items():
        rays_b = rays_with_errors(matches, truth, hits_a, errors)
        replaced = dataclasses.replace(matches, rays_b=rays_b)
        rows[label] = summary(solve_matches(replaced, radius, spacing_m, pair=pair,
                                            chain=chain)[3].poses)
    good = np.concatenate([e[v & (np.hypot(*e.T) < GOOD_MM)] for e, v in zip(measured, valid)])
    return {"variants": rows, "error_std_mm": {"axial": float(np.std(good[:, 0])),
                                               "circumferential": float(np.std(good[:, 1]))},
            "correlation_by_separation_mm": error_correlations(matches, hits_b, measured,
                                                               radius)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", default=["paper3", "paper7", "paper11", "demo"],
                        metavar="NAME", help="'demo', 'paperSEED' or 'hardSEED'")
    parser.add_argument("--jpeg-quality", type=int, default=None,
                        help="render at this JPEG quality instead of the preset's")
    parser.add_argument("--noise-mm", type=float, default=0.3)
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--data", type=Path, default=Path("/tmp/sewer-jax-bench"))
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    parser.add_argument("--json", action="store_true", help="print them as the last line")
    args = parser.parse_args(argv)
    results = {}
    for name in args.only:
        results[name] = limits(inspection(args.data, name, args.size, args.jpeg_quality),
                               args.noise_mm)
        print(f"\n{name} (JPEG {args.jpeg_quality or 'preset'}): errors of good matches "
              f"{results[name]['error_std_mm']['axial']:.2f} mm axial, "
              f"{results[name]['error_std_mm']['circumferential']:.2f} mm around (std)")
        for label, row in results[name]["variants"].items():
            print(f"  {label:18s} lateral {row['lateral_mm']:5.2f} mm (local axis "
                  f"{row['local_lateral_mm']:4.2f})   rotation {row['rotation_deg']:.3f} deg   "
                  f"axial max {row['axial_percent_max']:.2f} %")
        print("  correlation of two matches' errors by separation (mm): " + ", ".join(
            f"{span} {c['axial']:+.2f}/{c['circumferential']:+.2f}"
            for span, c in results[name]["correlation_by_separation_mm"].items()))
    summary = {"jpeg_quality": args.jpeg_quality, "noise_mm": args.noise_mm,
               "inspections": results}
    write_results(args.out, {"benchmark": "pose_limits", **summary})
    if args.json:
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
