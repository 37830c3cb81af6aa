"""Synthetic inspections: a painted wall, a robot drive, rendered JPEG frames, exact truth.

``write_synthetic_inspection`` writes an inspection folder (SPEC §3) that every stage reads
like a real one, plus ``truth/`` (poses, wall, labels). The wall is painted section by section and
the renderer's texture (colour, relief, gloss: 28 bytes a pixel) is kept only where the current
batch of frames can see it; only the truth wall and labels (4 bytes a pixel) are kept whole,
to be written at the end.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax import io
from sewer_jax.errors import InputError
from sewer_jax.geometry import Pose, WallGrid
from sewer_jax.io._common import read_json_object
from sewer_jax.io.inspection import SPACING_RANGE_MM
from sewer_jax.synth.analytic import default_camera
from sewer_jax.synth.render import RenderSettings, SensorRays, WallTexture, render_photos
from sewer_jax.synth.trajectory import TrajectorySpec, robot_trajectory
from sewer_jax.synth.wall import (
    CLASS_NAMES,
    MATERIALS,
    WallLayout,
    WallRegion,
    WallSpec,
    make_layout,
    paint_region,
)
from sewer_jax.synth.wall.noise import check_seed

Progress = Callable[[int, int], None]

# Metres of wall painted at a time (the cache unit of the rolling window).
_SECTION_M = 0.25
# The camera sees a little behind itself (185° lens, tilts): wall kept behind the rearmost
# camera of a batch.
_BEHIND_M = 0.3
# Wall beyond the last frame: the robot stops in the end shaft.
_END_MARGIN_M = 0.5


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named difficulty: pipe, drive, camera and wall settings."""

    diameter_mm: float
    material: str
    jpeg_quality: int
    trajectory: dict[str, Any]
    render: RenderSettings
    wall: dict[str, Any]


PRESETS: dict[str, Preset] = {
    "easy": Preset(300.0, "stoneware", 40,
                   dict(wander_m=0.004, tilt_deg=1.0, roll_deg=1.0, odometry_noise=0.01,
                        slip_probability=0.0, jerk_probability=0.0),
                   RenderSettings(read_noise=1.0, shot_noise=0.3),
                   dict(defect_rate=0.5)),
    # The paper's conditions: DN300 stoneware, a frame every 5 cm, JPEG quality ~30.
    "paper": Preset(300.0, "stoneware", 30, {}, RenderSettings(), {}),
    "hard": Preset(300.0, "concrete", 15,
                   dict(offset_below_axis_m=0.013, wander_m=0.012, tilt_deg=5.0, roll_deg=5.0,
                        odometry_noise=0.06, slip_probability=0.05, jerk_probability=0.08),
                   RenderSettings(read_noise=4.0, shot_noise=1.0, exposure=1.5),
                   dict(contrast=0.6, defect_rate=1.5)),
}


@dataclasses.dataclass(frozen=True)
class SynthSpec:
    """One synthetic inspection. ``None`` fields take the preset's value."""

    frames: int = 120
    seed: int = 0
    preset: str = "paper"
    diameter_mm: float | None = None
    material: str | None = None
    jpeg_quality: int | None = None
    size_px: int = 1024
    spacing_mm: float = 50.0
    batch_frames: int = 8

    def resolved(self) -> "SynthSpec":
        """The spec with the preset's values filled in, validated (ValueError if bad)."""
        if self.preset not in PRESETS:
            raise ValueError(f"unknown preset {self.preset!r}; expected one of {', '.join(PRESETS)}")
        preset = PRESETS[self.preset]
        spec = dataclasses.replace(
            self,
            diameter_mm=preset.diameter_mm if self.diameter_mm is None else float(self.diameter_mm),
            material=preset.material if self.material is None else self.material,
            jpeg_quality=preset.jpeg_quality if self.jpeg_quality is None else int(self.jpeg_quality))
        if spec.frames < 2:
            raise ValueError(f"frames must be at least 2, got {spec.frames}")
        if not 200.0 <= spec.diameter_mm <= 500.0:
            raise ValueError(f"diameter_mm must be within 200..500, got {spec.diameter_mm:g}")
        if spec.material not in MATERIALS:
            raise ValueError(f"unknown material {spec.material!r}; expected one of {', '.join(MATERIALS)}")
        if not 1 <= spec.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be within 1..100, got {spec.jpeg_quality}")
        if spec.size_px < 64:
            raise ValueError(f"size_px must be at least 64, got {spec.size_px}")
        # NaN and inf too; past 1 m no two frames overlap; below, what inspection.json takes
        if not SPACING_RANGE_MM[0] <= spec.spacing_mm <= 1000.0:
            raise ValueError(f"spacing_mm must be within {SPACING_RANGE_MM[0]:g}..1000, "
                             f"got {spec.spacing_mm:g}")
        if isinstance(spec.batch_frames, bool) or not isinstance(spec.batch_frames, int) \
                or spec.batch_frames < 1:
            raise ValueError(f"batch_frames must be a positive integer, got {spec.batch_frames!r}")
        check_seed(spec.seed)
        return spec


class RollingWall:
    """Paints the wall in fixed sections on demand and keeps the ones still in view.

    Sections are aligned to the wall's pixel lattice, so the concatenation of any run of them
    is exactly that stretch of the whole wall.
    """

    def __init__(self, layout: WallLayout, grid: WallGrid,
                 on_paint: Callable[[int, WallRegion], None] | None = None):
        """``on_paint(row0, region)`` is called once for every section when it is painted."""
        self.layout, self.grid, self.on_paint = layout, grid, on_paint
        self.section_rows = max(1, round(_SECTION_M / grid.m_per_px))
        self.sections: dict[int, WallRegion] = {}
        self.painted: set[int] = set()

    def _section(self, k: int) -> WallRegion:
        if k not in self.sections:
            row0 = k * self.section_rows
            rows = min(self.section_rows, self.grid.rows - row0)
            region = paint_region(self.layout, float(self.grid.z0_m) + row0 * self.grid.m_per_px,
                                  rows)
            if self.on_paint is not None and k not in self.painted:
                self.on_paint(row0, region)
            self.painted.add(k)
            self.sections[k] = region
        return self.sections[k]

    def paint_rest(self) -> None:
        """Paint the sections no window has needed (so ``on_paint`` has seen the whole wall)."""
        for k in range(self.count):
            if k not in self.painted:
                self._section(k)
                del self.sections[k]

    @property
    def count(self) -> int:
        return math.ceil(self.grid.rows / self.section_rows)

    def window(self, z_from: float, z_to: float, min_sections: int = 1) -> WallTexture:
        """The sections covering ``[z_from, z_to]`` as one texture, padded (past the wall's end)
        to at least ``min_sections`` so that every window has the same shape; older sections
        are dropped."""
        rows = (np.array([z_from, z_to]) - float(self.grid.z0_m)) / self.grid.m_per_px
        first = int(np.clip(rows[0] // self.section_rows, 0, self.count - 1))
        last = int(np.clip(rows[1] // self.section_rows, 0, self.count - 1))
        for k in [k for k in self.sections if k < first]:
            del self.sections[k]
        parts = [self._section(k) for k in range(first, last + 1)]
        return WallTexture.from_arrays(
            np.concatenate([p.rgb for p in parts]), np.concatenate([p.height_mm for p in parts]),
            np.concatenate([p.gloss for p in parts]), float(parts[0].grid.z0_m),
            self.grid.mm_per_px,
            pad_to_rows=max(min_sections, last - first + 1) * self.section_rows)


def section_axes(layout) -> dict:
    """Where each pipe section's axis lies (``truth/sections.json``).

    A section's radial offset (:class:`~sewer_jax.synth.wall.PipeSection`) raises the wall by
    ``offset_mm · cos(θ − φ)`` towards the axis (φ = ``offset_dir_deg``): it is the nominal
    cylinder moved by ``offset_mm`` *away* from clock angle φ, to first order. Its axis thus
    sits at ``−offset_mm · (sin φ, −cos φ)`` in world (x, y) (SPEC §1 clock angles).
    """
    sections = []
    for section in layout.sections:
        phi = math.radians(section.offset_dir_deg)
        axis = [-section.offset_mm * math.sin(phi), section.offset_mm * math.cos(phi)]
        sections.append({"z0_m": None if math.isinf(section.z0_m) else section.z0_m,
                         "z1_m": None if math.isinf(section.z1_m) else section.z1_m,
                         "axis_offset_mm": axis, "offset_mm": section.offset_mm,
                         "offset_dir_deg": section.offset_dir_deg})
    return {"format": "sewer-jax/sections@1",
            "note": "pipe sections between joints and where each one's axis lies in world "
                    "(x, y), mm; evaluate-poses reports errors against these local axes too",
            "sections": sections}


def _wall_spec(spec: SynthSpec, poses: Pose) -> WallSpec:
    preset = PRESETS[spec.preset]
    z_end = float(np.max(poses.t[:, 2])) + _END_MARGIN_M
    start = WallSpec(length_m=1.0).z_start_m
    length = z_end - start
    # A manhole chamber at each end, shortened on very short drives so pipe remains between.
    shaft_m = min(WallSpec(length_m=1.0).shaft_m, length / 4)
    return WallSpec(length_m=length, diameter_mm=spec.diameter_mm, material=spec.material,
                    seed=spec.seed, z_start_m=start, shaft_m=shaft_m, **preset.wall)


def check_not_a_real_inspection(out: Path) -> None:
    """Refuse to render into a folder that holds a real inspection (an ``inspection.json``
    without the ``synthetic`` block, or frames without ``truth/``); a synthetic one, even a
    render that was interrupted, is rendered again."""
    if (out / io.INSPECTION_JSON).is_file():
        try:
            synthetic = "synthetic" in read_json_object(out / io.INSPECTION_JSON)
        except InputError:
            synthetic = False
        if not synthetic:
            raise InputError("holds an inspection that sewer-jax synth did not render; "
                             "give another folder", file=out / io.INSPECTION_JSON)
    elif (out / "frames").is_dir() and any((out / "frames").iterdir()) and \
            not (out / "truth").is_dir():
        raise InputError("holds frames without truth/ (not a synthetic inspection); give "
                         "another folder", file=out / "frames")


def write_synthetic_inspection(out: str | Path, spec: SynthSpec, *, section_m: float = 25.0,
                               progress: Progress | None = None) -> Path:
    """Render ``spec`` into the inspection folder ``out`` (created); returns it.

    ``truth/wall`` and ``truth/labels`` longer than ``section_m`` are written in sections
    (SPEC §4, like mosaics).
    """
    spec = spec.resolved()
    if not section_m > 0:  # checked before minutes of rendering, not after
        raise ValueError(f"section_m must be positive, got {section_m}")
    preset = PRESETS[spec.preset]
    out = Path(out)
    camera = default_camera(spec.size_px)
    trajectory = TrajectorySpec(count=spec.frames, spacing_m=spec.spacing_mm / 1000.0,
                                seed=spec.seed, **preset.trajectory)
    poses = robot_trajectory(trajectory)
    wall_spec = _wall_spec(spec, poses)
    layout = make_layout(wall_spec)
    grid = WallGrid.spanning(spec.diameter_mm, wall_spec.z_start_m,
                             wall_spec.z_start_m + wall_spec.length_m, cols=wall_spec.cols)
    truth_rgb = np.zeros((grid.rows, grid.cols, 3), np.uint8)
    truth_labels = np.zeros((grid.rows, grid.cols), np.uint8)

    def keep_truth(row0: int, region: WallRegion) -> None:
        truth_rgb[row0:row0 + region.grid.rows] = region.rgb
        truth_labels[row0:row0 + region.grid.rows] = region.labels

    wall = RollingWall(layout, grid, on_paint=keep_truth)
    check_not_a_real_inspection(out)
    # Everything is checked (the layout too); until the new inspection.json is written last,
    # the folder is no inspection: an interrupted re-render must not pass for the old one.
    # truth/ comes first: it marks the folder as a render's, finished or not.
    (out / "truth").mkdir(parents=True, exist_ok=True)
    (out / io.INSPECTION_JSON).unlink(missing_ok=True)
    for stale in (out / "frames").glob("[0-9][0-9][0-9][0-9][0-9].jpg"):
        if int(stale.stem) >= spec.frames:  # an earlier, longer render's
            stale.unlink()
    radius = spec.diameter_mm / 2000.0
    sensor = SensorRays.of(camera)
    settings = preset.render
    noise_key = jax.random.PRNGKey(spec.seed)
    # Windows of one length (unless a batch travels unusually far) keep one compiled renderer.
    typical_span = _BEHIND_M + settings.view_distance_m + 1.5 * spec.batch_frames * spec.spacing_mm / 1000
    window_sections = math.ceil(typical_span / _SECTION_M) + 1

    for first in range(0, spec.frames, spec.batch_frames):
        index = np.minimum(np.arange(first, first + spec.batch_frames), spec.frames - 1)
        z = poses.t[index, 2]
        texture = wall.window(z.min() - _BEHIND_M, z.max() + settings.view_distance_m,
                              min_sections=window_sections)
        # Relative to the texture's start, so float32 stays exact far down the pipe.
        origin = float(texture.z0_m)
        batch = Pose(jnp.asarray(poses.R[index], jnp.float32),
                     jnp.asarray(poses.t[index] - [0.0, 0.0, origin], jnp.float32))
        texture = dataclasses.replace(texture, z0_m=jnp.float32(0.0))
        keys = jax.vmap(lambda i: jax.random.fold_in(noise_key, i))(jnp.asarray(index))
        frames = np.asarray(render_photos(batch, sensor, texture, radius, keys, settings))
        for slot, k in enumerate(range(first, min(first + spec.batch_frames, spec.frames))):
            io.write_image(out / "frames" / f"{k:05d}.jpg", frames[slot], quality=spec.jpeg_quality)
        if progress is not None:
            progress(min(first + spec.batch_frames, spec.frames), spec.frames)
    wall.paint_rest()

    truth = out / "truth"
    io.write_poses_csv(truth / "poses.csv", poses)
    io.atomic_write_json(truth / "sections.json", section_axes(layout))
    section_rows = io.rows_per_section(grid, section_m)
    io.write_mosaic(truth, truth_rgb, grid, spec.diameter_mm, stem="wall", section_rows=section_rows,
                    extra={"material": spec.material, "seed": spec.seed})
    io.write_mosaic(truth, truth_labels, grid, spec.diameter_mm, stem="labels",
                    section_rows=section_rows, extra={"classes": list(CLASS_NAMES)})
    io.write_inspection_json(
        out, camera, spec.diameter_mm, spec.frames, spec.spacing_mm, material=spec.material,
        extra={"synthetic": {"generator": "sewer_jax.synth", "preset": spec.preset,
                             "seed": spec.seed, "jpeg_quality": spec.jpeg_quality,
                             "trajectory": dataclasses.asdict(trajectory),
                             "wall": dataclasses.asdict(wall_spec),
                             "render": dataclasses.asdict(settings)}})
    return out

