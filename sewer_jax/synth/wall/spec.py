"""What a synthetic wall is: its specification, its class table and a painted region.

The wall is the unrolled inner surface of the pipe on the SPEC §2 lattice: row ``i`` at
``z_start_m + i · m_per_px``, column ``j`` at clock angle ``j · 360 / cols`` (crown = column 0,
invert = middle column), square pixels of ``π · diameter_mm / cols`` mm.
"""

from __future__ import annotations

import dataclasses
import math
from numbers import Real

import numpy as np

from sewer_jax.geometry.cylinder import WallGrid
from sewer_jax.synth.wall.noise import check_seed

MATERIALS = ("stoneware", "concrete")

#: SPEC §5, index = label value.
CLASS_NAMES = ("background", "joint", "connection", "residue", "crack", "root", "obstacle",
               "spalling", "shaft")
BACKGROUND, JOINT, CONNECTION, RESIDUE, CRACK, ROOT, OBSTACLE, SPALLING, SHAFT = range(9)

#: SPEC §5 colours (RGB) of the classes, for previews and overlays.
CLASS_COLOURS = np.array([(0, 0, 0), (255, 0, 0), (0, 200, 0), (0, 90, 255), (255, 0, 255),
                          (255, 230, 0), (0, 230, 230), (255, 140, 0), (160, 160, 160)],
                         dtype=np.uint8)

#: The order in which classes are painted; a later class overwrites an earlier one where they
#: overlap, so a pixel is labelled with what lies visibly on top. Surface features of the pipe
#: wall come first (joint, spalling, crack); a connection is a hole through the wall (no crack
#: or spalling inside it); residue lies on the invert over all of those; roots hang into the
#: pipe over residue and out of connections; an obstacle lies on top of everything; the
#: manhole chamber (shaft) replaces the pipe entirely at both ends.
PAINT_ORDER = (BACKGROUND, JOINT, SPALLING, CRACK, CONNECTION, RESIDUE, ROOT, OBSTACLE, SHAFT)
PRIORITY = {cls: rank for rank, cls in enumerate(PAINT_ORDER)}


def _number(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(float(value)):
        raise ValueError(f"WallSpec.{name} must be a finite number, got {value!r}")
    return float(value)


@dataclasses.dataclass(frozen=True)
class WallSpec:
    """Everything a synthetic wall is made from; the same spec always paints the same wall.

    ``length_m`` of wall from ``z_start_m`` (the camera starts at z = 0, so walls start a bit
    behind it). ``contrast < 1`` makes texture and defects fainter (hard examples),
    ``defect_rate`` scales the number of defects per metre (residue, crack, root, obstacle,
    spalling); connections are structural and come at ``connections_per_m``. ``shaft_m`` of
    manhole chamber at each end (class shaft); 0 = a pipe with no chambers.
    """

    length_m: float
    diameter_mm: float = 300.0
    material: str = "stoneware"
    seed: int = 0
    cols: int = 1200
    z_start_m: float = -0.5
    contrast: float = 1.0
    defect_rate: float = 1.0
    shaft_m: float = 0.6
    stains: bool = True
    wet_patches: bool = True
    connections_per_m: float = 0.12
    # Scales the radial displacement of pipe sections at their joints (0: every section on
    # the nominal axis, an exact cylinder; 1: realistic steps, a few mm, now and then 3–8 mm).
    joint_offset_scale: float = 1.0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the field for any value the painter cannot honour."""
        if self.material not in MATERIALS:
            raise ValueError(f"WallSpec.material must be one of {MATERIALS}, got {self.material!r}")
        for name in ("seed", "cols"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise ValueError(f"WallSpec.{name} must be an integer, got {value!r}")
        if self.cols < 64:
            raise ValueError(f"WallSpec.cols must be >= 64, got {self.cols}")
        check_seed(self.seed, "WallSpec.seed")
        length = _number("length_m", self.length_m)
        if length <= 0:
            raise ValueError(f"WallSpec.length_m must be > 0, got {self.length_m}")
        diameter = _number("diameter_mm", self.diameter_mm)
        if not 150.0 <= diameter <= 1000.0:
            raise ValueError(f"WallSpec.diameter_mm must be in 150..1000, got {self.diameter_mm}")
        _number("z_start_m", self.z_start_m)
        if not 0.0 < _number("contrast", self.contrast) <= 3.0:
            raise ValueError(f"WallSpec.contrast must be in (0, 3], got {self.contrast}")
        for name in ("defect_rate", "connections_per_m", "shaft_m", "joint_offset_scale"):
            if _number(name, getattr(self, name)) < 0:
                raise ValueError(f"WallSpec.{name} must be >= 0, got {getattr(self, name)}")
        if 2.0 * self.shaft_m >= length:
            raise ValueError(f"WallSpec.shaft_m = {self.shaft_m} leaves no pipe between the two "
                             f"shafts of a {length} m wall (need 2 * shaft_m < length_m)")
        for name in ("stains", "wet_patches"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"WallSpec.{name} must be True or False, "
                                 f"got {getattr(self, name)!r}")

    # -- the pixel lattice ------------------------------------------------------------------
    @property
    def mm_per_px(self) -> float:
        return math.pi * self.diameter_mm / self.cols

    @property
    def m_per_px(self) -> float:
        return self.mm_per_px / 1000.0

    @property
    def radius_mm(self) -> float:
        return self.diameter_mm / 2.0

    @property
    def circumference_mm(self) -> float:
        return math.pi * self.diameter_mm

    @property
    def z_end_m(self) -> float:
        return self.z_start_m + self.length_m

    @property
    def total_rows(self) -> int:
        """Rows of the whole wall (those of :meth:`grid`)."""
        return self.grid().rows

    @property
    def shaft_rows(self) -> int:
        """Rows of each chamber: rows ``< shaft_rows`` and ``>= total_rows − shaft_rows``."""
        return int(round(self.shaft_m / self.m_per_px))

    def grid(self) -> WallGrid:
        """The SPEC §2 grid of the whole wall."""
        return WallGrid.spanning(self.diameter_mm, self.z_start_m, self.z_end_m, cols=self.cols)

    def row_of(self, z_m: float) -> float:
        """Fractional wall row of axial position ``z_m`` (pixel centres at integers)."""
        return (z_m - self.z_start_m) / self.m_per_px

    def z_of(self, row: float) -> float:
        return self.z_start_m + row * self.m_per_px

    def col_of(self, theta_deg: float) -> float:
        """Fractional column of clock angle ``theta_deg`` (not wrapped)."""
        return theta_deg * self.cols / 360.0

    def px(self, mm: float) -> float:
        """Millimetres on the wall → pixels."""
        return mm / self.mm_per_px


@dataclasses.dataclass(frozen=True, eq=False)
class WallRegion:
    """Rows of the painted wall: what a renderer samples and a dataset chunk is cut from.

    ``height_mm`` is radial relief, positive into the pipe (roots, deposits, obstacles, joint
    steps), negative recessed (connection openings deep, gaps and spalling a few mm);
    ``gloss`` in 0..1 is specularity for flash highlights (wet patches, glaze).
    """

    rgb: np.ndarray        # uint8 [rows, cols, 3]
    labels: np.ndarray     # uint8 [rows, cols], SPEC §5 class index
    height_mm: np.ndarray  # float32 [rows, cols]
    gloss: np.ndarray      # float32 [rows, cols]
    grid: WallGrid


def label_colours(labels: np.ndarray) -> np.ndarray:
    """Class indices → SPEC §5 colours (``[..., 3]`` uint8 RGB); 255 (unannotated) → white."""
    table = np.full((256, 3), 255, np.uint8)
    table[:len(CLASS_COLOURS)] = CLASS_COLOURS
    return table[labels]
