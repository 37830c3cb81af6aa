"""Camera pose estimation: features, pairwise poses with RANSAC, the global sparse chain."""

from sewer_jax.tracking.chain import (
    BlockTridiagonalNormalCholesky,
    ChainConfig,
    ChainResult,
    solve_chain,
)
from sewer_jax.tracking.estimate import PoseEstimate, estimate_poses
from sewer_jax.tracking.features import (
    FeatureConfig,
    Features,
    Matches,
    MatchSet,
    detect,
    evaluate_matches,
    match_pair,
    match_sequence,
    resolution_scale,
)
from sewer_jax.tracking.pair import PairConfig, PairResult, solve_pair
from sewer_jax.tracking.residuals import (
    FREE,
    GAUGED,
    apply_delta,
    gauge_delta,
    match_residuals,
    to_spec_gauge,
    wall_hits,
)
from sewer_jax.tracking.synthetic import synthetic_chain

__all__ = ["FeatureConfig", "Features", "Matches", "MatchSet", "detect", "evaluate_matches",
           "match_pair", "match_sequence", "resolution_scale",
           "FREE", "GAUGED", "BlockTridiagonalNormalCholesky", "ChainConfig", "ChainResult",
           "apply_delta", "gauge_delta", "match_residuals", "solve_chain", "synthetic_chain",
           "to_spec_gauge", "wall_hits", "PairConfig", "PairResult", "solve_pair",
           "PoseEstimate", "estimate_poses"]
