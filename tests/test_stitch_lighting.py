"""Lighting correction: a planted linear falloff (different in every column, with bright and
dark spots the robust fit must ignore) is removed; unseen pixels stay out of it."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from sewer_jax.stitch.lighting import (
    correct_lighting,
    correct_lighting_batch,
    lighting_model,
    masked_lowpass,
    min_fit_pixels,
)

ROWS, COLS = 96, 240
U = np.arange(ROWS, dtype=np.float32)[:, None]
# The falloff's slope varies smoothly around the circumference (as an off-axis camera makes it).
SLOPE = (-0.55 + 0.25 * np.cos(np.linspace(0, 2 * np.pi, COLS, endpoint=False)))[None, :]


@pytest.fixture(scope="module")
def planted():
    """``(scene, lit)``: a textured wall with a flash reflection and a dark connection, and the
    same wall under the planted falloff."""
    rng = np.random.default_rng(3)
    scene = rng.normal(130.0, 8.0, (ROWS, COLS, 3)).astype(np.float32)
    scene[20:26, 40:55] += 90.0  # a flash reflection
    scene[60:68, 150:170] -= 80.0  # a dark connection
    lit = scene + (SLOPE * U)[..., None]
    return scene, lit.astype(np.float32)


def column_slopes(grey: np.ndarray, rows=slice(None)) -> np.ndarray:
    u = np.arange(grey.shape[0], dtype=np.float64)[rows]
    design = np.stack([np.ones_like(u), u], 1)
    return np.linalg.lstsq(design, grey[rows].astype(np.float64), rcond=None)[0][1]


def test_lighting_model_recovers_the_planted_slopes(planted):
    _, lit = planted
    line, _ = lighting_model(jnp.asarray(lit), jnp.ones((ROWS, COLS), bool))
    fitted = np.asarray(line[1] - line[0])
    clean = np.ones(COLS, bool)
    clean[30:65] = clean[140:180] = False  # columns whose line the spots could bend
    assert np.abs(fitted - SLOPE[0])[clean].max() < 0.05
    assert np.abs(fitted - SLOPE[0]).max() < 0.1  # the trimmed fit resists the spots


def test_correction_removes_the_falloff_and_keeps_the_texture(planted):
    scene, lit = planted
    corrected = np.asarray(correct_lighting(jnp.asarray(lit), jnp.ones((ROWS, COLS), bool)))
    own = column_slopes(scene.mean(-1))  # the wall's own slopes (texture, spots)
    before = np.abs(column_slopes(lit.mean(-1)) - own).mean()
    after = np.abs(column_slopes(corrected.mean(-1)) - own).mean()
    assert before > 0.4 and after < 0.02
    # What is left is the wall plus a per-column constant (the median offset).
    offset = np.median(corrected - scene, axis=0, keepdims=True)
    assert np.percentile(np.abs(corrected - scene - offset), 99) < 4.0  # of a 50-level falloff
    # The offset restores the column's level: the corrected image keeps the median brightness.
    assert abs(float(np.median(corrected)) - float(np.median(lit))) < 5.0


def test_unseen_pixels_neither_count_nor_get_values(planted):
    scene, lit = planted
    valid = np.ones((ROWS, COLS), bool)
    valid[:15] = False  # the first rows were outside the view
    hidden = lit.copy()
    hidden[:15] = 0.0
    corrected = np.asarray(correct_lighting(jnp.asarray(hidden), jnp.asarray(valid)))
    assert np.all(corrected[:15] == 0.0)
    full = np.asarray(correct_lighting(jnp.asarray(lit), jnp.ones((ROWS, COLS), bool)))
    # The falloff is still removed from the seen rows.
    seen = slice(15, None)
    own = column_slopes(scene.mean(-1), rows=seen)
    assert np.abs(column_slopes(corrected.mean(-1), rows=seen) - own).mean() < 0.03
    # Up to the level restored (the median of the seen rows only), as if all had been seen.
    change = corrected[15:] - full[15:]
    assert np.abs(change - np.median(change, axis=0, keepdims=True)).mean() < 1.0


def test_masked_lowpass_keeps_a_ramp_and_wraps_around_the_pipe():
    ramp = jnp.asarray(np.broadcast_to(3.0 * U + 7.0, (ROWS, COLS)))
    smooth = np.asarray(masked_lowpass(ramp, jnp.ones((ROWS, COLS), bool), 8.0))
    np.testing.assert_allclose(smooth, np.asarray(ramp), atol=1e-2)  # odd reflection at the ends
    spike = np.zeros((ROWS, COLS), np.float32)
    spike[:, 0] = 1.0
    smooth = np.asarray(masked_lowpass(jnp.asarray(spike), jnp.ones((ROWS, COLS), bool), 4.0))
    np.testing.assert_allclose(smooth[:, 3], smooth[:, -3], rtol=1e-4)  # symmetric across the wrap


def test_masked_lowpass_next_to_unseen_end_rows():
    flat = np.full((ROWS, COLS), 100.0, np.float32)
    valid = np.ones((ROWS, COLS), bool)
    valid[0, :] = False  # an end row unseen: no pivot for the odd reflection there
    valid[:10, 100:] = False
    flat[~valid] = np.nan  # what an unseen pixel holds must not matter
    smooth = np.asarray(masked_lowpass(jnp.asarray(flat), jnp.asarray(valid), 8.0))
    np.testing.assert_allclose(smooth[valid], 100.0, atol=1e-3)
    corrected = np.asarray(correct_lighting(jnp.asarray(np.nan_to_num(flat)[..., None]
                                                        .repeat(3, -1)), jnp.asarray(valid)))
    np.testing.assert_allclose(corrected[valid], 100.0, atol=0.05)  # no false ramp


def test_batch_matches_single_frames(planted):
    _, lit = planted
    frames = np.stack([lit, lit[::-1].copy()])
    valid = np.ones((2, ROWS, COLS), bool)
    batch = np.asarray(correct_lighting_batch(jnp.asarray(frames), jnp.asarray(valid)))
    for k in range(2):
        single = np.asarray(correct_lighting(jnp.asarray(frames[k]), jnp.asarray(valid[k])))
        # float32 op order may move a bisected quantile by a step (0.016 grey levels)
        np.testing.assert_allclose(batch[k], single, atol=0.05)


def test_a_sparsely_seen_column_is_left_alone_by_a_cubic_fit():
    """A column seen in four rows fits a line, but a cubic's trim keeps three of the four
    pixels for four coefficients and gave the trimmed one an arbitrary value."""
    rows, cols = 60, 8
    image = (100.0 + np.linspace(0.0, 20.0, rows)[:, None] + np.zeros((1, cols))).astype(np.float32)
    valid = np.ones((rows, cols), bool)
    valid[:, 3] = False
    valid[[0, 20, 40, 59], 3] = True
    assert min_fit_pixels(1, 0.7) == 4 and min_fit_pixels(3, 0.7) == 6
    for degree in (1, 3):
        corrected = np.asarray(correct_lighting(jnp.asarray(image), jnp.asarray(valid),
                                                degree=degree))
        sparse = corrected[valid[:, 3], 3]
        if degree == 1:  # enough for a line: the ramp is taken out
            assert np.ptp(sparse) < 1.0, sparse
        else:  # too few pixels for a cubic: left as it was
            np.testing.assert_allclose(sparse, image[valid[:, 3], 3], atol=1e-3)
