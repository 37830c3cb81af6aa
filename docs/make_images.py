"""Regenerate the README pictures from a demo run: ``python docs/make_images.py [DEMO_OUT]``.

Run ``make demo`` first (or pass the folder of a ``sewer-jax demo --out`` run).
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2

from sewer_jax import io

HERE = Path(__file__).parent / "images"


def main(demo_out: str = "demo-out") -> None:
    demo = Path(demo_out)
    HERE.mkdir(exist_ok=True)
    frame = io.read_image(demo / "inspection" / "frames" / "00010.jpg")
    io.write_image(HERE / "fisheye_frame.jpg", cv2.resize(frame, (400, 400), interpolation=cv2.INTER_AREA),
                   quality=85)
    comparison = io.read_image(demo / "comparison.png")
    scale = 960 / comparison.shape[1]
    small = cv2.resize(comparison, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    io.write_image(HERE / "demo_comparison.jpg", small[: int(small.shape[0] * 0.6)], quality=85)
    print(f"wrote {HERE}/fisheye_frame.jpg and {HERE}/demo_comparison.jpg")


if __name__ == "__main__":
    main(*sys.argv[1:])
