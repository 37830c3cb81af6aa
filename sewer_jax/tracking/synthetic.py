"""Synthetic matched rays along a robot drive: exact-truth input for the chain solver's tests
and benchmarks (no images: the matches a perfect feature tracker would report, plus noise).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax.geometry import FisheyeCamera, Pose
from sewer_jax.synth.analytic import default_camera
from sewer_jax.synth.trajectory import TrajectorySpec, robot_trajectory
from sewer_jax.tracking.residuals import apply_delta

_INCIDENCE_DEG = (55.0, 92.0)     # the sharp ring of the fisheye, where features are tracked
_AHEAD_M = (-0.01, 0.12)          # wall points from just behind frame k+1 to 12 cm ahead of k
_OUTLIER_INCIDENCE_DEG = (30.0, 92.0)
_OVERSAMPLE = 12


def _incidence_deg(pose_R: np.ndarray, pose_t: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Angle between each camera ray to ``points`` and the optical axis, degrees."""
    p_cam = (points - pose_t) @ pose_R  # Rᵀ (p − t), row-wise
    cos = p_cam[:, 2] / np.linalg.norm(p_cam, axis=1)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _noisy_rays(camera: FisheyeCamera, p_cam: np.ndarray, noise_px: float,
                rng: np.random.Generator) -> np.ndarray:
    """Camera rays after pixel noise applied where a tracker makes it: in the image."""
    uv = np.asarray(camera.project(jnp.asarray(p_cam)))
    uv = uv + noise_px * rng.standard_normal(uv.shape)
    return np.asarray(camera.unproject(jnp.asarray(uv)))


def _random_rays(count: int, rng: np.random.Generator) -> np.ndarray:
    """Unit rays at random azimuth and incidence within the lens: what a false match gives."""
    lo, hi = (math.radians(a) for a in _OUTLIER_INCIDENCE_DEG)
    incidence = rng.uniform(lo, hi, count)
    azimuth = rng.uniform(0.0, 2 * math.pi, count)
    return np.stack([np.sin(incidence) * np.cos(azimuth), np.sin(incidence) * np.sin(azimuth),
                     np.cos(incidence)], axis=-1)


def _pair_points(truth: Pose, k: int, matches: int, radius: float,
                 rng: np.random.Generator) -> tuple[np.ndarray, int]:
    """Up to ``matches`` wall points seen in the sharp ring of both frames k and k+1."""
    candidates = _OVERSAMPLE * matches
    z_lo = truth.t[k + 1, 2] + _AHEAD_M[0]
    z_hi = max(truth.t[k, 2] + _AHEAD_M[1], z_lo + 1e-3)
    theta = rng.uniform(0.0, 2 * math.pi, candidates)
    z = rng.uniform(z_lo, z_hi, candidates)
    points = np.stack([radius * np.sin(theta), -radius * np.cos(theta), z], axis=-1)
    ok = np.ones(candidates, bool)
    for frame in (k, k + 1):
        incidence = _incidence_deg(truth.R[frame], truth.t[frame], points)
        ok &= (incidence >= _INCIDENCE_DEG[0]) & (incidence <= _INCIDENCE_DEG[1])
    chosen = points[ok][:matches]
    found = len(chosen)
    padded = np.concatenate([chosen, np.repeat(points[:1], matches - found, axis=0)], axis=0)
    return padded, found


def synthetic_chain(count: int, matches_per_pair: int, *, seed: int, pixel_noise_px: float = 0.5,
                    outlier_fraction: float = 0.0, camera: FisheyeCamera | None = None,
                    diameter_mm: float = 300.0) -> tuple[Pose, np.ndarray, np.ndarray, np.ndarray]:
    """Truth poses and the matched rays of every consecutive pair of a robot drive.

    Per pair ``M = matches_per_pair`` random wall points that both frames see at 55–92°
    incidence; each camera's ray is projected, given Gaussian pixel noise, and unprojected;
    a fraction ``outlier_fraction`` of the matches get a random ray in frame k+1 instead.

    Returns ``(truth [K] (SPEC gauge), rays_a [K−1, M, 3], rays_b [K−1, M, 3], mask [K−1, M])``
    as float64 NumPy arrays (``mask`` bool; false only where too few points were visible).
    """
    camera = camera or default_camera(1024)
    radius = diameter_mm / 2000.0
    truth = robot_trajectory(TrajectorySpec(count=count, seed=seed))
    rng = np.random.default_rng([seed, 0xC4A1])
    shape = (count - 1, matches_per_pair)
    rays_a, rays_b = np.zeros(shape + (3,)), np.zeros(shape + (3,))
    mask = np.zeros(shape, bool)
    with jax.enable_x64(True):
        for k in range(count - 1):
            points, found = _pair_points(truth, k, matches_per_pair, radius, rng)
            for frame, rays in ((k, rays_a), (k + 1, rays_b)):
                p_cam = (points - truth.t[frame]) @ truth.R[frame]
                rays[k] = _noisy_rays(camera, p_cam, pixel_noise_px, rng)
            mask[k, :found] = True
    outliers = rng.random(shape) < outlier_fraction
    rays_b[outliers] = _random_rays(int(outliers.sum()), rng)
    return truth, rays_a, rays_b, mask


def perturb(poses: Pose, *, seed: int, translation_mm: float = 3.0,
            rotation_deg: float = 0.5) -> Pose:
    """``poses`` with independent Gaussian errors per frame: a stand-in for pair solutions."""
    rng = np.random.default_rng([seed, 0x9E27])
    count = len(poses.t)
    delta = np.concatenate([np.radians(rotation_deg) * rng.standard_normal((count, 3)),
                            translation_mm / 1000.0 * rng.standard_normal((count, 3))], axis=1)
    with jax.enable_x64(True):
        moved = apply_delta(Pose(jnp.asarray(poses.R), jnp.asarray(poses.t)), jnp.asarray(delta))
        return Pose(np.asarray(moved.R), np.asarray(moved.t))
