"""Regenerate the README pictures: ``python docs/make_images.py [DEMO_OUT] [STITCH_OUT] [ANALYTIC_OUT]``.

Run ``make demo`` first (or pass the folder of a ``sewer-jax demo --out`` run) for the report
screenshot (headless Chromium); the analytic test pipe (under ANALYTIC_OUT, default
``analytic-out``), the synthetic frames and wall strips are rendered here. The stitching comparisons use a 40-frame paper-preset
inspection and its mosaics under STITCH_OUT (default ``stitch-out``), made on the first run
(pose estimation takes a few minutes) and reused after.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from sewer_jax import io
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.synth.wall import WallSpec, make_layout, paint_region, preview

HERE = Path(__file__).parent / "images"


def small(image: np.ndarray, width: int) -> np.ndarray:
    return cv2.resize(image, (width, round(image.shape[0] * width / image.shape[1])),
                      interpolation=cv2.INTER_AREA)


_CAPTION_PX = 60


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


def analytic_pictures(work: Path) -> None:
    """The analytic test pipe unrolled with the axis assumption and with its true poses,
    beside the true wall (mean absolute grey-level error in each caption). Plain straight
    cuts: the lighting correction would shift the absolute grey levels compared here."""
    from sewer_jax.config import Config, StitchConfig
    from sewer_jax.pipeline import resolve_poses, run_unroll
    from sewer_jax.synth import demo_wall, render_truth_wall, write_analytic_inspection

    inspection_dir = work / "inspection"
    if not (inspection_dir / "inspection.json").is_file():
        write_analytic_inspection(inspection_dir, frames=40, size=1024)
    inspection = io.load_inspection(inspection_dir)
    config = Config(stitch=StitchConfig(lighting=False, seam=False, poisson=False))
    panels = []
    for name, source, folder in (("axis assumption", "axis", work / "axis"),
                                 ("true poses", inspection_dir / "truth" / "poses.csv",
                                  work / "true-poses")):
        poses, description = resolve_poses(inspection, source)
        run_unroll(inspection, poses, folder, config, poses_source=description)
        mosaic, grid, _ = io.read_mosaic(folder)
        truth = render_truth_wall(grid, demo_wall)
        error = float(np.mean(np.abs(mosaic.astype(np.float32) - truth)))
        panels.append((f"{name}: error {error:.1f}", mosaic))
    panels.append(("true wall", render_truth_wall(grid, demo_wall)))
    comparison = small(side_by_side(panels), 960)
    io.write_image(HERE / "demo_comparison.jpg", comparison[: int(comparison.shape[0] * 0.6)],
                   quality=85)
    frame = io.read_image(inspection_dir / "frames" / "00010.jpg")
    io.write_image(HERE / "fisheye_frame.jpg", small(frame, 400), quality=85)


def report_screenshot(demo: Path) -> None:
    """The top of the demo's report.html as headless Chromium shows it (skipped without
    Chromium)."""
    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    report = (demo / "run" / "report.html").resolve()
    if browser is None or not report.is_file():
        print("no chromium or no demo report: report screenshot skipped")
        return
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu",
                        "--hide-scrollbars", "--disable-background-networking",
                        "--disable-component-update", "--disable-sync", "--no-first-run",
                        f"--user-data-dir={profile}", "--window-size=1280,1700",
                        f"--screenshot={HERE / 'demo_report.png'}", report.as_uri()],
                       check=True, capture_output=True, timeout=120)


def synthetic_pictures() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        frames = []
        for preset, seed, k in (("paper", 2, 20), ("hard", 5, 30)):
            out = write_synthetic_inspection(Path(tmp) / preset,
                                             SynthSpec(frames=k + 25, seed=seed, preset=preset))
            frames.append(small(io.read_image(out / "frames" / f"{k:05d}.jpg"), 400))
    gap = np.full((400, 8, 3), 255, np.uint8)
    io.write_image(HERE / "synthetic_frames.jpg", np.concatenate([frames[0], gap, frames[1]], 1),
                   quality=85)
    strips = []
    for material, seed in (("stoneware", 11), ("concrete", 12)):
        layout = make_layout(WallSpec(length_m=30.0, material=material, seed=seed, defect_rate=2.0))
        # The 3 m with the most classes in view.
        best = max(range(1, 26), key=lambda z: len({o.cls for o in layout.objects_in(z, z + 3.0)}))
        region = paint_region(layout, float(best), round(3.0 / layout.spec.m_per_px))
        strips.append(preview(region, width=300))
    gap = np.full((strips[0].shape[0], 16, 3), 255, np.uint8)
    io.write_image(HERE / "synthetic_walls.jpg", np.concatenate([strips[0], gap, strips[1]], 1),
                   quality=85)


# The stitching pictures show 0.45 m of wall from the crown to 6 o'clock, with a connection.
_STITCH_Z_M, _STITCH_ROWS, _STITCH_COLS = 0.68, 576, 600


def _stitch_runs(work: Path) -> dict[str, Path]:
    """Mosaics of one inspection: each pose source and each set of stitching steps."""
    import dataclasses

    from sewer_jax.config import Config, StitchConfig
    from sewer_jax.pipeline import resolve_poses, run_unroll

    inspection_dir = work / "inspection"
    if not (inspection_dir / "inspection.json").is_file():
        write_synthetic_inspection(inspection_dir, SynthSpec(frames=40, seed=7, preset="paper"))
    inspection = io.load_inspection(inspection_dir)
    truth = inspection_dir / "truth" / "poses.csv"
    runs = {"axis": ("axis", StitchConfig()), "estimated": ("estimated", StitchConfig()),
            "straight": (truth, StitchConfig(lighting=False, seam=False, poisson=False)),
            "lighting": (truth, StitchConfig(seam=False, poisson=False)),
            "stitched": (truth, StitchConfig())}
    for name, (source, steps) in runs.items():
        if not (work / name / "mosaic.json").is_file():
            config = dataclasses.replace(Config(), stitch=steps)
            poses, description = resolve_poses(inspection, source, config, work / name)
            run_unroll(inspection, poses, work / name, config, poses_source=description)
    return {name: work / name for name in runs} | {"truth": inspection_dir / "truth"}


def _wall_crop(folder: Path, stem: str = "mosaic") -> np.ndarray:
    image, grid, _ = io.read_mosaic(folder, stem=stem)
    row = round((_STITCH_Z_M - float(grid.z0_m)) / grid.m_per_px)
    return image[row:row + _STITCH_ROWS, :_STITCH_COLS]


def stitching_pictures(work: Path) -> None:
    runs = _stitch_runs(work)
    crops = {name: _wall_crop(path, "wall" if name == "truth" else "mosaic")
             for name, path in runs.items()}
    for name, panels in (
            ("stitch_poses.jpg", [("axis assumption", crops["axis"]),
                                  ("estimated poses", crops["estimated"]),
                                  ("true wall", crops["truth"])]),
            ("stitch_lighting.jpg", [("no lighting correction", crops["straight"]),
                                     ("lighting corrected", crops["lighting"])]),
            ("stitch_seams.jpg", [("straight cut", crops["lighting"]),
                                  ("seam + Poisson", crops["stitched"])])):
        io.write_image(HERE / name, side_by_side(panels, scale=0.6), quality=85)


def main(demo_out: str = "demo-out", stitch_out: str = "stitch-out",
         analytic_out: str = "analytic-out") -> None:
    HERE.mkdir(exist_ok=True)
    report_screenshot(Path(demo_out))
    analytic_pictures(Path(analytic_out))
    synthetic_pictures()
    stitching_pictures(Path(stitch_out))
    print(f"wrote the pictures in {HERE}")


if __name__ == "__main__":
    main(*sys.argv[1:])
