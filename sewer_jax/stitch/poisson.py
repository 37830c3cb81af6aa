"""Poisson blending in a thin band around each seam (the paper's last step, after Pérez 2003).

Cutting two frames along the seam leaves whatever brightness difference remains between them
as a step. Poisson blending replaces the pixels of a band a few rows wide on either side of
the seam by the least-squares image ``f`` whose gradients are closest to the frames' own
gradients (the *guidance*), with the pixels outside the band fixed: to the previous frame on
one side and the current frame on the other. Inside the band the images' texture is kept and
the step is spread out into a gentle ramp.

Formulation. Let ``C`` be the cut composite. Every pair of 4-neighbours ``p → q`` (down a row;
right a column, periodic: column ``cols − 1`` → 0) gets the guidance ``g_pq``: the difference
``I_q − I_p`` of the frame that owns both pixels, or the mean of both frames' differences for
a pair the seam separates. With ``f = C + δ`` and ``δ = 0`` outside the band ``Ω``, minimise

    Σ_pq (δ_q − δ_p − r_pq)²,   r_pq = g_pq − (C_q − C_p)

(``r`` vanishes except across the seam). Its normal equations are the Poisson equation
``L_Ω δ = div r`` on ``Ω`` (``L_Ω`` the grid Laplacian restricted to ``Ω``, Neumann at the top
and bottom row of the overlap), symmetric positive definite whenever every part of ``Ω``
touches a fixed pixel; it is solved with conjugate gradients, a fixed number of iterations
(static cost, jit- and vmap-friendly) — the band is only a few rows thick, so CG converges in
a few dozen.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp


def _laplacian(delta: jax.Array, region: jax.Array) -> jax.Array:
    """``L_Ω δ``: the 4-neighbour grid Laplacian (periodic columns, Neumann rows) on ``Ω``,
    for ``δ[h, cols, C]`` that is zero outside ``Ω``."""
    delta = jnp.where(region[..., None], delta, 0.0)
    rows = delta.shape[0]
    up = jnp.concatenate([delta[:1] * 0.0, delta[:-1]])
    down = jnp.concatenate([delta[1:], delta[:1] * 0.0])
    degree = jnp.full((rows, 1, 1), 4.0).at[0].set(3.0).at[-1].set(3.0)
    left, right = jnp.roll(delta, 1, axis=1), jnp.roll(delta, -1, axis=1)
    out = degree * delta - up - down - left - right
    return jnp.where(region[..., None], out, 0.0)


def _divergence(r_down: jax.Array, r_right: jax.Array) -> jax.Array:
    """``Σ r(into p) − Σ r(out of p)`` for edge residuals ``r_down[h − 1, cols, C]`` (row ``u``
    → ``u + 1``) and ``r_right[h, cols, C]`` (column ``v`` → ``v + 1``, periodic)."""
    zero = jnp.zeros_like(r_down[:1])
    into_from_above = jnp.concatenate([zero, r_down])
    out_to_below = jnp.concatenate([r_down, zero])
    return into_from_above - out_to_below + jnp.roll(r_right, 1, axis=1) - r_right


def _conjugate_gradients(apply, rhs, iterations: int):
    def step(_, state):
        x, r, p, rr = state
        ap = apply(p)
        alpha = rr / jnp.maximum(jnp.vdot(p, ap), 1e-30)
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = jnp.vdot(r, r)
        p = r + (rr_new / jnp.maximum(rr, 1e-30)) * p
        return x, r, p, rr_new

    zero = jnp.zeros_like(rhs)
    state = (zero, rhs, rhs, jnp.vdot(rhs, rhs))
    return jax.lax.fori_loop(0, iterations, step, state)[0]


def poisson_solve(composite: jax.Array, guidance_down: jax.Array, guidance_right: jax.Array,
                  region: jax.Array, iterations: int = 60) -> jax.Array:
    """The least-squares image on ``region`` with gradients closest to the guidance.

    ``composite[h, cols, C]`` gives the fixed pixels (outside ``region``) and the starting
    point; ``guidance_down[h − 1, cols, C]`` the wanted ``f[u + 1] − f[u]``,
    ``guidance_right[h, cols, C]`` the wanted ``f[:, v + 1] − f[:, v]`` (periodic). Returns
    ``f`` (float32), equal to ``composite`` outside ``region``.
    """
    composite = composite.astype(jnp.float32)
    r_down = guidance_down - (composite[1:] - composite[:-1])
    r_right = guidance_right - (jnp.roll(composite, -1, axis=1) - composite)
    rhs = jnp.where(region[..., None], _divergence(r_down, r_right), 0.0)
    delta = _conjugate_gradients(lambda x: _laplacian(x, region), rhs, iterations)
    return composite + jnp.where(region[..., None], delta, 0.0)


def seam_band(seam: jax.Array, height: int, band_px: int) -> jax.Array:
    """``Ω[h, cols]``: rows within ``band_px`` of the seam, widened where the seam jumps
    between columns so that every pixel pair the seam separates lies inside. The top and
    bottom rows of the overlap stay fixed."""
    lowest = jnp.minimum(jnp.minimum(seam, jnp.roll(seam, 1)), jnp.roll(seam, -1))
    highest = jnp.maximum(jnp.maximum(seam, jnp.roll(seam, 1)), jnp.roll(seam, -1))
    rows = jnp.arange(height)[:, None]
    inside = (rows >= lowest[None, :] - band_px) & (rows < highest[None, :] + band_px)
    return inside & (rows > 0) & (rows < height - 1)


def _gradients(image: jax.Array) -> tuple[jax.Array, jax.Array]:
    return image[1:] - image[:-1], jnp.roll(image, -1, axis=1) - image


def cut(previous: jax.Array, current: jax.Array, seam: jax.Array) -> jax.Array:
    """The composite: rows above the seam from ``previous``, the rest from ``current``."""
    later = jnp.arange(previous.shape[0])[:, None] >= seam[None, :]
    if previous.ndim == 3:
        later = later[..., None]
    return jnp.where(later, current, previous)


@functools.partial(jax.jit, static_argnames=("band_px", "iterations"))
def blend_seam(previous: jax.Array, current: jax.Array, seam: jax.Array, band_px: int = 4,
               iterations: int = 60) -> jax.Array:
    """Cut ``previous`` and ``current`` (``[h, cols, C]``, the same overlap rows) along
    ``seam[cols]`` and Poisson-blend the band around it → ``[h, cols, C]`` float32."""
    previous = previous.astype(jnp.float32)
    current = current.astype(jnp.float32)
    squeeze = previous.ndim == 2
    if squeeze:
        previous, current = previous[..., None], current[..., None]
    height = previous.shape[0]
    later = jnp.arange(height)[:, None] >= seam[None, :]
    composite = cut(previous, current, seam)
    prev_down, prev_right = _gradients(previous)
    cur_down, cur_right = _gradients(current)
    both_down = later[1:] & later[:-1]
    neither_down = ~later[1:] & ~later[:-1]
    guidance_down = jnp.where(both_down[..., None], cur_down,
                              jnp.where(neither_down[..., None], prev_down,
                                        0.5 * (prev_down + cur_down)))
    later_right = jnp.roll(later, -1, axis=1)
    both_right = later & later_right
    neither_right = ~later & ~later_right
    guidance_right = jnp.where(both_right[..., None], cur_right,
                               jnp.where(neither_right[..., None], prev_right,
                                         0.5 * (prev_right + cur_right)))
    region = seam_band(seam, height, band_px)
    blended = poisson_solve(composite, guidance_down, guidance_right, region, iterations)
    return blended[..., 0] if squeeze else blended
