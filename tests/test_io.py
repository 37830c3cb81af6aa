"""sewer_jax.io: atomic writes, images and mosaics, inspection folders, frames, poses.csv."""

from __future__ import annotations

import json
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pytest

from sewer_jax import io as sio
from sewer_jax.errors import InputError
from sewer_jax.geometry import FisheyeCamera, Pose, WallGrid

CAMERA = FisheyeCamera.equidistant(64, 64, 31.5, 31.5, 60.0, 185.0)
FRAMES = 3


def raises_input(fn: Callable[[], Any], *parts: str) -> InputError:
    """Call ``fn``, expect an InputError whose text contains every one of ``parts``."""
    with pytest.raises(InputError) as info:
        fn()
    text = str(info.value)
    for part in parts:
        assert str(part) in text, f"{part!r} not in {text!r}"
    return info.value


def listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def random_frame(seed: int, shape=(64, 64, 3)) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, shape, dtype=np.uint8)


# ====================================================================== atomic writes
class TestAtomic:
    def test_writes_and_creates_parents(self, tmp_path):
        target = tmp_path / "a" / "b" / "x.bin"
        assert sio.atomic_write_bytes(target, b"\x00\x01") == target
        assert target.read_bytes() == b"\x00\x01"
        sio.atomic_write_text(tmp_path / "t.txt", "héllo\n")
        assert (tmp_path / "t.txt").read_text(encoding="utf-8") == "héllo\n"
        assert listing(tmp_path) == ["a", "t.txt"]
        assert listing(target.parent) == ["x.bin"]

    def test_json_format_and_numpy_values(self, tmp_path):
        path = sio.atomic_write_json(tmp_path / "m.json",
                                     {"a": np.float32(0.5), "b": np.arange(2), "c": [1]})
        text = path.read_text()
        assert text.endswith("}\n") and '\n  "a": 0.5' in text
        assert json.loads(text) == {"a": 0.5, "b": [0, 1], "c": [1]}

    def test_finished_file_mode_follows_umask(self, tmp_path):
        path = sio.atomic_write_bytes(tmp_path / "f", b"x")
        with open(tmp_path / "plain", "wb"):  # what open() makes under this process's umask
            pass
        assert path.stat().st_mode & 0o777 == (tmp_path / "plain").stat().st_mode & 0o777

    @pytest.mark.parametrize("failing", ["os.replace", "os.fsync"])
    def test_failed_write_keeps_old_file_and_no_temp(self, tmp_path, monkeypatch, failing):
        target = tmp_path / "keep.json"
        sio.atomic_write_json(target, {"old": True})

        def boom(*args, **kwargs):
            raise OSError("simulated crash")

        monkeypatch.setattr(failing, boom)
        with pytest.raises(OSError, match="simulated"):
            sio.atomic_write_json(target, {"new": True})
        monkeypatch.undo()
        assert json.loads(target.read_text()) == {"old": True}
        assert listing(tmp_path) == ["keep.json"]

    def test_errors_name_the_destination_not_the_temporary_file(self, tmp_path):
        (tmp_path / "mosaic.png").mkdir()  # a folder where the file should go
        with pytest.raises(OSError) as info:
            sio.atomic_write_bytes(tmp_path / "mosaic.png", b"x")
        assert info.value.filename == str(tmp_path / "mosaic.png")
        assert "cannot write" in str(info.value) and listing(tmp_path) == ["mosaic.png"]
        (tmp_path / "afile").write_text("")
        for folder in (tmp_path / "afile", tmp_path / "afile" / "below"):
            with pytest.raises(NotADirectoryError, match="expected a folder") as info:
                sio.make_folder(folder)
            assert info.value.filename == str(tmp_path / "afile")
        assert sio.make_folder(tmp_path / "new" / "deep").is_dir()

    def test_nan_is_rejected_before_touching_the_file(self, tmp_path):
        target = tmp_path / "x.json"
        sio.atomic_write_json(target, {"v": 1})
        with pytest.raises(ValueError):
            sio.atomic_write_json(target, {"v": float("nan")})
        assert json.loads(target.read_text()) == {"v": 1}
        assert listing(tmp_path) == ["x.json"]


# ====================================================================== images
class TestImages:
    def test_png_rgb_round_trip_and_bgr_on_disk(self, tmp_path):
        image = random_frame(0, (5, 7, 3))
        path = sio.write_image(tmp_path / "x.png", image)
        np.testing.assert_array_equal(sio.read_image(path), image)
        on_disk = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(on_disk, image[..., ::-1])  # OpenCV stores BGR
        assert listing(tmp_path) == ["x.png"]

    @pytest.mark.parametrize("shape", [(5, 7), (5, 7, 1)])
    def test_single_channel(self, tmp_path, shape):
        image = random_frame(1, shape)
        path = sio.write_image(tmp_path / "g.png", image)
        np.testing.assert_array_equal(sio.read_image(path, unchanged=True), image.reshape(5, 7))
        np.testing.assert_array_equal(sio.read_image(path, grayscale=True), image.reshape(5, 7))
        colour = sio.read_image(path)
        assert colour.shape == (5, 7, 3) and colour.dtype == np.uint8
        np.testing.assert_array_equal(colour[..., 1], image.reshape(5, 7))

    def test_uint16_png(self, tmp_path):
        image = np.arange(12, dtype=np.uint16).reshape(3, 4) * 5000
        path = sio.write_image(tmp_path / "d.png", image)
        back = sio.read_image(path, unchanged=True)
        assert back.dtype == np.uint16
        np.testing.assert_array_equal(back, image)

    def test_jpeg_quality(self, tmp_path):
        image = random_frame(2, (32, 32, 3))
        low = sio.write_image(tmp_path / "low.jpg", image, quality=20)
        high = sio.write_image(tmp_path / "high.jpeg", image, quality=100)
        assert low.stat().st_size < high.stat().st_size
        assert sio.read_image(high).shape == (32, 32, 3)

    def test_an_exif_orientation_tag_does_not_turn_the_pixels(self, tmp_path):
        """A camera's pixels are its calibration: read as stored, not turned a quarter."""
        import cv2

        stored = random_frame(3, (32, 48, 3))
        ok, jpeg = cv2.imencode(".jpg", stored[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        (tmp_path / "plain.jpg").write_bytes(jpeg.tobytes())
        tiff = (b"MM\x00\x2a\x00\x00\x00\x08" + b"\x00\x01"  # one IFD entry:
                + b"\x01\x12\x00\x03\x00\x00\x00\x01\x00\x06\x00\x00"  # orientation 6
                + b"\x00\x00\x00\x00")
        app1 = b"Exif\x00\x00" + tiff
        data = jpeg.tobytes()
        path = tmp_path / "turned.jpg"
        path.write_bytes(data[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1
                         + data[2:])
        assert cv2.imread(str(path)).shape[:2] == (48, 32)  # OpenCV would turn it
        image = sio.read_image(path)
        assert image.shape == (32, 48, 3)
        np.testing.assert_array_equal(image, sio.read_image(tmp_path / "plain.jpg"))
        assert sio.read_image(path, grayscale=True).shape == (32, 48)

    def test_grayscale_read_of_colour(self, tmp_path):
        path = sio.write_image(tmp_path / "c.png", random_frame(3, (4, 4, 3)))
        assert sio.read_image(path, grayscale=True).shape == (4, 4)

    @pytest.mark.parametrize("array, name, match", [
        (np.zeros((4, 4), np.float32), "x.png", "uint8"),
        (np.zeros((4, 4), np.uint16), "x.jpg", "uint8"),
        (np.zeros((4, 4, 2), np.uint8), "x.png", "shape"),
        (np.zeros((4,), np.uint8), "x.png", "shape"),
        (np.zeros((0, 4), np.uint8), "x.png", "empty"),
        (np.zeros((4, 4), np.uint8), "x.bmp", "bmp"),
    ])
    def test_bad_arrays(self, tmp_path, array, name, match):
        with pytest.raises(ValueError, match=match):
            sio.write_image(tmp_path / name, array)
        assert listing(tmp_path) == []

    def test_read_errors(self, tmp_path):
        raises_input(lambda: sio.read_image(tmp_path / "none.png"), "none.png", "file not found")
        (tmp_path / "empty.png").write_bytes(b"")
        raises_input(lambda: sio.read_image(tmp_path / "empty.png"), "empty.png", "empty file")
        (tmp_path / "bad.jpg").write_bytes(b"this is not an image at all")
        raises_input(lambda: sio.read_image(tmp_path / "bad.jpg"), "bad.jpg",
                     "cannot decode image (corrupt or unsupported format)")
        good = sio.write_image(tmp_path / "trunc.png", random_frame(4, (16, 16, 3)))
        good.write_bytes(good.read_bytes()[:40])
        raises_input(lambda: sio.read_image(good), "trunc.png", "cannot decode")
        raises_input(lambda: sio.read_image(tmp_path), "expected a file")

    def test_sidecar_written_after_image(self, tmp_path, monkeypatch):
        renamed: list[str] = []
        real_replace = os.replace
        monkeypatch.setattr(os, "replace", lambda a, b: (renamed.append(Path(b).name),
                                                          real_replace(a, b)))
        sio.write_image(tmp_path / "w.png", random_frame(5, (3, 3)), sidecar={"rows": 3})
        assert renamed == ["w.png", "w.json"]
        assert sio.read_sidecar(tmp_path / "w.png") == {"rows": 3}

    def test_failed_image_write_drops_stale_sidecar(self, tmp_path, monkeypatch):
        """A sidecar marks a finished image: an old one must not vouch for a failed write."""
        sio.write_image(tmp_path / "w.png", random_frame(6, (3, 3)), sidecar={"old": 1})

        def boom(*args):
            raise OSError("simulated crash")

        monkeypatch.setattr(os, "replace", boom)
        with pytest.raises(OSError):
            sio.write_image(tmp_path / "w.png", random_frame(7, (3, 3)), sidecar={"new": 1})
        assert listing(tmp_path) == ["w.png"]

    def test_read_sidecar_errors(self, tmp_path):
        raises_input(lambda: sio.read_sidecar(tmp_path / "a.png"), "a.json", "file not found")
        (tmp_path / "b.json").write_text('{"rows": 3,\n  oops}')
        raises_input(lambda: sio.read_sidecar(tmp_path / "b.png"), "b.json", "invalid JSON",
                     "line 2")
        (tmp_path / "c.json").write_text("[1, 2]")
        raises_input(lambda: sio.read_sidecar(tmp_path / "c.png"), "c.json", "JSON object")


# ====================================================================== mosaics
def make_grid(rows: int, cols: int = 12, z0_m: float = -0.25) -> WallGrid:
    return WallGrid.for_pipe(300.0, rows, z0_m=z0_m, cols=cols, theta0_deg=15.0)


class TestMosaic:
    def test_single_layout(self, tmp_path):
        grid, image = make_grid(10), random_frame(10, (10, 12, 3))
        written = sio.write_mosaic(tmp_path, image, grid, 300.0, extra={"source": "test"})
        assert [p.name for p in written] == ["mosaic.png", "mosaic.json"]
        assert listing(tmp_path) == ["mosaic.json", "mosaic.png"]
        for source in (tmp_path, tmp_path / "mosaic.png", tmp_path / "mosaic.json"):
            back, back_grid, meta = sio.read_mosaic(source)
            np.testing.assert_array_equal(back, image)
            assert back_grid == grid
        assert meta == {**grid.to_sidecar(300.0), "source": "test"}
        assert "sections" not in meta

    def test_section_rows_not_exceeded_gives_single(self, tmp_path):
        sio.write_mosaic(tmp_path, random_frame(11, (10, 12, 3)), make_grid(10), 300.0,
                         section_rows=10)
        assert listing(tmp_path) == ["mosaic.json", "mosaic.png"]

    def test_sectioned_layout(self, tmp_path):
        grid, image = make_grid(25), random_frame(12, (25, 12, 3))
        written = sio.write_mosaic(tmp_path, image, grid, 300.0, section_rows=10,
                                   extra={"source": "test"})
        assert [p.name for p in written] == ["mosaic-000.png", "mosaic-000.json",
                                             "mosaic-001.png", "mosaic-001.json",
                                             "mosaic-002.png", "mosaic-002.json", "mosaic.json"]
        assert "mosaic.png" not in listing(tmp_path)
        index = json.loads((tmp_path / "mosaic.json").read_text())
        assert {k: index[k] for k in grid.to_sidecar(300.0)} == grid.to_sidecar(300.0)
        assert index["source"] == "test"
        assert [s["file"] for s in index["sections"]] == [f"mosaic-00{k}.png" for k in range(3)]
        assert [s["rows"] for s in index["sections"]] == [10, 10, 5]
        for k, section in enumerate(index["sections"]):
            expected_z0 = -0.25 + 10 * k * grid.m_per_px
            assert section["z0_m"] == pytest.approx(expected_z0, abs=1e-12)
            meta = sio.read_sidecar(tmp_path / section["file"])
            part = WallGrid.from_sidecar(meta)
            assert (part.rows, part.cols, part.z0_m) == (section["rows"], 12, section["z0_m"])
            assert meta["row0"] == 10 * k and meta["section"] == k
            assert meta["diameter_mm"] == 300.0 and meta["source"] == "test"
            part_image = sio.read_image(tmp_path / section["file"])
            np.testing.assert_array_equal(part_image, image[10 * k:10 * k + part.rows])
        back, back_grid, meta = sio.read_mosaic(tmp_path)
        np.testing.assert_array_equal(back, image)
        assert back_grid == grid and meta == index

    def test_a_mosaic_is_whole_while_every_file_its_index_names_is_there(self, tmp_path):
        image = random_frame(14, (25, 12, 3))
        assert not sio.mosaic_is_whole(tmp_path)
        sio.write_mosaic(tmp_path, image, make_grid(25), 300.0, section_rows=10)
        assert sio.mosaic_is_whole(tmp_path) and not sio.mosaic_is_whole(tmp_path, "labels")
        (tmp_path / "mosaic-001.json").unlink()
        assert not sio.mosaic_is_whole(tmp_path)
        sio.write_mosaic(tmp_path, image, make_grid(25), 300.0)
        assert sio.mosaic_is_whole(tmp_path)
        (tmp_path / "mosaic.png").unlink()
        assert not sio.mosaic_is_whole(tmp_path)
        (tmp_path / "mosaic.json").write_text("{not json")
        assert not sio.mosaic_is_whole(tmp_path)

    def test_stale_files_of_other_layout_are_removed(self, tmp_path):
        image = random_frame(13, (25, 12, 3))
        sio.write_mosaic(tmp_path, image, make_grid(25), 300.0, section_rows=10)
        sio.write_mosaic(tmp_path, image[..., 0], make_grid(25), 300.0, stem="labels",
                         section_rows=10)
        sio.write_mosaic(tmp_path, image, make_grid(25), 300.0)  # single now
        assert [n for n in listing(tmp_path) if n.startswith("mosaic")] == [
            "mosaic.json", "mosaic.png"]
        assert len([n for n in listing(tmp_path) if n.startswith("labels")]) == 7  # untouched
        sio.write_mosaic(tmp_path, image, make_grid(25), 300.0, section_rows=12)  # 3 sections
        assert "mosaic.png" not in listing(tmp_path)
        sio.write_mosaic(tmp_path, image, make_grid(25), 300.0, section_rows=13)  # 2 sections
        assert [n for n in listing(tmp_path) if n.startswith("mosaic")] == [
            "mosaic-000.json", "mosaic-000.png", "mosaic-001.json", "mosaic-001.png",
            "mosaic.json"]
        np.testing.assert_array_equal(sio.read_mosaic(tmp_path)[0], image)

    @pytest.mark.parametrize("section_rows", [None, 4])
    def test_label_maps(self, tmp_path, section_rows):
        labels = np.random.default_rng(14).integers(0, 9, (10, 12)).astype(np.uint8)
        labels[0, :3] = 255  # "not annotated" survives
        sio.write_mosaic(tmp_path, labels, make_grid(10), 300.0, stem="labels",
                         section_rows=section_rows, extra={"classes": "SPEC §5"})
        back, grid, meta = sio.read_mosaic(tmp_path, stem="labels", unchanged=True)
        assert back.dtype == np.uint8 and back.shape == (10, 12)
        np.testing.assert_array_equal(back, labels)
        assert meta["classes"] == "SPEC §5" and grid == make_grid(10)

    def test_bad_writes_leave_old_files(self, tmp_path):
        grid = make_grid(10)
        sio.write_mosaic(tmp_path, random_frame(15, (10, 12, 3)), grid, 300.0)
        before = listing(tmp_path)
        with pytest.raises(ValueError, match="grid"):
            sio.write_mosaic(tmp_path, random_frame(15, (9, 12, 3)), grid, 300.0)
        with pytest.raises(ValueError, match="uint8"):
            sio.write_mosaic(tmp_path, np.zeros((10, 12), np.float32), grid, 300.0)
        with pytest.raises(ValueError, match="rows"):
            sio.write_mosaic(tmp_path, random_frame(15, (10, 12, 3)), grid, 300.0,
                             extra={"rows": 3})
        with pytest.raises(ValueError, match="section_rows"):
            sio.write_mosaic(tmp_path, random_frame(15, (10, 12, 3)), grid, 300.0,
                             section_rows=0)
        assert listing(tmp_path) == before

    def test_rows_per_section(self):
        grid = make_grid(10, cols=1200)  # 0.785 mm per pixel
        assert sio.rows_per_section(grid, 25.0) == round(25.0 / grid.m_per_px)
        assert sio.rows_per_section(grid, 1e-9) == 1
        with pytest.raises(ValueError):
            sio.rows_per_section(grid, 0.0)

    def _edit_json(self, path: Path, edit: Callable[[dict], None]) -> None:
        meta = json.loads(path.read_text())
        edit(meta)
        path.write_text(json.dumps(meta))

    @pytest.mark.parametrize("key, value", [("rows", 11), ("cols", 13)])
    def test_shape_mismatch(self, tmp_path, key, value):
        sio.write_mosaic(tmp_path, random_frame(16, (10, 12, 3)), make_grid(10), 300.0)
        square = {"mm_per_px": math.pi * 300.0 / value} if key == "cols" else {}
        self._edit_json(tmp_path / "mosaic.json", lambda m: m.update({key: value, **square}))
        raises_input(lambda: sio.read_mosaic(tmp_path), "mosaic.png", f": {key}:", "mosaic.json")

    def test_sidecar_pixels_must_be_square(self, tmp_path):
        sio.write_mosaic(tmp_path, random_frame(16, (10, 12, 3)), make_grid(10), 300.0)
        self._edit_json(tmp_path / "mosaic.json", lambda m: m.update(diameter_mm=600.0))
        raises_input(lambda: sio.read_mosaic(tmp_path), "mosaic.json", "mm_per_px",
                     "square pixels", "DN600")

    def test_sidecar_key_errors(self, tmp_path):
        sio.write_mosaic(tmp_path, random_frame(17, (10, 12, 3)), make_grid(10), 300.0)
        raises_input(lambda: sio.read_mosaic(tmp_path, stem="labels"), "labels.json",
                     "file not found")
        raises_input(lambda: sio.read_mosaic(tmp_path / "nowhere"), "nowhere", "not found")
        self._edit_json(tmp_path / "mosaic.json", lambda m: m.pop("mm_per_px"))
        raises_input(lambda: sio.read_mosaic(tmp_path), "mosaic.json", "mm_per_px", "missing")
        self._edit_json(tmp_path / "mosaic.json",
                        lambda m: m.update(mm_per_px=1.0, diameter_mm="big"))
        raises_input(lambda: sio.read_mosaic(tmp_path), "mosaic.json", "diameter_mm")

    def test_section_errors(self, tmp_path):
        image = random_frame(18, (25, 12, 3))
        sio.write_mosaic(tmp_path, image, make_grid(25), 300.0, section_rows=10)
        index = tmp_path / "mosaic.json"
        original = index.read_text()

        def edited(edit):
            index.write_text(original)
            self._edit_json(index, edit)
            return lambda: sio.read_mosaic(tmp_path)

        raises_input(edited(lambda m: m["sections"][1].update(rows=9)), "mosaic-001.png",
                     "rows")
        raises_input(edited(lambda m: m["sections"][2].update(rows="5")), "mosaic.json",
                     "sections[2].rows")
        raises_input(edited(lambda m: m["sections"][1].update(z0_m=5.0)), "mosaic.json",
                     "sections[1].z0_m")
        raises_input(edited(lambda m: m["sections"].pop()), "mosaic.json", "rows", "20 rows")
        raises_input(edited(lambda m: m.update(sections=[])), "mosaic.json", "sections")
        raises_input(edited(lambda m: m["sections"][0].pop("file")), "mosaic.json",
                     "sections[0]")
        index.write_text(original)
        cv2.imwrite(str(tmp_path / "mosaic-001.png"), image[10:20, :, 0])  # grey, not RGB
        raises_input(lambda: sio.read_mosaic(tmp_path, unchanged=True), "mosaic-001.png",
                     "section holds")
        (tmp_path / "mosaic-002.png").unlink()
        raises_input(lambda: sio.read_mosaic(tmp_path), "mosaic-002.png", "file not found")


# ====================================================================== inspection folders
def write_frames(root: Path, count: int = FRAMES, shape=(64, 64, 3)) -> None:
    for k in range(count):
        sio.write_image(root / "frames" / f"{k:05d}.jpg", random_frame(k, shape))


@pytest.fixture
def inspection_dir(tmp_path) -> Path:
    """A valid, tiny inspection folder: 64x64 camera, three JPEG frames."""
    root = tmp_path / "insp"
    write_frames(root)
    sio.write_inspection_json(root, CAMERA, 300.0, FRAMES, 50.0, material="stoneware",
                              extra={"operator": {"name": "A. Tester"}})
    return root


def edit_inspection(root: Path, edit: Callable[[dict], None]) -> Path:
    path = root / "inspection.json"
    raw = json.loads(path.read_text())
    edit(raw)
    path.write_text(json.dumps(raw))
    return path


def setter(dotted: str, value: Any) -> Callable[[dict], None]:
    """An edit that sets (or, with value ``...``, deletes) a dotted key."""
    *parents, last = dotted.split(".")

    def edit(raw: dict) -> None:
        for part in parents:
            raw = raw[part]
        if value is ...:
            del raw[last]
        else:
            raw[last] = value

    return edit


class TestInspection:
    def test_valid_folder(self, inspection_dir):
        insp = sio.load_inspection(inspection_dir)
        assert insp.root == inspection_dir and insp.camera == CAMERA
        assert (insp.diameter_mm, insp.material) == (300.0, "stoneware")
        assert (insp.frame_count, insp.spacing_mm) == (FRAMES, 50.0)
        assert insp.radius_m == 0.15 and insp.truth_dir is None
        assert insp.raw["operator"] == {"name": "A. Tester"}  # unknown keys are kept
        assert insp.raw["format"] == sio.FORMAT == "sewer-jax/inspection@1"
        assert len(insp.frames) == FRAMES
        frame = insp.frames.read(1)
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
        (inspection_dir / "truth").mkdir()
        again = sio.load_inspection(str(inspection_dir / "inspection.json"))
        assert again == insp  # frames are not compared
        assert again.truth_dir == inspection_dir / "truth"

    def test_written_json_is_spec_shaped(self, inspection_dir):
        raw = json.loads((inspection_dir / "inspection.json").read_text())
        assert raw["camera"] == CAMERA.to_dict()
        assert raw["pipe"] == {"diameter_mm": 300.0, "material": "stoneware"}
        assert raw["frames"] == {"pattern": "frames/{index:05d}.jpg", "count": 3,
                                 "spacing_mm": 50.0}
        with pytest.raises(ValueError):
            sio.write_inspection_json(inspection_dir, CAMERA, 300.0, 3, 50.0,
                                      extra={"format": "x"})

    def test_material_optional_and_extra_merges(self, tmp_path):
        write_frames(tmp_path)
        sio.write_inspection_json(tmp_path, CAMERA, 250.0, FRAMES, 40.0,
                                  extra={"pipe": {"length_m": 3.0}})
        insp = sio.load_inspection(tmp_path)
        assert insp.material is None
        assert insp.raw["pipe"] == {"diameter_mm": 250.0, "length_m": 3.0}

    def test_missing_folder_and_file(self, tmp_path):
        raises_input(lambda: sio.load_inspection(tmp_path / "nope"), "nope", "not found")
        raises_input(lambda: sio.load_inspection(tmp_path / "nope.json"), "nope.json",
                     "not found")
        raises_input(lambda: sio.load_inspection(tmp_path), "inspection.json",
                     "no inspection.json")

    def test_invalid_json_and_top_level(self, inspection_dir):
        path = inspection_dir / "inspection.json"
        path.write_text('{\n  "format": "sewer-jax/inspection@1",\n  "camera": {,\n}')
        raises_input(lambda: sio.load_inspection(inspection_dir), str(path), "invalid JSON",
                     "line 3, column")
        path.write_text("[]")
        raises_input(lambda: sio.load_inspection(inspection_dir), str(path), "object")
        path.write_text("")
        raises_input(lambda: sio.load_inspection(inspection_dir), str(path), "empty file")

    @pytest.mark.parametrize("dotted, value, key, message", [
        ("format", ..., "format", "sewer-jax/inspection@1"),
        ("format", "sewer-jax/inspection@2", "format", "expected 'sewer-jax/inspection@1'"),
        ("camera", ..., "camera", "missing"),
        ("camera", [1], "camera", "object"),
        ("camera.cx", ..., "camera.cx", "missing"),
        ("camera.cx", "31.5", "camera.cx", "number"),
        ("camera.width", 0, "camera.width", "positive"),
        ("camera.model", "pinhole", "camera.model", "unknown camera model"),
        ("camera.cx", 70.0, "camera.cx", "outside the 64x64 image"),
        ("pipe", ..., "pipe", "missing"),
        ("pipe", 300, "pipe", "object"),
        ("pipe.diameter_mm", ..., "pipe.diameter_mm", "missing"),
        ("pipe.diameter_mm", "300", "pipe.diameter_mm", "number"),
        ("pipe.diameter_mm", True, "pipe.diameter_mm", "number"),
        ("pipe.diameter_mm", 0, "pipe.diameter_mm", "positive"),
        ("pipe.diameter_mm", -300.0, "pipe.diameter_mm", "positive"),
        ("pipe.material", 5, "pipe.material", "string"),
        ("frames", ..., "frames", "missing"),
        ("frames.count", ..., "frames.count", "missing"),
        ("frames.count", 0, "frames.count", "positive"),
        ("frames.count", 2.5, "frames.count", "integer"),
        ("frames.count", True, "frames.count", "integer"),
        ("frames.spacing_mm", ..., "frames.spacing_mm", "missing"),
        ("frames.spacing_mm", 0, "frames.spacing_mm", "positive"),
        ("frames.spacing_mm", "50", "frames.spacing_mm", "number"),
        ("frames.pattern", ..., "frames.pattern", "exactly one of frames.pattern and "
                                                  "frames.video"),
        ("frames.video", "v.avi", "frames.pattern", "both"),
        ("frames.pattern", 7, "frames.pattern", "string"),
        ("frames.pattern", "", "frames.pattern", "string"),
        ("frames.pattern", "frames/{idx:05d}.jpg", "frames.pattern", "cannot format"),
        ("frames.pattern", "frames/{}.jpg", "frames.pattern", "cannot format"),
        ("frames.pattern", "frames/{index:q}.jpg", "frames.pattern", "cannot format"),
        ("frames.pattern", "frames/{index.real.x}.jpg", "frames.pattern", "cannot format"),
        ("frames.pattern", "frames/00000.jpg", "frames.pattern", "same file for every frame"),
    ])
    def test_bad_inspection_json(self, inspection_dir, dotted, value, key, message):
        path = edit_inspection(inspection_dir, setter(dotted, value))
        err = raises_input(lambda: sio.load_inspection(inspection_dir), str(path),
                           f": {key}: ", message)
        assert err.file == str(path) and err.key == key

    @pytest.mark.parametrize("text, key, message", [
        ('"diameter_mm": 1' + "0" * 400, "pipe.diameter_mm", "expected a finite number, got 1000"),
        ('"diameter_mm": 1e308', "pipe.diameter_mm", "expected 50 to 6000, got 1e+308"),
        ('"diameter_mm": 3e-7', "pipe.diameter_mm", "expected 50 to 6000"),
        ('"diameter_mm": ' + "[" * 100000 + "]" * 100000, None, "nested too deeply"),
        ('"diameter_mm": 300, "diameter_mm": 600', "diameter_mm", "appears twice"),
        ('"diameter_mm": 1' + "0" * 5000, None, "invalid JSON"),  # beyond int()'s digit limit
    ])
    def test_hostile_numbers_and_objects(self, inspection_dir, text, key, message):
        path = inspection_dir / "inspection.json"
        raw = json.loads(path.read_text())
        pipe = json.dumps(raw.pop("pipe"))
        body = json.dumps(raw)[:-1] + ', "pipe": {' + text + "}}"
        assert '"diameter_mm"' in pipe
        path.write_text(body)
        err = raises_input(lambda: sio.load_inspection(inspection_dir), str(path), message)
        assert err.key == key

    def test_missing_frame(self, inspection_dir):
        (inspection_dir / "frames" / "00001.jpg").unlink()
        missing = inspection_dir / "frames" / "00001.jpg"
        err = raises_input(lambda: sio.load_inspection(inspection_dir), str(missing),
                           "frame 1 of 3 is missing", "frames.pattern")
        assert err.file == str(missing)

    def test_more_frames_than_files(self, inspection_dir):
        edit_inspection(inspection_dir, setter("frames.count", 120))
        raises_input(lambda: sio.load_inspection(inspection_dir), "00003.jpg",
                     "frame 3 of 120 is missing")

    def test_empty_frame(self, inspection_dir):
        (inspection_dir / "frames" / "00002.jpg").write_bytes(b"")
        raises_input(lambda: sio.load_inspection(inspection_dir), "00002.jpg",
                     "frame 2 of 3 is an empty file")

    def test_corrupt_frame_fails_when_read(self, inspection_dir):
        (inspection_dir / "frames" / "00002.jpg").write_bytes(b"\xff\xd8garbage")
        insp = sio.load_inspection(inspection_dir)  # only existence is checked up front
        raises_input(lambda: insp.frames.read(2), "00002.jpg", "frames.pattern",
                     "frame 2 of 3: cannot decode image")

    def test_wrong_frame_size(self, inspection_dir):
        sio.write_image(inspection_dir / "frames" / "00001.jpg", random_frame(9, (48, 64, 3)))
        insp = sio.load_inspection(inspection_dir)
        raises_input(lambda: insp.frames.read(1), "00001.jpg", "64x48", "64x64")
        with pytest.raises(InputError):
            list(insp.frames)

    def test_video_errors(self, inspection_dir):
        def video(name: str):
            edit_inspection(inspection_dir, lambda raw: (raw["frames"].pop("pattern", None),
                                                         raw["frames"].update(video=name)))
            return lambda: sio.load_inspection(inspection_dir)

        raises_input(video("missing.avi"), str(inspection_dir / "missing.avi"),
                     "frames.video", "not found")
        (inspection_dir / "junk.avi").write_bytes(b"not a video" * 100)
        raises_input(video("junk.avi"), "junk.avi", "frames.video", "cannot open video")


# ====================================================================== frame sources
class TestPatternFrames:
    def test_sequence_protocol(self, tmp_path):
        write_frames(tmp_path, 4, shape=(8, 6, 3))
        frames = sio.PatternFrames(tmp_path, "frames/{index:05d}.jpg", 4, (8, 6))
        frames.check()
        assert len(frames) == 4
        assert frames.name(2) == str(tmp_path / "frames" / "00002.jpg")
        assert frames.path(-1) == tmp_path / "frames" / "00003.jpg"
        np.testing.assert_array_equal(frames[3], frames.read(-1))
        assert [f.shape for f in frames] == [(8, 6, 3)] * 4
        with pytest.raises(IndexError):
            frames.read(4)
        with pytest.raises(TypeError):
            frames.read(1.0)
        with frames as same:
            assert same is frames

    def test_check_names_first_missing(self, tmp_path):
        write_frames(tmp_path, 2, shape=(8, 6, 3))
        frames = sio.PatternFrames(tmp_path, "frames/{index:05d}.jpg", 5, (8, 6))
        raises_input(frames.check, "00002.jpg", "frame 2 of 5 is missing")
        (tmp_path / "frames" / "00002.jpg").mkdir()
        raises_input(frames.check, "00002.jpg", "frame 2 of 5 is not a file")


def write_video(path: Path, frames: list[np.ndarray], fourcc: str = "MJPG") -> Path:
    """Write RGB frames with OpenCV; skip the test if this OpenCV build cannot."""
    height, width = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (width, height))
    if not writer.isOpened():
        pytest.skip(f"this OpenCV build cannot write {fourcc} video")
    for frame in frames:
        writer.write(np.ascontiguousarray(frame[..., ::-1]))
    writer.release()
    return path


def video_frames(count: int = 5, shape=(48, 64)) -> list[np.ndarray]:
    """Frames that stay recognisable through MJPG: flat colours, red growing with the index."""
    return [np.broadcast_to(np.array([40 * k + 40, 60, 200 - 30 * k], np.uint8),
                            (*shape, 3)).copy() for k in range(count)]


class _CountingCapture:
    """Wraps a cv2.VideoCapture and counts seeks and decodes."""

    def __init__(self, capture):
        self.capture, self.seeks, self.decodes = capture, 0, 0

    def set(self, *args):
        self.seeks += 1
        return self.capture.set(*args)

    def grab(self):
        self.decodes += 1
        return self.capture.grab()

    def read(self):
        self.decodes += 1
        return self.capture.read()

    def __getattr__(self, name):
        return getattr(self.capture, name)


class TestVideoFrames:
    def test_reads_in_and_out_of_order_by_decoding_forward(self, tmp_path):
        expected = video_frames(6)
        path = write_video(tmp_path / "v.avi", expected)

        def assert_frame(got, k):
            assert got.shape == (48, 64, 3) and got.dtype == np.uint8
            np.testing.assert_allclose(got.mean(axis=(0, 1)), expected[k][0, 0], atol=6)

        with sio.VideoFrames(path, 6, (48, 64)) as frames:
            frames.check()
            counting = _CountingCapture(frames._capture)
            frames._capture = counting
            for k in range(3):
                assert_frame(frames.read(k), k)
            assert counting.decodes == 3
            assert_frame(frames.read(2), 2)  # the frame just read: kept, not decoded again
            assert_frame(frames.read(5), 5)  # a skip grabs the two between
            assert counting.decodes == 6 and counting.seeks == 0
            assert_frame(frames[1], 1)  # backwards: reopened and decoded from the start
            assert frames._capture is not counting
            assert frames.name(3) == f"{path}#3"
            copy = pickle.loads(pickle.dumps(frames))
            assert_frame(copy.read(4), 4)
            copy.close()
        assert frames._capture is None
        assert_frame(frames.read(0), 0)  # reopens after close
        frames.close()

    def test_fewer_frames_than_count(self, tmp_path):
        path = write_video(tmp_path / "v.avi", video_frames(3))
        frames = sio.VideoFrames(path, 5, (48, 64))
        raises_input(frames.check, str(path), "video has only 3 frames, frames.count says 5")
        assert frames.read(2).shape == (48, 64, 3)
        raises_input(lambda: frames.read(3), "video has only 3 frames, frames.count says 5")
        frames.close()

    def test_a_truncated_video_keeps_its_count_but_fails_a_thorough_check(self, tmp_path):
        path = write_video(tmp_path / "v.avi", video_frames(6))
        path.write_bytes(path.read_bytes()[:path.stat().st_size * 9 // 10])  # header says 6
        frames = sio.VideoFrames(path, 6, (48, 64))
        frames.check()  # the container's own count: nothing to see
        raises_input(lambda: frames.check(thorough=True), str(path), "frames.count says 6")
        frames.close()

    def test_ffmpeg_keeps_quiet_about_a_damaged_file(self, tmp_path):
        """FFmpeg's warnings went to stderr before (or instead of) the one-line error."""
        path = write_video(tmp_path / "v.avi", video_frames(5))
        data = path.read_bytes()
        path.write_bytes(data[:200] + bytes(5000) + data[5200:])  # a damaged header
        plain = "import cv2, sys; capture = cv2.VideoCapture(sys.argv[1]); capture.read()"
        ours = ("import sys; from sewer_jax.io.frames import VideoFrames\n"
                "with VideoFrames(sys.argv[1], 5, (48, 64)) as frames: frames.read(4)")
        env = {k: v for k, v in os.environ.items() if k != "OPENCV_FFMPEG_LOGLEVEL"}

        def stderr(script: str) -> str:
            return subprocess.run([sys.executable, "-c", script, str(path)], text=True, env=env,
                                  capture_output=True, check=True).stderr

        if "@ 0x" not in stderr(plain):
            pytest.skip("this OpenCV's FFmpeg does not warn about this damage")
        assert "@ 0x" not in stderr(ours)

    def test_wrong_size(self, tmp_path):
        path = write_video(tmp_path / "v.avi", video_frames(2))
        with sio.VideoFrames(path, 2, (64, 64)) as frames:
            raises_input(lambda: frames.read(0), f"{path}#0", "64x48", "64x64")

    def test_load_inspection_with_video(self, tmp_path):
        frames = video_frames(4, shape=(64, 64))
        write_video(tmp_path / "survey.avi", frames)
        path = sio.write_inspection_json(tmp_path, CAMERA, 300.0, 4, 50.0, video="survey.avi")
        insp = sio.load_inspection(tmp_path)
        assert isinstance(insp.frames, sio.VideoFrames)
        assert [f.shape for f in insp.frames] == [(64, 64, 3)] * 4
        insp.frames.close()
        edit_inspection(tmp_path, setter("frames.count", 6))
        raises_input(lambda: sio.load_inspection(tmp_path), "survey.avi", "frames.count",
                     "video has only 4 frames, frames.count says 6")
        assert path.name == "inspection.json"


# ====================================================================== poses.csv
def random_poses(count: int, seed: int = 0) -> tuple[Pose, np.ndarray]:
    """Poses with random rotations (numpy float64), including a 180° turn and w < 0 input."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(count, 4))
    q[0] = [0.0, 0.0, 0.0, 1.0]  # 180° about z
    q[1] = -np.abs(q[1])  # negative w: stored with the opposite sign
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    R = np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)
    t = rng.normal(size=(count, 3)) * [0.01, 0.01, 1.0]
    return Pose(R=R, t=t), np.where(q[:, :1] < 0, -q, q)


def poses_text(*rows: str, header: str = sio.POSES_HEADER) -> str:
    return "\n".join([header, *rows]) + "\n"


GOOD_ROW = "0,0.0,0.0,0.0,1.0,0.0,0.0,0.0"


class TestPoses:
    def test_round_trip_exact(self, tmp_path):
        poses, q_expected = random_poses(7)
        path = sio.write_poses_csv(tmp_path / "poses.csv", poses)
        lines = path.read_text().splitlines()
        assert lines[0] == "frame,x_m,y_m,z_m,qw,qx,qy,qz" == sio.POSES_HEADER
        assert len(lines) == 8
        table = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
        np.testing.assert_array_equal(table[:, 0], np.arange(7))
        np.testing.assert_array_equal(table[:, 1:4], poses.t)  # repr() loses nothing
        assert np.all(table[:, 4] >= 0)
        np.testing.assert_allclose(table[:, 4:], q_expected, atol=1e-15)
        back = sio.read_poses_csv(path, expected_count=7)
        assert isinstance(back.R, np.ndarray) and back.R.dtype == np.float64
        assert back.t.dtype == np.float64 and back.R.shape == (7, 3, 3)
        np.testing.assert_array_equal(back.t, poses.t)
        np.testing.assert_allclose(back.R, poses.R, atol=1e-15)
        again = sio.write_poses_csv(tmp_path / "again.csv", back)
        table2 = np.array([[float(v) for v in line.split(",")]
                           for line in again.read_text().splitlines()[1:]])
        np.testing.assert_array_equal(table2[:, :4], table[:, :4])
        np.testing.assert_allclose(table2[:, 4:], table[:, 4:], atol=1e-15)
        assert listing(tmp_path) == ["again.csv", "poses.csv"]

    def test_float32_jax_poses(self, tmp_path):
        poses = Pose.identity((2,))
        path = sio.write_poses_csv(tmp_path / "p.csv", poses)
        assert path.read_text().splitlines()[1] == "0,0.0,0.0,0.0,1.0,0.0,0.0,0.0"
        with pytest.raises(ValueError, match="batched"):
            sio.write_poses_csv(tmp_path / "x.csv", Pose.identity())
        broken = Pose(poses.R, np.array([[0.0, 0.0, 0.0], [np.nan, 0.0, 0.05]]))
        with pytest.raises(ValueError, match="frame 1 is not finite"):  # it would not read back
            sio.write_poses_csv(tmp_path / "nan.csv", broken)
        assert not (tmp_path / "nan.csv").exists()

    def test_lenient_formatting(self, tmp_path):
        """BOM, CRLF, spaces around cells, blank lines, qw < 0 and tiny norm errors are fine."""
        path = tmp_path / "p.csv"
        text = ("\ufeffframe, x_m,y_m,z_m,qw,qx,qy,qz\r\n"
                " 0 ,1,2,3, 1.0001,0,0,0\r\n\r\n"
                "1,0,0,0.5,-1,0,0,0\r\n\r\n")
        path.write_text(text, encoding="utf-8", newline="")
        poses = sio.read_poses_csv(path)
        np.testing.assert_allclose(poses.R, np.broadcast_to(np.eye(3), (2, 3, 3)), atol=1e-15)
        np.testing.assert_array_equal(poses.t, [[1, 2, 3], [0, 0, 0.5]])

    @pytest.mark.parametrize("text, key, message", [
        ("", None, "empty file"),
        ("\n\n", "header", sio.POSES_HEADER),
        (poses_text(GOOD_ROW, header="frame,x,y,z,qw,qx,qy,qz"), "header",
         "expected the header 'frame,x_m,y_m,z_m,qw,qx,qy,qz'"),
        (poses_text(GOOD_ROW, header=GOOD_ROW), "header", sio.POSES_HEADER),
        (poses_text(GOOD_ROW, "1,0,0,0,1,0,0"), "row 2", "expected 8 columns"),
        (poses_text(GOOD_ROW, "1,0,0,0,1,0,0,0,9"), "row 2", "got 9"),
        (poses_text(GOOD_ROW, "1,0,0,0,1,abc,0,0"), "row 2", "qx: expected a finite number"),
        (poses_text(GOOD_ROW, "", "1,0,0,0,1,abc,0,0"), "row 2", "qx"),  # blank lines skipped
        (poses_text("0,nan,0,0,1,0,0,0"), "row 1", "x_m: expected a finite number, got 'nan'"),
        (poses_text("0,0,0,inf,1,0,0,0"), "row 1", "z_m"),
        (poses_text("0,0,0,,1,0,0,0"), "row 1", "z_m"),
        (poses_text("0,0_004,0,0,1,0,0,0"), "row 1", "x_m: expected a finite number, got '0_004'"),
        (poses_text("0,0,\u0663,0,1,0,0,0"), "row 1", "y_m"),  # an Arabic-Indic 3
        (poses_text("1,0,0,0,1,0,0,0"), "row 1", "frame: expected 0, got 1"),
        (poses_text(GOOD_ROW, "2,0,0,0,1,0,0,0"), "row 2", "frame: expected 1, got 2"),
        (poses_text(GOOD_ROW, GOOD_ROW), "row 2", "frame: expected 1, got 0"),
        (poses_text("0.0,0,0,0,1,0,0,0"), "row 1", "frame: expected an integer"),
        (poses_text("0,0,0,0,0.5,0,0,0"), "row 1", "norm 0.5"),
        (poses_text("0,0,0,0,0,0,0,0"), "row 1", "unit quaternion"),
        (poses_text(), None, "no rows"),
    ])
    def test_bad_files(self, tmp_path, text, key, message):
        path = tmp_path / "poses.csv"
        path.write_text(text)
        err = raises_input(lambda: sio.read_poses_csv(path), str(path), message)
        assert err.key == key
        if key:
            assert f": {key}: " in str(err)

    def test_a_field_beyond_the_csv_limit(self, tmp_path):
        path = tmp_path / "poses.csv"
        path.write_text(poses_text("0," + "1" * 200_000 + ",0,0,1,0,0,0"))
        raises_input(lambda: sio.read_poses_csv(path), str(path), "not a readable CSV file")

    def test_missing_file_and_count_mismatch(self, tmp_path):
        raises_input(lambda: sio.read_poses_csv(tmp_path / "poses.csv"), "poses.csv",
                     "file not found")
        poses, _ = random_poses(39)
        path = sio.write_poses_csv(tmp_path / "poses.csv", poses)
        raises_input(lambda: sio.read_poses_csv(path, expected_count=40), str(path),
                     "39 rows, expected 40: one per frame")
        assert len(sio.read_poses_csv(path, expected_count=39)) == 39


def test_public_names():
    assert set(sio.__all__) <= set(dir(sio))
