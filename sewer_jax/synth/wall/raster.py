"""Rasterising object geometry into patches, and compositing patches onto a region.

An object is rasterised once into a :class:`Patch` covering its whole bounding box (never just
the part a region needs), so its pixels do not depend on which region asked: region
consistency for free. Compositing then uses plain arithmetic only (no blur, no
transcendental functions), which is exact element by element.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import cv2
import numpy as np

_SHIFT = 4  # OpenCV fixed-point bits for sub-pixel vertex positions
_ONE = 1 << _SHIFT


@dataclasses.dataclass(frozen=True, eq=False)
class Stroke:
    """A polyline with a width per vertex: a crack branch, a root strand, a stain streak.

    ``points[N, 2]`` are ``(row, col)`` in wall pixels (rows from the wall start, columns
    unwrapped near the owning object), pixel centres at integers.
    """

    points: np.ndarray            # float32 [N, 2]
    widths: np.ndarray            # float32 [N], pixels
    rgb: tuple[float, float, float] | None = None


class SuperCanvas:
    """A supersampled drawing surface for strokes and polygons → coverage (and mean colour).

    Drawing at ``ss``× and box-averaging down gives anti-aliased coverage of features thinner
    than a pixel (a 0.5 mm crack at 0.8 mm/px still covers ~60 % of a pixel). One rasteriser
    for cracks, roots, stains and obstacles.
    """

    def __init__(self, rows: int, cols: int, origin: tuple[float, float], ss: int = 4,
                 colour: bool = False) -> None:
        self.rows, self.cols, self.ss = rows, cols, ss
        self.origin = np.asarray(origin, np.float64)
        self._cover = np.zeros((rows * ss, cols * ss), np.uint8)
        self._colour = np.zeros((rows * ss, cols * ss, 3), np.uint8) if colour else None

    def _fixed(self, points: np.ndarray) -> np.ndarray:
        """Wall ``(row, col)`` → fixed-point ``(x, y)`` on the supersampled canvas."""
        local = np.asarray(points, np.float64) - self.origin
        xy = (local[:, ::-1] + 0.5) * self.ss - 0.5
        return np.round(xy * _ONE).astype(np.int32)

    def stroke(self, stroke: Stroke, min_px: float = 0.0) -> None:
        """Draw a polyline; runs of equal (supersampled) thickness go in one call.
        ``min_px`` widens sub-pixel strokes so their centre pixels stay well covered (a
        0.5 mm crack on a DN1000 wall is a fifth of a pixel)."""
        pts = self._fixed(stroke.points)
        if len(pts) < 2:
            return
        widths = np.maximum(stroke.widths, min_px)
        thick = np.maximum(1, np.round(widths * self.ss)).astype(np.int64)
        seg_thick = np.maximum(thick[:-1], thick[1:])
        breaks = np.flatnonzero(np.diff(seg_thick)) + 1
        starts = np.concatenate([[0], breaks])
        ends = np.concatenate([breaks, [len(seg_thick)]])
        colour = None if stroke.rgb is None else tuple(int(round(c)) for c in stroke.rgb)
        for s, e in zip(starts, ends):
            chunk = pts[s:e + 1].reshape(-1, 1, 2)
            t = int(seg_thick[s])
            cv2.polylines(self._cover, [chunk], False, 255, t, cv2.LINE_8, _SHIFT)
            if self._colour is not None and colour is not None:
                cv2.polylines(self._colour, [chunk], False, colour, t, cv2.LINE_8, _SHIFT)

    def polygon(self, points: np.ndarray, rgb: tuple[float, float, float] | None = None) -> None:
        """Fill a polygon given as wall ``(row, col)`` vertices."""
        pts = self._fixed(points).reshape(-1, 1, 2)
        cv2.fillPoly(self._cover, [pts], 255, cv2.LINE_8, _SHIFT)
        if self._colour is not None and rgb is not None:
            cv2.fillPoly(self._colour, [pts], tuple(int(round(c)) for c in rgb), cv2.LINE_8,
                         _SHIFT)

    def coverage(self) -> np.ndarray:
        """Fraction of each pixel covered, float32 ``[rows, cols]`` in 0..1."""
        return _down(self._cover.astype(np.float32) * np.float32(1 / 255), self.rows, self.cols)

    def colour(self) -> np.ndarray:
        """Mean colour of what covers each pixel, float32 ``[rows, cols, 3]``."""
        if self._colour is None:
            raise ValueError("this canvas was made without colour")
        total = _down(self._colour.astype(np.float32), self.rows, self.cols)
        cover = self.coverage()
        return total / np.maximum(cover, 1e-3)[..., None]


def _down(image: np.ndarray, rows: int, cols: int) -> np.ndarray:
    return cv2.resize(image, (cols, rows), interpolation=cv2.INTER_AREA)


def blur(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur of a patch-sized array (only ever applied to whole patches)."""
    if sigma_px <= 0.05:
        return image
    return cv2.GaussianBlur(image, (0, 0), sigmaX=float(sigma_px), borderType=cv2.BORDER_REPLICATE)


@dataclasses.dataclass(eq=False)
class Patch:
    """One object rasterised over its bounding box, ready to composite.

    ``row0`` is the wall row of patch row 0, ``col0`` the (unwrapped) wall column of patch
    column 0. Colour: ``out = lerp(bg, rgb, alpha) · mul``. Height: ``h + height`` when
    ``height_alpha`` is None, else ``lerp(h, height, height_alpha)`` (a joint gap or a
    connection opening replaces the wall's relief). Gloss: ``lerp(g, gloss, alpha)``.
    ``label`` marks the pixels that get the object's class.
    """

    row0: int
    col0: int
    alpha: np.ndarray
    rgb: np.ndarray | None = None
    mul: np.ndarray | None = None
    label: np.ndarray | None = None
    height: np.ndarray | None = None
    height_alpha: np.ndarray | None = None
    gloss: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, int]:
        return self.alpha.shape

    @property
    def nbytes(self) -> int:
        """Memory actually held (broadcast views count once)."""
        arrays = (self.alpha, self.rgb, self.mul, self.label, self.height, self.height_alpha,
                  self.gloss)
        return sum(a.itemsize * int(np.prod([n for n, st in zip(a.shape, a.strides) if st]))
                   for a in arrays if a is not None)


@dataclasses.dataclass
class RegionArrays:
    """The float working arrays of a region while it is painted."""

    row0: int
    rgb: np.ndarray      # float32 [R, C, 3]
    labels: np.ndarray   # uint8 [R, C]
    height: np.ndarray   # float32 [R, C]
    gloss: np.ndarray    # float32 [R, C]


def composite(region: RegionArrays, patch: Patch, cls: int, strength: float) -> None:
    """Paint ``patch`` (class ``cls``) onto the rows of ``region`` it overlaps.

    ``strength`` scales the colour change (the spec's low-contrast option); labels, height and
    gloss are unaffected by it.
    """
    rows, cols = region.labels.shape
    h, w = patch.shape
    lo = max(region.row0, patch.row0)
    hi = min(region.row0 + rows, patch.row0 + h)
    if lo >= hi:
        return
    ps = slice(lo - patch.row0, hi - patch.row0)
    rs = slice(lo - region.row0, hi - region.row0)
    c0 = patch.col0 % cols
    cs = slice(c0, c0 + w) if c0 + w <= cols else np.mod(c0 + np.arange(w), cols)
    alpha = patch.alpha[ps]
    if patch.rgb is not None or patch.mul is not None:
        rgb = region.rgb[rs, cs]
        if patch.rgb is not None:
            rgb = rgb + (patch.rgb[ps] - rgb) * (alpha * np.float32(strength))[..., None]
        if patch.mul is not None:
            rgb = rgb * (np.float32(1.0) + (patch.mul[ps] - np.float32(1.0))
                         * np.float32(strength))[..., None]
        region.rgb[rs, cs] = rgb
    if patch.label is not None:
        labels = region.labels[rs, cs]
        region.labels[rs, cs] = np.where(patch.label[ps], np.uint8(cls), labels)
    if patch.height is not None:
        height = region.height[rs, cs]
        if patch.height_alpha is None:
            region.height[rs, cs] = height + patch.height[ps]
        else:
            region.height[rs, cs] = height + (patch.height[ps] - height) * patch.height_alpha[ps]
    if patch.gloss is not None:
        gloss = region.gloss[rs, cs]
        region.gloss[rs, cs] = gloss + (patch.gloss[ps] - gloss) * alpha


def stroke_bounds(strokes: Sequence[Stroke], margin_px: float) -> tuple[int, int, int, int]:
    """Integer bounding box ``(row0, row1, col0, col1)`` of strokes plus a margin."""
    pts = np.concatenate([s.points for s in strokes])
    wmax = max(float(s.widths.max()) for s in strokes) / 2.0
    return box_of(pts, wmax + margin_px)


def box_of(points: np.ndarray, margin_px: float) -> tuple[int, int, int, int]:
    """Integer bounding box ``(row0, row1, col0, col1)`` of ``(row, col)`` points + margin."""
    pts = np.asarray(points, np.float64)
    lo = np.floor(pts.min(axis=0) - margin_px).astype(int)
    hi = np.ceil(pts.max(axis=0) + margin_px).astype(int) + 1
    return int(lo[0]), int(hi[0]), int(lo[1]), int(hi[1])
