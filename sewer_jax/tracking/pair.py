"""Pairwise poses: the paper's local problem, inside RANSAC.

For two consecutive frames, 10 unknowns — the first camera's x, y and two tilts (its z and roll
are the gauge), the second camera's six — make the matched rays meet the wall at the same
points. Gauss–Newton from a good start (the axis + odometry), linearised and iterated as in
the paper. Laterals, roots and deposits stand off the cylinder and break that model, so the
fit runs inside RANSAC: many minimal subsets are fitted at once (``vmap``), the hypothesis with
the most matches within ``inlier_mm`` on the wall wins, and it is refitted on its inliers.
Everything is jitted, float64.

Two additions to the paper's problem:

- **A weak pull to the start.** Every fit carries a Gaussian prior on both cameras' tilts and
  lateral positions, centred on the start poses — the axis, where the tracking calls it
  (``start_tilt_deg``, ``start_lateral`` × radius).
  Matches on one side of the pipe leave those free to trade against each other and against
  the step; matches all around outweigh the pull (it moves a clean pair's weak tilt–lateral
  mode by a few tenths of a millimetre, which the global chain, without it, takes out).
- **Nothing is seen behind the wall.** A rigid body in front of the wall — a root mass, a
  deposit — moves like wall seen at another scale, and when it holds most of a pair's
  matches RANSAC takes its motion. The matches on the real wall are then the ones the
  winner puts behind the wall (:func:`seen_behind_wall`). Where there are ``min_inliers`` of
  them, they are fitted alone, and that fit replaces the winner if it puts the winner's
  matches in front of the wall and its step is nearer the odometer's (``second_opinion``).
  A textured lateral seen through its opening also lies behind the wall, but with the true
  step: the odometer keeps the first fit there.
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
    behind_wall_mm: float = 20.0    # a match whose rays meet this far behind the wall ...
    ray_gap_mm: float = 5.0         # ... and this close to each other is hidden by the wall
    second_opinion: bool = True     # refit a winner's hidden matches (a root taken for wall)
    second_opinion_margin: float = 0.1  # ... taken if its step is nearer the odometer's by
                                        # more than this fraction of it
    start_tilt_deg: float = 3.0     # every fit's weak pull to the start: tilts (0 = none) ...
    start_lateral: float = 0.1      # ... and lateral position, as a fraction of the radius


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


def _gauss_newton(params, weights, pose_a, pose_b, rays_a, rays_b, radius, steps, damping,
                  prior=None):
    """``steps`` damped Gauss–Newton steps on the weighted residuals (weights [M]), with an
    optional Gaussian prior of precision ``prior [10]`` (per mm² of residual) on the
    parameters, centred on the start."""
    def step(_, params):
        def weighted(p):
            return (_residuals(p, pose_a, pose_b, rays_a, rays_b, radius)
                    * jnp.sqrt(weights)[:, None]).reshape(-1)
        r = weighted(params)
        J = jax.jacfwd(weighted)(params)
        H = J.T @ J
        g = J.T @ r
        if prior is not None:
            H, g = H + jnp.diag(prior), g + prior * params
        H = H + damping * (jnp.trace(H) + 1.0) * jnp.eye(PAIR_UNKNOWNS, dtype=H.dtype)
        return params - jnp.linalg.solve(H, g)
    return jax.lax.fori_loop(0, steps, step, params)


def _start_prior(config: PairConfig, radius) -> jax.Array | None:
    """Precision of every fit's pull towards the start (axis + odometry), on the lateral
    position and tilts of both cameras; the step and the roll stay free.

    Matches on one side of the pipe leave the tilts and the lateral position of a pair free to
    trade against each other and against the step (a camera 60 mm off the axis, tilted 14°,
    fits them as well as the true one). The pull settles that mode; matches all around the
    pipe outweigh it by far.
    """
    if config.start_tilt_deg <= 0 and config.start_lateral <= 0:
        return None
    zero = jnp.zeros((), radius.dtype)
    tilt = (jnp.full((), 1.0 / np.deg2rad(config.start_tilt_deg) ** 2, radius.dtype)
            if config.start_tilt_deg > 0 else zero)
    lateral = 1.0 / (config.start_lateral * radius) ** 2 if config.start_lateral > 0 else zero
    return jnp.stack([tilt, tilt, lateral, lateral, tilt, tilt, zero, lateral, lateral, zero])


def _distances(params, pose_a, pose_b, rays_a, rays_b, radius):
    return jnp.linalg.norm(_residuals(params, pose_a, pose_b, rays_a, rays_b, radius), axis=-1)


def _inliers(params, pose_a, pose_b, rays_a, rays_b, mask, radius, config: PairConfig):
    return mask & (_distances(params, pose_a, pose_b, rays_a, rays_b, radius) < config.inlier_mm)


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


def seen_behind_wall(params, pose_a, pose_b, rays_a, rays_b, radius, config: PairConfig):
    """``bool [M]``: matches whose two rays meet (within ``ray_gap_mm``) more than
    ``behind_wall_mm`` outside the cylinder under the pair's poses for ``params``.

    A camera inside a pipe cannot see behind its wall (except through a hole: a lateral).
    Poses that put many consistent matches there have taken a rigid body in front of the wall
    — a root mass, a deposit — for the wall, at the scale that makes it look like one.
    """
    a, b = pair_poses(pose_a, pose_b, params)
    da = rays_a @ a.R.T
    db = rays_b @ b.R.T
    da = da / jnp.linalg.norm(da, axis=-1, keepdims=True)
    db = db / jnp.linalg.norm(db, axis=-1, keepdims=True)
    # Closest points of the two rays (midpoint triangulation; the rays are unit vectors).
    w = a.t - b.t
    cos = jnp.sum(da * db, axis=-1)
    wa, wb = da @ w, db @ w
    den = jnp.maximum(1.0 - cos ** 2, 1e-12)
    along_a = (cos * wb - wa) / den
    along_b = (wb - cos * wa) / den
    on_a = a.t + along_a[:, None] * da
    on_b = b.t + along_b[:, None] * db
    middle = 0.5 * (on_a + on_b)
    behind_mm = 1000.0 * (jnp.hypot(middle[:, 0], middle[:, 1]) - radius)
    gap_mm = 1000.0 * jnp.linalg.norm(on_a - on_b, axis=-1)
    return ((behind_mm > config.behind_wall_mm) & (gap_mm < config.ray_gap_mm)
            & (along_a > 0) & (along_b > 0))


def _ransac(pose_a, pose_b, rays_a, rays_b, mask, radius, key, config: PairConfig):
    """The most-supported plausible hypothesis among ``mask``'s matches, refitted on its
    inliers; and whether any hypothesis was plausible."""
    count = rays_a.shape[0]
    prior = _start_prior(config, radius)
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
                               config.damping, prior)
        support = jnp.sum(mask & (_distances(params, pose_a, pose_b, rays_a, rays_b, radius)
                                  < config.inlier_mm))
        return params, jnp.where(_plausible(params, pose_a, pose_b, radius, config), support, -1)

    params, support = jax.vmap(hypothesis)(keys)
    best = params[jnp.argmax(support)]
    found = jnp.max(support) >= 0  # some hypothesis was plausible
    for _ in range(config.refits):
        inliers = _inliers(best, pose_a, pose_b, rays_a, rays_b, mask, radius, config)
        refit = _gauss_newton(best, inliers.astype(rays_a.dtype), pose_a, pose_b, rays_a, rays_b,
                              radius, config.gauss_newton_steps, config.damping, prior)
        # Matches on one side of the pipe only leave the fit nearly degenerate, and the refit
        # can slide off to a camera on the wall, where every ray meets it at the camera
        # itself and all residuals vanish: keep the last plausible fit instead.
        best = jnp.where(_plausible(refit, pose_a, pose_b, radius, config), refit, best)
    return best, found


def _step_m(params, pose_a, pose_b):
    a, b = pair_poses(pose_a, pose_b, params)
    return b.t[2] - a.t[2]


def _second_opinion(best, pose_a, pose_b, rays_a, rays_b, mask, radius, key,
                    config: PairConfig):
    """``best``, or the fit of the matches it puts behind the wall where that fit is the wall.

    A winner that needs many matches behind the wall has most likely fitted a body in front
    of it (see seen_behind_wall): those matches are then the wall. Fit them alone, and take
    that fit when it puts the winner's matches in front of the wall (no hole needed) and
    agrees better with the odometer's step — two independent signs, so that a textured
    lateral seen through its opening (also behind the wall, but with the true step) keeps
    the first fit. "Better" means nearer by more than ``second_opinion_margin`` of the
    odometer's step: a body's wrong scale is off by far more, while the true step itself
    strays from the odometer's by a few per cent, and a lateral's fit that happened to land a
    millimetre nearer took the place of the wall's (the demo drive rendered at JPEG q60: a
    step of 29 instead of 49 mm after the chain, benchmarks/RESULTS.md, session 20).
    """
    def hidden_by(params):
        inliers = _inliers(params, pose_a, pose_b, rays_a, rays_b, mask, radius, config)
        behind = seen_behind_wall(params, pose_a, pose_b, rays_a, rays_b, radius, config)
        return inliers, mask & ~inliers & behind

    hidden = hidden_by(best)[1]
    hidden_count = jnp.sum(hidden)

    def refit(_):
        other, other_found = _ransac(pose_a, pose_b, rays_a, rays_b, hidden, radius, key, config)
        other_inliers, other_hidden = hidden_by(other)
        odometer = pose_b.t[2] - pose_a.t[2]
        margin = config.second_opinion_margin * jnp.abs(odometer)
        closer = (jnp.abs(_step_m(other, pose_a, pose_b) - odometer) + margin
                  < jnp.abs(_step_m(best, pose_a, pose_b) - odometer))
        take = (other_found & (jnp.sum(other_inliers) >= config.min_inliers)
                & (jnp.sum(other_hidden) * 4 <= hidden_count) & closer)
        return jnp.where(take, other, best)

    return jax.lax.cond(hidden_count >= config.min_inliers, refit, lambda _: best, None)


@functools.partial(jax.jit, static_argnames=("config",))
def _solve(pose_a, pose_b, rays_a, rays_b, mask, radius, key, config: PairConfig):
    best, found = _ransac(pose_a, pose_b, rays_a, rays_b, mask, radius, key, config)
    if config.second_opinion:
        best = _second_opinion(best, pose_a, pose_b, rays_a, rays_b, mask, radius,
                               jax.random.fold_in(key, 1), config)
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
