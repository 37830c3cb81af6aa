"""The procedural wall: deterministic, region-consistent, periodic, all nine classes where
they belong."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sewer_jax.synth.wall import (CLASS_NAMES, Connection, WallSpec, iter_wall_sections,
                                  make_layout, paint_region, paint_rows, paint_wall)
from sewer_jax.synth.wall.layout import PatchCache
from sewer_jax.synth.wall.spec import CONNECTION, JOINT, OBSTACLE, RESIDUE, ROOT, SHAFT
from sewer_jax.synth.wall.surface import TILE

SHORT = WallSpec(length_m=4.0, seed=7, cols=600, defect_rate=6.0, connections_per_m=0.8)


def _same(a, b) -> None:
    for name in ("rgb", "labels", "height_mm", "gloss"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.fixture(scope="module")
def short_layout():
    return make_layout(SHORT)


@pytest.fixture(scope="module")
def short_wall():
    return paint_wall(SHORT)


def _histogram(spec: WallSpec, section_rows: int = 4096) -> np.ndarray:
    counts = np.zeros(len(CLASS_NAMES), np.int64)
    for region in iter_wall_sections(make_layout(spec), section_rows):
        counts += np.bincount(region.labels.ravel(), minlength=len(CLASS_NAMES))
    return counts


def test_region_arrays_and_grid(short_wall):
    wall = short_wall
    rows = SHORT.total_rows
    assert wall.rgb.shape == (rows, 600, 3) and wall.rgb.dtype == np.uint8
    assert wall.labels.shape == (rows, 600) and wall.labels.dtype == np.uint8
    assert wall.height_mm.dtype == np.float32 and wall.gloss.dtype == np.float32
    assert wall.gloss.min() >= 0.0 and wall.gloss.max() <= 1.0
    assert wall.labels.max() < len(CLASS_NAMES)
    assert wall.grid.rows == rows and wall.grid.cols == 600
    assert wall.grid.z0_m == pytest.approx(SHORT.z_start_m)
    assert wall.grid.mm_per_px == pytest.approx(np.pi * 300.0 / 600)
    assert rows == pytest.approx(4000.0 / wall.grid.mm_per_px, abs=1)


def test_deterministic_from_seed(short_wall):
    _same(paint_wall(SHORT), short_wall)
    other = paint_wall(dataclasses.replace(SHORT, seed=8))
    assert not np.array_equal(other.rgb, short_wall.rgb)
    assert not np.array_equal(other.labels, short_wall.labels)


def test_region_equals_rows_of_whole_wall(short_layout, short_wall):
    objects = [o for o in short_layout.objects if o.row1 - o.row0 > 40]
    assert objects
    cut = objects[0]
    starts = [(cut.row0 + cut.row1) // 2, 3 * TILE - 37, 5, SHORT.total_rows - 300]
    for a, rows in zip(starts, (333, 200, 700, 300)):
        z0 = SHORT.z_of(a) + 0.3 * SHORT.m_per_px  # snapped to the lattice
        region = paint_region(short_layout, z0, rows)
        assert region.grid.z0_m == pytest.approx(SHORT.z_of(a))
        for name in ("rgb", "labels", "height_mm", "gloss"):
            np.testing.assert_array_equal(getattr(region, name),
                                          getattr(short_wall, name)[a:a + rows],
                                          err_msg=f"{name} rows {a}:{a + rows}")


def test_sections_concatenate_to_the_wall(short_layout, short_wall):
    fresh = dataclasses.replace(short_layout, cache=PatchCache())
    parts = list(iter_wall_sections(fresh, 1000))
    assert [p.grid.rows for p in parts][:-1] == [1000] * (len(parts) - 1)
    for name in ("rgb", "labels", "height_mm", "gloss"):
        np.testing.assert_array_equal(np.concatenate([getattr(p, name) for p in parts]),
                                      getattr(short_wall, name), err_msg=name)


def test_texture_wraps_around_the_crown(short_wall):
    rgb = short_wall.rgb[SHORT.shaft_rows:-SHORT.shaft_rows].astype(np.float32)
    neighbours = np.abs(np.diff(rgb, axis=1)).mean()
    wrap = np.abs(rgb[:, 0] - rgb[:, -1]).mean()
    assert wrap < 1.5 * neighbours
    h = short_wall.height_mm[SHORT.shaft_rows:-SHORT.shaft_rows]
    assert np.abs(h[:, 0] - h[:, -1]).mean() < 1.5 * np.abs(np.diff(h, axis=1)).mean()


def test_object_across_the_crown_continues(short_layout):
    conn = next(o for o in short_layout.objects if isinstance(o, Connection))
    shift = int(round(SHORT.col_of(conn.theta_deg)))
    crown = dataclasses.replace(conn, theta_deg=0.0, col0=conn.col0 - shift,
                                col1=conn.col1 - shift)
    assert crown.col0 < 0 < crown.col1
    layout = dataclasses.replace(short_layout, objects=(crown,), stains=())  # shares the cache
    region = paint_rows(layout, crown.row0, crown.row1 - crown.row0)
    hole = region.labels == CONNECTION
    assert hole[:, 0].any() and hole[:, -1].any()
    # Mirror-symmetric about the crown up to the irregular edge: as many columns either side.
    left = hole[:, :SHORT.cols // 2].any(axis=0).sum()
    right = hole[:, SHORT.cols // 2:].any(axis=0).sum()
    assert abs(left - right) <= 0.15 * (left + right)
    assert region.height_mm[hole].min() < -30


def test_every_class_appears_on_a_long_wall():
    counts = _histogram(WallSpec(length_m=40.0, seed=0, cols=600, defect_rate=10.0,
                                 connections_per_m=0.3))
    missing = [CLASS_NAMES[k] for k in range(len(CLASS_NAMES)) if counts[k] == 0]
    assert not missing


@pytest.mark.parametrize("material", ["stoneware", "concrete"])
def test_background_fraction_of_a_default_wall(material):
    counts = _histogram(WallSpec(length_m=25.0, material=material, seed=3, cols=600))
    fractions = counts / counts.sum()
    assert 0.88 <= fractions[0] <= 0.97
    assert 0.003 <= fractions[1] <= 0.05  # joints: a few per cent at most
    assert fractions[SHAFT] == pytest.approx(2 * 0.6 / 25.0, abs=0.002)


def test_shaft_at_both_ends(short_wall):
    n = SHORT.shaft_rows
    assert n == round(0.6 / SHORT.m_per_px)
    labels = short_wall.labels
    assert (labels[:n] == SHAFT).all() and (labels[-n:] == SHAFT).all()
    assert not (labels[n:-n] == SHAFT).any()
    no_shaft = paint_wall(dataclasses.replace(SHORT, shaft_m=0.0))
    assert not (no_shaft.labels == SHAFT).any()


def test_rows_beyond_the_wall_continue_it(short_layout, short_wall):
    """A renderer may look past either end: the chambers (and the texture) go on."""
    before = paint_rows(short_layout, -200, 400)
    assert (before.labels == SHAFT).all()
    np.testing.assert_array_equal(before.rgb[200:], short_wall.rgb[:200])
    after = paint_rows(short_layout, SHORT.total_rows - 100, 300)
    assert (after.labels == SHAFT).all()
    np.testing.assert_array_equal(after.rgb[:100], short_wall.rgb[-100:])


def test_residue_lies_in_the_invert(short_wall):
    rows, cols = np.nonzero(short_wall.labels == RESIDUE)
    assert len(cols) > 0
    angle = cols * (2 * np.pi / SHORT.cols)
    mean = np.degrees(np.arctan2(np.sin(angle).mean(), np.cos(angle).mean())) % 360
    assert abs(mean - 180.0) < 15.0
    assert np.median(short_wall.height_mm[short_wall.labels == RESIDUE]) > 1.0


def test_relief_signs(short_wall):
    h, labels = short_wall.height_mm, short_wall.labels
    assert h[labels == CONNECTION].min() < -30.0
    assert np.median(h[labels == CONNECTION]) < -10.0
    long = paint_wall(WallSpec(length_m=12.0, seed=2, cols=600, defect_rate=25.0))
    assert (long.labels == OBSTACLE).any() and (long.labels == ROOT).any()
    assert np.median(long.height_mm[long.labels == ROOT]) > 2.0
    assert np.median(long.height_mm[long.labels == OBSTACLE]) > 10.0
    background = long.height_mm[long.labels == 0]
    assert np.abs(np.median(background)) < 3.0


def test_materials_differ_in_colour():
    def mean_rgb(material):
        wall = paint_wall(WallSpec(length_m=3.0, material=material, seed=1, cols=600,
                                   shaft_m=0.0))
        return wall.rgb[wall.labels == 0].reshape(-1, 3).astype(np.float64).mean(axis=0)

    stoneware, concrete = mean_rgb("stoneware"), mean_rgb("concrete")
    assert stoneware[0] - stoneware[2] > 40  # ochre/brown: red well above blue
    assert abs(concrete[0] - concrete[2]) < 25  # grey
    assert stoneware[0] - stoneware[2] > concrete[0] - concrete[2] + 30


def test_low_contrast_is_fainter():
    spec = WallSpec(length_m=3.0, seed=4, cols=600, shaft_m=0.0, material="concrete")
    normal = paint_wall(spec).rgb.astype(np.float32)
    faint = paint_wall(dataclasses.replace(spec, contrast=0.4)).rgb.astype(np.float32)
    assert faint.std(axis=(0, 1)).mean() < 0.75 * normal.std(axis=(0, 1)).mean()


def test_defect_rate_scales_counts():
    few = make_layout(WallSpec(length_m=60.0, seed=5, defect_rate=0.5)).counts()
    many = make_layout(WallSpec(length_m=60.0, seed=5, defect_rate=4.0)).counts()
    assert sum(many[k] for k in ("crack", "root", "residue", "spalling")) > \
        3 * sum(few[k] for k in ("crack", "root", "residue", "spalling"))
    assert few["joint"] == many["joint"]


def test_objects_in(short_layout):
    z0, z1 = 1.0, 1.5
    found = short_layout.objects_in(z0, z1)
    assert all(o.z0_m < z1 and o.z1_m > z0 for o in found)
    rest = [o for o in short_layout.objects if o not in found]
    assert all(o.z1_m <= z0 or o.z0_m >= z1 for o in rest)
    joints = [j.z_m for j in short_layout.joints]
    assert all(b - a > 0.3 for a, b in zip(joints, joints[1:]))


@pytest.mark.parametrize("change, word", [
    (dict(material="plastic"), "material"), (dict(diameter_mm=100.0), "diameter_mm"),
    (dict(diameter_mm=1200.0), "diameter_mm"), (dict(length_m=0.0), "length_m"),
    (dict(length_m=-3.0), "length_m"), (dict(cols=32), "cols"), (dict(cols=600.0), "cols"),
    (dict(contrast=0.0), "contrast"), (dict(defect_rate=-1.0), "defect_rate"),
    (dict(shaft_m=3.0), "shaft_m"), (dict(length_m=float("nan")), "length_m"),
    (dict(seed=1.5), "seed"), (dict(seed=-1), "seed"), (dict(seed=2 ** 32), "seed"),
    (dict(stains="yes"), "stains"),
])
def test_spec_validation(change, word):
    spec = dataclasses.replace(WallSpec(length_m=5.0), **change)
    with pytest.raises(ValueError, match=word):
        spec.validate()
    with pytest.raises(ValueError):
        make_layout(spec)


def test_a_joint_ring_is_whole_on_a_coarse_grid():
    """DN1000 in 300 columns (10.5 mm a pixel): a 14 mm gap is little more than a pixel,
    which the edges' noise could cross; every column still has joint pixels."""
    spec = WallSpec(length_m=6.0, cols=300, diameter_mm=1000.0, seed=0, shaft_m=0.0,
                    defect_rate=0.0, connections_per_m=0.0)
    layout = make_layout(spec)
    labels = paint_rows(layout, 0, spec.total_rows).labels
    checked = 0
    for joint in layout.joints:
        row = int(round(spec.row_of(joint.z_m)))
        reach = int(spec.px(joint.tilt_mm + joint.width_mm)) + 4
        if reach <= row < spec.total_rows - reach:
            assert (labels[row - reach:row + reach + 1] == JOINT).any(axis=0).all(), joint
            checked += 1
    assert checked >= 4
    with pytest.raises(ValueError):
        paint_rows(short_layout, 0, 0)
    with pytest.raises(ValueError):
        next(iter_wall_sections(short_layout, 0))


def test_patches_fade_out_inside_their_boxes():
    """An object's box must hold all of it: nothing but neutral values on the box border
    (else a region would show a straight cut where the box ends)."""
    from sewer_jax.synth.wall.objects import paint_object

    layout = make_layout(WallSpec(length_m=10.0, seed=3, cols=600, defect_rate=8.0,
                                  connections_per_m=0.6))
    for obj in layout.paint_items:
        patch = paint_object(obj, layout.spec)
        full_turn = obj.col1 - obj.col0 == layout.spec.cols
        edges = [np.s_[0], np.s_[-1]] + ([] if full_turn else [np.s_[:, 0], np.s_[:, -1]])
        for edge in edges:
            what = f"{obj.name} {obj.kind} #{obj.index} edge {edge}"
            assert patch.alpha[edge].max() < 0.02, what
            if patch.label is not None:
                assert not patch.label[edge].any(), what
            if patch.mul is not None:
                assert np.abs(patch.mul[edge] - 1).max() < 0.02, what
            if patch.height is not None:
                if patch.height_alpha is None:
                    assert np.abs(patch.height[edge]).max() < 0.05, what
                else:
                    assert patch.height_alpha[edge].max() < 0.02, what


def test_joint_offset_scale_zero_puts_every_section_on_the_nominal_axis():
    from sewer_jax.synth.wall import WallSpec, make_layout

    exact = make_layout(WallSpec(length_m=8.0, seed=7, joint_offset_scale=0.0))
    assert all(section.offset_mm == 0.0 for section in exact.sections)
    stepped = make_layout(WallSpec(length_m=8.0, seed=7))
    assert any(section.offset_mm > 0.0 for section in stepped.sections)
