"""Pixel-wise losses for segmentation: plain and bootstrapped cross-entropy.

Bootstrapping (Wu et al. 2016, used by Pohlen's FRRN and the sewer paper): per image, only the
``K = ceil(fraction * H * W)`` annotated pixels with the highest cross-entropy contribute (K is
``fraction``, 10 %, of the image's pixels, a static count), so the huge easy background does
not drown the rare thin defects (cracks, joints). They are found with ``lax.top_k``; pixels labelled
``ignore_index`` (SPEC §5: 255, not annotated) get a loss of -1 before the selection, so they
come last and are masked out. When an image has fewer than K annotated pixels, all of them
count. Both losses average over the pixels that count in the whole batch.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

IGNORE_INDEX = 255


def pixel_cross_entropy(logits: jax.Array, labels: jax.Array, *,
                        ignore_index: int = IGNORE_INDEX) -> tuple[jax.Array, jax.Array]:
    """Per-pixel cross-entropy ``[B, H, W]`` (0 where ignored) and the annotated mask.

    ``logits`` ``[B, H, W, classes]`` (any float dtype; computed in float32), ``labels``
    ``[B, H, W]`` integer class indices or ``ignore_index``.
    """
    logits = logits.astype(jnp.float32)
    labels = labels.astype(jnp.int32)
    valid = labels != ignore_index
    safe = jnp.where(valid, labels, 0)
    picked = jnp.take_along_axis(logits, safe[..., None], axis=-1)[..., 0]
    loss = jax.nn.logsumexp(logits, axis=-1) - picked
    return jnp.where(valid, loss, 0.0), valid


def cross_entropy(logits: jax.Array, labels: jax.Array, *,
                  ignore_index: int = IGNORE_INDEX) -> jax.Array:
    """Mean cross-entropy over the annotated pixels of the batch (0 if there are none)."""
    loss, valid = pixel_cross_entropy(logits, labels, ignore_index=ignore_index)
    return loss.sum() / jnp.maximum(valid.sum(), 1)


def hardest_count(pixels: int, fraction: float) -> int:
    """K, the number of pixels per image the bootstrapped loss keeps (at least one)."""
    if not 0.0 < fraction <= 1.0:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    return max(1, math.ceil(fraction * pixels))


def bootstrapped_cross_entropy(logits: jax.Array, labels: jax.Array, *, fraction: float = 0.10,
                               ignore_index: int = IGNORE_INDEX) -> jax.Array:
    """Mean cross-entropy of the ``fraction`` hardest annotated pixels of each image."""
    loss, valid = pixel_cross_entropy(logits, labels, ignore_index=ignore_index)
    batch = loss.shape[0]
    k = hardest_count(math.prod(loss.shape[1:]), fraction)
    ranked = jnp.where(valid, loss, -1.0).reshape(batch, -1)
    hardest, _ = jax.lax.top_k(ranked, k)
    counts = hardest >= 0.0
    return jnp.where(counts, hardest, 0.0).sum() / jnp.maximum(counts.sum(), 1)
