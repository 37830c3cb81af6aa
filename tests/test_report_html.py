"""sewer_jax.report.html and ``sewer-jax report``: a self-contained, well-formed report.html."""

from __future__ import annotations

import base64
import json
import math
import os
import shutil
import subprocess
from html.parser import HTMLParser

import cv2
import numpy as np
import pytest

from sewer_jax import io
from sewer_jax.cli import main
from sewer_jax.config import load_config
from sewer_jax.geometry import WallGrid, axis_poses
from sewer_jax.report import extract_observations, write_report
from sewer_jax.report.html import label_overlay, shrink_labels, shrink_mosaic, thumbnail
from sewer_jax.synth.wall.spec import CLASS_COLOURS, CRACK, JOINT, OBSTACLE, RESIDUE, ROOT, SHAFT

COLS = 240
DIAMETER_MM = 300.0
VOID = {"area", "base", "br", "col", "embed", "hr", "img", "input", "link", "meta", "source",
        "track", "wbr"}


def planted_run(rows: int = 1600):
    """A wall with texture and a few objects; one crack crosses the crown."""
    rng = np.random.default_rng(7)
    grid = WallGrid.for_pipe(DIAMETER_MM, rows=rows, cols=COLS)
    mosaic = rng.integers(90, 160, (rows, COLS, 3), dtype=np.uint8)
    labels = np.zeros((rows, COLS), np.uint8)
    labels[:60] = SHAFT
    labels[400:406] = JOINT
    labels[200:600, 230:] = RESIDUE
    labels[200:600, :12] = RESIDUE
    labels[800:1300, 50] = CRACK  # one pixel wide: must survive the shrinking
    labels[420:440, 100:120] = ROOT
    return mosaic, labels, grid


class Checker(HTMLParser):
    """Collects unbalanced tags and every URL an attribute points to."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.stack, self.problems, self.urls, self.tags = [], [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))
        for name, value in attrs:
            if name in ("src", "href", "action", "poster") and value is not None:
                self.urls.append(value)
        if tag not in VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack[-1] != tag:
            self.problems.append(f"unexpected </{tag}> with open {self.stack[-3:]}")
        else:
            self.stack.pop()


def check_html(text: str) -> Checker:
    checker = Checker()
    checker.feed(text)
    checker.close()
    assert not checker.problems, checker.problems[:5]
    assert checker.stack == [], checker.stack
    assert all(u.startswith(("data:", "#")) for u in checker.urls), \
        [u[:60] for u in checker.urls if not u.startswith(("data:", "#"))]
    assert "http://" not in text and "https://" not in text and "@import" not in text
    return checker


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    mosaic, labels, grid = planted_run()
    observations = extract_observations(labels, None, grid)
    out = tmp_path_factory.mktemp("report")
    path_png = out / "path.png"
    io.write_image(path_png, np.full((40, 60, 3), 200, np.uint8))
    config = load_config(overrides=["report.mosaic_cols=120", "report.tile_rows=300"])
    html_path = write_report(out, inspection_summary={"pipe": "DN300 stoneware", "frames": 40},
                             mosaic_rgb=mosaic, labels=labels, grid=grid,
                             observations=observations, path_png=path_png,
                             timings={"unroll": 2.0, "segmentation": 3.5},
                             model_info={"name": "frrn-test"}, config=config)
    return html_path, observations, grid


def test_report_is_well_formed_and_self_contained(report):
    html_path, observations, grid = report
    text = html_path.read_text(encoding="utf-8")
    checker = check_html(text)
    images = [attrs for tag, attrs in checker.tags if tag == "img"]
    tiles = math.ceil(grid.rows / 2 / 300)  # shrink factor 2, 300 displayed rows per tile
    assert sum(a.get("class") == "wall" for a in images) == tiles
    assert sum(a.get("class") == "labels" for a in images) == tiles
    assert sum(a.get("class") == "thumb" for a in images) == len(observations)
    assert any(a.get("alt") == "camera path" for a in images)
    for attrs in images:  # every embedded image decodes
        data = base64.b64decode(attrs["src"].split(",", 1)[1])
        assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) is not None
    for needle in ("DN300 stoneware", "frrn-test", "5.5 s", 'id="overlay-toggle"',
                   'id="overlay-opacity"', "<script>"):
        assert needle in text


def test_observation_table_is_sorted_by_distance_with_codes(report):
    html_path, observations, _ = report
    checker = check_html(html_path.read_text(encoding="utf-8"))
    row_ids = [int(a["id"][4:]) for tag, a in checker.tags
               if tag == "tr" and a.get("id", "").startswith("obs-")]
    by_distance = sorted(observations, key=lambda o: o.z_start_m)
    assert row_ids == [o.id for o in by_distance]
    markers = [a for tag, a in checker.tags if tag == "a" and a.get("class") == "marker"]
    crown = next(o for o in observations if o.class_name == "residue")
    assert crown.col_start + crown.col_span > COLS  # over the seam: one box on each side
    assert len(markers) == len(observations) + 1
    assert sum(a["data-obs"] == str(crown.id) for a in markers) == 2


def test_the_first_row_reads_zero_metres_not_minus_zero(report):
    """The shaft starts at row 0, whose outer edge lies half a pixel before 0 m."""
    html_path, observations, _ = report
    text = html_path.read_text(encoding="utf-8")
    shaft = next(o for o in observations if o.class_name == "shaft")
    assert shaft.z_start_m < 0 and round(shaft.z_start_m, 2) == 0
    assert "-0.00" not in text
    assert f'<tr id="obs-{shaft.id}">' in text and "<td class=num>0.00</td>" in text


def test_shrunk_labels_keep_thin_objects_and_overlay_colours():
    _, labels, _ = planted_run()
    small = shrink_labels(labels, 4)
    assert small.shape == (400, 60)
    assert (small[200:325, 12] == CRACK).all()  # the 1-px crack at column 50 -> 50 // 4
    labels_255 = labels.copy()
    labels_255[1500:, :] = 255
    overlay = label_overlay(shrink_labels(labels_255, 4))
    assert (overlay[375:, :, 3] == 0).all()  # not annotated: transparent
    assert (overlay[210, 12, :3] == CLASS_COLOURS[CRACK]).all() and overlay[210, 12, 3] == 255
    assert (overlay[300, 30, 3] == 0)
    rgb = np.arange(8 * 6 * 3, dtype=np.uint8).reshape(8, 6, 3)
    block_means = rgb.reshape(4, 2, 3, 2, 3).mean(axis=(1, 3))
    assert np.abs(shrink_mosaic(rgb, 2) - block_means).max() <= 0.5  # rounding only


def test_thumbnail_of_an_object_across_the_seam_shows_both_sides():
    mosaic, labels, grid = planted_run()
    observations = extract_observations(labels, None, grid)
    residue = next(o for o in observations if o.class_name == "residue")
    cfg = load_config(overrides=["report.thumbnail_margin_m=0"]).report
    thumb = thumbnail(mosaic, labels, residue, grid, cfg)
    assert max(thumb.shape[:2]) == cfg.thumbnail_px
    # The outline is drawn in the residue colour; the crop is centred on the seam.
    colour = CLASS_COLOURS[RESIDUE]
    outline = np.all(thumb == colour, axis=2)
    assert outline.any()
    assert outline[:, : thumb.shape[1] // 2].any() and outline[:, thumb.shape[1] // 2:].any()
    crack = next(o for o in observations if o.class_name == "crack")  # 1 px wide, 500 long
    thumb = thumbnail(mosaic, labels, crack, grid, cfg)
    assert max(thumb.shape[:2]) == cfg.thumbnail_px
    assert np.all(thumb == CLASS_COLOURS[CRACK], axis=2).sum() >= cfg.thumbnail_px


def test_thumbnail_outlines_its_own_object_only():
    grid = WallGrid.for_pipe(DIAMETER_MM, rows=300, cols=1200)
    labels = np.zeros((grid.rows, grid.cols), np.uint8)
    labels[100:140, 300:340] = labels[100:140, 380:420] = OBSTACLE  # two, 40 px apart
    mosaic = np.full(labels.shape + (3,), 90, np.uint8)
    first = min((o for o in extract_observations(labels, None, grid)), key=lambda o: o.col_start)
    cfg = load_config(overrides=["report.thumbnail_margin_m=0.1"]).report
    outline = np.all(thumbnail(mosaic, labels, first, grid, cfg) == CLASS_COLOURS[OBSTACLE], 2)
    count, _ = cv2.connectedComponents(outline.astype(np.uint8), connectivity=8)
    assert count - 1 == 1  # the neighbour, inside the window, is not outlined


def make_run_dir(path, *, with_labels=True, with_poses=True):
    mosaic, labels, grid = planted_run()
    io.write_mosaic(path, mosaic, grid, DIAMETER_MM, section_rows=700)
    if with_labels:
        io.write_mosaic(path, labels, grid, DIAMETER_MM, stem="labels", section_rows=700,
                        extra={"model": {"name": "hand-made"}})
        confidence = np.full(labels.shape, 200, np.uint8)
        io.write_mosaic(path, confidence, grid, DIAMETER_MM, stem="confidence")
    if with_poses:
        io.write_poses_csv(path / "poses.csv", axis_poses(5, 0.05))
    return path


def test_cli_report_writes_observations_and_report(tmp_path, capsys):
    run_dir = make_run_dir(tmp_path / "run")
    code = main(["report", str(run_dir), "--set", "report.mosaic_cols=120"])
    out = capsys.readouterr().out
    assert code == 0, out
    for name in ("observations.csv", "observations.json", "report.html", "path.png"):
        assert (run_dir / name).is_file(), name
    document = json.loads((run_dir / "observations.json").read_text())
    classes = sorted(r["class"] for r in document["observations"])
    assert classes == ["crack", "joint", "residue", "root", "shaft"]
    assert all(r["confidence"] == pytest.approx(200 / 255) for r in document["observations"])
    text = (run_dir / "report.html").read_text(encoding="utf-8")
    check_html(text)
    assert "hand-made" in text and "5 observations" in out
    assert document["unsure"] == [] and "not listed" not in text
    # Above the defects' confidence (200 / 255): they are named, not listed.
    assert main(["report", str(run_dir), "--set", "report.min_confidence=0.9"]) == 0
    out = capsys.readouterr().out
    document = json.loads((run_dir / "observations.json").read_text())
    assert sorted(r["class"] for r in document["observations"]) == ["joint", "shaft"]
    assert sorted(r["class"] for r in document["unsure"]) == ["crack", "residue", "root"]
    assert document["min_confidence"] == 0.9
    assert "3 more defects not listed" in out
    text = (run_dir / "report.html").read_text(encoding="utf-8")
    assert "not listed (confidence &lt; 0.9)" in text and "root at" in text
    # Without a confidence map no threshold applies, and none is claimed.
    for name in ("confidence.png", "confidence.json"):
        (run_dir / name).unlink()
    assert main(["report", str(run_dir), "--set", "report.min_confidence=0.9"]) == 0
    document = json.loads((run_dir / "observations.json").read_text())
    assert len(document["observations"]) == 5 and "unsure" not in document


def write_inspection(root, *, frames=3, diameter_mm=DIAMETER_MM):
    """A minimal SPEC §3 inspection folder (tiny black frames)."""
    (root / "frames").mkdir(parents=True)
    io.atomic_write_json(root / "inspection.json", {
        "format": "sewer-jax/inspection@1",
        "camera": {"model": "equidistant", "width": 64, "height": 64, "cx": 31.5, "cy": 31.5,
                   "circle_diameter_px": 62.5, "fov_deg": 185.0},
        "pipe": {"diameter_mm": diameter_mm, "material": "stoneware"},
        "frames": {"pattern": "frames/{index:05d}.jpg", "count": frames, "spacing_mm": 50.0}})
    for k in range(frames):
        io.write_image(root / "frames" / f"{k:05d}.jpg", np.zeros((64, 64, 3), np.uint8))
    return root


def test_cli_report_summarises_the_inspection_and_recorded_timings(tmp_path, capsys):
    run_dir = make_run_dir(tmp_path / "run", with_poses=False)
    io.atomic_write_json(run_dir / "tracking.json", {"frames": 3, "seconds": 42.5,
                                                     "flags": {"bridged": [0, 1]}})
    inspection = write_inspection(tmp_path / "inspection")
    assert main(["report", str(run_dir), "--inspection", str(inspection)]) == 0
    text = (run_dir / "report.html").read_text(encoding="utf-8")
    for needle in ("DN300 stoneware", "<th>frames</th><td>3</td>", "50 mm",
                   "<th>time: pose estimation</th><td>42.5 s</td>", "No camera path plot",
                   "<th>camera path</th><td>2 of 3 frames bridged (frames 0–1)"):
        assert needle in text, needle
    capsys.readouterr()
    def stamp(name):  # an atomic write is a new file
        status = os.stat(run_dir / name)
        return status.st_ino, status.st_mtime_ns

    written = {name: stamp(name) for name in ("observations.csv", "report.html")}
    (inspection / "frames" / "00001.jpg").unlink()
    assert main(["report", str(run_dir), "--inspection", str(inspection)]) == 2
    assert "00001.jpg" in capsys.readouterr().err
    # Nothing was rewritten before the error; a damaged tracking.json costs only its timing.
    assert all(stamp(name) == before for name, before in written.items())
    (run_dir / "tracking.json").write_text('{"seconds": ')
    assert main(["report", str(run_dir)]) == 0
    assert "time: pose estimation" not in (run_dir / "report.html").read_text(encoding="utf-8")


def test_bridged_frames_get_one_line(tmp_path, capsys):
    """A run whose frames could not be matched must say so: its poses are the odometer's."""
    from sewer_jax.cli import _print_bridged_note
    from sewer_jax.pipeline import bridged_note, frame_ranges

    assert frame_ranges([7, 0, 1, 2, 5]) == "0–2, 5, 7" and frame_ranges([]) == ""
    assert bridged_note(tmp_path) is None  # poses not estimated here
    for flags in ({"bridged": []}, {"bridged": [True]}, "none"):
        io.atomic_write_json(tmp_path / "tracking.json", {"frames": 6, "flags": flags})
        assert bridged_note(tmp_path) is None
    io.atomic_write_json(tmp_path / "tracking.json", {"frames": 6, "flags": {
        "bridged": list(range(6)), "odometry": [2]}})
    _print_bridged_note(tmp_path)
    out = capsys.readouterr().out
    assert out.startswith("note: 6 of 6 frames bridged (frames 0–5)") and "odometer" in out


def test_cli_report_without_labels_is_one_clear_error(tmp_path, capsys):
    run_dir = make_run_dir(tmp_path / "run", with_labels=False, with_poses=False)
    code = main(["report", str(run_dir)])
    err = capsys.readouterr().err
    assert code == 2 and "labels.json" in err and "Traceback" not in err
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "run folder not found" in capsys.readouterr().err
    _, labels, grid = planted_run()
    labels[5, 5] = 17
    io.write_mosaic(run_dir, labels, grid, DIAMETER_MM, stem="labels")
    assert main(["report", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert "labels.json" in err and "[17]" in err and "not SPEC" in err


def test_report_without_observations(tmp_path):
    mosaic, _, grid = planted_run(rows=300)
    path = write_report(tmp_path, inspection_summary={"pipe": "DN300"}, mosaic_rgb=mosaic,
                        labels=np.zeros((grid.rows, grid.cols), np.uint8), grid=grid,
                        observations=[], path_png=None, timings=None, model_info=None)
    text = path.read_text(encoding="utf-8")
    check_html(text)
    assert "No observations." in text and "No camera path plot" in text


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(_chromium() is None, reason="chromium is not installed")
def test_report_renders_in_headless_chromium(report, tmp_path):
    html_path, observations, _ = report
    base = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"]
    dom = subprocess.run([*base, "--dump-dom", html_path.as_uri()], capture_output=True,
                         text=True, timeout=60).stdout
    assert 'data-ready="1"' in dom  # the inline script ran to its end without an error
    assert dom.count('class="marker') >= len(observations)
    target = observations[-1].id
    dom = subprocess.run([*base, "--dump-dom", f"{html_path.as_uri()}?obs={target}"],
                         capture_output=True, text=True, timeout=60).stdout
    assert f'id="obs-{target}" class="current"' in dom  # ?obs=N selects that observation
    assert f'data-obs="{target}" title=' in dom and 'class="marker current"' in dom
    shot = tmp_path / "shot.png"
    subprocess.run([*base, "--window-size=1200,900", f"--screenshot={shot}",
                    html_path.as_uri()], capture_output=True, timeout=60)
    image = io.read_image(shot)
    assert image.shape[:2] == (900, 1200) and image.std() > 10  # rendered, not blank
