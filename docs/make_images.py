"""Regenerate the README pictures: ``python docs/make_images.py [DEMO_OUT]``.

Run ``make demo`` first (or pass the folder of a ``sewer-jax demo --out`` run); the synthetic
frames and wall strips are rendered here.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

from sewer_jax import io
from sewer_jax.synth.inspection import SynthSpec, write_synthetic_inspection
from sewer_jax.synth.wall import WallSpec, make_layout, paint_region, preview

HERE = Path(__file__).parent / "images"


def small(image: np.ndarray, width: int) -> np.ndarray:
    return cv2.resize(image, (width, round(image.shape[0] * width / image.shape[1])),
                      interpolation=cv2.INTER_AREA)


def demo_pictures(demo: Path) -> None:
    frame = io.read_image(demo / "inspection" / "frames" / "00010.jpg")
    io.write_image(HERE / "fisheye_frame.jpg", small(frame, 400), quality=85)
    comparison = small(io.read_image(demo / "comparison.png"), 960)
    io.write_image(HERE / "demo_comparison.jpg", comparison[: int(comparison.shape[0] * 0.6)],
                   quality=85)


def synthetic_pictures() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        frames = []
        for preset, seed, k in (("paper", 2, 20), ("hard", 5, 30)):
            out = write_synthetic_inspection(Path(tmp) / preset,
                                             SynthSpec(frames=k + 25, seed=seed, preset=preset))
            frames.append(small(io.read_image(out / "frames" / f"{k:05d}.jpg"), 400))
    gap = np.full((400, 8, 3), 255, np.uint8)
    io.write_image(HERE / "synthetic_frames.jpg", np.concatenate([frames[0], gap, frames[1]], 1),
                   quality=85)
    strips = []
    for material, seed in (("stoneware", 11), ("concrete", 12)):
        layout = make_layout(WallSpec(length_m=30.0, material=material, seed=seed, defect_rate=2.0))
        # The 3 m with the most classes in view.
        best = max(range(1, 26), key=lambda z: len({o.cls for o in layout.objects_in(z, z + 3.0)}))
        region = paint_region(layout, float(best), round(3.0 / layout.spec.m_per_px))
        strips.append(preview(region, width=300))
    gap = np.full((strips[0].shape[0], 16, 3), 255, np.uint8)
    io.write_image(HERE / "synthetic_walls.jpg", np.concatenate([strips[0], gap, strips[1]], 1),
                   quality=85)


def main(demo_out: str = "demo-out") -> None:
    HERE.mkdir(exist_ok=True)
    demo_pictures(Path(demo_out))
    synthetic_pictures()
    print(f"wrote the pictures in {HERE}")


if __name__ == "__main__":
    main(*sys.argv[1:])
