"""How the two pipe materials look, and how often each defect occurs on them.

Stoneware (vitrified clay) is glazed: ochre to dark brown, smooth, glossy, short sections
(~1–1.5 m) with narrow joints. Concrete is grey and matte with exposed aggregate (small stones,
pores), long sections (~2–2.5 m), wider mortar or gap joints, and far more spalling (corrosion
at the crown and the water line). Numbers are albedo in 0..255 RGB and millimetres.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

RGB = tuple[float, float, float]


@dataclasses.dataclass(frozen=True)
class MaterialLook:
    """The appearance and defect statistics of one pipe material."""

    palette: tuple[RGB, ...]                    # wall base colours; a wall picks between them
    section_m: tuple[float, float]              # nominal pipe section length range
    joint_width_mm: tuple[float, float]
    joint_styles: tuple[tuple[str, float], ...]  # (style, probability)
    gap_rgb: RGB                                # inside of an open joint
    body_rgb: RGB                               # the broken material (connection rims, spalling)
    gloss: float
    luminance: tuple[tuple[float, float], ...]  # (cell_mm, amplitude) texture octaves
    grain: float                                # per-pixel grain amplitude
    tint: RGB                                   # direction of the low-frequency colour drift
    tint_amp: float
    roughness_mm: float                         # height amplitude of the surface texture
    rates: Mapping[str, float]                  # objects per metre at defect_rate = 1


STONEWARE = MaterialLook(
    palette=((165, 112, 66), (142, 96, 60), (124, 82, 52), (150, 92, 52), (104, 70, 47)),
    section_m=(1.0, 1.5),
    joint_width_mm=(8.0, 16.0),
    joint_styles=(("gap", 0.6), ("socket", 0.3), ("mortar", 0.1)),
    gap_rgb=(38, 26, 18),
    body_rgb=(184, 128, 86),
    gloss=0.62,
    luminance=((2.0, 0.018), (6.0, 0.022), (15.0, 0.03), (40.0, 0.045), (100.0, 0.06),
               (250.0, 0.07), (500.0, 0.07)),
    grain=0.02,
    tint=(0.07, 0.0, -0.09),
    tint_amp=1.0,
    roughness_mm=0.2,
    rates={"crack": 0.40, "root": 0.20, "residue": 0.10, "obstacle": 0.016, "spalling": 0.08},
)

CONCRETE = MaterialLook(
    palette=((140, 137, 128), (122, 120, 113), (158, 153, 140), (128, 120, 106), (108, 106, 101)),
    section_m=(2.0, 2.5),
    joint_width_mm=(12.0, 25.0),
    joint_styles=(("mortar", 0.5), ("gap", 0.5)),
    gap_rgb=(36, 34, 31),
    body_rgb=(168, 162, 148),
    gloss=0.08,
    luminance=((2.0, 0.05), (5.0, 0.06), (12.0, 0.05), (30.0, 0.05), (80.0, 0.06),
               (200.0, 0.07), (450.0, 0.07)),
    grain=0.07,
    tint=(0.04, 0.01, -0.05),
    tint_amp=0.6,
    roughness_mm=0.8,
    rates={"crack": 0.30, "root": 0.12, "residue": 0.10, "obstacle": 0.016, "spalling": 0.45},
)

LOOKS: Mapping[str, MaterialLook] = {"stoneware": STONEWARE, "concrete": CONCRETE}

#: Residue kinds: (base colour, gloss, grain amplitude, probability).
RESIDUE_KINDS: Mapping[str, tuple[RGB, float, float, float]] = {
    "sludge": ((92, 72, 48), 0.6, 0.06, 0.35),
    "silt": ((122, 114, 100), 0.35, 0.08, 0.25),
    "sand": ((170, 150, 112), 0.12, 0.18, 0.25),
    "black": ((42, 37, 32), 0.55, 0.05, 0.15),
}

#: Root colours from young (whitish) to old (brown).
ROOT_PALETTE: tuple[RGB, ...] = ((226, 214, 188), (205, 180, 136), (184, 146, 100),
                                 (150, 112, 74), (118, 88, 60))

#: Obstacle kinds: (colours, probability).
OBSTACLE_KINDS: Mapping[str, tuple[tuple[RGB, ...], float]] = {
    "stone": (((128, 122, 110), (100, 96, 90), (150, 138, 118), (84, 80, 76)), 0.5),
    "brick": (((150, 72, 50), (168, 92, 64), (128, 62, 46)), 0.25),
    "debris": (((122, 92, 60), (70, 80, 92), (180, 178, 166), (150, 140, 120)), 0.25),
}

#: Lateral pipe colours (inside of a connection): stoneware, concrete, PVC.
LATERAL_RGB: Mapping[str, RGB] = {"stoneware": (140, 94, 58), "concrete": (132, 128, 120),
                                  "pvc": (190, 96, 46)}

MORTAR_RGB: RGB = (172, 166, 152)
