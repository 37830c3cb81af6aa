"""Poisson blending: two constant images with an offset become a smooth ramp across the band
and stay untouched beyond it; texture gradients survive; cv2.seamlessClone agrees."""

from __future__ import annotations

import cv2
import jax.numpy as jnp
import numpy as np

from sewer_jax.stitch.poisson import blend_seam, poisson_solve, seam_band

HEIGHT, COLS, BAND = 24, 160, 4


def test_constant_images_with_an_offset_give_a_ramp():
    previous = np.full((HEIGHT, COLS, 3), 100.0, np.float32)
    current = np.full((HEIGHT, COLS, 3), 140.0, np.float32)
    seam = jnp.full((COLS,), 12, jnp.int32)
    blended = np.asarray(blend_seam(previous, current, seam, BAND, 60))
    # Rows 8..15 are solved, rows 7 and 16 fixed: a linear ramp from 100 to 140 between them.
    expected = 100.0 + 40.0 * (np.arange(8, 16) - 7) / 9.0
    np.testing.assert_allclose(blended[8:16, :, 0], np.broadcast_to(expected[:, None], (8, COLS)),
                               atol=0.05)
    np.testing.assert_array_equal(blended[:8], previous[:8])  # far pixels untouched
    np.testing.assert_array_equal(blended[16:], current[16:])
    assert np.all(np.diff(blended[:, 0, 0]) >= -1e-4)  # smooth and monotone: no step


def test_a_wavy_seam_still_blends_smoothly_and_across_the_wrap():
    previous = np.full((HEIGHT, COLS), 50.0, np.float32)
    current = np.full((HEIGHT, COLS), 90.0, np.float32)
    seam = np.rint(12 + 3 * np.sin(2 * np.pi * np.arange(COLS) / COLS)).astype(np.int32)
    blended = np.asarray(blend_seam(previous, current, jnp.asarray(seam), BAND, 80))
    region = np.asarray(seam_band(jnp.asarray(seam), HEIGHT, BAND))
    assert np.abs(np.diff(blended, axis=0)).max() < 10.0  # a 40-level step spread out
    assert np.abs(blended - np.roll(blended, 1, axis=1)).max() < 10.0  # incl. columns 0 / last
    outside = ~region
    cut = np.where(np.arange(HEIGHT)[:, None] >= seam[None, :], current, previous)
    np.testing.assert_array_equal(blended[outside], cut[outside])


def test_texture_gradients_survive_the_blend():
    rng = np.random.default_rng(2)
    texture = rng.normal(0.0, 10.0, (HEIGHT, COLS, 3)).astype(np.float32)
    previous, current = 100.0 + texture, 130.0 + texture  # the same wall, lit differently
    blended = np.asarray(blend_seam(previous, current, jnp.full((COLS,), 12, jnp.int32), BAND,
                                    80))
    # Blended = texture + a smooth ramp: the texture comes back exactly up to that ramp.
    ramp = (blended - texture)[..., 0]
    assert np.abs(np.diff(ramp, axis=0)).max() < 4.0  # 30 levels over 9 rows, no step
    np.testing.assert_allclose(ramp[:8], 100.0, atol=1e-3)
    np.testing.assert_allclose(ramp[16:], 130.0, atol=1e-3)


def test_agrees_with_opencv_seamless_clone():
    # seamlessClone(NORMAL_CLONE) pastes src's gradients into dst inside the mask, dst fixed
    # outside it: the same least-squares problem with the guidance taken from src alone.
    rng = np.random.default_rng(4)
    y, x = np.mgrid[0:64, 0:96].astype(np.float32)
    dst = np.clip(np.stack([90 + 30 * np.sin(x / 9.0), 120 + 0.5 * y, 60 + 0.3 * x], -1)
                  + rng.normal(0, 3, (64, 96, 3)), 0, 255).astype(np.uint8)
    src = np.clip(np.stack([160 + 20 * np.cos(y / 5.0), 80 + 40 * np.sin(x / 7.0),
                            100 + 0.0 * x], -1), 0, 255).astype(np.uint8)
    mask = np.zeros((64, 96), np.uint8)
    mask[16:48, 24:72] = 255
    center = (48, 32)  # (x, y) of the mask's centre: src stays in place
    cloned = cv2.seamlessClone(src, dst, mask.copy(), center, cv2.NORMAL_CLONE)
    region = mask > 0
    region_inner = np.zeros_like(region)
    region_inner[17:47, 25:71] = True  # OpenCV solves inside the mask's border
    srcf = src.astype(np.float32)
    ours = np.asarray(poisson_solve(jnp.asarray(dst.astype(np.float32)),
                                    jnp.asarray(srcf[1:] - srcf[:-1]),
                                    jnp.asarray(np.roll(srcf, -1, axis=1) - srcf),
                                    jnp.asarray(region_inner), iterations=400))
    difference = np.abs(ours - cloned.astype(np.float32))[region_inner]
    # The same solution up to OpenCV's discretisation of the mask border (it leaves a drift of
    # 1-3 grey levels, growing towards the bottom rows) and its 8-bit rounding.
    assert np.median(difference) < 3.0 and np.mean(difference) < 4.0
    # ... while pasting src or keeping dst would be far off.
    assert np.mean(np.abs(srcf - cloned)[region_inner]) > 10.0
    assert np.mean(np.abs(dst.astype(np.float32) - cloned)[region_inner]) > 5.0
