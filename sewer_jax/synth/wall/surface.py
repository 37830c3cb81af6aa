"""The pipe surface under the objects: material texture, stains, water, and the chambers.

Painted in tiles of :data:`TILE` rows aligned to the wall's row lattice: a region is cut from
whole tiles, so a pixel is computed by the very same array operations whichever region asks
for it (no dependence of floating-point results on array position). Everything is a function
of absolute (row, column): hashed value noise, per-row pipe-section parameters, per-column
clock geometry.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import numpy as np

from sewer_jax.synth.wall.layout import WallLayout
from sewer_jax.synth.wall.materials import LOOKS, MORTAR_RGB
from sewer_jax.synth.wall.noise import (derive_key, fbm, fbm_1d, hash_uniform, make_layers,
                                        white_noise)

TILE = 256
_TILE_CACHE = 12


def _soft(x: np.ndarray, width: float) -> np.ndarray:
    """0 → 1 ramp of ``width`` centred on ``x = 0`` (anti-aliased edges from distances)."""
    return np.clip(x * np.float32(1.0 / width) + np.float32(0.5), 0.0, 1.0)


class SurfacePainter:
    """Paints tiles of the bare wall of one layout (colour, height, gloss; shaft rows marked).

    Column geometry, noise layers and section tables are built once per layout; recently
    painted tiles are kept (a renderer paints overlapping regions frame after frame).
    """

    def __init__(self, layout: WallLayout) -> None:
        spec, look, sp = layout.spec, LOOKS[layout.spec.material], layout.surface
        self.spec, self.look, self.sp = spec, look, sp
        cols, circ = spec.cols, spec.circumference_mm
        key = derive_key(spec.seed, "surface")
        self.key = key
        theta = np.arange(cols) * (2 * math.pi / cols)
        self.cos_t = np.cos(theta).astype(np.float32)
        self.sin_t = np.sin(theta).astype(np.float32)
        self.from_invert_deg = np.abs(np.degrees(theta) - 180.0).astype(np.float32)
        self.contrast = float(spec.contrast)
        self.strength = min(1.0, self.contrast)

        def layers(name, octaves, aniso=1.0):
            return make_layers(key, name, octaves, circ, cols, aniso)

        self.lum = layers("lum", look.luminance)
        self.tint = layers("tint", ((150.0, 0.5), (420.0, 0.5)))
        self.gloss_noise = layers("gloss", ((60.0, 0.5), (250.0, 0.5)))
        self.blots = layers("blot", ((70.0, 0.4), (180.0, 0.6)))
        self.wet = layers("wet", ((90.0, 0.4), (260.0, 0.6)))
        # Ragged edges of the stained band and of the water (in degrees of clock angle), and
        # the streaky look of flowing water.
        self.band_edge = layers("band-edge", ((12.0, 1.2), (45.0, 2.0), (150.0, 2.5)))
        self.water_edge = layers("water-edge", ((10.0, 0.8), (40.0, 1.5), (120.0, 2.0)))
        self.flow = layers("flow", ((4.0, 0.6), (15.0, 0.4)), aniso=12.0)
        if spec.material == "concrete":
            self.aggregate = layers("aggregate", ((4.5, 1.0), (2.2, 0.5)))
            self.stone_tone = layers("stone-tone", ((4.5, 1.0),))
            self.pores = layers("pores", ((1.6, 1.0),))
        else:
            self.drag = layers("drag", ((3.0, 1.0),), aniso=25.0)  # faint lines along the pipe
        # Pipe sections: a row belongs to the section after the last joint above it (the joint
        # band covers the tilt of the true boundary).
        self.joint_rows = np.array([spec.row_of(j.z_m) for j in layout.joints], np.float64)
        base = np.asarray(sp.base_rgb, np.float32)
        self.section_rgb = np.array([base * s.brightness ** self.strength
                                     * np.asarray(s.tint, np.float32) ** self.strength
                                     for s in layout.sections], np.float32)
        dirs = np.radians([s.offset_dir_deg for s in layout.sections])
        offsets = np.array([s.offset_mm for s in layout.sections])
        self.offset_cos = (offsets * np.cos(dirs)).astype(np.float32)
        self.offset_sin = (offsets * np.sin(dirs)).astype(np.float32)
        self.shaft_rows = spec.shaft_rows
        self.total_rows = spec.total_rows
        self._tiles: OrderedDict[int, tuple[np.ndarray, ...]] = OrderedDict()

    # -- regions ----------------------------------------------------------------------------
    def paint_rows(self, row0: int, row1: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``rgb [R, C, 3]``, ``height``, ``gloss`` (float32) and ``shaft [R]`` (bool) of wall
        rows ``row0:row1``, assembled from aligned tiles."""
        rows, cols = row1 - row0, self.spec.cols
        rgb = np.empty((rows, cols, 3), np.float32)
        height = np.empty((rows, cols), np.float32)
        gloss = np.empty((rows, cols), np.float32)
        shaft = np.empty(rows, bool)
        for t in range(row0 // TILE, -(-row1 // TILE)):
            lo, hi = max(row0, t * TILE), min(row1, (t + 1) * TILE)
            tile = self.tile(t)
            src, dst = slice(lo - t * TILE, hi - t * TILE), slice(lo - row0, hi - row0)
            for out, part in zip((rgb, height, gloss, shaft), tile):
                out[dst] = part[src]
        return rgb, height, gloss, shaft

    def is_shaft(self, rows: np.ndarray) -> np.ndarray:
        if self.shaft_rows <= 0:
            return np.zeros(rows.shape, bool)
        return (rows < self.shaft_rows) | (rows >= self.total_rows - self.shaft_rows)

    def tile(self, t: int) -> tuple[np.ndarray, ...]:
        if t in self._tiles:
            self._tiles.move_to_end(t)
            return self._tiles[t]
        rows = np.arange(t * TILE, (t + 1) * TILE, dtype=np.int64)
        rgb, height, gloss = self.pipe(rows)
        shaft = self.is_shaft(rows)
        if shaft.any():
            s_rgb, s_height, s_gloss = self.shaft(rows[shaft])
            rgb[shaft], height[shaft], gloss[shaft] = s_rgb, s_height, s_gloss
        value = (rgb, height, gloss, shaft)
        self._tiles[t] = value
        while len(self._tiles) > _TILE_CACHE:
            self._tiles.popitem(last=False)
        return value

    # -- the pipe ---------------------------------------------------------------------------
    def pipe(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The bare pipe wall at absolute ``rows``: colour, relief, gloss."""
        spec, look, cols = self.spec, self.look, self.spec.cols
        c, s = np.float32(self.contrast), np.float32(self.strength)
        lum = fbm(self.lum, rows, None, cols)
        fine = white_noise(derive_key(self.key, "grain"), rows, None, cols)
        lum += fine * np.float32(look.grain)
        height = lum * np.float32(look.roughness_mm / 0.1)
        shade = np.float32(1.0) + lum * c
        if spec.material == "concrete":
            self._aggregate(rows, shade, height, fine, c)
        else:
            self._glaze(rows, shade, fine, c)
        tint = fbm(self.tint, rows, None, cols) * np.float32(look.tint_amp) * c
        gloss = np.full(shade.shape, look.gloss, np.float32)
        gloss += fbm(self.gloss_noise, rows, None, cols) * np.float32(0.25 * look.gloss)
        if spec.stains:
            self._stains(rows, shade, tint, s)
        if spec.wet_patches:
            self._wet(rows, shade, gloss, s)
        k = np.searchsorted(self.joint_rows, rows, side="right")
        rgb = np.empty(shade.shape + (3,), np.float32)
        for ch in range(3):
            factor = shade * (np.float32(1.0) + tint * np.float32(look.tint[ch]))
            rgb[..., ch] = factor * self.section_rgb[k, ch][:, None]
        height += self.offset_cos[k][:, None] * self.cos_t[None, :]
        height += self.offset_sin[k][:, None] * self.sin_t[None, :]
        return rgb, height, gloss

    def _aggregate(self, rows, shade, height, fine, c) -> None:
        """Concrete: small stones (lighter or darker than the cement) and pores."""
        cols = self.spec.cols
        agg = fbm(self.aggregate, rows, None, cols)
        stone = np.clip((agg - np.float32(0.55)) * np.float32(5.0), 0.0, 1.0)
        tone = fbm(self.stone_tone, rows, None, cols)
        shade *= np.float32(1.0) + stone * (tone * np.float32(0.35) + np.float32(0.05)) * c
        pore = np.clip((np.float32(-0.72) - fbm(self.pores, rows, None, cols)) * np.float32(6.0),
                       0.0, 1.0)
        pore = np.maximum(pore, (fine > np.float32(0.992)).astype(np.float32))
        shade *= np.maximum(np.float32(1.0) - pore * np.float32(0.5) * c, 0.0)  # c up to 3
        height += stone * np.float32(0.6) - pore * np.float32(1.2)

    def _glaze(self, rows, shade, fine, c) -> None:
        """Stoneware: faint drag lines along the pipe and dark iron specks in the glaze."""
        drag = fbm(self.drag, rows, None, self.spec.cols)
        shade *= np.float32(1.0) + drag * np.float32(0.025) * c
        speck = white_noise(derive_key(self.key, "speck"), rows, None, self.spec.cols)
        dark = (speck > np.float32(0.997)).astype(np.float32)
        shade *= np.maximum(np.float32(1.0) - dark * np.float32(0.4) * c, 0.0)

    def _stains(self, rows, shade, tint, s) -> None:
        """The wetted perimeter around the invert (darker, browner, a high-water line at its
        edge) and large blotches."""
        sp, spec = self.sp, self.spec
        z_mm = rows * spec.mm_per_px
        band = sp.band_deg * (1.0 + fbm_1d(derive_key(self.key, "band"), z_mm,
                                           ((900.0, 0.15), (250.0, 0.06))))
        dist = band.astype(np.float32)[:, None] - self.from_invert_deg[None, :]
        dist += fbm(self.band_edge, rows, None, spec.cols)
        inside = _soft(dist, 3.0)
        line = np.clip(np.float32(1.0) - np.abs(dist) * np.float32(1 / 1.2), 0.0, 1.0)
        shade *= np.float32(1.0) - (inside * np.float32(sp.band_strength)
                                    + line * np.float32(sp.line_strength)) * s
        tint += inside * np.float32(0.6) * s
        blot = np.clip((fbm(self.blots, rows, None, spec.cols) - np.float32(0.3)) * np.float32(3.0),
                       0.0, 1.0)
        shade *= np.float32(1.0) - blot * np.float32(sp.blot_strength) * s

    def _wet(self, rows, shade, gloss, s) -> None:
        """Wet patches (darker, glossy) and the water trickle along the invert."""
        sp, spec = self.sp, self.spec
        wet = np.clip((fbm(self.wet, rows, None, spec.cols) - np.float32(0.35)) * np.float32(4.0),
                      0.0, 1.0) * np.float32(sp.wet_strength)
        z_mm = rows * spec.mm_per_px
        water = sp.water_deg * (1.0 + fbm_1d(derive_key(self.key, "water"), z_mm,
                                             ((600.0, 0.3), (120.0, 0.1))))
        edge = water.astype(np.float32)[:, None] - self.from_invert_deg[None, :]
        edge += fbm(self.water_edge, rows, None, spec.cols)
        trickle = _soft(edge, 2.0)
        wet = np.maximum(wet, trickle)
        flow = fbm(self.flow, rows, None, spec.cols)
        shade *= (np.float32(1.0) - wet * np.float32(0.22) * s
                  - trickle * (np.float32(0.12) + flow * np.float32(0.1)) * s)
        gloss += (np.float32(0.92) - gloss) * wet

    # -- the manhole chambers ---------------------------------------------------------------
    def shaft(self, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The chamber at either end: brick courses or rough precast concrete, a smooth wet
        benching with the flow channel around the invert, a dark gap at the pipe's end face."""
        spec, sp, cols = self.spec, self.sp, self.spec.cols
        key = derive_key(self.key, "shaft")
        c = np.float32(self.contrast)
        lum = fbm(make_layers(key, "lum", ((3.0, 0.06), (12.0, 0.06), (60.0, 0.08), (300.0, 0.1)),
                              spec.circumference_mm, cols), rows, None, cols)
        lum += white_noise(derive_key(key, "grain"), rows, None, cols) * np.float32(0.05)
        z_mm = rows.astype(np.float64) * spec.mm_per_px
        if sp.shaft_style == "brick":
            rgb, height = self._bricks(key, rows, z_mm, lum, c)
        else:
            rgb, height = self._chamber_rings(key, rows, z_mm, lum, c)
        gloss = np.full(height.shape, 0.1, np.float32)
        # Benching and channel around the invert.
        bench = _soft(np.float32(sp.bench_deg) - self.from_invert_deg, 4.0)[None, :]
        channel = _soft(np.float32(20.0) - self.from_invert_deg, 3.0)[None, :]
        bench_rgb = np.array([128, 123, 112], np.float32) * (np.float32(1.0) + lum * c)[..., None]
        bench_rgb *= (np.float32(1.0) - channel * np.float32(0.35))[..., None]
        rgb += (bench_rgb - rgb) * bench[..., None]
        height += (lum * np.float32(2.0) - height) * bench
        gloss += (np.float32(0.55) + channel * np.float32(0.4) - gloss) * bench
        # The end face of the pipe: a dark gap ring where pipe and chamber meet.
        end_row = self.total_rows - self.shaft_rows
        edge_mm = np.minimum(np.abs(rows - self.shaft_rows + 0.5),
                             np.abs(rows - end_row + 0.5)) * spec.mm_per_px
        gap = (edge_mm < 10.0).astype(np.float32)[:, None]
        rgb *= (np.float32(1.0) - gap * np.float32(0.7))[..., None]
        height -= gap * np.float32(6.0)
        return rgb, height, gloss

    def _chamber_rings(self, key: int, rows: np.ndarray, z_mm: np.ndarray, lum: np.ndarray,
                       c: np.float32) -> tuple[np.ndarray, np.ndarray]:
        """Precast concrete chamber rings: rough grey with pores, run-off streaks, and the
        ring joints every 500 mm."""
        spec = self.spec
        cols = spec.cols
        drips = fbm(make_layers(key, "drips", ((8.0, 0.6), (30.0, 0.4)), spec.circumference_mm,
                                cols, aniso=15.0), rows, None, cols)
        pores = white_noise(derive_key(key, "pores"), rows, None, cols) > np.float32(0.985)
        shade = (np.float32(1.0) + lum * c * np.float32(2.0)) \
            * (np.float32(1.0) - np.clip(drips, 0.0, 1.0) * np.float32(0.35) * c) \
            * np.where(pores, np.float32(0.55), np.float32(1.0))
        ring = (np.mod(z_mm, 500.0) < 12.0)[:, None]
        shade *= np.where(ring, np.float32(0.7), np.float32(1.0))
        rgb = np.array([112, 110, 104], np.float32) * shade[..., None]
        height = lum * np.float32(8.0) - ring.astype(np.float32) * np.float32(4.0) \
            - pores.astype(np.float32)
        return rgb.astype(np.float32), height.astype(np.float32)

    def _bricks(self, key: int, rows: np.ndarray, z_mm: np.ndarray, lum: np.ndarray,
                c: np.float32) -> tuple[np.ndarray, np.ndarray]:
        """Running-bond brick courses (71 mm bricks, 10 mm mortar), a whole number of bricks
        per turn so the bond closes at the crown."""
        spec = self.spec
        pitch, mortar = 81.0, 10.0
        per_turn = max(3, int(round(spec.circumference_mm / 250.0)))
        brick_len = spec.circumference_mm / per_turn
        course = np.floor(z_mm / pitch).astype(np.int64)
        in_course = z_mm - course * pitch
        bond = (course % 2)[:, None] * (brick_len / 2)  # alternate courses offset half a brick
        x_mm = (np.arange(spec.cols) * spec.mm_per_px)[None, :] + bond
        brick = np.floor(x_mm / brick_len).astype(np.int64)
        along = x_mm - brick * brick_len
        brick = np.mod(brick, per_turn)
        is_mortar = (in_course < mortar)[:, None] | (along < mortar)
        tone = hash_uniform(key, course[:, None], brick)
        palette = np.array([[150, 74, 52], [128, 62, 46], [166, 96, 66], [112, 66, 52]], np.float32)
        pick = np.minimum((tone * 4).astype(np.int64), 3)
        brick_rgb = palette[pick] * (np.float32(0.85) + np.float32(0.3) * tone)[..., None]
        rgb = np.where(is_mortar[..., None], np.asarray(MORTAR_RGB, np.float32) * np.float32(0.8),
                       brick_rgb)
        rgb *= (np.float32(1.0) + lum * c * np.float32(1.5))[..., None]
        height = np.where(is_mortar, np.float32(-4.0), np.float32(0.0)) + lum * np.float32(5.0)
        return rgb.astype(np.float32), height.astype(np.float32)
