"""``sewer-jax report RUN_DIR``: observations and report.html from a run folder's files.

Reads ``mosaic.png/json`` and ``labels.png/json`` (either SPEC §4 layout, sections joined into
one array, so objects across a section boundary are one object), ``confidence.png/json`` when
present (uint8 → ``/255``, uint16 → ``/65535``), ``poses.csv`` / ``path.png`` /
``tracking.json`` when present, and optionally the inspection folder for the pipe and frame
summary. Writes ``observations.csv``, ``observations.json`` and ``report.html`` into RUN_DIR.
"""

from __future__ import annotations

import dataclasses
import math
import time
from os import PathLike
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from sewer_jax import io
from sewer_jax.config import Config
from sewer_jax.errors import InputError
from sewer_jax.geometry import WallGrid
from sewer_jax.io._common import read_json_object
from sewer_jax.pipeline import bridged_note
from sewer_jax.report.html import write_report
from sewer_jax.report.observations import (NOT_ANNOTATED, Observation, split_observations,
                                            write_observations)
from sewer_jax.synth.wall.spec import CLASS_NAMES


@dataclasses.dataclass(frozen=True)
class ReportResult:
    observations: list[Observation]
    unsure: list[Observation]  # defects left out for their confidence (report.min_confidence)
    observations_csv: Path
    observations_json: Path
    report_html: Path
    seconds: float


def _same_grid(a: WallGrid, b: WallGrid) -> bool:
    return (a.rows, a.cols) == (b.rows, b.cols) and math.isclose(
        a.mm_per_px, b.mm_per_px, rel_tol=1e-6) and math.isclose(
        float(a.z0_m), float(b.z0_m), abs_tol=1e-6) and a.theta0_deg == b.theta0_deg


def _read_map(run_dir: Path, stem: str, mosaic_grid: WallGrid) -> np.ndarray:
    """A single-channel map on the mosaic's grid; InputError naming the file otherwise."""
    index = run_dir / f"{stem}.json"
    array, grid, _ = io.read_mosaic(run_dir, stem, unchanged=True)
    if array.ndim != 2:
        raise InputError(f"expected a single-channel {stem} map, got shape {array.shape}",
                         file=index)
    if not _same_grid(grid, mosaic_grid):
        raise InputError(f"{stem} grid ({grid.rows} x {grid.cols}, z0_m={float(grid.z0_m)}) "
                         f"differs from the mosaic's ({mosaic_grid.rows} x {mosaic_grid.cols}, "
                         f"z0_m={float(mosaic_grid.z0_m)})", file=index, key="rows")
    return array


def read_labels(run_dir: Path, grid: WallGrid) -> np.ndarray:
    if not (run_dir / "labels.json").is_file():
        raise InputError("no label map: segment the mosaic first (labels.png + labels.json)",
                         file=run_dir / "labels.json")
    labels = _read_map(run_dir, "labels", grid)
    if labels.dtype != np.uint8:
        raise InputError(f"labels must be 8-bit class indices, got {labels.dtype}",
                         file=run_dir / "labels.json")
    unknown = np.setdiff1d(np.unique(labels), [*range(len(CLASS_NAMES)), NOT_ANNOTATED])
    if unknown.size:
        raise InputError(f"class indices {unknown.tolist()[:5]} are not SPEC §5 classes "
                         f"(0..{len(CLASS_NAMES) - 1}, 255 = not annotated)",
                         file=run_dir / "labels.json")
    return labels


def read_confidence(run_dir: Path, grid: WallGrid) -> np.ndarray | None:
    """``confidence.png`` as stored (8- or 16-bit, value over the type's largest), which the
    observations take as it is (a float copy of a 100 m map would be 0.6 GB), or None when
    the run has none."""
    if not (run_dir / "confidence.json").is_file():
        return None
    return _read_map(run_dir, "confidence", grid)


def _summary(run_dir: Path, grid: WallGrid, meta: Mapping[str, Any],
             inspection_dir: Path | None) -> dict[str, Any]:
    summary: dict[str, Any] = {"run": run_dir.resolve().name}  # report.html lives in it
    frames = None
    if inspection_dir is not None:
        inspection = io.load_inspection(inspection_dir)
        summary["pipe"] = f"DN{inspection.diameter_mm:g}" + (
            f" {inspection.material}" if inspection.material else "")
        summary["inspection"] = str(inspection.root.resolve())
        frames = inspection.frame_count
        summary["frame spacing"] = f"{inspection.spacing_mm:g} mm"
    else:
        summary["pipe"] = f"DN{float(meta['diameter_mm']):g}"
    if frames is None and (run_dir / "poses.csv").is_file():
        frames = len(io.read_poses_csv(run_dir / "poses.csv"))
    summary["frames"] = "unknown" if frames is None else frames
    summary["inspected length"] = f"{grid.rows * grid.m_per_px:.2f} m"
    note = bridged_note(run_dir)
    if note is not None:
        summary["camera path"] = note
    return summary


def _path_plot(run_dir: Path) -> Path | None:
    """``path.png`` of the run; drawn from ``poses.csv`` when only that is there."""
    path_png = run_dir / "path.png"
    if not path_png.is_file() and (run_dir / "poses.csv").is_file():
        from sewer_jax.plots import plot_path

        plot_path(path_png, io.read_poses_csv(run_dir / "poses.csv"), title="camera path")
    return path_png if path_png.is_file() else None


#: what the summary calls the stages of ``run.json`` (sewer_jax.run)
_STAGE_NAMES = {"poses": "pose estimation", "mosaic": "mosaic", "labels": "segmentation"}


def _finite_seconds(value: Any) -> float | None:
    return float(value) if isinstance(value, (int, float)) and math.isfinite(value) else None


def _recorded_timings(run_dir: Path) -> dict[str, float]:
    """The earlier stages' times: from ``run.json`` when ``sewer-jax run`` made the folder,
    else the pose estimation's from ``tracking.json``."""
    from sewer_jax.run import RUN_JSON

    def tolerant(path: Path) -> dict[str, Any]:
        try:
            return read_json_object(path)
        except InputError:  # a damaged record only costs the timings
            return {}

    timings: dict[str, float] = {}
    if (run_dir / RUN_JSON).is_file():
        stages = tolerant(run_dir / RUN_JSON).get("stages")
        for stage, name in _STAGE_NAMES.items():
            record = stages.get(stage) if isinstance(stages, Mapping) else None
            seconds = (_finite_seconds(record.get("seconds")) if isinstance(record, Mapping)
                       else None)
            if seconds is not None:
                timings[name] = seconds
    if timings or not (run_dir / "tracking.json").is_file():
        return timings
    seconds = tolerant(run_dir / "tracking.json").get("seconds")
    parts = seconds.values() if isinstance(seconds, Mapping) else [seconds]
    values = [_finite_seconds(v) for v in parts]
    if values and all(v is not None for v in values):
        timings["pose estimation"] = sum(values)
    return timings


def _model_info(labels_meta: Mapping[str, Any]) -> dict[str, Any] | None:
    model = labels_meta.get("model")
    if isinstance(model, Mapping):
        return dict(model)
    return None if model is None else {"model": model}


def report_run(run_dir: str | PathLike, *, inspection_dir: str | PathLike | None = None,
               config: Config | None = None) -> ReportResult:
    """Observations and report.html for the run in ``run_dir`` (see the module doc)."""
    started = time.perf_counter()
    config = config or Config()
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError("run folder not found", file=run_dir)
    mosaic, grid, meta = io.read_mosaic(run_dir)
    labels = read_labels(run_dir, grid)
    confidence = read_confidence(run_dir, grid)
    labels_meta = read_json_object(run_dir / "labels.json")
    made_from = labels_meta.get("mosaic_sha256")  # None: labels from elsewhere, or older
    if made_from is not None and made_from != io.mosaic_digest(run_dir):
        raise InputError("the labels were made from another mosaic (it was written again "
                         "since): segment the run again", file=run_dir / "labels.json",
                         key="mosaic_sha256")
    # Every input is read before anything is written: a bad one leaves the old report whole.
    summary = _summary(run_dir, grid, meta,
                       None if inspection_dir is None else Path(inspection_dir))
    path_png = _path_plot(run_dir)
    observations, unsure = split_observations(labels, confidence, grid, config=config)
    threshold = None if confidence is None else config.report.min_confidence
    csv_path, json_path = write_observations(run_dir, observations, grid=grid,
                                             unsure=None if confidence is None else unsure,
                                             min_confidence=threshold)
    timings = {**_recorded_timings(run_dir),
               "reading + observations": time.perf_counter() - started}
    html_path = write_report(
        run_dir, inspection_summary=summary, mosaic_rgb=mosaic, labels=labels, grid=grid,
        observations=observations, path_png=path_png, timings=timings,
        model_info=_model_info(labels_meta), config=config, unsure=unsure)
    return ReportResult(observations=observations, unsure=unsure, observations_csv=csv_path,
                        observations_json=json_path, report_html=html_path,
                        seconds=time.perf_counter() - started)
