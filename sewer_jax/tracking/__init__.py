"""Camera pose estimation: features, pairwise poses with RANSAC, the global sparse chain."""

from sewer_jax.tracking.residuals import (
    FREE,
    GAUGED,
    apply_delta,
    gauge_delta,
    match_residuals,
    to_spec_gauge,
    wall_hits,
)

__all__ = ["FREE", "GAUGED", "apply_delta", "gauge_delta", "match_residuals", "to_spec_gauge",
           "wall_hits"]
