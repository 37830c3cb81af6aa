"""Rasterising each kind of object into a :class:`Patch` over its bounding box.

Every painter reads only its object (and the spec), evaluates any texture as hashed noise at
absolute wall positions keyed by the object's seed, and returns the patch; labels are set
where the object is visibly there (coverage or opacity ≥ 0.5; cracks ≥ 0.3 so sub-pixel cracks
keep a one-pixel label; roots too, for their fine hairs).
"""

from __future__ import annotations

import math
from typing import Callable

import cv2
import numpy as np

from sewer_jax.synth.wall.layout import (CRACK_HALO_PX, OBSTACLE_SHADOW_PX, RESIDUE_RAG_PX,
                                         ROOT_SHADOW_PX,
                                         Connection, Crack, Joint, Obstacle, Residue, Root,
                                         Spalling, Stain, WallObject)
from sewer_jax.synth.wall.materials import LOOKS, MORTAR_RGB
from sewer_jax.synth.wall.noise import (derive_key, fbm, fbm_1d, make_layers, noise_1d,
                                        white_noise)
from sewer_jax.synth.wall.raster import Patch, SuperCanvas, blur
from sewer_jax.synth.wall.spec import WallSpec

_F = np.float32


def _grid(obj: WallObject, spec: WallSpec) -> tuple[np.ndarray, np.ndarray]:
    """Absolute wall rows and (unwrapped) columns of the object's patch."""
    return (np.arange(obj.row0, obj.row1, dtype=np.int64),
            np.arange(obj.col0, obj.col1, dtype=np.int64))


def _texture(obj: WallObject, spec: WallSpec, name: str, octaves, rows, cols,
             aniso: float = 1.0) -> np.ndarray:
    """Object texture: value noise at absolute positions, keyed by the object."""
    layers = make_layers(derive_key(obj.seed, name), name, octaves, spec.circumference_mm,
                         spec.cols, aniso)
    return fbm(layers, rows, np.mod(cols, spec.cols), spec.cols)


def _shape(obj: WallObject) -> tuple[int, int]:
    return obj.row1 - obj.row0, obj.col1 - obj.col0


def _ramp(x: np.ndarray, width: float) -> np.ndarray:
    return np.clip(x / width, 0.0, 1.0)


def _colour(base, factor: np.ndarray) -> np.ndarray:
    return np.asarray(base, _F)[None, None, :] * factor[..., None]


def paint_joint(j: Joint, spec: WallSpec) -> Patch:
    """The joint band between ``z(θ) ± width/2`` with irregular edges; its look by style."""
    look = LOOKS[spec.material]
    rows, cols = _grid(j, spec)
    theta = cols * (2 * math.pi / spec.cols)
    tilt = np.sin(theta - math.radians(j.tilt_phase_deg))
    centre = spec.row_of(j.z_m) + spec.px(j.tilt_mm) * tilt
    arc_mm = cols * spec.mm_per_px
    octaves = ((25.0, 0.6), (6.0, 0.4))
    edge_px = spec.px(j.edge_mm)
    half = 0.5 * spec.px(j.width_mm)
    top = centre - half + edge_px * fbm_1d(derive_key(j.seed, "top"), arc_mm, octaves,
                                           spec.circumference_mm)
    bottom = centre + half + edge_px * fbm_1d(derive_key(j.seed, "bottom"), arc_mm, octaves,
                                              spec.circumference_mm)
    # On a coarse grid the edges' noise can cross a narrow band: at least a pixel stays, so
    # the ring is never cut (every row span of a pixel holds a pixel centre).
    bottom = np.maximum(bottom, top + 1.0)
    r = rows.astype(np.float64)[:, None]
    inside = np.minimum(r - top[None, :], bottom[None, :] - r).astype(_F)
    alpha = np.clip(inside + _F(0.5), 0.0, 1.0)
    across = np.clip(np.abs(r - centre[None, :]) / half, 0.0, 1.0).astype(_F)  # 0 centre, 1 edge
    tex = _texture(j, spec, "tex", ((2.0, 0.1), (8.0, 0.1), (40.0, 0.1)), rows, cols)
    bulge = np.sqrt(np.clip(_F(1.0) - across * across, 0.0, 1.0))
    if j.kind == "mortar":
        rgb = _colour(MORTAR_RGB, _F(1.0) + tex * _F(1.5))
        colour_alpha, mul = alpha * _F(0.95), None
        height = bulge * _F(j.depth_mm)
        gloss = np.full(alpha.shape, 0.08, _F)
    else:
        core_half = j.core_frac if j.kind == "gap" else 0.18
        core = np.clip((_F(core_half) - across) * _F(half) + _F(0.5), 0.0, 1.0) * alpha
        rgb = _colour(look.gap_rgb, _F(1.0) + tex * _F(2.0))
        colour_alpha = core * _F(0.9)
        band_mul = j.band_mul if j.kind == "gap" else 1.0 + abs(j.band_mul - 1.0) + 0.05
        mul = _F(1.0) + (_F(band_mul) - _F(1.0)) * alpha * (_F(1.0) - core)
        height = core * bulge * _F(j.depth_mm) - alpha * _F(0.5)
        gloss = np.full(alpha.shape, 0.15, _F)
    return Patch(row0=j.row0, col0=j.col0, alpha=colour_alpha, rgb=rgb, mul=mul,
                 label=inside >= 0, height=height.astype(_F), height_alpha=alpha, gloss=gloss)


def paint_connection(c: Connection, spec: WallSpec) -> Patch:
    """The opening (exact intersection of a branch cylinder with the wall, stretched along the
    pipe for an oblique branch), its rim, and the dark, deep inside of the lateral."""
    rows, cols = _grid(c, spec)
    radius, b = spec.radius_mm, 0.5 * c.branch_mm
    u = (cols - spec.col_of(c.theta_deg)) * spec.mm_per_px
    v = (rows - spec.row_of(c.z_m)) * spec.mm_per_px * math.sin(math.radians(c.angle_deg))
    s = radius * np.sin(np.clip(u / radius, -math.pi / 2, math.pi / 2))
    s = np.where(np.abs(u / radius) > math.pi / 2, 2 * radius, s)
    vv, ss = np.meshgrid(v, s, indexing="ij")
    raw = np.hypot(vv, ss) / b
    phi = np.arctan2(vv, ss)
    cells = 12
    edge = noise_1d(derive_key(c.seed, "edge"), (phi + math.pi) * (cells / (2 * math.pi)), cells)
    edge += 0.5 * noise_1d(derive_key(c.seed, "edge2"), (phi + math.pi) * (40 / (2 * math.pi)), 40)
    rho = (raw / (1.0 + c.edge_amp * edge / 1.5)).astype(_F)
    rim = _F(1.0 + c.rim_mm / b)
    to_px = _F(b / spec.mm_per_px)
    alpha = np.clip((rim - rho) * to_px + _F(0.5), 0.0, 1.0)
    hole = np.clip((_F(1.0) - rho) * to_px + _F(0.5), 0.0, 1.0)
    tex = _texture(c, spec, "tex", ((2.0, 0.08), (10.0, 0.08), (40.0, 0.06)), rows, cols)
    inner = np.clip(rho, 0.0, 1.0)
    # Deep inside is dark; the downstream inner wall of the lateral faces the camera and shows.
    facing = np.clip(vv / b, 0.0, 1.0).astype(_F)
    light = _F(0.05) + _F(0.55) * inner ** 4 * (_F(0.6) + _F(0.6) * facing)
    interior = _colour(c.lateral_rgb, light * (_F(1.0) + tex))
    rim_rgb = _colour(c.rim_rgb, _F(1.0) + tex * (_F(3.0) if c.kind == "collar" else _F(1.5)))
    rgb = rim_rgb + (interior - rim_rgb) * hole[..., None]
    depth = -_F(c.depth_mm) * np.sqrt(np.clip(_F(1.0) - inner * inner, 0.0, 1.0)) - _F(5.0)
    rim_h = _F(c.rim_height_mm) * np.clip((rim - rho) / (rim - _F(1.0)) * _F(2.0), 0.0, 1.0)
    height = rim_h + (depth - rim_h) * hole
    gloss = _F(0.1) + _F(0.25) * hole
    return Patch(row0=c.row0, col0=c.col0, alpha=alpha, rgb=rgb.astype(_F), label=rho < rim,
                 height=height.astype(_F), height_alpha=alpha, gloss=gloss.astype(_F))


def paint_residue(d: Residue, spec: WallSpec) -> Patch:
    """A deposit with ragged edges along the invert: thickest in the middle, tapering at its
    ends; a darker wet margin just outside it (not labelled)."""
    rows, cols = _grid(d, spec)
    r0, r1 = spec.row_of(d.z_m), spec.row_of(d.z_m + d.length_m)
    t = np.clip((rows - r0) / max(r1 - r0, 1.0), 0.0, 1.0)
    envelope = np.sqrt(_ramp(t, 0.12) * _ramp(1.0 - t, 0.12)) * ((rows >= r0) & (rows <= r1))
    z_mm = rows * spec.mm_per_px
    octaves = ((400.0, 0.25), (90.0, 0.12), (15.0, 0.05))
    half = 0.5 * d.width_frac * spec.cols * envelope
    left = half * (1.0 + fbm_1d(derive_key(d.seed, "left"), z_mm, octaves))
    right = half * (1.0 + fbm_1d(derive_key(d.seed, "right"), z_mm, octaves))
    centre = spec.col_of(d.theta_deg) + d.meander_px * fbm_1d(derive_key(d.seed, "mid"), z_mm,
                                                             ((1500.0, 1.0),))
    x = cols.astype(np.float64)[None, :]
    inside = np.minimum(x - (centre - left)[:, None], (centre + right)[:, None] - x).astype(_F)
    # Ragged, fractal edges (2-D noise in pixels), fading out where the deposit ends.
    rag = _texture(d, spec, "rag", ((5.0, 0.4), (18.0, 0.6)), rows, cols) * _F(RESIDUE_RAG_PX)
    inside = np.where((envelope > 0)[:, None],
                      inside + rag * np.sqrt(envelope).astype(_F)[:, None], _F(-1e3))
    alpha = np.clip(inside + _F(0.5), 0.0, 1.0)
    depth = np.clip(inside / np.maximum(0.5 * (left + right), 1.0).astype(_F)[:, None], 0.0, 1.0)
    tex = _texture(d, spec, "tex", ((6.0, 0.08), (30.0, 0.1), (120.0, 0.1)), rows, cols)
    mottle = _texture(d, spec, "mottle", ((25.0, 0.5), (80.0, 0.5)), rows, cols)
    streak = _texture(d, spec, "streak", ((4.0, 0.07),), rows, cols, aniso=10.0)
    grain = white_noise(derive_key(d.seed, "grain"), rows, np.mod(cols, spec.cols), spec.cols)
    patchy = np.clip(mottle * _F(2.0), -1.0, 1.0)  # darker wet and lighter dry areas
    rgb = _colour(d.rgb, (_F(1.0) + tex + grain * _F(d.grain) + streak)
                  * (_F(1.0) + _F(0.18) * patchy))
    colour_alpha = alpha * (_F(0.7) + _F(0.3) * np.clip(depth * _F(4.0), 0.0, 1.0))
    margin = np.clip(_F(1.0) + inside * _F(1 / 3.0), 0.0, 1.0) * (inside < 0)
    mul = _F(1.0) - _F(0.2) * margin
    height = _F(d.thickness_mm) * (depth * (_F(2.0) - depth)) ** _F(0.8) * (_F(1.0) + tex)
    height *= np.sqrt(envelope).astype(_F)[:, None] * (inside >= 0)
    gloss = np.full(alpha.shape, d.gloss, _F)
    return Patch(row0=d.row0, col0=d.col0, alpha=colour_alpha, rgb=rgb, mul=mul.astype(_F),
                 label=inside >= 0, height=height.astype(_F), gloss=gloss)


def paint_crack(k: Crack, spec: WallSpec) -> Patch:
    """Thin dark polylines with a faint weathered halo; labels where coverage ≥ 0.3."""
    canvas = SuperCanvas(*_shape(k), origin=(k.row0, k.col0), ss=4)
    for stroke in k.strokes:
        canvas.stroke(stroke, min_px=0.5)
    cover = canvas.coverage()
    halo = blur(cover, CRACK_HALO_PX) * _F(0.35)
    alpha = np.maximum(cover, halo) * _F(k.darkness)
    rgb = np.broadcast_to(np.array([22, 18, 15], _F), alpha.shape + (3,))
    return Patch(row0=k.row0, col0=k.col0, alpha=alpha, rgb=rgb, label=cover >= 0.3,
                 height=-cover * _F(k.depth_mm))


def paint_root(t: Root, spec: WallSpec) -> Patch:
    """Strands coloured one by one over an optional dense core; the strand density gives the
    thickness of the mass (its height) and the shadow between strands."""
    canvas = SuperCanvas(*_shape(t), origin=(t.row0, t.col0), ss=3, colour=True)
    for core in t.cores:
        canvas.polygon(core, t.core_rgb)
    for stroke in t.strokes:
        canvas.stroke(stroke)
    cover = canvas.coverage()
    colour = canvas.colour()
    density = blur(cover, ROOT_SHADOW_PX)
    rgb = colour * (_F(0.8) + _F(0.25) * cover)[..., None]
    alpha = np.clip(cover * _F(1.25), 0.0, 1.0)
    mul = _F(1.0) - _F(0.45) * np.clip(density * _F(1.5), 0.0, 1.0) * (_F(1.0) - alpha)
    thickness = np.clip(density * _F(1.6), 0.0, 1.0) ** _F(0.7)
    height = _F(t.height_mm) * thickness * np.clip(cover * _F(2.0), 0.0, 1.0)
    gloss = np.full(alpha.shape, 0.2, _F)
    return Patch(row0=t.row0, col0=t.col0, alpha=alpha, rgb=rgb.astype(_F), mul=mul,
                 label=cover >= 0.3, height=height.astype(_F), gloss=gloss)


def paint_obstacle(o: Obstacle, spec: WallSpec) -> Patch:
    """A solid outline with a height profile (dome for stones, bevelled slab for bricks),
    shaded by the light from upstream, and a contact shadow around it."""
    canvas = SuperCanvas(*_shape(o), origin=(o.row0, o.col0), ss=4)
    canvas.polygon(o.polygon)
    cover = canvas.coverage()
    solid = (cover >= 0.5).astype(np.uint8)
    dist = cv2.distanceTransform(solid, cv2.DIST_L2, 5)
    q = dist / max(float(dist.max()), 1.0)
    if o.kind == "brick":
        profile = np.clip(q * 4.0, 0.0, 1.0)
    elif o.kind == "stone":
        profile = np.sqrt(np.clip(q * (2.0 - q), 0.0, 1.0))
    else:
        profile = np.clip(q * 2.5, 0.0, 1.0) ** 0.7
    rows, cols = _grid(o, spec)
    tex = _texture(o, spec, "tex", ((3.0, 0.1), (12.0, 0.1), (40.0, 0.08)), rows, cols)
    height = (_F(o.height_mm) * profile * (_F(1.0) + _F(0.3) * tex)).astype(_F)
    rgb = _colour(o.rgb, _relief_shade(height, spec.mm_per_px, 0.45) * (_F(1.0) + tex))
    shadow = blur(cover, OBSTACLE_SHADOW_PX)
    mul = (_F(1.0) - _F(0.4) * shadow * (_F(1.0) - cover)).astype(_F)
    gloss = np.full(cover.shape, o.gloss, _F)
    return Patch(row0=o.row0, col0=o.col0, alpha=cover, rgb=rgb, mul=mul, label=solid > 0,
                 height=height, gloss=gloss)


def paint_spalling(p: Spalling, spec: WallSpec) -> Patch:
    """An irregular recessed patch (a noisy threshold of an ellipse, possibly in islands) of
    exposed aggregate: stones of several colours in a rough matrix, pits, a shadowed broken
    edge; shaded by its own relief so it reads as rough."""
    rows, cols = _grid(p, spec)
    a, b = spec.px(p.radii_mm[0]), spec.px(p.radii_mm[1])
    dr = (rows - spec.row_of(p.z_m)).astype(np.float64)[:, None]
    dc = (cols - spec.col_of(p.theta_deg)).astype(np.float64)[None, :]
    ang = math.radians(p.angle_deg)
    along = dr * math.cos(ang) + dc * math.sin(ang)
    around = -dr * math.sin(ang) + dc * math.cos(ang)
    rho = np.sqrt((along / b) ** 2 + (around / a) ** 2).astype(_F)
    shape_noise = _texture(p, spec, "shape", ((max(p.radii_mm) * 0.6, 0.22), (12.0, 0.09),
                                              (4.0, 0.04)), rows, cols)
    field = _F(1.0) - rho + shape_noise
    thr = _F(0.35)
    alpha = np.clip((field - thr) * _F(min(a, b) / 1.5) + _F(0.5), 0.0, 1.0)
    q = np.clip((field - thr) / _F(0.3), 0.0, 1.0)
    stones = _texture(p, spec, "stones", ((7.0, 1.0), (3.0, 0.5)), rows, cols)
    tone = _texture(p, spec, "tone", ((7.0, 1.0),), rows, cols)
    grain = white_noise(derive_key(p.seed, "grain"), rows, np.mod(cols, spec.cols), spec.cols)
    stone = np.clip((stones - _F(0.3)) * _F(5.0), 0.0, 1.0)
    pit = np.clip((_F(-0.75) - stones) * _F(6.0), 0.0, 1.0)
    pit = np.maximum(pit, (grain > _F(0.96)).astype(_F))
    height = (-_F(p.depth_mm) * np.sqrt(q) + stone * _F(1.5) - pit * _F(1.5)
              + grain * _F(0.3)) * alpha
    relief = _relief_shade(height, spec.mm_per_px, 0.5)
    light, dark = _GRAINS[p.kind]
    stone_rgb = np.where((tone > 0)[..., None], np.array(light, _F), np.array(dark, _F))
    matrix = _colour(p.matrix_rgb, _F(1.0) + grain * _F(0.15))
    rgb = matrix + (stone_rgb * (_F(0.85) + _F(0.3) * np.abs(tone))[..., None] - matrix) \
        * stone[..., None]
    rgb *= (relief * (_F(1.0) - pit * _F(0.55)) * (_F(0.8) + _F(0.2) * q))[..., None]
    gloss = np.full(alpha.shape, 0.05, _F)
    return Patch(row0=p.row0, col0=p.col0, alpha=alpha * _F(0.97), rgb=rgb.astype(_F),
                 label=field >= thr, height=height.astype(_F), gloss=gloss)


#: Exposed grains (light, dark): aggregate stones in concrete, grog in the stoneware body.
_GRAINS = {"concrete": ((196, 186, 166), (92, 88, 84)), "glaze": ((205, 150, 105), (122, 78, 52))}


def _relief_shade(height_mm: np.ndarray, mm_per_px: float, ambient: float) -> np.ndarray:
    """Lambert shading of a patch's own relief, light from upstream (−z) and the camera:
    baked in so relief reads in the flat wall image too (the renderer adds its own light)."""
    grad_r, grad_c = np.gradient(height_mm.astype(_F) / _F(mm_per_px))
    light = np.array([-0.5, 0.15, 1.0]) / math.sqrt(1.0 + 0.25 + 0.0225)
    lambert = (-grad_r * light[0] - grad_c * light[1] + light[2]) \
        / np.sqrt(1.0 + grad_r * grad_r + grad_c * grad_c)
    return (_F(ambient) + _F(1.0 - ambient) * np.clip(lambert, 0.0, 1.0) / _F(light[2])
            ).astype(_F)


def paint_stain(s: Stain, spec: WallSpec) -> Patch:
    """A blurred, mottled streak of discolouration (background: no label)."""
    canvas = SuperCanvas(*_shape(s), origin=(s.row0, s.col0), ss=2)
    for stroke in s.strokes:
        canvas.stroke(stroke)
    cover = blur(canvas.coverage(), spec.px(s.blur_mm))
    rows, cols = _grid(s, spec)
    mottle = _texture(s, spec, "mottle", ((8.0, 0.2), (30.0, 0.2)), rows, cols)
    alpha = np.clip(cover * _F(s.strength) * (_F(0.8) + mottle), 0.0, 1.0).astype(_F)
    rgb = np.broadcast_to(np.asarray(s.rgb, _F), alpha.shape + (3,))
    return Patch(row0=s.row0, col0=s.col0, alpha=alpha, rgb=rgb)


PAINTERS: dict[type, Callable[[WallObject, WallSpec], Patch]] = {
    Joint: paint_joint, Connection: paint_connection, Residue: paint_residue, Crack: paint_crack,
    Root: paint_root, Obstacle: paint_obstacle, Spalling: paint_spalling, Stain: paint_stain,
}


def paint_object(obj: WallObject, spec: WallSpec) -> Patch:
    """The patch of any layout object."""
    patch = PAINTERS[type(obj)](obj, spec)
    if patch.shape != _shape(obj):
        raise AssertionError(f"{type(obj).__name__} patch {patch.shape} != box {_shape(obj)}")
    return patch
