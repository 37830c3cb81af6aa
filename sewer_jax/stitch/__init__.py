"""From unrolled frames to one mosaic of the pipe wall (SPEC §2, §4).

``plain`` is the straight-cut baseline; ``lighting``, ``seam`` and ``poisson`` are the paper's
three enhancement steps; ``mosaic`` streams poses and frames through them; ``quality``
measures a mosaic against a synthetic inspection's true wall.
"""

from sewer_jax.stitch.lighting import correct_lighting, correct_lighting_batch, lighting_model
from sewer_jax.stitch.mosaic import (
    MosaicBlock,
    MosaicPlan,
    plan_mosaic,
    stitched_mosaic,
    stream_mosaic,
    write_mosaic_stream,
)
from sewer_jax.stitch.plain import frame_bands, plain_mosaic
from sewer_jax.stitch.poisson import blend_seam, poisson_solve
from sewer_jax.stitch.quality import MosaicQuality, evaluate_run, mosaic_quality
from sewer_jax.stitch.seam import optimal_seam, seam_difference

__all__ = ["MosaicBlock", "MosaicPlan", "MosaicQuality", "blend_seam", "correct_lighting",
           "correct_lighting_batch", "evaluate_run", "frame_bands", "lighting_model",
           "mosaic_quality", "optimal_seam", "plain_mosaic", "plan_mosaic", "poisson_solve",
           "seam_difference", "stitched_mosaic", "stream_mosaic", "write_mosaic_stream"]
