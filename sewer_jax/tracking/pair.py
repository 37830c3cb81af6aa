"""Pairwise poses: the paper's local problem, inside RANSAC.

For two consecutive frames, 10 unknowns — the first camera's x, y and two tilts (its z and roll
are the gauge), the second camera's six — make the matched rays meet the wall at the same
points. Gauss–Newton from a good start (the axis + odometry), linearised and iterated as in
the paper. Laterals, roots and deposits stand off the cylinder and break that model, so the
fit runs inside RANSAC: many minimal subsets are fitted at once (``vmap``), the hypothesis with
the most matches within ``inlier_mm`` on the wall wins, and it is refitted on its inliers.
Everything is jitted, float64.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax.geometry import Pose
from sewer_jax.tracking.residuals import FREE, GAUGED, apply_delta, gauge_delta, match_residuals

PAIR_UNKNOWNS = GAUGED + FREE  # 10


@dataclasses.dataclass(frozen=True)
class PairConfig:
    """Tunables of the pairwise solve (hashable: it is a static argument)."""

    gauss_newton_steps: int = 8     # iterations of the linearised solve
    hypotheses: int = 128           # RANSAC: minimal subsets fitted in parallel
    sample_size: int = 8            # matches per subset (5 is the minimum: 2 constraints each)
    hypothesis_steps: int = 4       # Gauss–Newton steps per hypothesis
    inlier_mm: float = 1.5          # a match is an inlier within this distance on the wall
    refits: int = 2                 # refit on the inliers, re-select, refit again
    min_inliers: int = 12           # fewer: the pair is reported as failed
    damping: float = 1e-9           # relative Levenberg damping (keeps tiny subsets solvable)
    max_offset: float = 0.6         # plausible camera: within this fraction of the radius ...
    max_tilt_deg: float = 20.0      # ... tilted less than this ...
    max_step_change_m: float = 0.1  # ... and moved this close to the start (odometry)


@dataclasses.dataclass(frozen=True)
class PairResult:
    """Both poses of the pair, which matches fit, and how well."""

    pose_a: Pose
    pose_b: Pose
    inliers: jax.Array     # bool [M]
    inlier_count: jax.Array
    rms_mm: jax.Array      # residual RMS over the inliers
    ok: jax.Array          # enough inliers


jax.tree_util.register_dataclass(
    PairResult, data_fields=["pose_a", "pose_b", "inliers", "inlier_count", "rms_mm", "ok"],
    meta_fields=[])


def pair_poses(pose_a: Pose, pose_b: Pose, params: jax.Array) -> tuple[Pose, Pose]:
    """The pair's poses for the 10 parameters (first four: frame a, gauge-fixed)."""
    return (apply_delta(pose_a, gauge_delta(params[:GAUGED])),
            apply_delta(pose_b, params[GAUGED:]))


def _residuals(params, pose_a, pose_b, rays_a, rays_b, radius):
    a, b = pair_poses(pose_a, pose_b, params)
    return match_residuals(a, b, rays_a, rays_b, radius)  # [M, 3]


def _gauss_newton(params, weights, pose_a, pose_b, rays_a, rays_b, radius, steps, damping):
    """``steps`` damped Gauss–Newton steps on the weighted residuals (weights [M])."""
    def step(_, params):
        def weighted(p):
            return (_residuals(p, pose_a, pose_b, rays_a, rays_b, radius)
                    * jnp.sqrt(weights)[:, None]).reshape(-1)
        r = weighted(params)
        J = jax.jacfwd(weighted)(params)
        H = J.T @ J
        H = H + damping * (jnp.trace(H) + 1.0) * jnp.eye(PAIR_UNKNOWNS, dtype=H.dtype)
        return params - jnp.linalg.solve(H, J.T @ r)
    return jax.lax.fori_loop(0, steps, step, params)


def _distances(params, pose_a, pose_b, rays_a, rays_b, radius):
    return jnp.linalg.norm(_residuals(params, pose_a, pose_b, rays_a, rays_b, radius), axis=-1)


def _plausible(params, pose_a, pose_b, radius, config: PairConfig):
    """Whether a hypothesis describes a robot in the pipe: a subset fit can run off to a
    degenerate solution (e.g. a camera outside the wall) that happens to fit a few matches."""
    a, b = pair_poses(pose_a, pose_b, params)
    offsets = jnp.hypot(jnp.stack([a.t[0], b.t[0]]), jnp.stack([a.t[1], b.t[1]]))
    cos_tilt = jnp.stack([a.R[2, 2], b.R[2, 2]])
    step_change = jnp.abs((b.t[2] - a.t[2]) - (pose_b.t[2] - pose_a.t[2]))
    return (jnp.all(offsets < config.max_offset * radius)
            & jnp.all(cos_tilt > jnp.cos(jnp.deg2rad(config.max_tilt_deg)))
            & (step_change < config.max_step_change_m))


@functools.partial(jax.jit, static_argnames=("config",))
def _solve(pose_a, pose_b, rays_a, rays_b, mask, radius, key, config: PairConfig):
    count = rays_a.shape[0]
    start = jnp.zeros(PAIR_UNKNOWNS, rays_a.dtype)
    # Minimal subsets drawn among the valid matches only (Gumbel top-k = sampling without
    # replacement, static shapes).
    logits = jnp.where(mask, 0.0, -jnp.inf)
    keys = jax.random.split(key, config.hypotheses)

    def hypothesis(k):
        gumbel = jax.random.gumbel(k, (count,), rays_a.dtype)
        _, chosen = jax.lax.top_k(logits + gumbel, config.sample_size)
        # Fit on the subset's rays alone: weighting all M with zeros would cost M / sample_size
        # times the work for the same result.
        params = _gauss_newton(start, jnp.ones(config.sample_size, rays_a.dtype), pose_a, pose_b,
                               rays_a[chosen], rays_b[chosen], radius, config.hypothesis_steps,
                               config.damping)
        support = jnp.sum(mask & (_distances(params, pose_a, pose_b, rays_a, rays_b, radius)
                                  < config.inlier_mm))
        return params, jnp.where(_plausible(params, pose_a, pose_b, radius, config), support, -1)

    params, support = jax.vmap(hypothesis)(keys)
    best = params[jnp.argmax(support)]
    found = jnp.max(support) >= 0  # some hypothesis was plausible
    for _ in range(config.refits):
        inliers = mask & (_distances(best, pose_a, pose_b, rays_a, rays_b, radius)
                          < config.inlier_mm)
        refit = _gauss_newton(best, inliers.astype(rays_a.dtype), pose_a, pose_b, rays_a, rays_b,
                              radius, config.gauss_newton_steps, config.damping)
        # Matches on one side of the pipe only leave the fit nearly degenerate, and the refit
        # can slide off to a camera on the wall, where every ray meets it at the camera
        # itself and all residuals vanish: keep the last plausible fit instead.
        best = jnp.where(_plausible(refit, pose_a, pose_b, radius, config), refit, best)
    distances = _distances(best, pose_a, pose_b, rays_a, rays_b, radius)
    inliers = mask & (distances < config.inlier_mm) & found
    n = jnp.sum(inliers)
    rms = jnp.sqrt(jnp.sum(jnp.where(inliers, distances ** 2, 0.0)) / jnp.maximum(n, 1))
    a, b = pair_poses(pose_a, pose_b, best)
    return PairResult(pose_a=a, pose_b=b, inliers=inliers, inlier_count=n, rms_mm=rms,
                      ok=n >= config.min_inliers)


def solve_pair(pose_a: Pose, pose_b: Pose, rays_a, rays_b, mask, radius: float, *,
               config: PairConfig = PairConfig(), seed: int = 0) -> PairResult:
    """Estimate both poses of a frame pair from matched rays (``[M, 3]`` each, ``mask[M]``).

    ``pose_a``/``pose_b`` are the start (e.g. the axis and odometry); frame a keeps its z and
    roll. A pair with fewer than ``sample_size`` valid matches returns the start, flagged.
    """
    with jax.enable_x64(True):
        rays_a, rays_b = jnp.asarray(rays_a, jnp.float64), jnp.asarray(rays_b, jnp.float64)
        mask = jnp.asarray(mask, bool)
        # Padded or invalid slots get a ray that meets the wall: an axial ray never does, and
        # its infinite residual times a zero weight would still be NaN.
        sideways = jnp.array([1.0, 0.0, 0.0])
        rays_a = jnp.where(mask[:, None], rays_a, sideways)
        rays_b = jnp.where(mask[:, None], rays_b, sideways)
        as64 = lambda p: Pose(jnp.asarray(p.R, jnp.float64), jnp.asarray(p.t, jnp.float64))
        pose_a, pose_b = as64(pose_a), as64(pose_b)
        if int(np.sum(np.asarray(mask))) < config.sample_size:
            return PairResult(pose_a=pose_a, pose_b=pose_b, inliers=jnp.zeros_like(mask),
                              inlier_count=jnp.asarray(0), rms_mm=jnp.asarray(jnp.nan),
                              ok=jnp.asarray(False))
        return _solve(pose_a, pose_b, rays_a, rays_b, mask, jnp.float64(radius),
                      jax.random.PRNGKey(seed), config)
