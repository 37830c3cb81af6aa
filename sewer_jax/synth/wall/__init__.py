"""A procedural, seeded sewer-pipe wall with exact labels (SPEC §2 grid, §5 classes).

The wall is the unrolled inner surface of the pipe: rows along the pipe (z), columns around it
(crown = column 0, invert = middle column). ``make_layout`` places every object once from the
seed; ``paint_region`` paints any rows of it, identical to the same rows of ``paint_wall``;
``iter_wall_sections`` paints a long wall in bounded memory. Each region has colour, labels,
radial relief (``height_mm``, + into the pipe) and gloss, for a renderer and for dataset chunks.

Overlaps: later classes overwrite earlier ones, in ``PAINT_ORDER`` = background (with stains,
water), joint, spalling, crack, connection, residue, root, obstacle, shaft.
"""

from sewer_jax.synth.wall.layout import (Connection, Crack, Joint, Obstacle, PipeSection,
                                         Residue, Root, Spalling, Stain, SurfaceParams,
                                         WallLayout, WallObject, make_layout)
from sewer_jax.synth.wall.paint import (iter_wall_sections, paint_region, paint_rows,
                                        paint_wall, preview, snap_row)
from sewer_jax.synth.wall.raster import Stroke
from sewer_jax.synth.wall.spec import (CLASS_COLOURS, CLASS_NAMES, MATERIALS, PAINT_ORDER,
                                       WallRegion, WallSpec, label_colours)

__all__ = [
    "CLASS_COLOURS", "CLASS_NAMES", "MATERIALS", "PAINT_ORDER", "Connection", "Crack", "Joint",
    "Obstacle", "PipeSection", "Residue", "Root", "Spalling", "Stain", "Stroke", "SurfaceParams",
    "WallLayout", "WallObject", "WallRegion", "WallSpec", "iter_wall_sections", "label_colours",
    "make_layout", "paint_region", "paint_rows", "paint_wall", "preview", "snap_row",
]
