"""``sewer-jax demo``: a synthetic ``paper`` inspection of about 3 m, run through the whole
pipeline (poses → mosaic → labels → observations → report.html), with its ground truth for
comparison.

The inspection is rendered once into ``OUT/inspection`` and the run goes to ``OUT/run``; both
are reused by a second demo on the same folder (the run resumes like ``sewer-jax run``), so an
interrupted demo continues where it stopped.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from sewer_jax import io
from sewer_jax.config import Config
from sewer_jax.errors import InputError
from sewer_jax.io._common import read_json_object
from sewer_jax.run import ProgressFactory, RunResult, run_inspection
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.tracking.evaluate import local_axis_truth, pose_errors

#: 60 frames 5 cm apart: 2.95 m of DN300 stoneware pipe, the paper's conditions (JPEG q30)
DEMO_FRAMES = 60
DEMO_SEED = 7
DEMO_PRESET = "paper"


@dataclass(frozen=True)
class DemoResult:
    inspection: Path
    run: RunResult
    rendered_s: float            # 0 when the inspection of an earlier demo was reused
    pose_summary: dict           # estimated poses against the truth (local pipe axis)
    class_counts: dict[str, int]  # observations per class


def demo_spec(frames: int = DEMO_FRAMES, size: int = 1024, seed: int = DEMO_SEED) -> SynthSpec:
    return SynthSpec(frames=frames, seed=seed, preset=DEMO_PRESET, size_px=size).resolved()


def _rendered_as(inspection_dir: Path, spec: SynthSpec) -> bool:
    """Whether ``inspection_dir`` holds a finished rendering of ``spec`` (inspection.json is
    written last, so an interrupted rendering has none)."""
    try:
        document = read_json_object(inspection_dir / io.INSPECTION_JSON)
    except InputError:
        return False
    synthetic = document.get("synthetic") or {}
    camera = document.get("camera") or {}
    frames = document.get("frames") or {}
    return (synthetic.get("preset") == spec.preset and synthetic.get("seed") == spec.seed
            and frames.get("count") == spec.frames and camera.get("width") == spec.size_px)


def truth_pose_summary(poses_csv: Path, truth_dir: Path) -> dict:
    """Errors of an estimated path against a synthetic truth, relative to the axis of the pipe
    section each camera looks at (``truth/sections.json``; the nominal axis without it)."""
    truth = io.read_poses_csv(truth_dir / "poses.csv")
    estimate = io.read_poses_csv(poses_csv, expected_count=len(truth))
    sections_file = truth_dir / "sections.json"
    if sections_file.is_file():
        truth = local_axis_truth(truth, io.read_truth_sections(sections_file))
    return pose_errors(estimate, truth).summary()


def _class_counts(observations_json: Path) -> dict[str, int]:
    records = read_json_object(observations_json).get("observations", [])
    return dict(Counter(str(record.get("class", "?")) for record in records))


def run_demo(out: str | Path, config: Config, *, frames: int = DEMO_FRAMES, size: int = 1024,
             seed: int = DEMO_SEED, progress: ProgressFactory | None = None,
             log: Callable[[str], None] = print) -> DemoResult:
    """Render (once) a ``paper`` inspection under ``out`` and run the pipeline on it.

    ``progress(label, unit)`` makes a progress callback per stage; ``log`` gets one line per
    step.
    """
    out = Path(out)
    inspection_dir = out / "inspection"
    spec = demo_spec(frames, size, seed)
    rendered_s = 0.0
    if not _rendered_as(inspection_dir, spec):
        log(f"rendering a synthetic '{spec.preset}' inspection: {frames} frames "
            f"({(frames - 1) * spec.spacing_mm / 1000:.2f} m of DN{spec.diameter_mm:g} "
            f"{spec.material}, JPEG q{spec.jpeg_quality}, {size}x{size}) -> {inspection_dir}")
        started = time.perf_counter()
        write_synthetic_inspection(inspection_dir, spec,
                                   progress=progress("render", "frames") if progress else None)
        rendered_s = time.perf_counter() - started
    inspection = io.load_inspection(inspection_dir)
    log(f"running the pipeline -> {out / 'run'}")
    result = run_inspection(inspection, out / "run", config, progress=progress, log=log)
    return DemoResult(inspection=inspection_dir, run=result, rendered_s=rendered_s,
                      pose_summary=truth_pose_summary(result.out_dir / "poses.csv",
                                                      inspection_dir / "truth"),
                      class_counts=_class_counts(result.out_dir / "observations.json"))
