"""sewer_jax.report.observations and .codes: hand-made label maps with known objects."""

from __future__ import annotations

import csv
import json
import math

import cv2
import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.config import ReportConfig, load_config
from sewer_jax.geometry import WallGrid
from sewer_jax.report import extract_observations, occupied_arc, wrap_components
from sewer_jax.report.codes import crack_orientation, in_lower_half
from sewer_jax.report.observations import (SPEC_COLUMNS, clock_hours, unsure_observations,
                                           write_observations)
from sewer_jax.synth.wall.spec import (CONNECTION, CRACK, JOINT, OBSTACLE, RESIDUE, ROOT, SHAFT,
                                       SPALLING)

COLS = 1200
DIAMETER_MM = COLS / math.pi  # 1 mm per pixel: rows and columns read as millimetres
Z0 = 2.0


def grid_of(rows: int) -> WallGrid:
    return WallGrid.for_pipe(DIAMETER_MM, rows=rows, z0_m=Z0, cols=COLS)


def col_of_deg(deg: float) -> int:
    return round(deg / 360.0 * COLS) % COLS


def z_edge(row: float) -> float:
    return Z0 + row / 1000.0


@pytest.fixture(scope="module")
def planted():
    """A 3 m map: shafts at both ends, a joint ring, and one object per interesting case."""
    rows = 3000
    labels = np.zeros((rows, COLS), np.uint8)
    labels[0:150, :] = SHAFT                                   # start node
    labels[2850:3000, :] = SHAFT                               # end node
    labels[1000:1020, :] = JOINT                               # ring at 3.0 m
    labels[300:700, col_of_deg(330):] = RESIDUE                # 11 -> 1 o'clock over the crown
    labels[300:700, :col_of_deg(30) + 1] = RESIDUE
    labels[1200:1700, col_of_deg(160):col_of_deg(200)] = RESIDUE      # settled on the invert
    labels[1800:2300, 300:302] = CRACK                         # 0.5 m longitudinal at 3 o'clock
    labels[2400:2404, col_of_deg(200):col_of_deg(260)] = CRACK  # circumferential, 4 rows
    labels[1040:1080, 880:920] = ROOT                          # 2 cm after the joint ring
    labels[2500:2540, 880:920] = ROOT                          # far from any joint
    labels[200:230, 600:630] = CONNECTION
    labels[2600:2630, 100:130] = OBSTACLE
    labels[2700:2702, 500:502] = SPALLING                      # a speck: opened away
    labels[2750:2755, 700:705] = OBSTACLE                      # 0.25 cm²: under min_area
    labels[2760:2765, 800:805] = 255                           # not annotated: ignored
    confidence = np.full(labels.shape, 0.5, np.float32)
    confidence[1800:2300, 300:302] = 0.9
    observations = extract_observations(labels, confidence, grid_of(rows),
                                        config=ReportConfig())
    return labels, confidence, observations


def find(observations, class_name, z_near):
    hits = [o for o in observations if o.class_name == class_name
            and o.z_start_m - 0.01 <= z_near <= o.z_end_m + 0.01]
    assert len(hits) == 1, (class_name, z_near, hits)
    return hits[0]


def test_every_planted_object_is_found_once_and_specks_are_not(planted):
    _, _, observations = planted
    counts = {}
    for o in observations:
        counts[o.class_name] = counts.get(o.class_name, 0) + 1
    assert counts == {"shaft": 2, "joint": 1, "residue": 2, "crack": 2, "root": 2,
                      "connection": 1, "obstacle": 1}
    assert [o.id for o in observations] == list(range(1, len(observations) + 1))
    assert [o.z_start_m for o in observations] == sorted(o.z_start_m for o in observations)


def test_object_across_the_crown_is_one_object_reading_11_to_1(planted):
    _, _, observations = planted
    residue = find(observations, "residue", z_edge(500))
    assert residue.clock_from == 11 and residue.clock_to == 1
    assert residue.clock_from_deg == pytest.approx(330.0) and residue.clock_to_deg == pytest.approx(30.0)
    assert residue.col_start == col_of_deg(330) and residue.col_span == 201
    assert residue.code_en13508 == "BBB" and residue.code_pacp == "DAZ"  # on the wall: attached
    assert residue.area_cm2 == pytest.approx(400 * 201 / 100.0)


def test_distances_lengths_and_the_continuous_flag(planted):
    _, _, observations = planted
    crack = find(observations, "crack", z_edge(2000))
    assert crack.z_start_m == pytest.approx(z_edge(1799.5), abs=1e-6)
    assert crack.z_end_m == pytest.approx(z_edge(2299.5), abs=1e-6)
    assert crack.length_m == pytest.approx(0.5, abs=1e-6) and crack.continuous
    short = find(observations, "crack", z_edge(2402))
    assert short.length_m == pytest.approx(0.004, abs=1e-6) and not short.continuous
    settled = find(observations, "residue", z_edge(1500))
    assert settled.length_m == pytest.approx(0.5, abs=1e-6) and settled.continuous
    connection = find(observations, "connection", z_edge(215))
    assert connection.length_m == pytest.approx(0.03, abs=1e-6) and not connection.continuous


def test_crack_codes_follow_orientation_and_width(planted):
    _, _, observations = planted
    longitudinal = find(observations, "crack", z_edge(2000))
    assert (longitudinal.clock_from, longitudinal.clock_to) == (3, 3)
    assert longitudinal.crack_width_mm == pytest.approx(2.0, rel=0.05)
    assert longitudinal.code_en13508 == "BABBA" and longitudinal.code_pacp == "CL"
    circumferential = find(observations, "crack", z_edge(2402))
    assert (circumferential.clock_from, circumferential.clock_to) == (7, 9)  # 200 deg -> 259.7
    assert circumferential.code_en13508 == "BABBB" and circumferential.code_pacp == "CC"


def test_residue_shaft_joint_and_root_codes(planted):
    _, _, observations = planted
    settled = find(observations, "residue", z_edge(1500))
    assert (settled.code_en13508, settled.code_pacp) == ("BBC", "DSZ")
    assert (settled.clock_from, settled.clock_to) == (5, 7)
    start, end = (o for o in observations if o.class_name == "shaft")
    assert (start.code_en13508, start.code_pacp) == ("BCD", "AMH")
    assert (end.code_en13508, end.code_pacp) == ("BCE", "AMH")
    joint = find(observations, "joint", z_edge(1010))
    assert (joint.code_en13508, joint.code_pacp) == ("", "")
    assert (joint.clock_from, joint.clock_to) == (12, 12) and joint.col_span == COLS
    near = find(observations, "root", z_edge(1060))
    far = find(observations, "root", z_edge(2520))
    assert near.at_joint and not far.at_joint
    assert (near.code_en13508, near.code_pacp) == ("BBAB", "RFJ")
    assert far.code_pacp == "RFB"
    assert find(observations, "connection", z_edge(215)).code_en13508 == "BCA"
    assert find(observations, "obstacle", z_edge(2615)).code_en13508 == "BBE"


def test_confidence_is_the_mean_over_the_object(planted):
    _, _, observations = planted
    assert find(observations, "crack", z_edge(2000)).confidence == pytest.approx(0.9)
    assert find(observations, "connection", z_edge(215)).confidence == pytest.approx(0.5)
    labels, _, _ = planted
    without = extract_observations(labels, None, grid_of(labels.shape[0]))
    assert all(o.confidence is None for o in without)


def test_unsure_defects_are_left_out_and_named(planted):
    labels, confidence, observations = planted
    grid = grid_of(labels.shape[0])
    unsure_map = confidence.copy()
    unsure_map[2500:2540, 880:920] = 0.3    # the root far from the joint
    unsure_map[0:150, :] = 0.2              # the start shaft: a landmark, listed whatever
    listed = extract_observations(labels, unsure_map, grid)
    unsure = unsure_observations(labels, unsure_map, grid)
    assert [o.class_name for o in unsure] == ["root"]
    assert find(unsure, "root", z_edge(2500)).confidence == pytest.approx(0.3)
    assert len(listed) == len(observations) - 1
    assert find(listed, "shaft", z_edge(0)).confidence == pytest.approx(0.2)
    off = ReportConfig(min_confidence=0.0)
    assert len(extract_observations(labels, unsure_map, grid, config=off)) == len(observations)
    assert unsure_observations(labels, unsure_map, grid, config=off) == []
    assert unsure_observations(labels, None, grid) == []


def test_config_thresholds_change_the_result(planted):
    labels, _, _ = planted
    grid = grid_of(labels.shape[0])
    cfg = load_config(overrides=["report.continuous_m=0.6", "report.joint_distance_m=0.01",
                                 "report.min_area_cm2=0.01", "report.opening_px=1"])
    observations = extract_observations(labels, None, grid, config=cfg)
    assert not any(o.continuous for o in observations)
    assert not find(observations, "root", z_edge(1060)).at_joint
    tiny = find(observations, "obstacle", z_edge(2752))
    assert tiny.area_cm2 == pytest.approx(0.25)
    assert find(observations, "spalling", z_edge(2701)).area_cm2 == pytest.approx(0.04)


def test_wrap_components_against_cv2_on_a_rolled_map():
    rng = np.random.default_rng(3)
    mask = cv2.dilate((rng.random((200, 300)) > 0.997).astype(np.uint8), np.ones((7, 7)))
    mask[:, 150] = 0  # an empty column: rolled to the edge, the seam cuts nothing
    ids, count = wrap_components(mask.astype(bool))
    reference, _ = cv2.connectedComponents(np.roll(mask, -150, axis=1), connectivity=8)
    assert count == reference - 1
    assert ids.max() == count and set(np.unique(ids)) == set(range(count + 1))
    # A blob over the seam, touching it only diagonally, is one object, not two.
    mask = np.zeros((20, 40), bool)
    mask[5:8, 38:40] = True
    mask[8:10, 0:3] = True
    ids, count = wrap_components(mask)
    assert count == 1 and ids[5, 39] == ids[9, 0] == 1


def test_occupied_arc_takes_the_complement_of_the_widest_gap():
    assert occupied_arc(np.r_[1190:1200, 0:10], 1200) == (1190, 20)
    assert occupied_arc(np.array([5]), 1200) == (5, 1)
    assert occupied_arc(np.arange(1200), 1200) == (0, 1200)
    assert occupied_arc(np.r_[100:200, 600:800], 1200) == (100, 700)  # gap 800..99 wider
    assert occupied_arc(np.r_[100:200, 800:900], 1200) == (800, 600)  # gap 200..799 wider


def test_code_geometry_helpers():
    assert crack_orientation(0.5, 0.01, 0.0) == "longitudinal"
    assert crack_orientation(0.01, 0.5, 0.0) == "circumferential"
    assert crack_orientation(0.2, 0.2, 0.95) == "helical"
    assert crack_orientation(0.2, 0.2, 0.1) == "complex"
    assert in_lower_half(150.0, 210.0, False) and not in_lower_half(60.0, 120.0, False)
    assert not in_lower_half(330.0, 30.0, False) and not in_lower_half(0.0, 0.0, True)


def test_helical_crack_is_coded_spiral():
    labels = np.zeros((600, COLS), np.uint8)
    for k in range(400):  # one diagonal line, 45 degrees on the wall
        labels[100 + k, 400 + k:402 + k] = CRACK
    (crack,) = extract_observations(labels, None, grid_of(600))
    assert crack.code_pacp == "CS" and crack.code_en13508.endswith("D")


def test_object_across_mosaic_sections_is_one_object(tmp_path, planted):
    labels, _, whole = planted
    grid = grid_of(labels.shape[0])
    io.write_mosaic(tmp_path, labels, grid, DIAMETER_MM, stem="labels", section_rows=512)
    assert (tmp_path / "labels-001.png").is_file()  # rows 512..1023 hold the ring's start
    read, read_grid, _ = io.read_mosaic(tmp_path, "labels", unchanged=True)
    again = extract_observations(read, None, read_grid)
    assert again == extract_observations(labels, None, grid)
    assert len(again) == len(whole)


def test_write_observations_csv_and_json(tmp_path, planted):
    _, _, observations = planted
    csv_path, json_path = write_observations(tmp_path, observations, grid=grid_of(3000))
    with csv_path.open() as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0].keys())[:len(SPEC_COLUMNS)] == SPEC_COLUMNS
    assert len(rows) == len(observations)
    crack = next(r for r in rows if r["code_pacp"] == "CL")
    assert crack["continuous"] == "true" and float(crack["length_m"]) == pytest.approx(0.5)
    assert rows[0]["class"] == "shaft" and rows[0]["confidence"] == "0.5000"
    document = json.loads(json_path.read_text())
    assert document["format"] == "sewer-jax/observations@1" and document["grid"]["cols"] == COLS
    assert WallGrid.from_sidecar(document["grid"]) == grid_of(3000)  # read back as a sidecar
    assert [r["id"] for r in document["observations"]] == [o.id for o in observations]
    assert document["observations"][0]["class"] == "shaft"
    assert not list(tmp_path.glob(".*.tmp"))


def test_bad_inputs_raise_clear_errors():
    grid = grid_of(10)
    with pytest.raises(ValueError, match="uint8"):
        extract_observations(np.zeros((10, COLS), np.int32), None, grid)
    with pytest.raises(ValueError, match="grid"):
        extract_observations(np.zeros((11, COLS), np.uint8), None, grid)
    with pytest.raises(ValueError, match="confidence"):
        extract_observations(np.zeros((10, COLS), np.uint8), np.zeros((10, 5)), grid)
    labels = np.zeros((10, COLS), np.uint8)
    labels[2:8, 10:20] = OBSTACLE
    for bad, shown in ((np.nan, "NaN"), (200.0, "200.0"), (-0.5, "-0.5")):
        confidence = np.full(labels.shape, 0.5, np.float32)
        confidence[4, 12] = bad  # a NaN read as unsure moved even a joint off the list
        with pytest.raises(ValueError, match=rf"confidence must be a probability.*{shown}"):
            extract_observations(labels, confidence, grid)


def test_a_record_json_refuses_leaves_neither_file(tmp_path, planted):
    """The two files are written together or not at all: the CSV is not written first."""
    import dataclasses
    _, _, observations = planted
    broken = [dataclasses.replace(observations[0], confidence=float("nan")), *observations[1:]]
    with pytest.raises(ValueError, match="JSON"):
        write_observations(tmp_path, broken)
    assert list(tmp_path.iterdir()) == []


def test_diagonal_cracks_are_as_wide_as_straight_ones():
    """The skeleton's length counts a diagonal step as √2: a pixel count made a crack at 45°
    √2 times wider than the same crack along the pipe."""
    rows = np.arange(100, 400)
    grid = grid_of(500)
    widths = {}
    for name, columns in (("along", lambda r: np.full_like(r, 600)),
                          ("diagonal", lambda r: r + 300)):
        labels = np.zeros((500, COLS), np.uint8)
        for offset in range(6):  # 6 pixels across each row: 6 / √2 ≈ 4.24 px wide on the slant
            labels[rows, columns(rows) + offset] = CRACK
        (crack,) = extract_observations(labels, None, grid)
        widths[name] = crack.crack_width_mm
    assert widths["along"] == pytest.approx(6.0, rel=0.03)
    assert widths["diagonal"] == pytest.approx(6.0 / math.sqrt(2.0), rel=0.05)


def test_fragments_closer_than_the_group_distance_are_one_object():
    labels = np.zeros((400, COLS), np.uint8)
    labels[100:140, 500:530] = CONNECTION
    labels[100:140, 540:570] = CONNECTION   # 10 mm gap (a root across the opening): merged
    labels[100:140, 630:660] = CONNECTION   # 60 mm further: a second connection
    labels[300:340, 1190:] = CONNECTION     # 15 mm gap over the seam: merged
    labels[300:340, 5:20] = CONNECTION
    observations = extract_observations(labels, None, grid_of(400))
    spans = sorted((o.col_start, o.col_span) for o in observations)
    assert spans == [(500, 70), (630, 30), (1190, 30)]
    merged = next(o for o in observations if o.col_start == 500)
    assert merged.area_cm2 == pytest.approx(40 * 60 / 100.0)  # its own pixels, not the gap
    apart = extract_observations(labels, None, grid_of(400),
                                 config=ReportConfig(group_distance_m=0.0))
    assert len(apart) == 5


def test_the_fragments_of_a_shaft_are_one_node():
    labels = np.zeros((400, COLS), np.uint8)
    labels[0:40, 100:400] = SHAFT
    labels[0:40, 460:520] = SHAFT    # 60 mm apart: one node
    labels[0:40, 1150:] = SHAFT      # and 150 mm from column 100 the other way, over the seam
    labels[300:400, :] = SHAFT       # 0.26 m along the pipe from the first: still one node
    node = extract_observations(labels, None, grid_of(400))
    assert len(node) == 1 and node[0].class_name == "shaft" and node[0].col_span == COLS
    apart = extract_observations(labels, None, grid_of(400),
                               config=ReportConfig(shaft_group_distance_m=0.02))
    assert len(apart) == 4


def test_clock_positions_follow_theta0():
    grid = WallGrid.for_pipe(DIAMETER_MM, rows=200, z0_m=Z0, cols=COLS, theta0_deg=90.0)
    labels = np.zeros((200, COLS), np.uint8)
    labels[50:90, 0:101] = OBSTACLE            # column 0 is 3 o'clock: 90 -> 120 degrees
    labels[120:160, 1100:] = SPALLING          # 60 -> 90 degrees, up to the seam
    labels[120:160, :3] = SPALLING             # ... and over it
    observations = {o.class_name: o for o in extract_observations(labels, None, grid)}
    obstacle, spalling = observations["obstacle"], observations["spalling"]
    assert (obstacle.clock_from_deg, obstacle.clock_to_deg) == (90.0, 120.0)
    assert (obstacle.clock_from, obstacle.clock_to) == (3, 4)
    assert spalling.clock_from_deg == pytest.approx(60.0) and spalling.clock_to_deg == pytest.approx(90.6)
    assert (spalling.clock_from, spalling.clock_to) == (2, 3)
    # A hair before 0 degrees rounds to 0, not to 360 (clock_from_deg lies in [0, 360)).
    tilted = WallGrid.for_pipe(DIAMETER_MM, rows=200, z0_m=Z0, cols=COLS, theta0_deg=-1e-4)
    (obstacle,) = extract_observations(np.where(labels == OBSTACLE, labels, 0), None, tilted)
    assert obstacle.clock_from_deg == 0.0 and obstacle.clock_from == 12


def test_half_hours_round_clockwise_and_distances_stay_exact_far_down_the_pipe():
    z0 = 250.0  # float32 holds 250 m to 15 µm only
    grid = WallGrid.for_pipe(DIAMETER_MM, rows=200, z0_m=z0, cols=COLS)
    labels = np.zeros((200, COLS), np.uint8)
    for row, half_hour_col in zip((20, 80, 140), (50, 550, 1150)):  # 0:30, 5:30, 11:30
        labels[row:row + 20, half_hour_col:half_hour_col + 10] = OBSTACLE
    observations = sorted(extract_observations(labels, None, grid), key=lambda o: o.z_start_m)
    assert [o.clock_from for o in observations] == [1, 6, 12]
    half_hours = np.radians(np.arange(12) * 30.0 + 15.0)  # 0:30 ... 11:30
    assert clock_hours(half_hours).tolist() == list(range(1, 13))
    assert clock_hours(np.arange(COLS) * 2 * np.pi / COLS)[50::100].tolist() == list(range(1, 13))
    assert [o.z_start_m for o in observations] == pytest.approx(
        [z0 + (row - 0.5) / 1000 for row in (20, 80, 140)], abs=1e-9, rel=0)
    assert [o.length_m for o in observations] == pytest.approx([0.020] * 3, abs=1e-9, rel=0)


def test_only_defects_are_continuous():
    labels = np.zeros((1000, COLS), np.uint8)
    labels[0:410, :] = SHAFT                          # a 0.41 m opening: the start node
    labels[500:900, 300:302] = CRACK                  # a 0.4 m crack
    observations = {o.class_name: o for o in extract_observations(labels, None, grid_of(1000))}
    assert observations["shaft"].length_m > 0.3 and not observations["shaft"].continuous
    assert observations["crack"].continuous


def test_codes_from_geometry_alone():
    from sewer_jax.report.codes import Geometry, assign_codes

    def geometry(**changes):
        base = dict(length_m=0.1, arc_m=0.01, arc_from_deg=80.0, arc_to_deg=100.0,
                    full_ring=False, area_cm2=5.0, at_joint=False, nearer_start=True,
                    crack_width_mm=2.0)
        return Geometry(**{**base, **changes})

    assert assign_codes("crack", geometry(crack_width_mm=0.5)).en13508 == "BABAA"
    assert assign_codes("crack", geometry(crack_width_mm=8.0)).en13508 == "BABCA"
    assert assign_codes("root", geometry(area_cm2=150.0)).en13508 == "BBAC"
    assert assign_codes("root", geometry(area_cm2=150.0)).pacp == "RMB"
    assert assign_codes("residue", geometry()).en13508 == "BBB"  # at 3 o'clock: attached
    assert assign_codes("residue", geometry(arc_from_deg=170.0, arc_to_deg=190.0)).pacp == "DSZ"
    assert assign_codes("shaft", geometry(nearer_start=False)).en13508 == "BCE"
    assert (assign_codes("spalling", geometry()).en13508,
            assign_codes("obstacle", geometry()).pacp) == ("BAF", "OBZ")
    with pytest.raises(ValueError, match="background"):
        assign_codes("background", geometry())
