"""The label clean-up: patches inside an opening become the opening, nothing else moves."""

from __future__ import annotations

import numpy as np
import pytest

from sewer_jax.config import ConfigError, load_config
from sewer_jax.segment.cleanup import (OpeningCleanup, StreamedCleanup, absorb_into_openings,
                                      row_bands)
from sewer_jax.synth.wall.spec import CLASS_NAMES

BACKGROUND, JOINT, CONNECTION, RESIDUE, CRACK, ROOT, OBSTACLE, SPALLING, SHAFT = range(9)
assert CLASS_NAMES[CONNECTION] == "connection" and CLASS_NAMES[SHAFT] == "shaft"


def disc(labels, centre, radius, value):
    rows, cols = np.indices(labels.shape)
    dc = (cols - centre[1] + labels.shape[1] / 2) % labels.shape[1] - labels.shape[1] / 2
    labels[(rows - centre[0]) ** 2 + dc ** 2 <= radius ** 2] = value


def test_patches_inside_a_connection_become_connection_and_others_stay():
    labels = np.zeros((120, 200), np.uint8)
    disc(labels, (40, 60), 25, CONNECTION)
    labels[35:45, 55:65] = OBSTACLE          # inside the opening
    labels[38:42, 58:62] = RESIDUE           # nested in the obstacle: goes with it
    labels[90:100, 150:160] = OBSTACLE       # on plain wall
    labels[10:12, 100:180] = CRACK           # on plain wall
    labels[60:62, :] = JOINT
    before = labels.copy()
    out = absorb_into_openings(labels)
    np.testing.assert_array_equal(labels, before)  # not in place
    expected = before.copy()
    expected[35:45, 55:65] = CONNECTION
    np.testing.assert_array_equal(out, expected)


def test_the_border_fraction_decides_a_patch_half_in_an_opening():
    labels = np.zeros((60, 100), np.uint8)
    labels[10:50, 10:50] = SHAFT
    labels[20:30, 45:65] = ROOT  # its border: about a third shaft, the rest wall
    border = np.zeros_like(labels, bool)
    border[19:31, 44:66] = True
    border[20:30, 45:65] = False
    share = np.mean(labels[border] == SHAFT)
    assert 0.25 < share < 0.45
    kept = absorb_into_openings(labels, border_fraction=share + 0.01)
    np.testing.assert_array_equal(kept, labels)
    taken = absorb_into_openings(labels, border_fraction=share - 0.01)
    assert (taken[20:30, 45:65] == SHAFT).all() and (taken == ROOT).sum() == 0


def test_an_opening_across_the_seam_absorbs_across_it():
    labels = np.zeros((80, 160), np.uint8)
    disc(labels, (40, 0), 20, CONNECTION)
    labels[35:45, 155:] = SPALLING
    labels[35:45, :5] = SPALLING  # one patch: the columns wrap round the pipe
    out = absorb_into_openings(labels)
    assert (out == SPALLING).sum() == 0
    assert (out[35:45, 155:] == CONNECTION).all() and (out[35:45, :5] == CONNECTION).all()


def test_off_batches_and_what_may_be_absorbed():
    labels = np.zeros((2, 50, 80), np.uint8)
    disc(labels[0], (25, 40), 15, CONNECTION)
    labels[0, 22:28, 37:43] = JOINT
    labels[1] = labels[0]
    labels[1, 22:28, 37:43] = ROOT
    np.testing.assert_array_equal(absorb_into_openings(labels, border_fraction=0.0), labels)
    out = absorb_into_openings(labels)
    np.testing.assert_array_equal(out[0], labels[0])  # joints are not absorbed by default
    assert (out[1] == ROOT).sum() == 0
    np.testing.assert_array_equal(out[1], absorb_into_openings(labels[1]))
    with_joints = OpeningCleanup(absorbable=("joint", "root"))(labels)
    assert (with_joints == JOINT).sum() == 0 and (with_joints == ROOT).sum() == 0
    np.testing.assert_array_equal(OpeningCleanup(border_fraction=0.0)(labels), labels)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="unknown absorbable"):
        OpeningCleanup(absorbable=("moss",))
    with pytest.raises(ValueError, match="border_fraction"):
        OpeningCleanup(border_fraction=1.5)
    with pytest.raises(ValueError, match="uint8"):
        absorb_into_openings(np.zeros((4, 4), np.int32))
    with pytest.raises(ConfigError, match="absorb_classes"):
        load_config(None, ["segment.absorb_classes=[connection]"])
    cfg = load_config(None, ["segment.absorb_classes=[root]",
                             "segment.absorb_border_fraction=0.7"]).segment
    assert OpeningCleanup.from_config(cfg) == OpeningCleanup(0.7, ("root",))


def test_row_bands_cover_occupied_rows_with_margin():
    present = np.zeros(100, bool)
    present[[10, 12, 40, 99]] = True
    assert row_bands(present, 3) == [(7, 16), (37, 44), (96, 100)]
    assert row_bands(present, 15) == [(0, 56), (84, 100)]
    assert row_bands(np.zeros(5, bool), 3) == []


def busy_map(rows, cols, seed):
    """Openings, patches in and beside them, speckle and long strands along the pipe (regions
    that cross any cut), some across the seam."""
    rng = np.random.default_rng(seed)
    labels = np.zeros((rows, cols), np.uint8)
    for _ in range(rows // 25):
        centre = (int(rng.integers(0, rows)), int(rng.integers(0, cols)))
        disc(labels, centre, int(rng.integers(5, 20)), int(rng.choice([CONNECTION, SHAFT])))
        disc(labels, centre, int(rng.integers(2, 8)), int(rng.choice([OBSTACLE, ROOT])))
    speckle = rng.random((rows, cols)) < 0.01
    labels[speckle] = rng.choice([RESIDUE, CRACK, SPALLING], int(speckle.sum()))
    for _ in range(3):  # strands along the pipe, some inside openings
        col, top = int(rng.integers(0, cols)), int(rng.integers(0, rows // 2))
        labels[top:top + int(rng.integers(20, rows)), col:col + 2] = RESIDUE
    return labels


@pytest.mark.parametrize("seed", range(4))
def test_the_streamed_clean_up_is_the_whole_maps_cut_into_pieces(seed):
    labels = busy_map(400, 90, seed)
    cleanup = OpeningCleanup()
    whole = cleanup(labels)
    assert not np.array_equal(whole, labels)  # something was absorbed: a test, not a copy
    rng = np.random.default_rng(100 + seed)
    cuts = np.unique(rng.integers(1, 400, 12))
    stream = StreamedCleanup(cleanup)
    assert stream.push(labels[:0]).shape == (0, 90)  # nothing in, nothing out
    blocks = np.split(labels, cuts)
    pieces = [stream.push(block) for block in blocks]
    handed, pushed = (np.cumsum([len(part) for part in parts]) for parts in (pieces, blocks))
    assert (handed < pushed).any()  # rows were held back for regions still open
    np.testing.assert_array_equal(np.concatenate(pieces + [stream.finish()]), whole)
    # the settled rows are final: more rows below never change them
    settled = cleanup.settled_rows(labels[:200])
    np.testing.assert_array_equal(cleanup(labels[:200])[:settled], whole[:settled])
    off = StreamedCleanup(OpeningCleanup(border_fraction=0.0))
    pieces = [off.push(labels[:10]), off.push(labels[10:]), off.finish()]
    np.testing.assert_array_equal(np.concatenate(pieces), labels)
    assert StreamedCleanup(None).finish().shape[0] == 0
