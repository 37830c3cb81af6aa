"""Inspection codes of an observation: EN 13508-2 and PACP, from its class and its geometry.

A segmentation knows *what* a pixel shows and *where* it is on the wall; an inspection code
also says what kind of defect it is. Where the wall geometry decides that (a crack's
orientation, a deposit on the invert or on the wall, the shaft at the start or at the end), the
code below carries the characterisation; where it needs information the label map does not
hold (a deposit's material, how a connection was made), only the main code or a documented
default is given. This is a **proposal for inspection engineers to check**, not a certified
coding; the mapping is:

=========== ============================================ ==========================================
class       EN 13508-2 (SPEC §6 main code + geometry)    PACP (family per SPEC §6, specific code)
=========== ============================================ ==========================================
joint       none (a structural element; it sets the      none
            *at joint* flag of nearby observations)
connection  ``BCA``                                      ``TF`` (tap, factory made: the default,
                                                         break-in ``TB`` needs a view of the hole)
residue     ``BBC`` settled when the object lies         settled ``DSZ`` (settled, other),
            entirely in the lower half (3 → 9 o'clock    attached ``DAZ`` (attached, other): the
            through 6), else ``BBB`` attached            material is not in the label map
crack       ``BAB`` + width class (``A`` surface,        orientation: ``CL`` longitudinal,
            < 1 mm; ``B`` crack, 1–5 mm; ``C`` open,     ``CC`` circumferential, ``CM`` multiple
            > 5 mm) + orientation (``A`` longitudinal,   (complex), ``CS`` spiral
            ``B`` circumferential, ``C`` complex, ``D``
            helical), e.g. ``BABBA``
root        ``BBA`` + ``B`` fine roots (< 100 cm²) or    ``RF`` fine / ``RM`` medium (mass), then
            ``C`` complex mass (``A``, a tap root, is    ``J`` at a joint or ``B`` barrel: ``RFJ``
            not told apart)
obstacle    ``BBE``                                      ``OBZ`` (obstacle, other)
spalling    ``BAF``                                      ``SSS`` (surface spalling)
shaft       ``BCD`` (start node) when the object lies    ``AMH`` (manhole)
            nearer the start of the inspection, else
            ``BCE`` (end node)
=========== ============================================ ==========================================

Crack orientation from the object's extents: along the pipe ``L`` (m) and around it ``W``
(arc length, m). ``L ≥ 2 W`` is longitudinal, ``W ≥ 2 L`` circumferential; in between, a crack
whose pixels follow one straight diagonal line (|correlation of z and arc position| ≥ 0.8) is
helical, any other complex. The width is the object's area over its skeleton length.
"""

from __future__ import annotations

import dataclasses

#: One extent at least this many times the other decides longitudinal vs circumferential.
ORIENTATION_RATIO = 2.0
#: |corr(z, arc position)| of a helical crack's pixels (one straight diagonal line).
HELICAL_CORRELATION = 0.8
#: EN 13508-2 crack width classes (mm): below the first a surface crack, above the second open.
CRACK_WIDTH_MM = (1.0, 5.0)
#: A root object at least this large (cm²) is a mass of roots, not fine roots.
ROOT_MASS_CM2 = 100.0
#: The lower half of the pipe (clock degrees, clockwise from the crown): 3 → 9 o'clock via 6.
LOWER_HALF_DEG = (90.0, 270.0)

ORIENTATIONS = ("longitudinal", "circumferential", "complex", "helical")
_EN_ORIENTATION = {"longitudinal": "A", "circumferential": "B", "complex": "C", "helical": "D"}
_PACP_CRACK = {"longitudinal": "CL", "circumferential": "CC", "complex": "CM", "helical": "CS"}


@dataclasses.dataclass(frozen=True)
class Geometry:
    """What the codes depend on, measured on the wall by :mod:`sewer_jax.report.observations`.

    ``arc_from_deg``/``arc_to_deg``: the object's clock arc read clockwise (degrees in
    ``[0, 360)``; equal ends and ``full_ring`` for an object all around). ``nearer_start``: the
    object's centre is nearer the start of the inspected length than its end.
    """

    length_m: float
    arc_m: float
    arc_from_deg: float
    arc_to_deg: float
    full_ring: bool
    area_cm2: float
    at_joint: bool
    nearer_start: bool
    z_arc_correlation: float = 0.0
    crack_width_mm: float | None = None


@dataclasses.dataclass(frozen=True)
class Codes:
    en13508: str
    pacp: str
    description: str


def crack_orientation(length_m: float, arc_m: float, z_arc_correlation: float) -> str:
    """``longitudinal``, ``circumferential``, ``helical`` or ``complex`` (see module doc)."""
    if length_m >= ORIENTATION_RATIO * arc_m:
        return "longitudinal"
    if arc_m >= ORIENTATION_RATIO * length_m:
        return "circumferential"
    if abs(z_arc_correlation) >= HELICAL_CORRELATION:
        return "helical"
    return "complex"


def crack_width_class(width_mm: float) -> tuple[str, str]:
    """EN 13508-2 crack characterisation 1 (letter, word) from the crack's width."""
    surface, open_ = CRACK_WIDTH_MM
    if width_mm < surface:
        return "A", "surface crack"
    if width_mm <= open_:
        return "B", "crack"
    return "C", "open crack"


def in_lower_half(arc_from_deg: float, arc_to_deg: float, full_ring: bool) -> bool:
    """Whether the clockwise arc ``from → to`` lies entirely between 3 and 9 o'clock via 6."""
    if full_ring:
        return False
    low, high = LOWER_HALF_DEG
    span = (arc_to_deg - arc_from_deg) % 360.0
    return low <= arc_from_deg <= high and arc_from_deg + span <= high


def assign_codes(class_name: str, geometry: Geometry) -> Codes:
    """EN 13508-2 and PACP codes plus a short English description for one object."""
    if class_name == "joint":
        return Codes("", "", "pipe joint")
    if class_name == "connection":
        return Codes("BCA", "TF", "lateral connection")
    if class_name == "residue":
        if in_lower_half(geometry.arc_from_deg, geometry.arc_to_deg, geometry.full_ring):
            return Codes("BBC", "DSZ", "settled deposits")
        return Codes("BBB", "DAZ", "attached deposits")
    if class_name == "crack":
        orientation = crack_orientation(geometry.length_m, geometry.arc_m,
                                        geometry.z_arc_correlation)
        width = geometry.crack_width_mm if geometry.crack_width_mm is not None else 0.0
        letter, word = crack_width_class(width)
        return Codes("BAB" + letter + _EN_ORIENTATION[orientation], _PACP_CRACK[orientation],
                     f"{word}, {orientation}, about {width:.1f} mm wide")
    if class_name == "root":
        mass = geometry.area_cm2 >= ROOT_MASS_CM2
        place = "J" if geometry.at_joint else "B"
        return Codes("BBA" + ("C" if mass else "B"), ("RM" if mass else "RF") + place,
                     ("mass of roots" if mass else "fine roots")
                     + (" at a joint" if geometry.at_joint else ""))
    if class_name == "obstacle":
        return Codes("BBE", "OBZ", "obstacle")
    if class_name == "spalling":
        return Codes("BAF", "SSS", "surface damage, spalling")
    if class_name == "shaft":
        if geometry.nearer_start:
            return Codes("BCD", "AMH", "start node (manhole)")
        return Codes("BCE", "AMH", "end node (manhole)")
    raise ValueError(f"no codes for class {class_name!r}")
