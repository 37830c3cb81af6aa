"""Elementary functions that XLA:CPU computes slowly.

``jnp.arctan2`` is not vectorised on XLA:CPU (≈ 18 ns an element on this machine, 15× a
polynomial), and the unroll and the renderer call it once or more per pixel. In float32 a
minimax polynomial is as good as the library (max error 1e-6 rad, i.e. 3e-4 px for a 1000 px
fisheye circle); in float64 — pose estimation — the exact library function is used.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# Minimax coefficients of atan(a) / a on a² ∈ [0, 1] (odd polynomial of degree 15).
_ATAN_COEFFICIENTS = (-0.0040540580, 0.0218612288, -0.0559098861, 0.0964200441,
                      -0.1390853351, 0.1994653599, -0.3332985605)


def atan2(y: jax.Array, x: jax.Array) -> jax.Array:
    """``arctan2(y, x)`` in ``(−π, π]``; a fast polynomial below float64, exact in float64."""
    y, x = jnp.asarray(y), jnp.asarray(x)
    if jnp.result_type(y, x) == jnp.float64:
        return jnp.arctan2(y, x)
    ax, ay = jnp.abs(x), jnp.abs(y)
    big, small = jnp.maximum(ax, ay), jnp.minimum(ax, ay)
    a = small / jnp.where(big > 0, big, 1.0)
    s = a * a
    poly = jnp.zeros_like(s)
    for c in _ATAN_COEFFICIENTS:
        poly = (poly + c) * s
    angle = a + a * poly  # atan(a) for a in [0, 1]
    angle = jnp.where(ay > ax, math.pi / 2 - angle, angle)
    angle = jnp.where(x < 0, math.pi - angle, angle)
    return jnp.where(y < 0, -angle, angle)
