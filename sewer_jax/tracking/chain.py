"""Global pose optimisation over the whole chain of frames (the paper's final adjustment).

All ``K`` poses are refined at once from the matches of every consecutive pair ``(k, k+1)``:
``6K − 2`` unknowns (frame 0 keeps its ``αz`` and ``Δtz``: the SPEC §1 gauge, fixed through
:func:`~sewer_jax.tracking.residuals.gauge_delta`'s slots). The unknowns ``y[K, 6]`` are the
paper's deltas (:func:`~sewer_jax.tracking.residuals.apply_delta`) from the initial poses.

Why a custom linear solver: optimistix's Gauss-Newton hands the Jacobian over as a matrix-free
operator, and lineax's defaults either materialise it densely (QR: ~29 GB at K = 1000) or
iterate without a preconditioner (CG fails on long chains). A pair's residuals depend on two
neighbouring frames only, so ``JᵀJ`` is block tridiagonal with 6 × 6 blocks;
:class:`BlockTridiagonalNormalCholesky` recovers the Jacobian blocks exactly with 12 coloured
JVPs (even and odd frames never share a residual), forms the blocks of ``JᵀJ`` and solves by
block Cholesky in ``lax.scan``: O(K) time and memory, never a dense matrix.

Residual layout: :func:`chain_residuals` returns a tuple ``(pair [K−1, P], frame [K, Q])``,
and ``smooth [K−2, 5]`` after them when the motion prior is on; row ``k`` of ``pair``
depends on frames ``k`` and ``k+1`` only, row ``k`` of ``frame`` on frame ``k`` only, row
``k`` of ``smooth`` on frames ``k`` to ``k+2``. The motion prior makes ``JᵀJ`` block
pentadiagonal; taking the frames two at a time turns it back into a block-tridiagonal
matrix of 12 × 12 blocks, which the same block Cholesky factors (:func:`factor_chain`).
The generic route (coloured JVPs, two colours) only knows the tridiagonal part, so it
requires the motion prior off.

Motion prior: a robot drives smoothly, so over three consecutive frames the camera's
lateral position, its viewing direction and its roll change at a steady rate. Each frame's
own matches locate it anew (its position and tilts against the wall), with an error of its
own; a robust (Cauchy) prior on the second differences of those quantities
(``smooth_*`` in :class:`ChainConfig`) averages that error over neighbouring frames, and
lets a jolt (a second difference of several ``σ``) go. Its residuals are multiplied by the
matches' residual noise (re-estimated every round), so that matches in mm and the prior in
``σ`` add up to a posterior. It leaves the path's distance along the pipe alone: the
odometer-triggered steps vary by a few per cent, more than the matches' error.

Long chains: where the last round's Gauss–Newton solve (see the robust loss below) does
not converge within ``max_steps``, a second solve finishes it with every step refined
towards the exact Newton step (``JᵀJ`` plus the residuals' second-order term) by a few
conjugate-gradient iterations preconditioned by the block Cholesky factor, with exact
Hessian-vector products from forward-mode autodiff of the closed-form gradient
(:func:`hessian_product`).

Robust loss: iteratively reweighted least squares in an outer loop. Each round fixes the
per-match weights from the residual norms at the current solution (Cauchy, or Huber, at a
scale annealed geometrically from ``initial_scale_mm`` to ``robust_scale_mm``) and runs one
optimistix Gauss-Newton solve with them. Fixed weights inside a solve keep it a plain
least-squares problem (quadratic convergence, a clean termination test); the annealing
lets the first round accept inliers that are still millimetres off from a rough start. Only
the last round is solved to full tolerance: the earlier ones merely set the next round's
weights (``early_tolerance``).

Weak pairs (fewer than ``min_inliers`` inliers: a dark, blurred or missing frame) would leave
the relative pose of their two frames (at least its z shift and roll) undetermined. A
first-difference prior ``w_k · s ⊙ (y[k+1] − y[k])`` on every pair keeps the correction of
both frames alike, i.e. it keeps the initial relative pose (from the pair solver or the
odometry's constant-velocity guess); its weight is tiny for good pairs and
``weak_prior_weight`` for weak ones. A still pair (the robot stood: ``solve_chain``'s
``still``) has no matches either, but its two frames are known to share one pose: there the
weight is ``still_prior_weight``, which holds their initial relative pose (the identity,
as :func:`~sewer_jax.tracking.estimate.initial_path` starts them). A tiny Tikhonov term on every
delta keeps the normal equations positive definite whatever the data, so a pair with 0
matches never gives NaN.

The matches' noise is calibrated (``calibrate_noise``): a pair's matches share errors that
their residuals cannot show, so each round compares how far each frame's two pairs put it
apart with what their residual noise predicts (:func:`frame_disagreement`), and weighs the
motion prior and scales the covariances by the ratio (:func:`noise_inflation`).
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from sewer_jax.geometry import Pose, ray_cylinder_xy, skew, small_angle_rotation
from sewer_jax.tracking.residuals import FREE, GAUGED, apply_delta, gauge_delta, to_spec_gauge

_SAFE_RAY = (1.0, 0.0, 0.0)  # padded rays: sideways meets the wall from anywhere inside (one
#                            along the axis never does from a camera with R = I: inf, NaN)
_COLOURS = 2                 # frames k mod 2: neighbours differ, so one JVP per colour suffices


# ---------------------------------------------------------------------- configuration
@dataclasses.dataclass(frozen=True)
class ChainConfig:
    """How :func:`solve_chain` solves (hashable: it is a static argument of the jitted parts).

    Attributes:
        max_steps: Gauss-Newton steps per reweighting round (it converges in 3–5 from a
            pair-solver start; the cap only guards against a bad start).
        rtol, atol: optimistix's Cauchy termination on the deltas (rad, m) and the residuals
            (mm): stop when both change by less than ``atol + rtol·|value|``, element by
            element, summarised by ``norm``. 1e-5 (10 µm, 10 µrad) converges at K = 1000 to
            the same poses (to 1 µm) as 1e-10, which never terminated there.
        norm: how the element ratios are summarised: ``"rms"`` (default) or ``"max"``. Over
            ~600k residuals some element always moves more than the rest: at K = 1000 the
            max norm stops after 13 steps, the RMS after 10, 0.8 µm from a 35-step reference.
        loss: ``"cauchy"`` (outliers get almost no say: their influence falls like 1/r),
            ``"huber"`` (bounded but non-vanishing influence) or ``"none"``.
        robust_scale_mm: the robust loss's scale in the last round: about 2–3× the residual
            noise of an inlier (0.3 px ≈ 0.1–0.3 mm on the wall).
        initial_scale_mm: its scale in the first round: the error of the starting poses, so
            that matches a rough start puts millimetres off still count as inliers.
        rounds: reweighting rounds (each is one Gauss-Newton solve).
        inlier_factor: a match is an inlier when its residual is below
            ``inlier_factor × scale`` (with ``loss="none"``: every masked match); inliers are
            counted for the weak-pair test and the quality report.
        min_inliers: a pair with fewer inliers is weak: its frames get the strong prior and
            are flagged.
        step_prior_weight: weight of the first-difference prior on every pair (keeps the
            initial relative pose; tiny, so good data is not biased).
        weak_prior_weight: the same prior's weight on weak pairs (one millimetre of wall
            motion costs as much as a residual of this many millimetres).
        still_prior_weight: the same prior's weight on still pairs (``solve_chain``'s
            ``still``: the robot stood, both frames show the wall from one place, and their
            matches say nothing of where that is): it holds their initial relative pose
            (start them at one pose), so the pairs before and after both locate them.
        bridge_sigma_mm: the standard deviation of a weak pair's relative pose (the guess
            its prior holds; mm of wall motion per component) in the reported covariance.
            The prior's weight is a device of the solve; as a measurement it would claim
            the matches' precision for an odometer's guess.
        tikhonov_weight: weight of a pull of every delta towards 0 (keeps ``JᵀJ`` positive
            definite whatever the data; tiny).
        jacobian: how each Gauss–Newton step gets ``JᵀJ``: ``"closed-form"``
            (:class:`ChainGaussNewton`, the match Jacobians written out) or
            ``"coloured-jvp"`` (``optx.GaussNewton`` with the lineax solver
            :class:`BlockTridiagonalNormalCholesky`, which recovers them from 12 JVPs of any
            residual function of the chain's layout; slower, kept as the generic reference).
        newton_iterations: conjugate-gradient iterations refining each step towards the
            exact Newton step (:func:`newton_cg`) in the solve that finishes the last round
            when its Gauss–Newton solve did not converge within ``max_steps``; 0:
            Gauss–Newton only.
            On long chains the residuals' second-order term, which Gauss–Newton drops, is
            not small against the weakest modes (the drifts of roll and distance): at
            K = 5000 Gauss–Newton alone still moved 2–4 % a step after 20 steps and stopped
            150 µm from the optimum. Short chains converge before, so the refinement (and its
            compilation) is never needed there. Closed-form Jacobians only.
        smooth_lateral_mm, smooth_tilt_deg, smooth_roll_deg: the motion prior's ``σ`` for
            the second difference over three frames of the camera's lateral position (x, y,
            mm), of its viewing direction (its x and y components, degrees) and of its roll
            (degrees); 0 switches that part off. The prior is weighed against the matches
            by their own residual noise, so the sum is a posterior and noise-free matches
            leave it no say. The defaults are what the synthetic robot drives show between
            frames 5 cm apart (median second differences 0.07–0.19 mm, 0.02–0.08°,
            0.01–0.05°; :func:`~sewer_jax.tracking.estimate.stage_configs` scales them
            with the spacing squared).
        smooth_outlier_sigma: the prior's Cauchy scale, in ``σ``: a second difference well
            beyond it (a jolt, a joint's step) pulls the neighbours little.
        calibrate_noise: weigh the matches by their effective noise, not their residual
            noise alone. Errors shared by the matches of a pair (the images' biases: flash
            highlights, bump shading, JPEG) do not average out over its matches, so the
            residual noise overstates what a pair knows. Each inner frame's tilts and
            lateral position are determined twice, by its pair before and its pair after
            (independent matches): the median of their disagreement's χ² (4 degrees of
            freedom, predicted from the residual noise) over its expected median gives a
            variance inflation ``λ ≥ 1`` (:func:`noise_inflation`). The motion prior is then
            weighed against matches of noise ``σ̂·√λ`` and the covariances scaled by ``λ``;
            with the prior off the poses are unchanged. White match noise gives ``λ ≈ 1``.
        early_tolerance: the factor on ``rtol`` and ``atol`` in the rounds before the last.
            Their solution only sets the next round's robust weights, so they stop sooner
            and Newton–CG does not finish them. At 10 (200 matches a pair, 0.5 px noise): at
            K = 1000 the robust default takes 18 steps instead of 26, 0.04 µm from solving
            every round to full tolerance; with 10 % outliers 27 instead of 62 (2.9 µm); at
            K = 5000 38 instead of 83 (14 µm), where the poses' σ is 60–80 µm. 1: every
            round to full tolerance.
    """

    max_steps: int = 20
    rtol: float = 1e-5
    atol: float = 1e-5
    norm: Literal["rms", "max"] = "rms"
    loss: Literal["cauchy", "huber", "none"] = "cauchy"
    robust_scale_mm: float = 1.0
    initial_scale_mm: float = 10.0
    rounds: int = 4
    inlier_factor: float = 3.0
    min_inliers: int = 12
    step_prior_weight: float = 1e-3
    weak_prior_weight: float = 1.0
    still_prior_weight: float = 100.0
    bridge_sigma_mm: float = 10.0
    tikhonov_weight: float = 1e-4
    jacobian: Literal["closed-form", "coloured-jvp"] = "closed-form"
    newton_iterations: int = 3
    smooth_lateral_mm: float = 0.1
    smooth_tilt_deg: float = 0.04
    smooth_roll_deg: float = 0.02
    smooth_outlier_sigma: float = 3.0
    calibrate_noise: bool = True
    early_tolerance: float = 10.0

    def validate(self) -> None:
        if self.jacobian not in ("closed-form", "coloured-jvp"):
            raise ValueError(f"jacobian must be 'closed-form' or 'coloured-jvp', got {self.jacobian!r}")
        if self.loss not in ("cauchy", "huber", "none"):
            raise ValueError(f"loss must be 'cauchy', 'huber' or 'none', got {self.loss!r}")
        if self.norm not in _NORMS:
            raise ValueError(f"norm must be 'rms' or 'max', got {self.norm!r}")
        if self.rounds < 1 or self.max_steps < 1:
            raise ValueError("rounds and max_steps must be at least 1")
        if not (self.robust_scale_mm > 0 and self.initial_scale_mm > 0):
            raise ValueError("robust_scale_mm and initial_scale_mm must be positive")
        if not self.early_tolerance >= 1.0:
            raise ValueError(f"early_tolerance must be at least 1 (a factor on rtol and atol), "
                             f"got {self.early_tolerance}")
        if self.newton_iterations < 0:
            raise ValueError(f"newton_iterations must be at least 0, got {self.newton_iterations}")
        if min(self.step_prior_weight, self.weak_prior_weight, self.still_prior_weight,
               self.tikhonov_weight) < 0:
            raise ValueError("prior weights must not be negative")
        if not self.bridge_sigma_mm > 0:
            raise ValueError(f"bridge_sigma_mm must be positive, got {self.bridge_sigma_mm}")
        if min(self.smooth_lateral_mm, self.smooth_tilt_deg, self.smooth_roll_deg) < 0:
            raise ValueError("the motion prior's sigmas must not be negative (0: off)")
        if not self.smooth_outlier_sigma > 0:
            raise ValueError("smooth_outlier_sigma must be positive, "
                             f"got {self.smooth_outlier_sigma}")
        if self.smoothed and self.jacobian != "closed-form":
            raise ValueError("the motion prior (smooth_*) needs jacobian='closed-form': the "
                             "coloured-JVP route solves tridiagonal chains only")

    @property
    def smoothed(self) -> bool:
        """Whether any part of the motion prior is on."""
        return max(self.smooth_lateral_mm, self.smooth_tilt_deg, self.smooth_roll_deg) > 0

    def without_motion_prior(self) -> "ChainConfig":
        """The same settings for the paper's objective: the matches alone."""
        return dataclasses.replace(self, smooth_lateral_mm=0.0, smooth_tilt_deg=0.0,
                                   smooth_roll_deg=0.0)

    def smooth_scale(self) -> np.ndarray:
        """``1/σ`` of each smoothed quantity (x, y, view x, view y, roll); 0 where off."""
        sigmas = [self.smooth_lateral_mm] * 2 + [self.smooth_tilt_deg] * 2 + [self.smooth_roll_deg]
        return np.array([1.0 / s if s > 0 else 0.0 for s in sigmas])

    def scales_mm(self) -> list[float]:
        """The robust scale of each round: geometric from ``initial`` to ``robust``."""
        if self.rounds == 1:
            return [self.robust_scale_mm]
        ratio = self.robust_scale_mm / self.initial_scale_mm
        return [self.initial_scale_mm * ratio ** (r / (self.rounds - 1)) for r in range(self.rounds)]


@dataclasses.dataclass(frozen=True)
class ChainResult:
    """The refined chain (NumPy arrays, float64).

    Attributes:
        poses: camera-to-world poses ``[K]`` in the SPEC §1 gauge.
        inliers: inlier matches touching each frame ``[K]`` (both its pairs).
        pair_inliers: inlier matches of each pair ``[K−1]``.
        rms_mm: RMS distance between the wall points of the inliers touching each frame
            ``[K]``, mm (NaN: none), like :attr:`PairResult.rms_mm`.
        covariance: marginal covariance ``[K, 6, 6]`` of each frame's delta
            ``(αx, αy, αz, Δtx, Δty, Δtz)`` (rad, m) in the SPEC gauge: the diagonal blocks of
            ``σ̂² (JᵀJ)⁻¹``; frame 0's ``αz``, ``Δtz`` rows are 0 (fixed by the gauge).
        sigma: ``sqrt`` of the covariance diagonal ``[K, 6]`` (rad, m).
        sigma0_mm: the estimated standard deviation σ̂ of a residual component along the
            wall (two a match), mm.
        noise_inflation: the variance inflation ``λ`` of the matches (1 when
            ``calibrate_noise`` is off or too few frames have two good pairs); the
            covariance is ``λ σ̂²`` times the normal equations' inverse.
        weak: frames touching a weak pair ``[K]`` (too few inliers, not still: their pose
            leans on the prior).
        iterations: Gauss-Newton steps over all rounds.
        cost: the final objective ``½‖r‖²`` (weighted residuals and priors, mm²).
        converged: whether the last round's solve met its tolerance (the earlier rounds,
            which set its weights, stop at ``early_tolerance`` times it and are not asked
            to).
    """

    poses: Pose
    inliers: np.ndarray
    pair_inliers: np.ndarray
    rms_mm: np.ndarray
    covariance: np.ndarray
    sigma: np.ndarray
    sigma0_mm: float
    noise_inflation: float
    weak: np.ndarray
    iterations: int
    cost: float
    converged: bool


# ---------------------------------------------------------------------- the residuals
class ChainProblem(NamedTuple):
    """Everything the residual function needs besides the deltas (a pytree of arrays)."""

    initial: Pose           # [K]
    rays_a: jax.Array       # [3, K−1, M]: coordinate-major, so every array below is [K−1, M]
    rays_b: jax.Array       # [3, K−1, M]
    sqrt_weight: jax.Array  # [K−1, M]: mask × √(robust weight)
    step_weight: jax.Array  # [K−1]: first-difference prior weight per pair
    tikhonov: jax.Array     # scalar
    radius: jax.Array       # scalar, metres
    # The motion prior, None when it is off (then the residuals have no smooth leaf):
    smooth_scale: jax.Array | None = None   # [5]: 1/σ per smoothed quantity (0: that one off)
    smooth_weight: jax.Array | None = None  # [K−2]: matches' noise (mm) × √(robust weight)
    noise_inflation: jax.Array | None = None  # scalar λ (see ChainConfig.calibrate_noise)
    still: jax.Array | None = None  # [K−1]: 1 for a still pair (see solve_chain)


def free_mask(count: int, dtype=jnp.float64) -> jax.Array:
    """``[K, 6]`` ones, except frame 0's gauge-fixed slots (``αz``, ``Δtz``): 0."""
    return jnp.ones((count, FREE), dtype).at[0].set(gauge_delta(jnp.ones(GAUGED, dtype)))


def _prior_scale(radius: jax.Array) -> jax.Array:
    """Deltas (rad, m) → millimetres of wall motion, so priors and matches share a unit."""
    r_mm = 1000.0 * radius
    return jnp.stack([r_mm, r_mm, r_mm, 1000.0, 1000.0, 1000.0])


def gauged_poses(y: jax.Array, initial: Pose) -> Pose:
    """The poses the unknowns ``y[K, 6]`` stand for (frame 0's gauge slots ignored)."""
    return apply_delta(initial, y * free_mask(y.shape[0], y.dtype))


def _wall_hits(R: jax.Array, t: jax.Array, rays: jax.Array, radius
               ) -> tuple[list[jax.Array], jax.Array, list[jax.Array]]:
    """Directions ``d = R·ray``, distances ``λ`` and wall points ``p = t + λ d`` of the rays
    ``[3, K, M]`` of frames ``(R [K, 3, 3], t [K, 3])``, each coordinate an array ``[K, M]``.
    Written per coordinate: XLA:CPU runs these tiny 3 × 3 products as fused loops, where a
    trailing axis of 3 (or einsums over it) would not vectorise."""
    d = _rotated(R, rays)
    lam = ray_cylinder_xy(t[:, 0, None], t[:, 1, None], d[0], d[1], radius)
    return d, lam, [t[:, a, None] + lam * d[a] for a in range(3)]


def _rotated(matrix: jax.Array, rays: jax.Array) -> list[jax.Array]:
    """``matrix [K, 3, 3]`` applied to every ray ``[3, K, M]`` → 3 arrays ``[K, M]``."""
    return [sum(matrix[:, a, b, None] * rays[b] for b in range(3)) for a in range(3)]


def pair_residuals(y: jax.Array, problem: ChainProblem) -> jax.Array:
    """Unweighted match residuals ``[3, K−1, M]`` in mm at the deltas ``y`` (the
    :func:`~sewer_jax.tracking.residuals.match_residuals` of every pair)."""
    poses = gauged_poses(y, problem.initial)
    _, _, p_a = _wall_hits(poses.R[:-1], poses.t[:-1], problem.rays_a, problem.radius)
    _, _, p_b = _wall_hits(poses.R[1:], poses.t[1:], problem.rays_b, problem.radius)
    return 1000.0 * (jnp.stack(p_a) - jnp.stack(p_b))


class WallBasis(NamedTuple):
    """A basis of the match Jacobian at one frame's wall hits, weighted, in each hit's
    tangent plane (:func:`_wall_hit_basis`).

    ``columns[c] = (along, around)``: ``w · P v_c`` for the six wall motions ``v_c`` =
    ``e_x × p̃``, ``e_y × p̃``, ``e_z × p̃`` (turns about the world axes through the pair's
    reference point on the axis, ``p̃`` the hit relative to it), ``e_x``, ``e_y``, ``e_z``
    (shifts), as components along the pipe axis ``e_z`` and around it ``e_θ = (−p_y, p_x,
    0) / r``; ``None`` where a component is exactly 0: ``e_z × p̃ = r e_θ`` and ``e_z`` lie
    in the tangent plane already. ``around``: ``e_θ``'s ``(x, y)`` (0 where the ray misses
    the wall). Arrays ``[K, M]``.
    """

    columns: list[list[jax.Array | None]]
    around: list[jax.Array]


def _wall_hit_basis(R: jax.Array, t: jax.Array, rays: jax.Array, radius, z_ref: jax.Array,
                    weight: jax.Array) -> WallBasis:
    """The :class:`WallBasis` of the rays ``[3, K, M]`` of frames ``(R [K, 3, 3], t [K,
    3])``, relative to the points ``(0, 0, z_ref [K])`` on the axis, weighted by ``weight
    [K, M]`` (and 0 where a ray misses the wall).

    ``p = t + λ d`` with ``d = R·ray`` and ``λ`` such that ``p`` lies on the cylinder; moving
    ``t`` or turning ``d`` slides ``p`` along the wall: ``dp = P (dt + λ dd)`` with the
    oblique projection ``P v = v − d (n·v) / (n·d)`` onto the wall's tangent plane along the
    ray (``n = (p_x, p_y, 0)`` the wall normal), from differentiating ``|p_xy|² = r²``. A turn
    ``dd = ω × d`` of the camera moves the hit by ``P(ω × (p − t))``, which is the turn's
    ``P(ω × p̃)`` less the shift ``P(ω × t̃)``: so six columns per hit, none of them needing
    the frame's rotation derivatives, span every frame's six (:func:`_basis_to_deltas`).
    """
    d, lam, p = _wall_hits(R, t, rays, radius)
    n_dot_d = p[0] * d[0] + p[1] * d[1]
    # A ray along the axis never meets the wall (λ = inf): no derivative, rather than NaN.
    meets = jnp.isfinite(lam) & (jnp.abs(n_dot_d) > 1e-12)
    per_n_dot_d = jnp.where(meets, 1.0 / jnp.where(meets, n_dot_d, 1.0), 0.0)
    lam = jnp.where(meets, lam, 0.0)
    x, y = (t[:, a, None] + lam * d[a] for a in range(2))
    z = (t[:, 2] - z_ref)[:, None] + lam * d[2]  # from the reference: centimetres, not metres
    weight = weight * meets
    inside = meets.astype(lam.dtype) / radius
    around = [-y * inside, x * inside]
    slide_along = d[2] * per_n_dot_d                                   # e_z · d / (n·d)
    slide_around = (around[0] * d[0] + around[1] * d[1]) * per_n_dot_d  # e_θ · d / (n·d)

    def slide(n_dot_v, around_dot_v, along_v):  # w · P v in (e_z, e_θ)
        return [weight * (along_v - slide_along * n_dot_v),
                weight * (around_dot_v - slide_around * n_dot_v)]

    columns = [slide(-y * z, -around[1] * z, y),   # e_x × p̃ = (0, −p̃_z, p_y)
               slide(x * z, around[0] * z, -x),    # e_y × p̃ = (p̃_z, 0, −p_x)
               [None, radius * weight],            # e_z × p̃ = r e_θ
               slide(x, around[0], 0.0), slide(y, around[1], 0.0),
               [weight, None]]                     # e_z
    return WallBasis(columns, around)


def _rotation_generators(alpha: jax.Array) -> jax.Array:
    """``[K, 3, 3]``: column ``j`` is the axis ``w_j`` of ``∂S/∂α_j = [w_j]× S`` for the
    rotation update ``S = small_angle_rotation(α)`` of every frame (a rotation's derivative
    is a turn of it, so ``∂S/∂α_j Sᵀ`` is skew-symmetric)."""
    turn = jnp.einsum("kabj,kcb->kjac", jax.vmap(jax.jacfwd(small_angle_rotation))(alpha),
                      small_angle_rotation(alpha))
    return 0.5 * jnp.stack([turn[..., 2, 1] - turn[..., 1, 2], turn[..., 0, 2] - turn[..., 2, 0],
                            turn[..., 1, 0] - turn[..., 0, 1]], axis=-2)


def _basis_to_deltas(alpha: jax.Array, t: jax.Array, z_ref: jax.Array) -> jax.Array:
    """``T [K, 6, 6]`` with a frame's match Jacobian ``∂p/∂delta = B T`` for the
    :class:`WallBasis` ``B`` relative to ``(0, 0, z_ref)``, at the deltas' rotations
    ``alpha [K, 3]`` and the frames' positions ``t [K, 3]``.

    With ``∂R/∂α_j = [w_j]× R`` (:func:`_rotation_generators`, ``W = [w_j]``) the hit moves by
    ``P(w_j × (p̃ − t̃))``, ``t̃ = t − z_ref e_z``: ``Σ_c W_cj`` turn ``c`` plus ``([t̃]× W)_cj``
    shift ``c``; a shift ``j`` is shift ``j``. So ``T = [[W, 0], [[t̃]× W, I]]``.
    """
    generators = _rotation_generators(alpha)
    shifted = t.at[:, 2].add(-z_ref)
    top = jnp.concatenate([generators, jnp.zeros_like(generators)], axis=-1)
    bottom = jnp.concatenate([skew(shifted) @ generators,
                              jnp.broadcast_to(jnp.eye(3, dtype=t.dtype), generators.shape)],
                             axis=-1)
    return jnp.concatenate([top, bottom], axis=-2)


def match_basis(y: jax.Array, problem: ChainProblem
                ) -> tuple[tuple[WallBasis, WallBasis], jax.Array]:
    """The :class:`WallBasis` of every match's ray in frame ``k`` and in frame ``k+1``
    (weighted ``1000 · sqrt_weight``: m → mm; frame ``k+1``'s negated, as its hit enters the
    residual ``p_k − p_{k+1}``), relative to frame ``k``'s initial position along the axis,
    and ``T [K−1, 12, 12]``, block-diagonal, turning the basis into the pair's Jacobian
    columns ``∂(p_k − p_{k+1}) / ∂(delta_k, delta_{k+1})`` (gauge slots not yet zeroed)."""
    free = free_mask(y.shape[0], y.dtype)
    poses = gauged_poses(y, problem.initial)
    alpha = y[:, :3] * free[:, :3]
    z_ref = problem.initial.t[:-1, 2]
    weight = 1000.0 * problem.sqrt_weight
    sides = (_wall_hit_basis(poses.R[:-1], poses.t[:-1], problem.rays_a, problem.radius, z_ref,
                             weight),
             _wall_hit_basis(poses.R[1:], poses.t[1:], problem.rays_b, problem.radius, z_ref,
                             -weight))
    to_a = _basis_to_deltas(alpha[:-1], poses.t[:-1], z_ref)
    to_b = _basis_to_deltas(alpha[1:], poses.t[1:], z_ref)
    zero = jnp.zeros_like(to_a)
    transform = jnp.concatenate([jnp.concatenate([to_a, zero], axis=-1),
                                 jnp.concatenate([zero, to_b], axis=-1)], axis=-2)
    return sides, transform


_ROLL = 4  # the smoothed quantities: x, y (mm), view x, view y, roll (degrees)


def _smoothed_quantities(d: jax.Array, pose: Pose) -> jax.Array:
    """What the motion prior keeps smooth, for one frame at delta ``d`` from ``pose``:
    lateral position x, y (mm), the viewing direction's x, y components and the roll
    (degrees) ``[5]``."""
    moved = apply_delta(pose, d)
    view = moved.R[:, 2]
    roll = jnp.arctan2(moved.R[1, 0], moved.R[0, 0])
    return jnp.stack([1000.0 * moved.t[0], 1000.0 * moved.t[1], jnp.degrees(view[0]),
                      jnp.degrees(view[1]), jnp.degrees(roll)])


def _second_differences(quantities: jax.Array) -> jax.Array:
    """``q[k] − 2 q[k+1] + q[k+2]`` ``[K−2, 5]``, the roll's steps wrapped to ±180°."""
    steps = quantities[1:] - quantities[:-1]
    steps = steps.at[:, _ROLL].set((steps[:, _ROLL] + 180.0) % 360.0 - 180.0)
    return steps[1:] - steps[:-1]


def smooth_residuals(y: jax.Array, problem: ChainProblem) -> jax.Array:
    """The motion prior's weighted residuals ``[K−2, 5]``: each frame triple's second
    differences in ``σ``, times its ``smooth_weight`` (so in mm, like the matches')."""
    d = y * free_mask(y.shape[0], y.dtype)
    quantities = jax.vmap(_smoothed_quantities)(d, problem.initial)
    return problem.smooth_weight[:, None] * problem.smooth_scale * _second_differences(quantities)


def chain_residuals(y: jax.Array, problem: ChainProblem) -> tuple[jax.Array, ...]:
    """The weighted residual vector optimistix minimises, in the layout the solver expects.

    Returns ``(pair [K−1, 3M + 6], frame [K, 6])``: per pair its weighted match residuals
    (coordinate-major: the M x, then the M y, then the M z components) and its
    first-difference prior, per frame its Tikhonov term (all in mm); with the motion prior
    on, a third leaf ``smooth [K−2, 5]`` (:func:`smooth_residuals`).
    """
    d = y * free_mask(y.shape[0], y.dtype)
    scale = _prior_scale(problem.radius)
    matches = pair_residuals(y, problem) * problem.sqrt_weight
    step = problem.step_weight[:, None] * scale * (d[1:] - d[:-1])
    pair = jnp.concatenate([*matches, step], axis=1)
    frame = problem.tikhonov * scale * d
    if problem.smooth_scale is None:
        return pair, frame
    return pair, frame, smooth_residuals(y, problem)


# ---------------------------------------------------------------------- the linear solver
class NormalBlocks(eqx.Module):
    """The chain's Jacobian blocks, transposed: ``JaT[k] = (∂pair_k/∂y_k)ᵀ [6, P]``,
    ``JbT[k] = (∂pair_k/∂y_{k+1})ᵀ``, ``DT[k] = (∂frame_k/∂y_k)ᵀ [6, Q]``."""

    JaT: jax.Array
    JbT: jax.Array
    DT: jax.Array


def jacobian_blocks(operator: lx.AbstractLinearOperator) -> NormalBlocks:
    """Recover every Jacobian block of a chain operator from 12 coloured JVPs.

    Tangent ``(c, j)`` is parameter ``j`` of every frame ``k`` with ``k mod 2 = c``. A pair
    row ``k`` sees exactly one frame of each colour (``k`` and ``k+1``), a frame row only its
    own, so each JVP's output row holds one Jacobian column of one block, exactly.
    """
    count = operator.in_structure().shape[0]
    dtype = operator.in_structure().dtype
    colour = jnp.arange(count) % _COLOURS
    tangents = (colour[None, None, :, None] == jnp.arange(_COLOURS)[:, None, None, None]) \
        & (jnp.arange(FREE)[None, :, None, None] == jnp.arange(FREE)[None, None, None, :])
    tangents = tangents.astype(dtype).reshape(_COLOURS * FREE, count, FREE)
    pair, frame = jax.vmap(operator.mv)(tangents)
    pair = pair.reshape(_COLOURS, FREE, *pair.shape[1:])     # [2, 6, K−1, P]
    frame = frame.reshape(_COLOURS, FREE, *frame.shape[1:])  # [2, 6, K, Q]
    k_pair = jnp.arange(count - 1)
    return NormalBlocks(JaT=pair[k_pair % _COLOURS, :, k_pair, :],
                        JbT=pair[(k_pair + 1) % _COLOURS, :, k_pair, :],
                        DT=frame[colour, :, jnp.arange(count), :])


@jax.custom_jvp
def _sum_over_matches(terms: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
    """Each ``[K, M]`` term summed over its last axis, all in one variadic reduction.

    The sum is linear, so its JVP is the same reduction of the tangents (declared here:
    JAX's generic JVP of a variadic ``lax.reduce`` builds a pairwise tree of full-size
    intermediates, which made the Hessian-vector product 3× slower than autodiff's).
    """
    return jax.lax.reduce(terms, tuple(jnp.zeros((), t.dtype) for t in terms),
                          lambda a, b: tuple(x + z for x, z in zip(a, b)), (terms[0].ndim - 1,))


@_sum_over_matches.defjvp
def _sum_over_matches_jvp(primals, tangents):
    return _sum_over_matches(*primals), _sum_over_matches(*tangents)


def _dot(u: list[jax.Array | None], v: list[jax.Array | None]) -> jax.Array | None:
    """``u·v`` of two ``(along, around)`` pairs whose components may be ``None`` (exactly 0);
    ``None`` when every product is."""
    products = [a * b for a, b in zip(u, v) if a is not None and b is not None]
    return sum(products[1:], products[0]) if products else None


def _match_sums(columns_a: list[list[jax.Array | None]], columns_b: list[list[jax.Array | None]],
                around_a: list[jax.Array], around_b: list[jax.Array], residual: list[jax.Array],
                *, gram: bool = True) -> tuple[jax.Array | None, jax.Array]:
    """``Σ_m u_i·u_j`` → ``[K, I, I]`` and ``Σ_m u_i·r`` → ``[K, I]`` for the columns ``u_i``,
    first frame ``k``'s (``columns_a``, in its wall hits' tangent planes, whose ``e_θ`` is
    ``around_a``), then frame ``k+1``'s (``columns_b``, ``around_b``), each ``(along,
    around)`` (a component ``None`` is exactly 0), and the residual's coordinates ``r = (x,
    y, z)`` (arrays ``[K, M]``); with ``gram=False`` only the second (the first is ``None``).

    The two frames' hits of a match are different points, so their tangent planes share
    ``e_z`` but not ``e_θ``: ``u_a·u_b = along_a along_b + around_a around_b (e_θa·e_θb)``
    and ``u·r = along r_z + around (e_θ·r)``, exactly.

    All sums are one variadic reduction: XLA:CPU emits it as a single loop over the matches
    with every accumulator in it, so each input is read once (and the columns' computation
    fuses into that loop). Written as separate reductions, every sum re-read two columns
    from memory (≈ 750 MB a step at K = 1000, 5× slower); stacked into one array for a
    batched matrix product, the interleaving copy cost more than the product saved. The
    loop is scalar (XLA:CPU keeps the order of a floating-point sum, so it does not
    vectorise a reduction), and its time follows its multiplications: products with a
    component that is exactly 0 are left out, not multiplied by a zero array.
    """
    cross = around_a[0] * around_b[0] + around_a[1] * around_b[1]  # e_θa · e_θb
    seen_from_a = [[along, None if around is None else cross * around]
                   for along, around in columns_b]
    columns = columns_a + columns_b
    first = len(columns_a)
    size = len(columns)
    projected_residual = [[residual[2], around[0] * residual[0] + around[1] * residual[1]]
                          for around in (around_a, around_b)]
    partner = lambda i, j: seen_from_a[j - first] if i < first <= j else columns[j]  # noqa: E731
    upper = [(i, j) for i in range(size) for j in range(i, size)] if gram else []
    products = {(i, j): _dot(columns[i], partner(i, j)) for i, j in upper}
    upper = [key for key in upper if products[key] is not None]
    terms = [products[key] for key in upper] \
        + [_dot(u, projected_residual[i >= first]) for i, u in enumerate(columns)]
    sums = _sum_over_matches(tuple(terms))
    projected = jnp.stack(sums[len(upper):], axis=-1)
    if not gram:
        return None, projected
    entries = dict(zip(upper, sums))
    zero = jnp.zeros_like(projected[..., 0])
    return jnp.stack([jnp.stack([entries.get((min(i, j), max(i, j)), zero) for j in range(size)],
                                axis=-1) for i in range(size)], axis=-2), projected


def pair_normal(y: jax.Array, problem: ChainProblem, residual: list[jax.Array], *,
                gram: bool = True) -> tuple[jax.Array | None, jax.Array]:
    """Every pair's ``JᵀJ`` ``[K−1, 12, 12]`` and ``Jᵀr`` ``[K−1, 12]`` over its weighted
    matches (frame ``k``'s deltas, then frame ``k+1``'s; gauge slots not zeroed), for the
    weighted residual coordinates ``residual`` (3 × ``[K−1, M]``); with ``gram=False`` the
    first is ``None``.

    The sums run over the matches' basis (:func:`match_basis`) and become the deltas' after
    it, ``Tᵀ (Σ b bᵀ) T`` and ``Tᵀ Σ b r``: per match, two of the twelve columns are
    constant in the tangent plane, and none needs the frames' rotation derivatives.
    """
    (side_a, side_b), transform = match_basis(y, problem)
    products, projected = _match_sums(side_a.columns, side_b.columns, side_a.around,
                                      side_b.around, residual, gram=gram)
    projected = jnp.einsum("kbi,kb->ki", transform, projected)
    if not gram:
        return None, projected
    return jnp.einsum("kbi,kbc,kcj->kij", transform, products, transform), projected


def closed_form_normal(y: jax.Array, problem: ChainProblem, residuals, pair_sums=None
                       ) -> tuple[jax.Array, jax.Array, jax.Array | None, jax.Array]:
    """``JᵀJ`` — its diagonal ``[K, 6, 6]``, first ``[K−1, 6, 6]`` and second
    ``[K−2, 6, 6]`` super-diagonal blocks (the last from the motion prior; None without it),
    gauge-fixed as by :func:`normal_equations` — and ``Jᵀr`` ``[K, 6]`` of
    :func:`chain_residuals` at ``y`` with residuals ``r``, from the closed-form match
    Jacobians (:func:`pair_normal`), never from JVPs (each of the 12 would be a multiply-add
    pass over every match for one column per pair). ``pair_sums``: :func:`pair_normal`'s
    output for these ``y``, ``problem`` and residuals, when already at hand."""
    return _assemble(y, problem, residuals, gram=True, pair_sums=pair_sums)


def chain_gradient(y: jax.Array, problem: ChainProblem) -> jax.Array:
    """``∇(½‖r‖²) = Jᵀr`` ``[K, 6]`` of :func:`chain_residuals` at ``y`` (gauge slots 0), in
    closed form. Its forward-mode derivative is the exact Hessian-vector product
    (:func:`hessian_product`)."""
    return _assemble(y, problem, chain_residuals(y, problem), gram=False)[3]


def hessian_product(y: jax.Array, problem: ChainProblem, v: jax.Array) -> jax.Array:
    """``∇²(½‖r‖²)·v`` at ``y``: ``JᵀJ v`` plus the residuals' second-order term, which
    Gauss–Newton drops; one JVP of :func:`chain_gradient` (a few passes over the matches,
    where reverse-over-forward through the residuals cost ~15× more at K = 5000)."""
    return jax.jvp(lambda z: chain_gradient(z, problem), (y,), (v,))[1]


_SECOND_DIFFERENCE = (1.0, -2.0, 1.0)  # frames k, k+1, k+2 in q[k] − 2q[k+1] + q[k+2]


def _smooth_jacobians(y: jax.Array, problem: ChainProblem) -> list[jax.Array]:
    """``∂smooth_k/∂y_{k+i}`` ``[K−2, 5, 6]`` for ``i = 0, 1, 2`` (gauge slots zeroed)."""
    free = free_mask(y.shape[0], y.dtype)
    own = jax.vmap(jax.jacfwd(_smoothed_quantities))(y * free, problem.initial) * free[:, None, :]
    rows = problem.smooth_weight[:, None, None] * problem.smooth_scale[None, :, None]
    count = y.shape[0]
    return [c * rows * own[i:count - 2 + i] for i, c in enumerate(_SECOND_DIFFERENCE)]


def weighted_matches(pair: jax.Array) -> list[jax.Array]:
    """The weighted match residuals' coordinates ``3 × [K−1, M]`` (mm) in the ``pair`` leaf
    of :func:`chain_residuals`."""
    return jnp.split(pair[:, :-FREE], 3, axis=1)


def _step_prior_normal(step_weight: jax.Array, scale: jax.Array, free: jax.Array
                       ) -> tuple[jax.Array, jax.Array]:
    """The first-difference prior's share of ``JᵀJ``: its diagonal ``[K, 6, 6]`` and
    super-diagonal ``[K−1, 6, 6]`` blocks for the per-pair weights ``step_weight``."""
    step_sq = (step_weight[:, None] * scale) ** 2                                # [K−1, 6]
    diagonal = jax.vmap(jnp.diag)
    diag = jnp.zeros(free.shape + (FREE,), free.dtype)
    diag = diag.at[:-1].add(diagonal(step_sq * free[:-1])).at[1:].add(diagonal(step_sq * free[1:]))
    return diag, -diagonal(step_sq * free[:-1] * free[1:])


def _assemble(y: jax.Array, problem: ChainProblem, residuals, *, gram: bool, pair_sums=None):
    count = y.shape[0]
    free = free_mask(count, y.dtype)
    scale = _prior_scale(problem.radius)
    pair, frame, *smooth = residuals
    if pair_sums is None:  # [K−1, 12, 12], [K−1, 12]
        pair_sums = pair_normal(y, problem, weighted_matches(pair), gram=gram)
    products, projected = pair_sums
    # The gauge slots' columns are 0: zeroed on the sums, not on every match's columns.
    free_pair = jnp.concatenate([free[:-1], free[1:]], axis=1)                   # [K−1, 12]
    projected = projected * free_pair
    step_r = problem.step_weight[:, None] * scale * pair[:, -FREE:]  # ∂step/∂y_{k+1} · r
    rhs = problem.tikhonov * scale * free * frame
    rhs = rhs.at[:-1].add(projected[:, :FREE] - step_r * free[:-1])
    rhs = rhs.at[1:].add(projected[:, FREE:] + step_r * free[1:])
    smooth_j = _smooth_jacobians(y, problem) if smooth else []
    for i, jac in enumerate(smooth_j):
        rhs = rhs.at[i:count - 2 + i].add(jnp.einsum("kqj,kq->kj", jac, smooth[0]))
    if not gram:
        return None, None, None, rhs
    products = products * free_pair[:, :, None] * free_pair[:, None, :]
    tikhonov_sq = (problem.tikhonov * scale) ** 2 * free                         # [K, 6]
    gram_of = lambda a, b: jnp.einsum("kqi,kqj->kij", a, b)  # noqa: E731
    prior_diag, prior_upper = _step_prior_normal(problem.step_weight, scale, free)
    diag = jax.vmap(jnp.diag)(tikhonov_sq) + prior_diag
    diag = diag.at[:-1].add(products[:, :FREE, :FREE]).at[1:].add(products[:, FREE:, FREE:])
    upper = products[:, :FREE, FREE:] + prior_upper
    upper2 = None
    if smooth_j:
        for i, jac in enumerate(smooth_j):
            diag = diag.at[i:count - 2 + i].add(gram_of(jac, jac))
        upper = upper.at[:count - 2].add(gram_of(smooth_j[0], smooth_j[1]))
        upper = upper.at[1:].add(gram_of(smooth_j[1], smooth_j[2]))
        upper2 = gram_of(smooth_j[0], smooth_j[2])
    diag = diag.at[0].add(jnp.diag(1.0 - free[0]))
    return diag, upper, upper2, rhs


def normal_equations(blocks: NormalBlocks) -> tuple[jax.Array, jax.Array]:
    """Diagonal ``A[K, 6, 6]`` and super-diagonal ``B[K−1, 6, 6]`` blocks of ``JᵀJ``, with
    frame 0's gauge slots made an identity row and column (their update is 0)."""
    gram = lambda x, z: jnp.einsum("kir,kjr->kij", x, z)  # noqa: E731
    diag = gram(blocks.DT, blocks.DT)
    diag = diag.at[:-1].add(gram(blocks.JaT, blocks.JaT)).at[1:].add(gram(blocks.JbT, blocks.JbT))
    free0 = free_mask(1, diag.dtype)[0]
    diag = diag.at[0].set(diag[0] * jnp.outer(free0, free0) + jnp.diag(1.0 - free0))
    upper = gram(blocks.JaT, blocks.JbT)
    upper = upper.at[0].multiply(free0[:, None])
    return diag, upper


class BlockCholesky(eqx.Module):
    """``H = L Lᵀ`` of a block-tridiagonal SPD matrix: ``chol[k] = L_kk`` (lower),
    ``below[k] = L_{k+1,k} = B_kᵀ L_kk⁻ᵀ``; ``upper`` keeps ``B`` for the covariance."""

    chol: jax.Array   # [K, 6, 6]
    below: jax.Array  # [K−1, 6, 6]
    upper: jax.Array  # [K−1, 6, 6]


def _tri_solve(lower: jax.Array, rhs: jax.Array, *, transpose: bool = False) -> jax.Array:
    """``L⁻¹ rhs`` (or ``L⁻ᵀ rhs``) for a lower-triangular block."""
    return jax.scipy.linalg.solve_triangular(lower, rhs, lower=True, trans=1 if transpose else 0)


def block_cholesky(diag: jax.Array, upper: jax.Array) -> BlockCholesky:
    """Factor block by block: ``S_0 = A_0``, ``S_{k+1} = A_{k+1} − L_{k+1,k} L_{k+1,k}ᵀ``."""
    def step(schur, blocks):
        a_next, b = blocks
        l_kk = jnp.linalg.cholesky(schur)
        l_below = _tri_solve(l_kk, b).T  # B_kᵀ L_kk⁻ᵀ
        return a_next - l_below @ l_below.T, (l_kk, l_below)

    last, (chol, below) = jax.lax.scan(step, diag[0], (diag[1:], upper))
    chol = jnp.concatenate([chol, jnp.linalg.cholesky(last)[None]], axis=0)
    return BlockCholesky(chol, below, upper)


def block_solve(factor: BlockCholesky, rhs: jax.Array) -> jax.Array:
    """``H⁻¹ rhs`` for ``rhs[K, 6]``: forward elimination, then back substitution."""
    def forward(prev, blocks):
        l_kk, l_below, g = blocks
        z = _tri_solve(l_kk, g - l_below @ prev)
        return z, z

    first = _tri_solve(factor.chol[0], rhs[0])
    _, rest = jax.lax.scan(forward, first, (factor.chol[1:], factor.below, rhs[1:]))
    z = jnp.concatenate([first[None], rest], axis=0)

    def backward(nxt, blocks):
        l_kk, l_below, zk = blocks
        x = _tri_solve(l_kk, zk - l_below.T @ nxt, transpose=True)
        return x, x

    last = _tri_solve(factor.chol[-1], z[-1], transpose=True)
    _, rest = jax.lax.scan(backward, last, (factor.chol[:-1], factor.below, z[:-1]), reverse=True)
    return jnp.concatenate([rest, last[None]], axis=0)


def marginal_covariance(factor: BlockCholesky) -> jax.Array:
    """Diagonal blocks ``[K, 6, 6]`` of ``H⁻¹`` in O(K): ``Σ_{K−1} = S_{K−1}⁻¹``,
    ``Σ_k = S_k⁻¹ + G_k Σ_{k+1} G_kᵀ`` with ``G_k = S_k⁻¹ B_k`` (the RTS-smoother recursion)."""
    eye = jnp.eye(factor.chol.shape[-1], dtype=factor.chol.dtype)

    def schur_inverse(l_kk):
        inv_l = _tri_solve(l_kk, eye)
        return inv_l.T @ inv_l

    def backward(sigma_next, blocks):
        l_kk, l_below = blocks
        gain = _tri_solve(l_kk, l_below.T, transpose=True)  # L_kk⁻ᵀ L_kk⁻¹ B_k = S_k⁻¹ B_k
        sigma = schur_inverse(l_kk) + gain @ sigma_next @ gain.T
        return sigma, sigma

    last = schur_inverse(factor.chol[-1])
    _, rest = jax.lax.scan(backward, last, (factor.chol[:-1], factor.below), reverse=True)
    return jnp.concatenate([rest, last[None]], axis=0)


class ChainFactor(eqx.Module):
    """Block Cholesky of the chain's ``JᵀJ``: over its frames when it is block tridiagonal;
    block pentadiagonal (the motion prior), over the frames taken two at a time (12 × 12
    blocks, block tridiagonal again), an odd chain padded with one decoupled frame."""

    blocks: BlockCholesky
    count: int = eqx.field(static=True)
    paired: bool = eqx.field(static=True)


def factor_chain(diag: jax.Array, upper: jax.Array, upper2: jax.Array | None = None
                 ) -> ChainFactor:
    """Factor ``JᵀJ`` given its diagonal ``[K, 6, 6]``, first ``[K−1]`` and second ``[K−2]``
    super-diagonal blocks (:func:`closed_form_normal`; None: tridiagonal)."""
    count = diag.shape[0]
    if upper2 is None:
        return ChainFactor(block_cholesky(diag, upper), count, False)
    if count % 2:
        diag = jnp.concatenate([diag, jnp.eye(FREE, dtype=diag.dtype)[None]])
        upper = jnp.concatenate([upper, jnp.zeros_like(diag[:1])])
        upper2 = jnp.concatenate([upper2, jnp.zeros_like(diag[:1])])
    even, odd = diag[0::2], diag[1::2]
    inner = upper[0::2]  # frame 2j ↔ 2j+1
    pair_diag = jnp.block([[even, inner], [jnp.swapaxes(inner, 1, 2), odd]])
    # Pair j ↔ j+1: frames (2j, 2j+1) × (2j+2, 2j+3); frames three apart never meet.
    zero = jnp.zeros_like(upper2[0::2])
    pair_upper = jnp.block([[upper2[0::2], zero], [upper[1::2], upper2[1::2]]])
    return ChainFactor(block_cholesky(pair_diag, pair_upper), count, True)


def chain_solve(factor: ChainFactor, rhs: jax.Array) -> jax.Array:
    """``(JᵀJ)⁻¹ rhs`` for ``rhs[K, 6]``."""
    if not factor.paired:
        return block_solve(factor.blocks, rhs)
    padded = jnp.concatenate([rhs, jnp.zeros((factor.count % 2, FREE), rhs.dtype)])
    solution = block_solve(factor.blocks, padded.reshape(-1, 2 * FREE))
    return solution.reshape(-1, FREE)[:factor.count]


def chain_covariance(factor: ChainFactor) -> jax.Array:
    """Diagonal blocks ``[K, 6, 6]`` of ``(JᵀJ)⁻¹`` (:func:`marginal_covariance`, O(K))."""
    if not factor.paired:
        return marginal_covariance(factor.blocks)
    pairs = marginal_covariance(factor.blocks)
    frames = jnp.stack([pairs[:, :FREE, :FREE], pairs[:, FREE:, FREE:]], axis=1)
    return frames.reshape(-1, FREE, FREE)[:factor.count]


def solve_normal(blocks: NormalBlocks, factor: BlockCholesky, residuals) -> jax.Array:
    """``(JᵀJ)⁻¹ Jᵀ r`` for residuals ``r = (pair [K−1, P], frame [K, Q])``; frame 0's gauge
    slots get 0."""
    pair, frame = residuals
    free = free_mask(blocks.DT.shape[0], blocks.DT.dtype)
    rhs = jnp.einsum("kir,kr->ki", blocks.DT, frame)
    rhs = rhs.at[:-1].add(jnp.einsum("kir,kr->ki", blocks.JaT, pair))
    rhs = rhs.at[1:].add(jnp.einsum("kir,kr->ki", blocks.JbT, pair))
    return block_solve(factor, rhs * free) * free


class _ChainSolverState(eqx.Module):
    blocks: NormalBlocks
    factor: BlockCholesky
    transposed: bool = eqx.field(static=True)


class BlockTridiagonalNormalCholesky(lx.AbstractLinearSolver):
    """Least-squares solve ``min ‖J x − r‖`` of a chain Jacobian through its block-tridiagonal
    normal equations ``JᵀJ x = Jᵀ r`` (block Cholesky, O(K)).

    The operator must map ``y[K, 6]`` to the :func:`chain_residuals` layout. Frame 0's
    gauge slots get a zero update. The normal equations square the condition number; in
    float64, with the Tikhonov term and millimetre-scaled residuals, that is harmless here.
    Transposed (``Jᵀ u = v``, underdetermined) it returns the minimum-norm solution
    ``J (JᵀJ)⁻¹ v``, which is what lineax's transpose rule expects.
    """

    def init(self, operator: lx.AbstractLinearOperator, options: dict[str, Any]) -> _ChainSolverState:
        del options
        blocks = jacobian_blocks(operator)
        return _ChainSolverState(blocks, block_cholesky(*normal_equations(blocks)), False)

    def compute(self, state: _ChainSolverState, vector, options: dict[str, Any]):
        del options
        blocks = state.blocks
        free = free_mask(blocks.DT.shape[0], blocks.DT.dtype)
        if state.transposed:
            x = block_solve(state.factor, vector * free)
            pair = jnp.einsum("kir,ki->kr", blocks.JaT, x[:-1]) \
                + jnp.einsum("kir,ki->kr", blocks.JbT, x[1:])
            return (pair, jnp.einsum("kir,ki->kr", blocks.DT, x)), lx.RESULTS.successful, {}
        return solve_normal(blocks, state.factor, vector), lx.RESULTS.successful, {}

    def transpose(self, state: _ChainSolverState, options: dict[str, Any]):
        return _ChainSolverState(state.blocks, state.factor, not state.transposed), options

    def conj(self, state: _ChainSolverState, options: dict[str, Any]):
        return state, options  # real operators only

    def assume_full_rank(self) -> bool:
        return False  # the gauge columns are zero: the safe answer for lineax's autodiff


def newton_cg(y: jax.Array, problem: ChainProblem, factor: ChainFactor, gradient: jax.Array,
              start: jax.Array, iterations: int) -> jax.Array:
    """Refine ``start`` towards the Newton step ``∇²f⁻¹ ∇f`` (``f = ½‖r‖²``) by at most
    ``iterations`` steps of conjugate gradients, preconditioned by the Gauss–Newton factor.

    The exact Hessian differs from ``JᵀJ`` by the residuals' second-order term; on a long
    chain that term is not small against the weakest modes (the drifts of roll and
    distance), so Gauss–Newton alone converges there by a few per cent a step. With ``JᵀJ``
    as preconditioner the rest of the spectrum is already ~1, and a few iterations fix
    those modes. On negative curvature (far from a minimum) it stops and keeps what it has:
    with ``start`` the Gauss–Newton step, the worst case is that step.
    """
    free = free_mask(y.shape[0], y.dtype)
    product = lambda v: hessian_product(y, problem, v) * free  # noqa: E731
    precondition = lambda v: chain_solve(factor, v) * free      # noqa: E731
    residual = gradient - product(start)
    direction = precondition(residual)
    initial = (0, start, residual, direction, jnp.vdot(residual, direction), jnp.asarray(False))

    def unfinished(carry):
        count, *_, done = carry
        return (count < iterations) & ~done

    def iterate(carry):
        count, x, residual, direction, rz, _ = carry
        curved = product(direction)
        curvature = jnp.vdot(direction, curved)
        done = (curvature <= 0) | (rz <= 0)
        alpha = jnp.where(done, 0.0, rz / jnp.where(done, 1.0, curvature))
        x = x + alpha * direction
        residual = residual - alpha * curved
        z = precondition(residual)
        rz_next = jnp.vdot(residual, z)
        beta = jnp.where(done, 0.0, rz_next / jnp.where(rz > 0, rz, 1.0))
        return count + 1, x, residual, z + beta * direction, rz_next, done

    return jax.lax.while_loop(unfinished, iterate, initial)[1]


class _ChainDescentState(eqx.Module):
    newton: jax.Array
    result: optx.RESULTS
    normal: tuple  # the last query's JᵀJ blocks (closed_form_normal's first 3; upper2 may be None)
    fresh: jax.Array               # no query yet: the first is at the solve's start


class ChainNewtonDescent(optx.AbstractDescent):
    """The Gauss–Newton step of the chain, ``(JᵀJ)⁻¹ Jᵀ r``, with ``JᵀJ`` and ``Jᵀr``
    assembled from closed-form Jacobians (:func:`closed_form_normal`), factored by block
    Cholesky; with ``newton_iterations > 0`` refined towards the exact Newton step
    (:func:`newton_cg`).

    optimistix hands a descent the residuals and a matrix-free Jacobian operator; this one
    uses the residuals and, for the Jacobian, the problem it carries: the chain's structure
    is known, so nothing is recovered from JVPs. ``start_sums``: :func:`pair_normal` at the
    solve's start (the noise calibration has them), taken by the first query instead of
    summing over every match again. The state keeps the last query's blocks of ``JᵀJ``,
    which optimistix computed at the point it returns (the covariance needs them there).
    """

    problem: ChainProblem
    newton_iterations: int = eqx.field(static=True, default=0)
    start_sums: tuple[jax.Array, jax.Array] | None = None

    def init(self, y, f_info_struct) -> _ChainDescentState:
        del f_info_struct
        count = y.shape[0]
        blocks = lambda n: jnp.zeros((n, FREE, FREE), y.dtype)  # noqa: E731
        normal = (blocks(count), blocks(count - 1),
                  None if self.problem.smooth_scale is None else blocks(count - 2))
        return _ChainDescentState(jnp.zeros_like(y), optx.RESULTS.successful, normal,
                                  jnp.asarray(True))

    def query(self, y, f_info, state: _ChainDescentState) -> _ChainDescentState:
        sums = None
        if self.start_sums is not None:
            sums = jax.lax.cond(state.fresh, lambda: self.start_sums, lambda: pair_normal(
                y, self.problem, weighted_matches(f_info.residual[0])))
        diag, upper, upper2, rhs = closed_form_normal(y, self.problem, f_info.residual, sums)
        factor = factor_chain(diag, upper, upper2)
        step = chain_solve(factor, rhs) * free_mask(y.shape[0], y.dtype)
        if self.newton_iterations:
            step = newton_cg(y, self.problem, factor, rhs, step, self.newton_iterations)
        return _ChainDescentState(step, optx.RESULTS.successful, (diag, upper, upper2),
                                  jnp.asarray(False))

    def step(self, step_size, state: _ChainDescentState):
        return -step_size * state.newton, state.result


class ChainGaussNewton(optx.AbstractGaussNewton):
    """optimistix Gauss–Newton (unit steps, Cauchy termination) with :class:`ChainNewtonDescent`."""

    rtol: float
    atol: float
    norm: Callable[[Any], jax.Array]
    descent: ChainNewtonDescent
    search: optx.LearningRate
    verbose: Callable[..., None]

    def __init__(self, rtol: float, atol: float, problem: ChainProblem,
                 norm: Callable[[Any], jax.Array] = optx.rms_norm, newton_iterations: int = 0,
                 start_sums: tuple[jax.Array, jax.Array] | None = None):
        self.rtol, self.atol, self.norm = rtol, atol, norm
        self.descent = ChainNewtonDescent(problem, newton_iterations, start_sums)
        self.search = optx.LearningRate(1.0)
        self.verbose = lambda **kwargs: None


# ---------------------------------------------------------------------- one round, summaries
_PAIR_FIRST = (0, 1, 3, 4)    # the first camera's parameters a pair solves: αx, αy, Δtx, Δty
_CHI2_4_MEDIAN = 3.356694     # the median of a χ² with 4 degrees of freedom
_MIN_CALIBRATION_FRAMES = 5   # fewer inner frames with two good pairs: no inflation
# A match's residual joins two points of the same cylinder: it has two components along the
# wall (the radial one is second order in them, and the Jacobian's is zero), so σ̂ counts 2.
_MATCH_COMPONENTS = 2.0


def frame_disagreement(y: jax.Array, problem: ChainProblem, noise_mm: jax.Array,
                       pair_sums: tuple[jax.Array, jax.Array] | None = None) -> jax.Array:
    """``χ²`` ``[K−2]`` of how far apart each inner frame's two pairs put it.

    Pair ``(k, k+1)`` alone determines the tilts and lateral position ``(αx, αy, Δtx, Δty)``
    of frame ``k`` and all six parameters of frame ``k+1`` (the paper's 10 unknowns), with
    the covariance ``σ² N⁻¹`` of its matches' normal matrix ``N``. One Gauss–Newton step of
    each pair alone from ``y`` (the problem's weights) gives both pairs' estimates of frame
    ``k``'s four; their difference ``d`` has the covariance ``C`` of the two added, and
    ``χ² = dᵀ C⁻¹ d`` follows a χ² with 4 degrees of freedom when the match noise is
    white with standard deviation ``noise_mm``. ``pair_sums``: :func:`pair_normal` at ``y``
    (:func:`start_sums`), when already at hand.
    """
    normal, projected = start_sums(y, problem) if pair_sums is None else pair_sums
    solved_for = np.concatenate([_PAIR_FIRST, FREE + np.arange(FREE)])  # the paper's 10
    normal, projected = normal[:, solved_for][:, :, solved_for], projected[:, solved_for]
    size = normal.shape[-1]
    # A pair without matches has no information: a tiny ridge keeps its inverse finite.
    ridge = 1e-9 * (jnp.trace(normal, axis1=-2, axis2=-1)[:, None, None] / size + 1.0)
    inverse = jnp.linalg.inv(normal + ridge * jnp.eye(size, dtype=y.dtype))
    step = -jnp.einsum("kij,kj->ki", inverse, projected)
    first = np.arange(len(_PAIR_FIRST))
    later = len(_PAIR_FIRST) + np.array(_PAIR_FIRST)  # the same four of the second camera
    difference = step[:-1, later] - step[1:, first]
    covariance = noise_mm ** 2 * (inverse[:-1][:, later][:, :, later]
                                  + inverse[1:][:, first][:, :, first])
    solved = jnp.linalg.solve(covariance, difference[..., None])[..., 0]
    return jnp.einsum("ki,ki->k", difference, solved)


def start_sums(y: jax.Array, problem: ChainProblem) -> tuple[jax.Array, jax.Array]:
    """:func:`pair_normal` of the weighted matches at ``y``: what both the noise calibration
    and the first Gauss–Newton step from ``y`` take."""
    return pair_normal(y, problem, [r * problem.sqrt_weight for r in pair_residuals(y, problem)])


def noise_inflation(chi2: jax.Array, valid: jax.Array) -> jax.Array:
    """The matches' variance inflation ``λ = max(1, median χ² / median χ²₄)`` over the
    ``valid`` frames (both pairs good); 1 when fewer than a handful are valid (a median of
    one or two χ² says little) or the noise is zero."""
    count = jnp.sum(valid)
    median = jnp.nanmedian(jnp.where(valid, chi2, jnp.nan))
    ok = (count >= _MIN_CALIBRATION_FRAMES) & jnp.isfinite(median)
    return jnp.where(ok, jnp.maximum(median / _CHI2_4_MEDIAN, 1.0), 1.0)


def _robust_weight(norm_mm: jax.Array, scale_mm: jax.Array, loss: str) -> jax.Array:
    """IRLS weight ``ρ'(s)/s`` of a match whose residual norm is ``norm_mm``."""
    if loss == "cauchy":
        return 1.0 / (1.0 + (norm_mm / scale_mm) ** 2)
    if loss == "huber":
        return jnp.minimum(1.0, scale_mm / jnp.maximum(norm_mm, 1e-300))
    return jnp.ones_like(norm_mm)


@functools.partial(jax.jit, static_argnames="config")
def _reweight(y, problem: ChainProblem, mask, scale_mm, config: ChainConfig
              ) -> tuple[ChainProblem, tuple[jax.Array, jax.Array] | None]:
    """Fix the robust weights and the priors' weights from the residuals at ``y``; with the
    noise calibration, also its :func:`start_sums` under the new weights (else ``None``)."""
    norm = jnp.linalg.norm(pair_residuals(y, problem), axis=0)
    weight = mask * _robust_weight(norm, scale_mm, config.loss)
    inlier = mask if config.loss == "none" else mask * (norm < config.inlier_factor * scale_mm)
    inliers = jnp.sum(inlier, axis=-1)
    step = config.step_prior_weight + config.weak_prior_weight * (inliers < config.min_inliers)
    step = jnp.where(problem.still > 0, config.still_prior_weight, step)
    problem = problem._replace(sqrt_weight=jnp.sqrt(weight), step_weight=step.astype(y.dtype))
    noise_mm = jnp.sqrt(jnp.sum(weight * norm ** 2)
                        / jnp.maximum(_MATCH_COMPONENTS * jnp.sum(weight), 1.0))
    inflation, sums = jnp.ones((), y.dtype), None
    if config.calibrate_noise and y.shape[0] >= 3:
        good = inliers >= config.min_inliers
        sums = start_sums(y, problem)
        inflation = noise_inflation(frame_disagreement(y, problem, noise_mm, sums),
                                    good[:-1] & good[1:])
    problem = problem._replace(noise_inflation=inflation)
    if problem.smooth_scale is None:
        return problem, sums
    unit = problem._replace(smooth_weight=jnp.ones_like(problem.smooth_weight))
    jolt = jnp.linalg.norm(smooth_residuals(y, unit), axis=1)
    smooth = _robust_weight(jolt, jnp.asarray(config.smooth_outlier_sigma, y.dtype), config.loss)
    # Matches weigh 1/mm², the prior 1/σ²: scaling it by the matches' effective noise makes
    # the sum a proper posterior (noise-free matches leave the prior no say).
    return problem._replace(smooth_weight=noise_mm * jnp.sqrt(inflation * smooth)), sums


_NORMS = {"rms": optx.rms_norm, "max": optx.max_norm}


def _refines(config: ChainConfig) -> bool:
    return config.newton_iterations > 0 and config.jacobian == "closed-form"


class _Solver(NamedTuple):
    """The settings a Gauss–Newton solve compiles with: only these, so that a change of the
    robust scales or the priors' sizes (arrays in the problem) compiles nothing new."""

    rtol: float
    atol: float
    norm: str
    max_steps: int
    newton_iterations: int
    jacobian: str


def _gauss_newton(y0, problem: ChainProblem, config: ChainConfig, newton: bool = False,
                  final: bool = True, start_sums=None):
    """One optimistix Gauss-Newton solve with the weights in ``problem`` held fixed; with
    ``newton``, every step refined by ``config.newton_iterations`` CG iterations; unless
    ``final``, to ``config.early_tolerance`` times the tolerances. ``start_sums``:
    :func:`start_sums` at ``y0``, if at hand. Returns the solution, the steps taken, whether
    it converged, and ``JᵀJ``'s blocks there (closed-form Jacobians; else ``None``)."""
    loose = 1.0 if final else config.early_tolerance
    solver = _Solver(config.rtol * loose, config.atol * loose, config.norm, config.max_steps,
                     config.newton_iterations if newton else 0, config.jacobian)
    return _solve_round(y0, problem, solver, start_sums)


@functools.partial(jax.jit, static_argnames="settings")
def _solve_round(y0, problem: ChainProblem, settings: _Solver, start_sums=None):
    closed_form = settings.jacobian == "closed-form"
    if closed_form:
        solver = ChainGaussNewton(settings.rtol, settings.atol, problem, _NORMS[settings.norm],
                                  settings.newton_iterations, start_sums)
    else:
        solver = optx.GaussNewton(rtol=settings.rtol, atol=settings.atol,
                                  norm=_NORMS[settings.norm],
                                  linear_solver=BlockTridiagonalNormalCholesky())
    sol = optx.least_squares(chain_residuals, solver, y0, args=problem,
                             max_steps=settings.max_steps, throw=False)
    normal = sol.state.descent_state.normal if closed_form else None
    return sol.value, sol.stats["num_steps"], sol.result == optx.RESULTS.successful, normal


def _summarise(y, problem: ChainProblem, mask, config: ChainConfig, normal=None
               ) -> dict[str, jax.Array]:
    """Quality, weak flags and marginal covariance at the solution (all O(K)); ``normal``:
    the blocks of ``JᵀJ`` at ``y`` under ``problem`` (:func:`_gauss_newton`'s last), if at
    hand."""
    count = y.shape[0]
    norm = jnp.linalg.norm(pair_residuals(y, problem), axis=0)
    inlier = mask if config.loss == "none" else \
        mask * (norm < config.inlier_factor * config.robust_scale_mm)
    pair_inliers = jnp.sum(inlier, axis=-1)
    pair_sq = jnp.sum(inlier * norm ** 2, axis=-1)
    touching = lambda v: jnp.zeros(count, v.dtype).at[:-1].add(v).at[1:].add(v)  # noqa: E731
    inliers = touching(pair_inliers)
    rms = jnp.sqrt(touching(pair_sq) / jnp.maximum(inliers, 1.0))
    # A still pair has no matches but is held by its own prior: not weak (not bridged).
    weak_pair = ((pair_inliers < config.min_inliers) & (problem.still <= 0)).astype(y.dtype)
    weak = touching(weak_pair) > 0

    residuals = chain_residuals(y, problem)
    weight = problem.sqrt_weight ** 2
    dof = jnp.maximum(_MATCH_COMPONENTS * jnp.sum(weight) - (FREE * count - 2), 1.0)
    # mm²; × (JᵀJ)⁻¹ [m²/mm²] → m², rad². Without a single weighted match the residuals say
    # nothing of the noise: the nominal scale stands in (a 0 would report every pose exact).
    sigma0_sq = jnp.where(jnp.sum(weight) > 0, jnp.sum(weight * norm ** 2) / dof,
                          config.robust_scale_mm ** 2)
    effective_sq = sigma0_sq * problem.noise_inflation
    # A weak pair's prior counts with the odometer's uncertainty, not the matches' noise.
    bridged = problem._replace(step_weight=jnp.where(
        weak_pair > 0, jnp.sqrt(effective_sq) / config.bridge_sigma_mm, problem.step_weight))
    free = free_mask(count, y.dtype)
    if normal is None:  # (the residuals only enter Jᵀr, which the factor does not take)
        normal = closed_form_normal(y, bridged, residuals)[:3]
    else:  # the solve's last JᵀJ, with the bridged pairs' prior swapped in
        scale = _prior_scale(problem.radius)
        (solved_diag, solved_upper), (bridged_diag, bridged_upper) = (
            _step_prior_normal(p.step_weight, scale, free) for p in (problem, bridged))
        normal = (normal[0] - solved_diag + bridged_diag, normal[1] - solved_upper + bridged_upper,
                  normal[2])
    covariance = effective_sq * _covariance(*normal) * free[:, :, None] * free[:, None, :]
    cost = 0.5 * sum(jnp.sum(r ** 2) for r in residuals)
    return dict(inliers=inliers, pair_inliers=pair_inliers, rms_mm=jnp.where(inliers > 0, rms, jnp.nan),
                weak=weak, covariance=covariance, sigma0_mm=jnp.sqrt(sigma0_sq), cost=cost,
                noise_inflation=problem.noise_inflation)


#: the ridge, relative to the largest diagonal entry, that a degenerate chain's covariance gets
_COVARIANCE_RIDGE = 1e-12


def _covariance(diag: jax.Array, upper: jax.Array, upper2: jax.Array | None) -> jax.Array:
    """The marginal covariance blocks ``[K, 6, 6]`` of the block-banded ``JᵀJ`` (in the
    matches' units: times σ² for metres and radians).

    A degenerate chain (every pair failed, its few matches alike) may end where its rays
    meet the wall at a grazing angle metres away: ``JᵀJ`` is then conditioned beyond 10¹⁶,
    rounding leaves it a slightly negative eigenvalue and the block Cholesky a NaN. There
    the factor is taken again with a ridge of ``_COVARIANCE_RIDGE`` times its largest
    diagonal entry: finite, and as meaningless as the poses it describes (their pairs are
    flagged weak).
    """
    covariance = chain_covariance(factor_chain(diag, upper, upper2))

    def ridged():
        ridge = _COVARIANCE_RIDGE * jnp.max(jnp.abs(jnp.diagonal(diag, axis1=-2, axis2=-1)))
        return chain_covariance(factor_chain(diag + ridge * jnp.eye(FREE, dtype=diag.dtype),
                                             upper, upper2))

    return jax.lax.cond(jnp.all(jnp.isfinite(covariance)), lambda: covariance, ridged)


def _rotate_covariance(covariance: jax.Array, turn: jax.Array) -> jax.Array:
    """Re-express delta covariances after a world rotation ``turn``: the deltas are
    world-frame small rotations and translations, so both halves rotate with it."""
    z = jnp.zeros((3, 3), turn.dtype)
    big = jnp.block([[turn, z], [z, turn]])
    return big @ covariance @ big.T


# ---------------------------------------------------------------------- the public solve
def _validate(initial: Pose, rays_a, rays_b, mask) -> int:
    count = int(np.shape(initial.t)[0])
    if count < 2:
        raise ValueError(f"a chain needs at least 2 frames, got {count}")
    pairs, matches = np.shape(mask)[:2] if np.ndim(mask) == 2 else (None, None)
    expected = (count - 1, matches, 3)
    if pairs != count - 1 or np.shape(rays_a) != expected or np.shape(rays_b) != expected:
        raise ValueError(f"for {count} frames expected rays_a, rays_b of shape [{count - 1}, M, 3] "
                         f"and mask [{count - 1}, M]; got {np.shape(rays_a)}, {np.shape(rays_b)}, "
                         f"{np.shape(mask)}")
    return count


def make_problem(initial: Pose, rays_a, rays_b, mask, radius) -> tuple[ChainProblem, jax.Array]:
    """Float64 problem with plain (unit) weights, and the mask as 0/1 floats. Padded rays are
    replaced by a harmless ray (their weight is 0, but ``0 · inf`` would still be NaN)."""
    with jax.enable_x64(True):
        return _make_problem(Pose(jnp.asarray(initial.R, jnp.float64), jnp.asarray(initial.t, jnp.float64)),
                             jnp.asarray(rays_a, jnp.float64), jnp.asarray(rays_b, jnp.float64),
                             jnp.asarray(mask, jnp.float64), jnp.asarray(radius, jnp.float64))


@jax.jit
def _make_problem(initial: Pose, rays_a, rays_b, mask, radius) -> tuple[ChainProblem, jax.Array]:
    safe = jnp.asarray(_SAFE_RAY, rays_a.dtype)
    rays = [jnp.moveaxis(jnp.where(mask[..., None] > 0, r, safe), -1, 0) for r in (rays_a, rays_b)]
    count = initial.t.shape[0]
    problem = ChainProblem(initial, rays[0], rays[1], mask, jnp.zeros(count - 1, radius.dtype),
                           jnp.zeros((), radius.dtype), radius,
                           noise_inflation=jnp.ones((), radius.dtype),
                           still=jnp.zeros(count - 1, radius.dtype))
    return problem, mask


@functools.partial(jax.jit, static_argnames="config")
def _finish(y, problem: ChainProblem, mask, config: ChainConfig, normal=None) -> dict[str, Any]:
    """The summary of :func:`_summarise`, with the poses and their covariance in the SPEC
    gauge (one compiled call: done op by op, the re-gauging cost more than the summary)."""
    summary = _summarise(y, problem, mask, config, normal)
    solved = gauged_poses(y, problem.initial)
    poses = to_spec_gauge(solved)
    summary["covariance"] = _rotate_covariance(summary["covariance"], poses.R[0] @ solved.R[0].T)
    summary["sigma"] = jnp.sqrt(jnp.maximum(jnp.diagonal(summary["covariance"], axis1=-2, axis2=-1), 0.0))
    summary["poses"] = poses
    return summary


def solve_chain(initial: Pose, rays_a, rays_b, mask, radius, *,
                config: ChainConfig = ChainConfig(), still=None) -> ChainResult:
    """Refine all poses of a chain from the matches of its consecutive pairs.

    Args:
        initial: starting poses ``[K]`` (e.g. chained pair solutions), any gauge.
        rays_a, rays_b: ``[K−1, M, 3]`` unit camera rays of the matches of pair ``(k, k+1)``
            in frame ``k`` and frame ``k+1``; pad every pair to the same ``M``.
        mask: ``[K−1, M]``, true for real matches (padding and known outliers: false).
        radius: pipe radius, metres.
        config: see :class:`ChainConfig`.
        still: ``[K−1]``, true for pairs whose frames show the wall from the same place
            (the robot stood; their initial relative pose is held, ``still_prior_weight``:
            give both frames the same initial pose).

    Runs in float64 whatever the global setting. The work is O(K); the compiled functions
    are cached per shape and config.
    """
    config.validate()
    count = _validate(initial, rays_a, rays_b, mask)
    if still is not None and np.shape(still) != (count - 1,):
        raise ValueError(f"for {count} frames expected still of shape [{count - 1}], got "
                         f"{np.shape(still)}")
    with jax.enable_x64(True):
        problem, mask = make_problem(initial, rays_a, rays_b, mask, radius)
        problem = problem._replace(tikhonov=jnp.asarray(config.tikhonov_weight, jnp.float64))
        if still is not None:
            problem = problem._replace(still=jnp.asarray(still, jnp.float64))
        if config.smoothed:
            problem = problem._replace(
                smooth_scale=jnp.asarray(config.smooth_scale(), jnp.float64),
                smooth_weight=jnp.ones(problem.initial.t.shape[0] - 2, jnp.float64))
        y = jnp.zeros((problem.initial.t.shape[0], FREE), jnp.float64)
        steps, converged, normal = 0, True, None
        scales = config.scales_mm()
        for round_, scale in enumerate(scales):
            final = round_ == len(scales) - 1
            reweighted, sums = _reweight(y, problem, mask, jnp.asarray(scale), config)
            solved_y, num_steps, ok, solved_normal = _gauss_newton(
                y, reweighted, config, final=final, start_sums=sums)
            steps += int(num_steps)
            finite = bool(jnp.all(jnp.isfinite(solved_y)))
            if finite and not bool(ok) and _refines(config) and final:
                # Gauss–Newton crawled (a long chain's weak modes): finish with Newton–CG.
                solved_y, num_steps, ok, solved_normal = _gauss_newton(solved_y, reweighted,
                                                                       config, True)
                steps += int(num_steps)
                finite = bool(jnp.all(jnp.isfinite(solved_y)))
            if not finite:
                # A diverged round (degenerate weak pairs) must not turn every pose into NaN:
                # keep the last finite solution, and say it did not converge.
                converged = False
                break
            y, problem, normal = solved_y, reweighted, solved_normal
            converged &= bool(ok) or not final
        summary = jax.device_get(_finish(y, problem, mask, config, normal))
        return ChainResult(
            poses=Pose(np.asarray(summary["poses"].R), np.asarray(summary["poses"].t)),
            inliers=np.asarray(summary["inliers"]).astype(int),
            pair_inliers=np.asarray(summary["pair_inliers"]).astype(int),
            rms_mm=np.asarray(summary["rms_mm"]),
            covariance=np.asarray(summary["covariance"]),
            sigma=np.asarray(summary["sigma"]),
            sigma0_mm=float(summary["sigma0_mm"]),
            noise_inflation=float(summary["noise_inflation"]),
            weak=np.asarray(summary["weak"]),
            iterations=steps,
            cost=float(summary["cost"]),
            converged=converged,
        )
