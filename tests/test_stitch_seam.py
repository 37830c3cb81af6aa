"""The optimal seam: planted low-cost paths (also across the wrap-around), brute force on a
tiny overlap, and OpenCV's DpSeamFinder on an ordinary (non-periodic) overlap."""

from __future__ import annotations

import itertools

import cv2
import jax.numpy as jnp
import numpy as np
import pytest

from sewer_jax.stitch.seam import UNSEEN_COST, optimal_seam, seam_cost, seam_difference

RNG = np.random.default_rng(5)
HEIGHT, COLS = 24, 200


def planted(path: np.ndarray, low: float = 0.3) -> np.ndarray:
    """A random difference image in [low, 1] with zero cost along ``path``."""
    difference = RNG.uniform(low, 1.0, (HEIGHT, COLS)).astype(np.float32)
    difference[path, np.arange(COLS)] = 0.0
    return difference


def test_finds_a_planted_closed_path():
    path = np.rint(12 + 8 * np.sin(2 * np.pi * np.arange(COLS) / COLS)).astype(int)
    seam = np.asarray(optimal_seam(jnp.asarray(planted(path)), 1.0, 0.5))
    np.testing.assert_array_equal(seam, path)


def test_finds_a_planted_path_that_crosses_the_wrap_around():
    # Rows 4 → 20 over columns 192 → 8, one row a column, so the path crosses from the last
    # column to the first half-way up its climb; it comes down again in the middle.
    v = np.arange(COLS)
    closed = np.rint(np.interp(v, [-8, 8, 100, 116, 192, 208], [4, 20, 20, 4, 4, 20])).astype(int)
    seam = np.asarray(optimal_seam(jnp.asarray(planted(closed)), 1.0, 0.5))
    np.testing.assert_array_equal(seam, closed)
    assert abs(int(seam[0]) - int(seam[-1])) == 1  # it does cross the wrap


def test_a_margin_keeps_the_seam_off_the_overlaps_edges():
    """A planted path through rows 12 ± 8 is followed where the margin allows and clipped to
    rows margin … HEIGHT − margin elsewhere."""
    path = np.rint(12 + 8 * np.sin(2 * np.pi * np.arange(COLS) / COLS)).astype(int)
    difference = np.random.default_rng(9).uniform(0.3, 1.0, (HEIGHT, COLS)).astype(np.float32)
    difference[path, np.arange(COLS)] = 0.0  # its own draws: the module's RNG feeds the rest
    seam = np.asarray(optimal_seam(jnp.asarray(difference), 1.0, 0.5, margin=6))
    assert seam.min() >= 6 and seam.max() <= HEIGHT - 6
    inside = (path >= 6) & (path <= HEIGHT - 6)
    assert np.mean(seam[inside] == path[inside]) > 0.8


def test_closed_seam_turns_with_the_pipe():
    # Around the circumference no column is special: rolling the overlap by k columns must
    # roll the closed seam by k (an open DP, with free ends, does not have this property).
    difference = RNG.uniform(0.0, 1.0, (HEIGHT, COLS)).astype(np.float32)
    seam = np.asarray(optimal_seam(jnp.asarray(difference), 1.0, 2.0))
    for k in (1, 37, 150):
        rolled = np.asarray(optimal_seam(jnp.asarray(np.roll(difference, k, axis=1)), 1.0, 2.0))
        np.testing.assert_array_equal(rolled, np.roll(seam, k))


@pytest.mark.parametrize("wrap", [True, False])
def test_matches_brute_force_on_a_tiny_overlap(wrap):
    rng = np.random.default_rng(11)
    height, cols, alpha, beta = 4, 5, 1.3, 0.7
    for _ in range(3):
        difference = rng.uniform(0.0, 1.0, (height, cols)).astype(np.float32)
        cost = jnp.asarray(alpha * difference)
        seams = np.array(list(itertools.product(range(height), repeat=cols)))  # every seam
        along = (alpha * difference)[seams, np.arange(cols)].sum(1)
        ends = np.concatenate([seams, seams[:, :1]], 1) if wrap else seams
        jumps = (np.diff(ends, axis=1) ** 2).sum(1) * beta / height
        best = float((along + jumps).min())
        seam = optimal_seam(jnp.asarray(difference), alpha, beta, wrap=wrap)
        # The seam found, scored by the brute force's own formula, and by seam_cost.
        found = np.flatnonzero((seams == np.asarray(seam)).all(axis=1))
        assert found.size == 1 and float((along + jumps)[found[0]]) == pytest.approx(best, abs=1e-5)
        assert float(seam_cost(cost, seam, beta, wrap=wrap)) == pytest.approx(best, abs=1e-5)


def test_difference_is_normalised_grey_and_penalises_unseen_pixels():
    previous = np.full((4, 6, 3), 100.0, np.float32)
    current = previous + 51.0
    valid = np.ones((4, 6), bool)
    d = np.asarray(seam_difference(previous, current, valid, valid))
    np.testing.assert_allclose(d, 0.2, rtol=1e-5)
    valid[1, 2] = False
    d = np.asarray(seam_difference(previous, current, valid, np.ones((4, 6), bool)))
    assert d[1, 2] == UNSEEN_COST and d[0, 0] == pytest.approx(0.2)


def test_agrees_with_opencv_dp_seam_finder():
    # OpenCV's DpSeamFinder cuts an ordinary overlap (no wrap-around; its ends are pinned
    # near the overlap's corners), with the colour difference on both sides of the cut as
    # its cost. Plant a 3-row corridor where both frames agree; both seams must follow it.
    height, cols, top = 24, 120, 10
    v = np.arange(cols)
    path = np.rint(2 + 16 * np.sin(np.pi * v / (cols - 1))).astype(int)
    base = RNG.uniform(0, 255, (height, cols, 3)).astype(np.float32)
    sign = RNG.choice([-1.0, 1.0], (height, cols, 1))
    other = base + sign * RNG.uniform(60, 120, (height, cols, 1)).astype(np.float32)
    for d in (-1, 0, 1):
        rows = np.clip(path + d, 0, height - 1)
        other[rows, v] = base[rows, v]
    first = np.full((top + height, cols, 3), 128, np.float32)
    first[top:] = base
    second = np.full((height + top, cols, 3), 128, np.float32)
    second[:height] = other
    masks = cv2.detail.DpSeamFinder("COLOR").find(
        [first, second], [(0, 0), (0, top)],
        [cv2.UMat(np.full(first.shape[:2], 255, np.uint8)),
         cv2.UMat(np.full(second.shape[:2], 255, np.uint8))])
    kept_first = masks[0].get()[top:] > 0
    opencv_seam = np.where(kept_first.all(0), height, np.argmax(~kept_first, axis=0))
    difference = seam_difference(base, other, np.ones((height, cols), bool),
                                 np.ones((height, cols), bool))
    ours = np.asarray(optimal_seam(difference, 1.0, 0.5, wrap=False))
    inner = slice(8, cols - 8)  # OpenCV pins its ends to the corners
    assert np.mean(np.abs(ours - path) <= 1) == 1.0
    assert np.mean(np.abs(opencv_seam[inner] - path[inner]) <= 2) >= 0.95
    assert np.mean(np.abs(ours[inner] - opencv_seam[inner]) <= 2) >= 0.95
