"""The synthetic segmentation dataset (SPEC §7): wall chunks with exact labels, split by wall.

Each wall gets its own seed, material and diameter; walls are assigned whole to train, val or
test (about 70/15/15, at least one each), so no test chunk shares a wall with training. Chunks
are 600 × 1200 (rows along the pipe × the whole circumference), cut without overlap, and
degraded like an unrolled inspection image (defocus, sensor noise, JPEG, exposure) — the
labels stay exact.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from sewer_jax import io
from sewer_jax.synth.wall import CLASS_NAMES, MATERIALS, WallSpec, iter_wall_sections, make_layout

FORMAT = "sewer-jax/dataset@1"
SPLITS = ("train", "val", "test")
Progress = Callable[[int, int], None]


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    walls: int
    seed: int = 0
    length_m: float = 24.0            # of each wall (shafts at both ends: ~5 % of it)
    chunk_rows: int = 600
    cols: int = 1200
    diameter_mm: float | None = None  # None: each wall draws one from 200..500 mm
    degrade: bool = True

    def validate(self) -> None:
        if self.walls < 3:
            raise ValueError(f"walls must be at least 3 (one per split), got {self.walls}")
        for name, least in (("chunk_rows", 16), ("cols", 64)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < least:
                raise ValueError(f"{name} must be an integer of at least {least}, got {value!r}")
        if self.diameter_mm is not None and not 200 <= self.diameter_mm <= 500:
            raise ValueError(f"diameter_mm must be within 200..500, got {self.diameter_mm:g}")
        # One chunk at the widest pipe, and pipe left between the two end shafts.
        min_length = max(self.chunk_rows * np.pi * 500 / self.cols / 1000,
                         2 * WallSpec.shaft_m + 0.1)
        if not min_length <= self.length_m <= 1000.0:  # NaN and inf too
            raise ValueError(f"length_m must be at least {min_length:.2f} m for one chunk "
                             f"between the end shafts, and at most 1000, got {self.length_m:g}")


def split_walls(count: int, rng: np.random.Generator) -> list[str]:
    """Assign ``count`` walls to splits, ~70/15/15 with at least one wall in each."""
    val = max(1, round(0.15 * count))
    test = max(1, round(0.15 * count))
    names = ["train"] * (count - val - test) + ["val"] * val + ["test"] * test
    return list(rng.permutation(names))


def degrade(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """What the camera, the compression and the unroll do to the wall's appearance."""
    out = cv2.GaussianBlur(image, (0, 0), rng.uniform(0.4, 1.2)).astype(np.float32)
    out = out * rng.uniform(0.75, 1.2) + rng.uniform(-15, 15)
    out += rng.normal(0.0, rng.uniform(1.0, 4.0), out.shape)
    out = np.clip(np.round(out), 0, 255).astype(np.uint8)
    quality = int(rng.integers(25, 75))
    ok, encoded = cv2.imencode(".jpg", out[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(encoded, cv2.IMREAD_COLOR)[..., ::-1].copy()


def _wall_specs(spec: DatasetSpec, rng: np.random.Generator) -> list[WallSpec]:
    walls = []
    for k in range(spec.walls):
        diameter = spec.diameter_mm or float(rng.choice([200, 250, 300, 350, 400, 450, 500]))
        walls.append(WallSpec(length_m=spec.length_m, diameter_mm=diameter,
                              material=MATERIALS[k % len(MATERIALS)],
                              seed=int(rng.integers(2 ** 31)), cols=spec.cols,
                              contrast=float(rng.uniform(0.6, 1.0)),
                              defect_rate=float(rng.uniform(0.8, 1.6))))
    return walls


def write_dataset(out: str | Path, spec: DatasetSpec, *, progress: Progress | None = None) -> Path:
    """Write the dataset folder ``out`` (SPEC §7); returns it."""
    spec.validate()
    out = Path(out)
    rng = np.random.default_rng([spec.seed, 0xDA7A])
    walls = _wall_specs(spec, rng)
    splits = split_walls(spec.walls, rng)
    counters = {split: 0 for split in SPLITS}
    manifest: dict[str, list] = {split: [] for split in SPLITS}
    for k, (wall, split) in enumerate(zip(walls, splits)):
        first = counters[split]
        for region in iter_wall_sections(make_layout(wall), spec.chunk_rows):
            if region.grid.rows < spec.chunk_rows:
                continue  # the wall's ragged end: only whole chunks
            name = f"{counters[split]:06d}.png"
            image = degrade(region.rgb, rng) if spec.degrade else region.rgb
            io.write_image(out / split / "images" / name, image)
            io.write_image(out / split / "labels" / name, region.labels)
            counters[split] += 1
        manifest[split].append({
            "id": f"wall-{k:03d}", "seed": wall.seed, "material": wall.material,
            "diameter_mm": wall.diameter_mm, "length_m": wall.length_m,
            "mm_per_px": np.pi * wall.diameter_mm / wall.cols,
            "chunks": [first, counters[split]]})
        if progress is not None:
            progress(k + 1, spec.walls)
    per_px = {w["mm_per_px"] for split in SPLITS for w in manifest[split]}
    io.atomic_write_json(out / "dataset.json", {
        "format": FORMAT, "classes": list(CLASS_NAMES), "chunk": [spec.chunk_rows, spec.cols],
        # One number when every wall has the same diameter; otherwise see each wall.
        "mm_per_px": per_px.pop() if len(per_px) == 1 else None,
        "walls": manifest, "seed": spec.seed, "degraded": spec.degrade})
    return out
