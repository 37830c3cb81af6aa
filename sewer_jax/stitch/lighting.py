"""Removing each frame's lighting falloff (the paper's "elimination of uneven lighting").

The robot's flash lights the wall close to the camera more brightly than the wall further
ahead, so each unrolled frame darkens along the pipe axis (rows ``u``) and consecutive frames
meet with a jump in brightness. The paper models the falloff per frame and per column ``v`` as
a straight line in ``u``:

1. grey image ``G`` (Rec. 601 luma) and a strong Gaussian low-pass, so that local reflections
   or dark spots (a connection, a joint) barely move the fit; the low-pass is periodic around
   the circumference and normalised by the blurred validity mask, so unseen pixels do not
   darken their neighbours;
2. per column a robust line ``L_v(u) = a_v + b_v u``: a weighted least-squares fit, refitted
   ``iterations`` times, each time keeping only the ``keep`` fraction of the column's pixels
   with the smallest residuals (trimmed least squares);
3. per column the median ``O_v`` of the low-passed grey values as the level to restore;
4. ``I*(u, v) = I(u, v) − L_v(u) + O_v`` on every channel.

Columns stay independent (materials and deposits change around the circumference too); the
fit is vectorised over columns and, in :func:`correct_lighting_batch`, vmapped over frames.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp

# Rec. 601 luma, the grey OpenCV's cvtColor(RGB2GRAY) uses.
_LUMA = jnp.array([0.299, 0.587, 0.114], jnp.float32)
# A column needs this many seen pixels for a line fit; fewer and it is left as it is.
_MIN_PIXELS = 4


def min_fit_pixels(degree: int, keep: float) -> int:
    """Seen pixels a column needs for its trimmed fit: :data:`_MIN_PIXELS`, and enough that
    the ``keep`` fraction left by a trim still pins the ``degree + 1`` coefficients."""
    return max(_MIN_PIXELS, math.ceil((degree + 1) / keep))


def grey(image: jax.Array) -> jax.Array:
    """``[rows, cols, 3]`` → ``[rows, cols]`` luma (a 2-D image is returned as it is)."""
    return image if image.ndim == 2 else image @ _LUMA


def _gaussian_taps(sigma: float, size: int) -> jax.Array:
    offsets = jnp.arange(size) - (size - 1) / 2.0
    taps = jnp.exp(-0.5 * (offsets / sigma) ** 2)
    return taps / taps.sum()


def masked_lowpass(values: jax.Array, valid: jax.Array, sigma: float) -> jax.Array:
    """Gaussian low-pass of ``values[rows, cols]`` over the ``valid`` pixels only.

    Periodic around the circumference (column ``cols − 1`` neighbours column 0, done in the
    Fourier domain). Along the pipe the image is extended past its ends by odd reflection
    (``x[−k] = 2 x[0] − x[k]``, the weights evenly), which continues a linear ramp exactly, so
    the falloff the fit is after is not flattened near the ends; a column whose end row is
    unseen is extended evenly at that end. Unseen pixels neither contribute nor darken their
    neighbours (normalised convolution: ``blur(values · valid) / blur(valid)``).
    """
    rows, cols = values.shape
    weight = valid.astype(jnp.float32)
    pad = min(rows - 1, int(3 * sigma))
    # Along rows (few of them): a dense [rows, rows + 2 pad] Gaussian matrix.
    u = jnp.arange(rows, dtype=jnp.float32)
    source = jnp.arange(-pad, rows + pad, dtype=jnp.float32)
    offset = u[:, None] - source[None, :]
    # Truncated at ± pad for every row alike, so the kernel stays symmetric near the ends.
    row_blur = jnp.where(jnp.abs(offset) <= pad, jnp.exp(-0.5 * (offset / sigma) ** 2), 0.0)
    # Around the circumference: the periodic Gaussian's transfer function.
    frequency = jnp.fft.rfftfreq(cols).astype(jnp.float32)
    transfer = jnp.exp(-2.0 * (jnp.pi * sigma * frequency) ** 2)

    def extend(x, reflect_type):
        return jnp.pad(x, ((pad, pad), (0, 0)), mode="reflect", reflect_type=reflect_type)

    def blur(x):
        x = row_blur @ x
        return jnp.fft.irfft(jnp.fft.rfft(x, axis=1) * transfer, n=cols, axis=1)

    values = jnp.where(weight > 0, values, 0.0)  # an unseen pixel may hold anything, NaN too
    # The odd reflection pivots on the end row's value, so it needs that row seen; a column
    # whose end row is not is extended evenly there (no pivot, no ramp continued).
    row = jnp.arange(rows + 2 * pad)[:, None]
    pivot_seen = jnp.where(row < pad, weight[:1], jnp.where(row >= rows + pad, weight[-1:], 1.0))
    extended = jnp.where(pivot_seen > 0, extend(values, "odd"), extend(values, "even"))
    extended_weight = extend(weight, "even")
    blurred, norm = blur(extended * extended_weight), blur(extended_weight)
    return jnp.where(norm > 1e-6, blurred / jnp.maximum(norm, 1e-6), 0.0)


def _weighted_polynomial(u: jax.Array, g: jax.Array, w: jax.Array, degree: int) -> jax.Array:
    """Per-column weighted least-squares polynomial ``g ≈ Σ_k c_k u^k`` → ``c[degree + 1, cols]``
    (normal equations per column; an empty column solves to zero, and :func:`lighting_model`
    leaves it uncorrected)."""
    powers = jnp.stack([u ** k for k in range(degree + 1)])  # [d + 1, rows, 1]
    gram = jnp.einsum("irc,jrc->cij", powers * w,
                      jnp.broadcast_to(powers, (degree + 1,) + g.shape))
    moments = jnp.einsum("irc,rc->ci", powers * w, g)
    # A tiny ridge keeps an (almost) empty column's system solvable; real columns have
    # weights of order rows^(2 degree), far above it.
    ridge = 1e-6 * jnp.eye(degree + 1)
    coeffs = jnp.linalg.solve(gram + ridge, moments[..., None])[..., 0]  # [cols, d + 1]
    return coeffs.T


def _evaluate(coeffs: jax.Array, u: jax.Array) -> jax.Array:
    return sum(coeffs[k][None, :] * u ** k for k in range(coeffs.shape[0]))


def _masked_quantile(values: jax.Array, valid: jax.Array, q: float,
                     steps: int = 14) -> jax.Array:
    """Per-column ``q``-quantile of ``values[rows, cols]`` over ``valid``, by bisection.

    Bisection on the value (``steps`` halvings of each column's range: 255 grey levels to
    0.016) instead of a sort: XLA:CPU sorts a column at a time, about 10 ms for a 96×1200
    window, while a counting step is one compare and sum.
    """
    count = valid.sum(0)
    target = jnp.maximum(jnp.ceil(q * count), 1.0)
    low = jnp.min(jnp.where(valid, values, jnp.inf), axis=0)
    high = jnp.max(jnp.where(valid, values, -jnp.inf), axis=0)
    low, high = jnp.where(count > 0, low, 0.0), jnp.where(count > 0, high, 0.0)

    def halve(_, bounds):
        low, high = bounds
        middle = 0.5 * (low + high)
        enough = (valid & (values <= middle[None, :])).sum(0) >= target
        return jnp.where(enough, low, middle), jnp.where(enough, middle, high)

    return jax.lax.fori_loop(0, steps, halve, (low, high))[1]


def lighting_model(image: jax.Array, valid: jax.Array, *, sigma: float = 8.0, keep: float = 0.7,
                   iterations: int = 3, degree: int = 1) -> tuple[jax.Array, jax.Array]:
    """The lighting of one unrolled frame: ``(L[rows, cols], O[cols])``.

    ``L`` is the robust per-column fit through the low-passed grey image (the paper's line
    for ``degree = 1``), ``O`` the column's median grey level. Columns with fewer than
    :func:`min_fit_pixels` seen pixels get ``L = O`` (no correction).
    """
    smooth = masked_lowpass(grey(image.astype(jnp.float32)), valid, sigma)
    rows = image.shape[0]
    # Centred and scaled to [-1, 1], so the normal equations are well conditioned.
    u = (jnp.arange(rows, dtype=jnp.float32)[:, None] - (rows - 1) / 2.0) / max(rows / 2.0, 1.0)

    def refit(_, coeffs):
        residual = jnp.abs(smooth - _evaluate(coeffs, u))
        threshold = _masked_quantile(residual, valid, keep)
        kept = valid & (residual <= threshold[None, :])
        return _weighted_polynomial(u, smooth, kept.astype(jnp.float32), degree)

    start = _weighted_polynomial(u, smooth, valid.astype(jnp.float32), degree)
    coeffs = jax.lax.fori_loop(0, iterations, refit, start)
    offset = _masked_quantile(smooth, valid, 0.5)
    enough = valid.sum(0) >= min_fit_pixels(degree, keep)
    line = jnp.where(enough[None, :], _evaluate(coeffs, u), offset[None, :])
    return line, offset


def correct_lighting(image: jax.Array, valid: jax.Array, *, sigma: float = 8.0,
                     keep: float = 0.7, iterations: int = 3, degree: int = 1) -> jax.Array:
    """``I* = I − L_v(u) + O_v`` on every channel of ``image[rows, cols(, C)]`` (float32).

    Unseen pixels stay 0. Values are not clipped (the caller rounds once, at the end).
    """
    line, offset = lighting_model(image, valid, sigma=sigma, keep=keep, iterations=iterations,
                                  degree=degree)
    shift = offset[None, :] - line
    if image.ndim == 3:
        shift = shift[..., None]
        mask = valid[..., None]
    else:
        mask = valid
    return jnp.where(mask, image.astype(jnp.float32) + shift, 0.0)


@functools.partial(jax.jit, static_argnames=("sigma", "keep", "iterations", "degree"))
def correct_lighting_batch(images: jax.Array, valid: jax.Array, *, sigma: float = 8.0,
                           keep: float = 0.7, iterations: int = 3, degree: int = 1) -> jax.Array:
    """:func:`correct_lighting` vmapped over frames: ``images[B, rows, cols(, C)]``."""
    return jax.vmap(lambda image, mask: correct_lighting(
        image, mask, sigma=sigma, keep=keep, iterations=iterations, degree=degree))(images, valid)
