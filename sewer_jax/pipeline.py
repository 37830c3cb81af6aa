"""Stage runners shared by the CLI and notebooks: they read inputs, call the pure stages, write
outputs (atomically, SPEC §4). The numerics live in the stage modules; this is the glue."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from sewer_jax import __version__, io
from sewer_jax.config import Config
from sewer_jax.errors import InputError
from sewer_jax.geometry import Pose, axis_poses
from sewer_jax.stitch import plain_mosaic

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class UnrollResult:
    """What :func:`run_unroll` wrote and how long it took."""

    out_dir: Path
    poses_csv: Path
    mosaic_files: list[Path]
    rows: int
    cols: int
    seconds: float
    seen_fraction: float


def resolve_poses(inspection: io.Inspection, poses: str | Path) -> tuple[Pose, str]:
    """``"axis"`` (the commercial assumption) or a poses.csv path → ``(poses, description)``."""
    if str(poses) == "axis":
        return axis_poses(inspection.frame_count, inspection.spacing_mm / 1000.0), "axis"
    path = Path(poses)
    loaded = io.read_poses_csv(path, expected_count=inspection.frame_count)
    check_poses_inside_pipe(loaded, inspection, str(path))
    return loaded, str(path)


def run_unroll(inspection: io.Inspection, poses: Pose, out_dir: str | Path, config: Config, *,
               poses_source: str = "", progress: Progress | None = None) -> UnrollResult:
    """Write ``poses.csv`` and the plain mosaic (``mosaic.png`` + ``mosaic.json``) to ``out_dir``."""
    started = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cfg = config.unroll
    mosaic, seen, grid = plain_mosaic(
        inspection.frames, inspection.camera, poses, inspection.diameter_mm, cols=cfg.cols,
        lookahead_m=cfg.lookahead_m, last_band_m=inspection.spacing_mm / 1000.0,
        theta0_deg=cfg.theta0_deg, batch_frames=cfg.batch_frames,
        margin_px=cfg.interpolation_margin_px, progress=progress)
    poses_csv = out_dir / "poses.csv"
    io.write_poses_csv(poses_csv, poses)
    section_rows = io.rows_per_section(grid, config.stitch.section_m)
    files = io.write_mosaic(
        out_dir, mosaic, grid, inspection.diameter_mm, section_rows=section_rows,
        extra={"kind": "plain", "poses": poses_source, "frames": inspection.frame_count,
               "inspection": str(inspection.root), "lookahead_m": cfg.lookahead_m,
               "seen_fraction": float(seen.mean()), "sewer_jax_version": __version__})
    return UnrollResult(out_dir=out_dir, poses_csv=poses_csv, mosaic_files=files,
                        rows=grid.rows, cols=grid.cols, seconds=time.perf_counter() - started,
                        seen_fraction=float(seen.mean()))


def check_poses_inside_pipe(poses: Pose, inspection: io.Inspection, source: str) -> None:
    """Every camera must sit inside the pipe, or no ray meets the wall the way it should."""
    t = np.asarray(poses.t)
    off_axis = np.hypot(t[:, 0], t[:, 1])
    worst = int(np.argmax(off_axis))
    if off_axis[worst] >= inspection.radius_m:
        raise InputError(
            f"camera {worst} is {off_axis[worst] * 1000:.1f} mm off the axis, outside the "
            f"{inspection.diameter_mm:g} mm pipe", file=source, key=f"row {worst + 1}")
