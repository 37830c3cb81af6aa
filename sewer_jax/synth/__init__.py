"""A synthetic pipe world with exact ground truth: what every stage is tested against."""

from sewer_jax.synth.analytic import (
    default_camera,
    demo_wall,
    joint_mask,
    render_frames,
    render_truth_wall,
    smooth_wall,
    wavy_trajectory,
    write_analytic_inspection,
)
from sewer_jax.synth.render import pixel_grid, pixel_wall_hits, render_wall

__all__ = [
    "default_camera", "demo_wall", "joint_mask", "pixel_grid", "pixel_wall_hits",
    "render_frames", "render_truth_wall", "render_wall", "smooth_wall", "wavy_trajectory",
    "write_analytic_inspection",
]

# The procedural wall (materials, defects, exact labels): sewer_jax.synth.wall.
from sewer_jax.synth.wall import (  # noqa: E402
    CLASS_NAMES,
    MATERIALS,
    WallLayout,
    WallRegion,
    WallSpec,
    iter_wall_sections,
    make_layout,
    paint_region,
    paint_wall,
)

__all__ += [
    "CLASS_NAMES", "MATERIALS", "WallLayout", "WallRegion", "WallSpec", "iter_wall_sections",
    "make_layout", "paint_region", "paint_wall",
]
