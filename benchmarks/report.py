"""Observations and report.html on a long synthetic pipe: time and report size.

Paints a synthetic wall (all nine classes, SPEC §5 labels) of ``--length-m`` metres, DN300,
1200 columns (0.785 mm/px), and times, on its exact labels: ``extract_observations`` (per-class
clean-up, wrap-aware components, measures, codes) and ``render_report`` (tiles, overlay,
thumbnails, HTML). Reports the HTML size (the issue asks < 20 MB for 100 m) and the objects
found per class against the objects the wall was painted with.

    python benchmarks/report.py [--length-m 100] [--salt P] [--json FILE] [--keep DIR]

``--salt P`` sets a fraction ``P`` of the pixels to random classes first (a crude stand-in
for a segmentation's specks) to show what the clean-up removes.

``--keep DIR`` also writes the run folder (mosaic, labels in sections, observations, report).
"""

from __future__ import annotations

import argparse
import importlib
import time
from collections import Counter
from pathlib import Path

import numpy as np
from common import write_results

from sewer_jax import io
from sewer_jax.config import Config
from sewer_jax.geometry import WallGrid
from sewer_jax.report import extract_observations, write_observations
from sewer_jax.report.html import render_report
from sewer_jax.synth.wall import WallSpec, iter_wall_sections, make_layout

DIAMETER_MM = 300.0


def paint(length_m: float, seed: int) -> tuple[np.ndarray, np.ndarray, WallGrid, dict]:
    layout = make_layout(WallSpec(length_m=length_m, diameter_mm=DIAMETER_MM, seed=seed))
    parts = list(iter_wall_sections(layout, 8192))
    rgb = np.concatenate([p.rgb for p in parts])
    labels = np.concatenate([p.labels for p in parts])
    first = parts[0].grid
    grid = WallGrid(rows=rgb.shape[0], cols=first.cols, mm_per_px=first.mm_per_px,
                    z0_m=float(first.z0_m), theta0_deg=first.theta0_deg)
    return rgb, labels, grid, layout.counts()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--length-m", type=float, default=100.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--salt", type=float, default=0.0,
                        help="fraction of pixels set to a random class before extraction")
    parser.add_argument("--json", type=Path, help="write the results here")
    parser.add_argument("--keep", type=Path, help="write the run folder here")
    args = parser.parse_args()

    started = time.perf_counter()
    rgb, labels, grid, painted = paint(args.length_m, args.seed)
    paint_s = time.perf_counter() - started
    if args.salt > 0:
        rng = np.random.default_rng(args.seed)
        flipped = rng.random(labels.shape) < args.salt
        labels[flipped] = rng.integers(1, 9, int(flipped.sum()), dtype=np.uint8)
    config = Config()
    importlib.import_module("skimage.morphology")  # imported once per process (0.7 s): not timed
    extract_observations(labels[:2000], None, WallGrid(  # warm-up: JAX dispatch
        rows=2000, cols=grid.cols, mm_per_px=grid.mm_per_px, z0_m=float(grid.z0_m)))
    started = time.perf_counter()
    observations = extract_observations(labels, None, grid, config=config)
    extract_s = time.perf_counter() - started
    started = time.perf_counter()
    text = render_report(inspection_summary={"pipe": f"DN{DIAMETER_MM:g} synthetic",
                                             "inspected length": f"{args.length_m:g} m"},
                         mosaic_rgb=rgb, labels=labels, grid=grid, observations=observations,
                         config=config)
    render_s = time.perf_counter() - started
    found = Counter(o.class_name for o in observations)
    results = {
        "length_m": args.length_m, "salt": args.salt, "rows": grid.rows, "cols": grid.cols,
        "paint_s": round(paint_s, 2), "extract_observations_s": round(extract_s, 2),
        "render_report_s": round(render_s, 2), "report_mb": round(len(text) / 1e6, 2),
        "observations": len(observations), "found_per_class": dict(found),
        "painted_objects": painted,
    }
    if args.keep:
        section_rows = io.rows_per_section(grid, config.stitch.section_m)
        io.write_mosaic(args.keep, rgb, grid, DIAMETER_MM, section_rows=section_rows)
        io.write_mosaic(args.keep, labels, grid, DIAMETER_MM, stem="labels",
                        section_rows=section_rows, extra={"model": {"name": "exact labels "
                                                                    "(synthetic truth)"}})
        write_observations(args.keep, observations, grid=grid)
        io.atomic_write_text(args.keep / "report.html", text)

    print(f"{args.length_m:g} m DN{DIAMETER_MM:g} wall, {grid.rows} x {grid.cols} px "
          f"(painted in {paint_s:.1f} s)")
    print(f"{'step':28s} {'s':>8s}")
    print(f"{'extract_observations':28s} {extract_s:8.2f}")
    print(f"{'render_report':28s} {render_s:8.2f}")
    print(f"report.html {results['report_mb']:.1f} MB, {len(observations)} observations")
    print(f"{'class':12s} {'found':>6s}  painted objects: {painted}")
    for name, count in sorted(found.items()):
        print(f"{name:12s} {count:6d}")
    write_results(args.json, results)


if __name__ == "__main__":
    main()
