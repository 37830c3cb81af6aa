"""Stage runners shared by the CLI and notebooks: they read inputs, call the pure stages, write
outputs (atomically, SPEC §4). The numerics live in the stage modules; this is the glue."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from sewer_jax import __version__, io
from sewer_jax.config import Config
from sewer_jax.errors import InputError
from sewer_jax.geometry import Pose, axis_poses
from sewer_jax.io._common import read_json_object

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
    lookahead_m: float  # where the bands began: unroll.lookahead_m, or further on a crop


ESTIMATE_RECORDS = ("path.png", "tracking.json")  # what estimating poses writes beside them


def resolve_poses(inspection: io.Inspection, poses: str | Path, config: Config | None = None,
                  out_dir: str | Path | None = None, progress: Progress | None = None
                  ) -> tuple[Pose, str]:
    """``"axis"`` (the commercial assumption), ``"estimated"`` (from the frames) or a
    poses.csv path → ``(poses, description)``.

    Estimating also writes ``path.png`` (the path against the axis assumption, and the truth
    for a synthetic inspection) and ``tracking.json`` (per-frame quality) to ``out_dir``;
    another source removes an earlier estimate's from it.
    """
    if str(poses) == "estimated":
        return estimate_and_report(inspection, config or Config(), out_dir, progress), "estimated"
    if str(poses) == "axis":
        resolved = axis_poses(inspection.frame_count, inspection.spacing_mm / 1000.0)
        source = "axis"
    else:  # read before anything is removed: a bad file must not cost the earlier records
        resolved, source = read_given_poses(inspection, poses), str(poses)
    if out_dir is not None:  # an earlier estimate's records would describe other poses
        for record in ESTIMATE_RECORDS:
            (Path(out_dir) / record).unlink(missing_ok=True)
    return resolved, source


def read_given_poses(inspection: io.Inspection, path: str | Path) -> Pose:
    """A poses.csv given for ``inspection``: one pose per frame, every camera inside the pipe
    (:class:`InputError` naming the file otherwise)."""
    loaded = io.read_poses_csv(Path(path), expected_count=inspection.frame_count)
    check_poses_inside_pipe(loaded, inspection, str(path))
    check_poses_advance(loaded, inspection, str(path))
    return loaded


def frame_ranges(frames: Sequence[int]) -> str:
    """``[0, 1, 2, 5]`` → ``"0–2, 5"``."""
    runs: list[list[int]] = []
    for frame in sorted(frames):
        if runs and frame == runs[-1][1] + 1:
            runs[-1][1] = frame
        else:
            runs.append([frame, frame])
    return ", ".join(f"{a}" if a == b else f"{a}–{b}" for a, b in runs)


def bridged_note(run_dir: str | Path) -> str | None:
    """One line on the frames whose poses lean on the odometer (``tracking.json``'s
    ``bridged`` flag), or None when there are none or the run did not estimate its poses."""
    path = Path(run_dir) / "tracking.json"
    if not path.is_file():
        return None
    try:
        record = read_json_object(path)
    except InputError:  # a damaged record only costs the note
        return None
    flags = record.get("flags")
    bridged = flags.get("bridged") if isinstance(flags, dict) else None
    if not isinstance(bridged, list) or not bridged or \
            not all(isinstance(k, int) and not isinstance(k, bool) for k in bridged):
        return None
    return (f"{len(bridged)} of {record.get('frames', '?')} frames bridged (frames "
            f"{frame_ranges(bridged)}): too few matches with a neighbour (dark, blurred, "
            "featureless or not overlapping), so their poses lean on the odometer")


def _finite_or_none(values) -> list[float | None]:
    """JSON has no NaN: a frame without a value (no inliers, no uncertainty) gets null."""
    return [float(v) if np.isfinite(v) else None for v in np.asarray(values, np.float64)]


def estimate_and_report(inspection: io.Inspection, config: Config, out_dir: str | Path | None,
                        progress: Progress | None = None) -> Pose:
    """Estimate the camera path and record how it went (``tracking.json``, ``path.png``)."""
    from sewer_jax.plots import plot_path
    from sewer_jax.tracking.estimate import FLAG_REASONS, estimate_poses, stage_configs
    from sewer_jax.tracking.features import resolution_scale

    if inspection.frame_count < 2:
        raise InputError("estimating poses needs at least two frames", file=inspection.json_path,
                         key="frames.count")
    # The truth (synthetic inspections) is read first: a bad file must not cost the estimate.
    truth_csv = inspection.root / "truth" / "poses.csv"
    truth = io.read_poses_csv(truth_csv, expected_count=inspection.frame_count) \
        if out_dir is not None and truth_csv.is_file() else None
    features, pair, chain = stage_configs(config.tracking, inspection.spacing_mm)
    estimate = estimate_poses(inspection.frames, inspection.camera, inspection.diameter_mm,
                              inspection.spacing_mm, features=features, pair=pair, chain=chain,
                              odometry_tolerance=config.tracking.odometry_tolerance,
                              progress=progress)
    if out_dir is not None:
        out_dir = Path(out_dir)
        plot_path(out_dir / "path.png", estimate.poses, truth=truth,
                  title=f"camera path: {inspection.root.name}")
        io.atomic_write_json(out_dir / "tracking.json", {
            "frames": inspection.frame_count, "seconds": estimate.seconds,
            "flagged_frames": np.flatnonzero(estimate.flagged).tolist(),
            "flags": {reason: np.flatnonzero(frames).tolist()
                      for reason, frames in estimate.flags.items()},
            "flag_reasons": FLAG_REASONS,
            "resolution_scale": resolution_scale(inspection.camera),
            "scale_to_camera": config.tracking.scale_to_camera,
            "detection_cols": estimate.features.cols,
            "detection_blur_px": estimate.features.blur_px,
            "pair_matches": estimate.matches.counts.tolist(),
            "pair_inliers": estimate.pair_inliers.tolist(),
            "frame_rms_mm": _finite_or_none(estimate.chain.rms_mm),
            "frame_sigma_lateral_mm": _finite_or_none(
                np.hypot(estimate.chain.sigma[:, 3], estimate.chain.sigma[:, 4]) * 1000),
            "chain_noise_inflation": estimate.chain.noise_inflation,
            "chain_iterations": estimate.chain.iterations,
            "chain_converged": bool(estimate.chain.converged)})
    return estimate.poses


def run_unroll(inspection: io.Inspection, poses: Pose, out_dir: str | Path, config: Config, *,
               poses_source: str = "", progress: Progress | None = None,
               write_poses: bool = True) -> UnrollResult:
    """Write ``poses.csv`` (unless ``write_poses`` is off: the poses were read from there) and
    the stitched mosaic (``mosaic.png`` + ``mosaic.json``, sections past ``stitch.section_m``)
    to ``out_dir``.

    The stitching steps (lighting, seam, Poisson) follow ``config.stitch``; with all three
    off the mosaic is the plain straight cut through the frames that advance at least
    ``2 · overlap_px + 1`` rows (:mod:`sewer_jax.stitch.mosaic`). The sidecar records the steps
    and the hand-over rows (``frame_rows``) for :mod:`sewer_jax.stitch.quality`.
    """
    from sewer_jax.config import config_to_dict
    from sewer_jax.stitch.mosaic import (plan_mosaic, ring_lookahead_m, stream_mosaic,
                                         write_mosaic_stream)

    started = time.perf_counter()
    out_dir = Path(out_dir)
    io.make_folder(out_dir)
    cfg, steps = config.unroll, config.stitch
    lookahead = cfg.lookahead_m
    if cfg.lookahead_auto:  # the band's nearest row (its overlap included) must see the ring
        ring = ring_lookahead_m(inspection.camera, poses, inspection.diameter_mm,
                                cfg.interpolation_margin_px)
        if ring is not None:
            mm_per_px = math.pi * inspection.diameter_mm / cfg.cols
            lookahead = max(lookahead, ring + steps.overlap_px * mm_per_px / 1000.0)
    plan = plan_mosaic(np.asarray(poses.t, np.float64)[:, 2], inspection.diameter_mm,
                       cols=cfg.cols, lookahead_m=lookahead,
                       last_band_m=inspection.spacing_mm / 1000.0, overlap_px=steps.overlap_px,
                       theta0_deg=cfg.theta0_deg)
    grid = plan.grid
    poses_csv = out_dir / "poses.csv"
    if write_poses:
        io.write_poses_csv(poses_csv, poses)
    blocks = stream_mosaic(inspection.frames, inspection.camera, poses, inspection.diameter_mm,
                           plan, steps, batch_frames=cfg.batch_frames,
                           margin_px=cfg.interpolation_margin_px, progress=progress)
    # Sections are written as the stream fills them: memory holds one, not the whole pipe.
    files, seen_fraction = write_mosaic_stream(
        blocks, out_dir, grid, inspection.diameter_mm,
        section_rows=io.rows_per_section(grid, steps.section_m),
        extra={"kind": "stitched" if (steps.lighting or steps.seam or steps.poisson)
               else "plain",
               "poses": poses_source, "frames": inspection.frame_count,
               "frames_used": int(plan.frames.size),
               "inspection": str(inspection.root.resolve()),
               "lookahead_m": lookahead, "lookahead_auto": cfg.lookahead_auto,
               "stitch": config_to_dict(config)["stitch"],
               "sewer_jax_version": __version__},
        frame_rows=plan.bounds[1:-1])
    return UnrollResult(out_dir=out_dir, poses_csv=poses_csv, mosaic_files=files,
                        rows=grid.rows, cols=grid.cols, seconds=time.perf_counter() - started,
                        seen_fraction=seen_fraction, lookahead_m=lookahead)


#: how far a given path's mean step may stray from the odometer's spacing (a factor either
#: way): long stops or slips stay well inside, millimetres read as metres do not
STEP_FACTOR_LIMIT = 20.0


def check_poses_advance(poses: Pose, inspection: io.Inspection, source: str) -> None:
    """The path must run along +z (SPEC §1, the survey direction) by about the odometer's
    spacing a frame: a path that goes back, or whose steps are far from ``frames.spacing_mm``
    (a unit mistake), would unroll into a mosaic of one frame or of millions of rows."""
    if len(poses) < 2:
        return
    z = np.asarray(poses.t)[:, 2]
    mean_step_mm = (z[-1] - z[0]) * 1000.0 / (len(z) - 1)
    spacing = inspection.spacing_mm
    if not spacing / STEP_FACTOR_LIMIT <= mean_step_mm <= spacing * STEP_FACTOR_LIMIT:
        raise InputError(
            f"the path advances {mean_step_mm:.4g} mm a frame along z (rows 1 to {len(z)}); "
            f"expected about frames.spacing_mm = {spacing:g} mm (within {STEP_FACTOR_LIMIT:g}x), "
            "in metres, along the survey direction (SPEC §1)", file=source, key="z_m")


def check_poses_inside_pipe(poses: Pose, inspection: io.Inspection, source: str) -> None:
    """Every camera must sit inside the pipe, or no ray meets the wall the way it should."""
    t = np.asarray(poses.t)
    off_axis = np.hypot(t[:, 0], t[:, 1])
    worst = int(np.argmax(off_axis))
    if off_axis[worst] >= inspection.radius_m:
        raise InputError(
            f"camera {worst} is {off_axis[worst] * 1000:.1f} mm off the axis, outside the "
            f"{inspection.diameter_mm:g} mm pipe", file=source, key=f"row {worst + 1}")
