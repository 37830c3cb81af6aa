"""The whole pose estimation: features → pairwise poses (RANSAC) → the global chain.

The pairs give every frame a first pose: its lateral position and tilts directly (a cylinder
pins those down), its position along the pipe and its roll by accumulating the pairs'
relative steps. The chain then refines all frames at once from there. A pair that fails (a
dark, blurred or over-exposed frame) contributes nothing; its frames are bridged by odometry
and the chain's prior, and flagged.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Sequence

import jax
import numpy as np

from sewer_jax.geometry import FisheyeCamera, Pose, from_roll_yaw_pitch, roll_yaw_pitch
from sewer_jax.tracking.chain import ChainConfig, ChainResult, solve_chain
from sewer_jax.tracking.features import FeatureConfig, MatchSet, PairGuide, match_sequence
from sewer_jax.tracking.pair import PairConfig, PairResult, solve_pair

Progress = Callable[[int, int], None]


@dataclasses.dataclass(frozen=True)
class PoseEstimate:
    """Estimated poses (SPEC gauge, float64) with what produced them."""

    poses: Pose
    flagged: np.ndarray          # frames with any of the flags below [K]
    flags: dict[str, np.ndarray]  # why, per reason (see FLAG_REASONS) [K] each
    pair_inliers: np.ndarray     # RANSAC inliers per pair [K−1]
    pair_ok: np.ndarray          # pairs that were solved [K−1]
    initial: Pose                # the path from the pairs, before the chain
    chain: ChainResult
    matches: MatchSet
    seconds: dict[str, float]
    features: FeatureConfig  # the matching's settings, scaled to the camera (for_camera)


FLAG_REASONS = {
    "bridged": "a pair with too few inlier matches (dark, blurred, over-exposed, occluded): "
               "the pose leans on its neighbours and the odometer",
    "still": "the frame shows the wall where the previous one did (a stop or a duplicate)",
    "odometry": "the estimated step from the previous frame and the odometer's spacing "
                "disagree by more than the tolerance (a wheel slip, a skipped frame)",
}


def frame_flags(estimated_z: np.ndarray, weak: np.ndarray, still: np.ndarray,
                spacing_m: float, odometry_tolerance: float) -> dict[str, np.ndarray]:
    """Per-frame flags ``[K]`` by reason (:data:`FLAG_REASONS`); a pair's step flags the
    frame it leads to."""
    step = np.diff(np.asarray(estimated_z, np.float64))
    off = np.abs(step - spacing_m) > odometry_tolerance * spacing_m
    still = np.asarray(still, bool)
    lead_to = lambda pair_flag: np.concatenate([[False], pair_flag])  # noqa: E731
    return {"bridged": np.asarray(weak, bool), "still": lead_to(still),
            "odometry": lead_to(off & ~still)}


def _axis_start(z: float, spacing_m: float) -> tuple[Pose, Pose]:
    return (Pose(np.eye(3), np.array([0.0, 0.0, z])),
            Pose(np.eye(3), np.array([0.0, 0.0, z + spacing_m])))


def _placed(pose: Pose, turn: float, z_shift: float) -> Pose:
    """``pose`` turned about the pipe axis by ``turn`` and shifted along it (a gauge move)."""
    c, s = np.cos(turn), np.sin(turn)
    G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    R, t = np.asarray(pose.R, np.float64), np.asarray(pose.t, np.float64)
    return Pose(G @ R, G @ t + np.array([0.0, 0.0, z_shift]))


def initial_path(pairs: Sequence[PairResult], spacing_m: float,
                 still: np.ndarray | None = None) -> tuple[Pose, np.ndarray]:
    """Chain the pair solutions into one path → ``(poses [K], frames without any pair)``.

    Pair ``k`` fixes frame k's z and roll to its start; each solved pair is turned and shifted
    so its first frame continues the path, its second frame's z and roll carry on. Lateral
    position and tilts of a frame in two pairs are the mean of both. An unsolved pair moves
    on by the odometer's ``spacing_m``, a ``still`` one (the robot stood) not at all: its
    frames share one pose, from every pair that saw any of them.
    """
    count = len(pairs) + 1
    still = np.zeros(count - 1, bool) if still is None else np.asarray(still, bool)
    estimates: list[list[np.ndarray]] = [[] for _ in range(count)]  # (x, y, yaw, pitch) each
    roll = np.zeros(count)
    z = np.zeros(count)
    for k, pair in enumerate(pairs):
        if bool(pair.ok):
            roll_a = float(roll_yaw_pitch(np.asarray(pair.pose_a.R))[0])
            a = _placed(pair.pose_a, roll[k] - roll_a, z[k] - float(pair.pose_a.t[2]))
            b = _placed(pair.pose_b, roll[k] - roll_a, z[k] - float(pair.pose_a.t[2]))
            for frame, pose in ((k, a), (k + 1, b)):
                r, yaw, pitch = np.asarray(roll_yaw_pitch(np.asarray(pose.R)))
                estimates[frame].append(np.array([pose.t[0], pose.t[1], yaw, pitch]))
            roll[k + 1] = float(roll_yaw_pitch(np.asarray(b.R))[0])
            z[k + 1] = float(b.t[2])
        else:
            roll[k + 1], z[k + 1] = roll[k], z[k] + (0.0 if still[k] else spacing_m)
    for k in np.flatnonzero(still):  # in order: a run of still pairs pools into one list
        estimates[k].extend(estimates[k + 1])
        estimates[k + 1] = estimates[k]
    alone = np.array([not e for e in estimates])
    known = np.array([np.mean(e, axis=0) if e else np.full(4, np.nan) for e in estimates])
    for column in range(4):  # frames no pair saw: interpolate from their neighbours
        values = known[:, column]
        good = ~np.isnan(values)
        values[~good] = np.interp(np.flatnonzero(~good), np.flatnonzero(good), values[good]) \
            if good.any() else 0.0
    with jax.enable_x64(True):
        R = np.asarray(from_roll_yaw_pitch(np.stack([roll, known[:, 2], known[:, 3]], -1)))
    return Pose(R, np.stack([known[:, 0], known[:, 1], z], axis=-1)), alone


#: the frame spacing the motion prior's sigmas (``tracking.smooth_*``) are given for
SMOOTH_SPACING_MM = 50.0


def stage_configs(tracking, spacing_mm: float = SMOOTH_SPACING_MM
                  ) -> tuple[FeatureConfig, PairConfig, ChainConfig]:
    """The stages' settings from the ``tracking`` config section (:class:`TrackingConfig`)
    for frames ``spacing_mm`` apart. The motion prior bounds second differences, which grow
    with the square of the spacing along a path of given curvature."""
    curvature = (spacing_mm / SMOOTH_SPACING_MM) ** 2
    return (FeatureConfig(detector=tracking.detector, max_features=tracking.max_features,
                          max_matches=tracking.max_matches, min_shift_px=tracking.min_shift_px,
                          still_grey=tracking.still_grey, guided_px=tracking.guided_px,
                          prior_px=tracking.prior_px,
                          glint_incidence_deg=tracking.glint_incidence_deg,
                          plane_polish_px=tracking.plane_polish_px,
                          polish_blur_px=tracking.polish_blur_px,
                          scale_to_camera=tracking.scale_to_camera),
            PairConfig(inlier_mm=tracking.pair_inlier_mm, hypotheses=tracking.ransac_hypotheses,
                       min_inliers=tracking.min_inliers,
                       second_opinion=tracking.pair_second_opinion,
                       second_opinion_margin=tracking.pair_second_opinion_margin,
                       start_tilt_deg=tracking.pair_start_tilt_deg,
                       start_lateral=tracking.pair_start_lateral),
            ChainConfig(robust_scale_mm=tracking.robust_scale_mm, rounds=tracking.chain_rounds,
                        min_inliers=tracking.min_inliers,
                        weak_prior_weight=tracking.weak_prior_weight,
                        still_prior_weight=tracking.still_prior_weight,
                        bridge_sigma_mm=tracking.bridge_sigma_mm,
                        smooth_lateral_mm=tracking.smooth_lateral_mm * curvature,
                        smooth_tilt_deg=tracking.smooth_tilt_deg * curvature,
                        smooth_roll_deg=tracking.smooth_roll_deg * curvature,
                        smooth_outlier_sigma=tracking.smooth_outlier_sigma,
                        calibrate_noise=tracking.calibrate_noise))


def pair_guide(radius: float, spacing_m: float, config: PairConfig = PairConfig()) -> PairGuide:
    """The pair solver as the matcher's pose guide (:data:`~sewer_jax.tracking.features.PairGuide`):
    both poses from the axis + odometry start, or None where RANSAC finds too few inliers."""
    start_a, start_b = _axis_start(0.0, spacing_m)

    def guide(rays_a, rays_b, mask):
        result = solve_pair(start_a, start_b, rays_a, rays_b, mask, radius, config=config)
        return (result.pose_a, result.pose_b) if bool(result.ok) else None
    return guide


def solve_matches(matches: MatchSet, radius: float, spacing_m: float, *,
                  pair: PairConfig = PairConfig(), chain: ChainConfig = ChainConfig(),
                  seconds: dict[str, float] | None = None
                  ) -> tuple[list[PairResult], Pose, np.ndarray, ChainResult]:
    """The poses from a sequence's matches: every pair solved from the axis + odometry
    start, the pairs chained (:func:`initial_path`) and the chain refined. Returns ``(pairs,
    initial path, frames without any pair, chain result)``; the stages' wall times are added
    to ``seconds`` under ``"pairs"`` and ``"chain"`` if given."""
    seconds = {} if seconds is None else seconds
    start_a, start_b = _axis_start(0.0, spacing_m)
    started = time.perf_counter()
    pairs = [solve_pair(start_a, start_b, matches.rays_a[k], matches.rays_b[k], matches.mask[k],
                        radius, config=pair, seed=k) for k in range(len(matches.counts))]
    jax.block_until_ready(pairs)  # dispatched, not done: the time would land in no stage
    seconds["pairs"] = time.perf_counter() - started
    initial, alone = initial_path(pairs, spacing_m, matches.still)
    started = time.perf_counter()
    inliers = np.stack([np.asarray(p.inliers) for p in pairs])
    result = solve_chain(initial, matches.rays_a, matches.rays_b, inliers, radius, config=chain,
                         still=matches.still)
    seconds["chain"] = time.perf_counter() - started
    return pairs, initial, alone, result


def estimate_poses(frames, camera: FisheyeCamera, diameter_mm: float, spacing_mm: float, *,
                   features: FeatureConfig = FeatureConfig(), pair: PairConfig = PairConfig(),
                   chain: ChainConfig = ChainConfig(), odometry_tolerance: float = 0.5,
                   progress: Progress | None = None) -> PoseEstimate:
    """Estimate every frame's pose from the frames alone (plus the odometer's spacing).

    Frames are flagged (:data:`FLAG_REASONS`) where the estimate leans on its neighbours,
    where the robot stood, and where its step differs from the odometer's ``spacing_mm`` by
    more than ``odometry_tolerance`` of it.
    """
    radius = diameter_mm / 2000.0
    spacing_m = spacing_mm / 1000.0
    seconds = {}
    started = time.perf_counter()
    # Every pair starts from the axis + odometry; the chain ties their gauges together.
    start_a, start_b = _axis_start(0.0, spacing_m)
    matches = match_sequence(frames, camera, diameter_mm, features, progress=progress,
                             guide=pair_guide(radius, spacing_m, pair), prior=(start_a, start_b))
    seconds["features"] = time.perf_counter() - started

    pairs, initial, alone, result = solve_matches(matches, radius, spacing_m, pair=pair,
                                                  chain=chain, seconds=seconds)
    flags = frame_flags(np.asarray(result.poses.t)[:, 2], np.asarray(result.weak) | alone,
                        matches.still, spacing_m, odometry_tolerance)
    return PoseEstimate(
        poses=result.poses, flagged=np.any(np.stack(list(flags.values())), axis=0), flags=flags,
        pair_inliers=np.array([int(p.inlier_count) for p in pairs]),
        pair_ok=np.array([bool(p.ok) for p in pairs]), initial=initial, chain=result,
        matches=matches, seconds=seconds, features=features.for_camera(camera))
