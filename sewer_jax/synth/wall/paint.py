"""Painting regions of a wall: the bare surface in aligned tiles, then every object patch that
overlaps, in paint order, then the chambers on top.

``paint_region`` of rows ``[a, b)`` equals rows ``[a, b)`` of ``paint_wall`` exactly (all four
arrays): tiles are aligned to the wall lattice, object patches cover whole objects, and
compositing is element-wise arithmetic.
"""

from __future__ import annotations

from typing import Iterator

import cv2
import numpy as np

from sewer_jax.geometry.cylinder import WallGrid
from sewer_jax.synth.wall.layout import WallLayout, make_layout
from sewer_jax.synth.wall.objects import paint_object
from sewer_jax.synth.wall.raster import Patch, RegionArrays, composite
from sewer_jax.synth.wall.spec import SHAFT, WallRegion, WallSpec, label_colours
from sewer_jax.synth.wall.surface import TILE, SurfacePainter


def _surface_painter(layout: WallLayout) -> SurfacePainter:
    """The layout's surface painter, rebuilt if the layout was copied with other parts."""
    sources = (layout.spec, layout.joints, layout.sections, layout.surface)
    cached = layout.cache.extra.get("surface")
    if cached is None or any(a is not b for a, b in zip(cached[0], sources)):
        cached = layout.cache.extra["surface"] = (sources, SurfacePainter(layout))
    return cached[1]


def _patch(layout: WallLayout, obj) -> Patch:
    return layout.cache.get(obj, lambda: paint_object(obj, layout.spec))


def snap_row(spec: WallSpec, z0_m: float) -> int:
    """The wall row nearest to ``z0_m`` (regions start on the wall's pixel lattice)."""
    return int(round(spec.row_of(z0_m)))


def paint_rows(layout: WallLayout, row0: int, rows: int) -> WallRegion:
    """Wall rows ``row0 .. row0 + rows`` (rows may lie before or beyond the wall: the texture,
    and the chambers when ``shaft_m > 0``, continue)."""
    if rows <= 0:
        raise ValueError(f"rows must be positive, got {rows}")
    spec = layout.spec
    rgb, height, gloss, shaft = _surface_painter(layout).paint_rows(row0, row0 + rows)
    region = RegionArrays(row0=row0, rgb=rgb, labels=np.zeros(height.shape, np.uint8),
                          height=height, gloss=gloss)
    keep = (rgb[shaft].copy(), height[shaft].copy(), gloss[shaft].copy()) if shaft.any() else None
    strength = min(1.0, spec.contrast)
    for obj in layout.items_in_rows(row0, row0 + rows):
        composite(region, _patch(layout, obj), obj.cls, strength)
    if keep is not None:  # the chambers win over anything reaching into them
        region.rgb[shaft], region.height[shaft], region.gloss[shaft] = keep
        region.labels[shaft] = SHAFT
    out_rgb = np.clip(region.rgb + np.float32(0.5), 0.0, 255.0).astype(np.uint8)
    grid = WallGrid(rows=rows, cols=spec.cols, mm_per_px=spec.mm_per_px,
                    z0_m=spec.z_of(row0), theta0_deg=0.0)
    return WallRegion(rgb=out_rgb, labels=region.labels, height_mm=region.height,
                      gloss=np.clip(region.gloss, 0.0, 1.0), grid=grid)


def paint_region(layout: WallLayout, z0_m: float, rows: int) -> WallRegion:
    """``rows`` rows of the wall from ``z0_m``, snapped to the nearest wall row."""
    return paint_rows(layout, snap_row(layout.spec, z0_m), rows)


def paint_wall(spec: WallSpec) -> WallRegion:
    """The whole wall at once (convenience; long walls: :func:`iter_wall_sections`)."""
    layout = make_layout(spec)
    return paint_rows(layout, 0, spec.total_rows)


def iter_wall_sections(layout: WallLayout, section_rows: int) -> Iterator[WallRegion]:
    """The whole wall, ``section_rows`` rows at a time (the last section may be shorter);
    memory stays bounded by one section plus the cached patches."""
    if section_rows <= 0:
        raise ValueError(f"section_rows must be positive, got {section_rows}")
    total = layout.spec.total_rows
    for row0 in range(0, total, section_rows):
        row1 = min(total, row0 + section_rows)
        yield paint_rows(layout, row0, row1 - row0)
        layout.cache.drop(o for o in layout.items_in_rows(row0, row1) if o.row1 <= row1)


def preview(region: WallRegion, width: int = 600) -> np.ndarray:
    """RGB preview: the wall beside its colour-coded labels (SPEC §5), each ``width`` wide."""
    rows, cols = region.labels.shape
    height = max(1, round(rows * width / cols))
    rgb = cv2.resize(region.rgb, (width, height), interpolation=cv2.INTER_AREA)
    lab = cv2.resize(label_colours(region.labels), (width, height),
                     interpolation=cv2.INTER_NEAREST)
    gap = np.full((height, 8, 3), 255, np.uint8)
    return np.concatenate([rgb, gap, lab], axis=1)


__all__ = ["TILE", "iter_wall_sections", "paint_region", "paint_rows", "paint_wall", "preview",
           "snap_row"]
