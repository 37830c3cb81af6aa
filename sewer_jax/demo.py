"""``sewer-jax demo``: the analytic test pipe, unrolled with the axis assumption and with its
true poses, side by side with the true wall."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from sewer_jax import io
from sewer_jax.config import Config
from sewer_jax.pipeline import Progress, UnrollResult, resolve_poses, run_unroll
from sewer_jax.synth import demo_wall, render_truth_wall, write_analytic_inspection

_CAPTION_PX = 60


@dataclass(frozen=True)
class DemoResult:
    inspection: Path
    axis: UnrollResult
    true_poses: UnrollResult
    comparison: Path
    axis_error: float
    true_pose_error: float


def mosaic_error(mosaic_dir: Path) -> tuple[np.ndarray, float]:
    """A mosaic of the analytic wall and its mean absolute error (grey levels) against it."""
    mosaic, grid, _ = io.read_mosaic(mosaic_dir)
    truth = render_truth_wall(grid, demo_wall)
    return mosaic, float(np.mean(np.abs(mosaic.astype(np.float32) - truth)))


def side_by_side(panels: list[tuple[str, np.ndarray]], scale: float = 0.5) -> np.ndarray:
    """Panels (same height) next to each other, scaled, each under a caption bar."""
    rows = min(p.shape[0] for _, p in panels)
    columns = []
    for caption, panel in panels:
        panel = cv2.resize(panel[:rows], None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
        bar = np.full((_CAPTION_PX, panel.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, caption, (10, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (0, 0, 0), 2,
                    cv2.LINE_AA)
        gap = np.full((panel.shape[0] + _CAPTION_PX, 8, 3), 255, np.uint8)
        columns += [np.concatenate([bar, panel]), gap]
    return np.concatenate(columns[:-1], axis=1)


def run_demo(out: str | Path, config: Config, *, frames: int = 40, size: int = 1024,
             progress: Callable[[str], Progress] | None = None, log=print) -> DemoResult:
    """Render (once) and unroll the analytic pipe under ``out``; ``progress(label)`` makes a
    progress callback per stage.

    The mosaics are the plain straight cut: the demo measures the geometry (axis assumption
    against true poses) in absolute grey levels of the analytic wall, which the lighting
    correction would shift.
    """
    config = replace(config, stitch=replace(config.stitch, lighting=False, seam=False,
                                            poisson=False))
    out = Path(out)
    inspection_dir = out / "inspection"
    if not (inspection_dir / "inspection.json").exists():
        log(f"rendering the analytic test pipe ({frames} frames, {size}x{size}) -> {inspection_dir}")
        write_analytic_inspection(inspection_dir, frames=frames, size=size)
    inspection = io.load_inspection(inspection_dir)
    results = {}
    for name, source in (("axis", "axis"), ("true-poses", inspection_dir / "truth" / "poses.csv")):
        poses, description = resolve_poses(inspection, source)
        log(f"unrolling with {name} poses -> {out / name}")
        results[name] = run_unroll(inspection, poses, out / name, config,
                                   poses_source=description,
                                   progress=progress(f"unroll ({name})") if progress else None)
    axis_mosaic, axis_error = mosaic_error(out / "axis")
    true_mosaic, true_error = mosaic_error(out / "true-poses")
    _, grid, _ = io.read_mosaic(out / "true-poses")
    panels = [(f"axis assumption: error {axis_error:.1f}", axis_mosaic),
              (f"true poses: error {true_error:.1f}", true_mosaic),
              ("true wall", render_truth_wall(grid, demo_wall))]
    comparison = out / "comparison.png"
    io.write_image(comparison, side_by_side(panels))
    return DemoResult(inspection=inspection_dir, axis=results["axis"],
                      true_poses=results["true-poses"], comparison=comparison,
                      axis_error=axis_error, true_pose_error=true_error)
