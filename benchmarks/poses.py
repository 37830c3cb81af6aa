"""Pose accuracy on the panel of synthetic inspections, for one or more tracking settings.

The panel is what issue 4's accuracy targets are measured on: four 40-frame ``paper``
inspections (seeds 3, 7, 11, 19), the demo's (``paper``, seed 7, 60 frames) and a ``hard``
one (seed 7); ``--only`` picks some, or others (``paper5``: seed 5, 40 frames, for a check
on inspections a setting was not chosen on). Each is rendered once into ``--data`` (reused afterwards), then
:func:`sewer_jax.tracking.estimate.estimate_poses` runs on it with the settings of each
variant: the defaults, plus every ``--variant NAME KEY=VALUE[,KEY=VALUE...]`` (config
overrides as for ``--set``, e.g. ``--variant uncalibrated tracking.calibrate_noise=false``).

Errors are against the axis of the pipe section each camera looks at (``truth/sections.json``;
the synthetic pipes' sections are displaced a little at their joints), gauge-aligned:
lateral and rotation medians and maxima, the axial maximum in % of the distance travelled,
the chain's noise inflation ``λ``, and how well the reported uncertainty fits (the median
of lateral error / lateral σ: 0.67–0.83 for a Gaussian error of that σ in the plane, larger
when the uncertainty is too small). Targets (issue 4, ``paper``): 0.5 mm, 0.1°, 0.3 %.

    python benchmarks/poses.py [--only NAME ...] [--variant NAME OVERRIDES] [--out FILE] [--json]
        [--poses-out DIR]
"""

from __future__ import annotations

import argparse
import json
import re
import time
from pathlib import Path

import numpy as np
from common import write_results

from sewer_jax import io
from sewer_jax.config import load_config
from sewer_jax.errors import ConfigError
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.tracking.estimate import estimate_poses, stage_configs
from sewer_jax.tracking.evaluate import local_axis_truth, pose_errors

PANEL = ("paper3", "paper7", "paper11", "paper19", "demo", "hard7")
PANEL_FRAMES = 40
TARGETS = {"lateral_mm": 0.5, "rotation_deg": 0.1, "axial_percent": 0.3}


def panel_entry(name: str) -> tuple[str, int, int]:
    """``demo`` or PRESETSEED (``paper3``, ``hard7``: 40 frames) → (preset, seed, frames)."""
    if name == "demo":
        return "paper", 7, 60
    found = re.fullmatch(r"(paper|hard)(\d+)", name)
    if found is None:
        raise argparse.ArgumentTypeError(f"not a panel inspection: {name!r} (expected 'demo', "
                                         f"'paperSEED' or 'hardSEED')")
    return found[1], int(found[2]), PANEL_FRAMES


def inspection(data: Path, name: str, size: int, jpeg_quality: int | None = None) -> Path:
    """The panel inspection ``name`` rendered under ``data`` (once; at the preset's JPEG
    quality unless ``jpeg_quality`` is given, into a folder of its own)."""
    preset, seed, frames = panel_entry(name)
    suffix = "" if jpeg_quality is None else f"-q{jpeg_quality}"
    folder = data / f"panel-{name}-{size}{suffix}"
    if not (folder / io.INSPECTION_JSON).exists():  # written last: a finished rendering
        write_synthetic_inspection(folder, SynthSpec(frames=frames, seed=seed, preset=preset,
                                                     size_px=size, jpeg_quality=jpeg_quality))
    return folder


def accuracy(folder: Path, overrides: list[str], poses_csv: Path | None = None) -> dict:
    """Run the tracking with ``overrides`` on one inspection; its errors and chain figures
    (and the estimated path written to ``poses_csv``, SPEC §3, if given)."""
    config = load_config(None, overrides)
    ins = io.load_inspection(folder)
    truth = io.read_poses_csv(ins.truth_dir / "poses.csv", ins.frame_count)
    truth = local_axis_truth(truth, io.read_truth_sections(ins.truth_dir / "sections.json"))
    frames = [ins.frames[k] for k in range(ins.frame_count)]
    features, pair, chain = stage_configs(config.tracking, ins.spacing_mm)
    started = time.perf_counter()
    estimate = estimate_poses(frames, ins.camera, ins.diameter_mm, ins.spacing_mm,
                              features=features, pair=pair, chain=chain,
                              odometry_tolerance=config.tracking.odometry_tolerance)
    seconds = time.perf_counter() - started
    if poses_csv is not None:
        io.write_poses_csv(poses_csv, estimate.poses)
    errors = pose_errors(estimate.poses, truth)
    sigma_lateral_mm = 1000.0 * np.hypot(estimate.chain.sigma[:, 3], estimate.chain.sigma[:, 4])
    ratio = errors.lateral_mm[1:] / np.maximum(sigma_lateral_mm[1:], 1e-12)  # frame 0: gauge
    return {**errors.summary(), "noise_inflation": estimate.chain.noise_inflation,
            "lateral_error_per_sigma_median": float(np.median(ratio)),
            "flagged": int(np.sum(estimate.flagged)), "seconds": seconds}


def mean_of_paper(rows: dict[str, dict], key: str) -> float:
    values = [row[key] for name, row in rows.items() if panel_entry(name)[0] == "paper"]
    return float(np.mean(values)) if values else float("nan")


def print_table(variant: str, rows: dict[str, dict]) -> None:
    print(f"\n{variant}: lateral mm / rotation deg (medians), worst frame, axial max %, λ, "
          f"median lateral error/σ")
    for name, row in rows.items():
        print(f"  {name:8s} {row['lateral_mm_median']:5.2f} / {row['rotation_deg_median']:.3f}   "
              f"worst {row['lateral_mm_max']:5.2f} / {row['rotation_deg_max']:.2f}   "
              f"axial {row['axial_percent_of_distance_max']:.2f} %   "
              f"λ {row['noise_inflation']:5.2f}   err/σ {row['lateral_error_per_sigma_median']:.2f}"
              f"   ({row['seconds']:.0f} s)")
    if any(panel_entry(name)[0] == "paper" for name in rows):
        print(f"  mean of paper: {mean_of_paper(rows, 'lateral_mm_median'):.3f} mm / "
              f"{mean_of_paper(rows, 'rotation_deg_median'):.3f} deg, worst frame "
              f"{mean_of_paper(rows, 'lateral_mm_max'):.2f} mm / "
              f"{mean_of_paper(rows, 'rotation_deg_max'):.2f} deg "
              f"(targets {TARGETS['lateral_mm']} mm, {TARGETS['rotation_deg']} deg)")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", default=list(PANEL), metavar="NAME",
                        help="inspections to run: 'demo', 'paperSEED' or 'hardSEED' "
                             "(default: the panel, " + " ".join(PANEL) + ")")
    parser.add_argument("--variant", nargs=2, action="append", default=[],
                        metavar=("NAME", "OVERRIDES"),
                        help="settings to compare with the defaults: comma-separated "
                             "SECTION.KEY=VALUE (repeatable)")
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--data", type=Path, default=Path("/tmp/sewer-jax-bench"))
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    parser.add_argument("--json", action="store_true", help="print them as the last line")
    parser.add_argument("--poses-out", type=Path, default=None, metavar="DIR",
                        help="write each estimated path to DIR/VARIANT/NAME.csv, to study it")
    args = parser.parse_args(argv)

    for name in args.only:
        try:
            panel_entry(name)
        except argparse.ArgumentTypeError as err:
            parser.error(str(err))
    variants = {"default": []} | {name: overrides.split(",") for name, overrides in args.variant}
    for name, overrides in variants.items():  # a bad key fails now, not after a rendering
        try:
            load_config(None, overrides)
        except ConfigError as err:
            parser.error(f"variant {name!r}: {err}")
    results: dict[str, dict[str, dict]] = {name: {} for name in variants}
    for name in args.only:
        folder = inspection(args.data, name, args.size)
        for variant, overrides in variants.items():  # alternating: the machine's speed drifts
            out = None if args.poses_out is None else args.poses_out / variant / f"{name}.csv"
            results[variant][name] = accuracy(folder, overrides, out)
    for variant, rows in results.items():
        print_table(variant, rows)
    summary = {"panel": {name: panel_entry(name) for name in args.only}, "size_px": args.size,
               "targets": TARGETS,
               "variants": {name: {"overrides": variants[name], "inspections": rows,
                                   "paper_mean_lateral_mm": mean_of_paper(rows, "lateral_mm_median"),
                                   "paper_mean_rotation_deg": mean_of_paper(rows,
                                                                            "rotation_deg_median")}
                            for name, rows in results.items()}}
    write_results(args.out, {"benchmark": "poses", **summary})
    if args.json:
        print(json.dumps(summary))


if __name__ == "__main__":
    main()
