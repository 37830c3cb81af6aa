"""The layout: every object of a wall, placed once from the seed.

Painting reads only the layout, so a wall painted in sections, a region painted for one
camera frame and the whole wall all see the same objects. Each object carries its class, its
parameters, its geometry in wall pixels (rows from the wall start, columns unwrapped around the
object, so an object crossing the crown at column 0 is one piece) and its integer bounding box,
which is exactly the patch it is rasterised into.

Placement follows how sewers look (and the class statistics of Künzel et al. 2018): joints every
section length; connections mostly in the upper half; residue and obstacles in the invert;
roots mostly at joints and connections; spalling mostly on concrete (crown and water line);
counts per metre are Poisson, scaled by ``defect_rate``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections import OrderedDict
from typing import Any, Callable, Sequence

import numpy as np

from sewer_jax.synth.wall.materials import (LATERAL_RGB, LOOKS, OBSTACLE_KINDS, RESIDUE_KINDS,
                                            ROOT_PALETTE, MaterialLook, RGB)
from sewer_jax.synth.wall.noise import derive_key, seed_words
from sewer_jax.synth.wall.raster import Stroke, box_of, stroke_bounds
from sewer_jax.synth.wall.shapes import blob_polygon, random_walks, taper
from sewer_jax.synth.wall.spec import (BACKGROUND, CLASS_NAMES, CONNECTION, CRACK, JOINT,
                                       OBSTACLE, PRIORITY, RESIDUE, ROOT, SPALLING, WallSpec)

CRACK_HALO_PX = 1.5      # blur of the weathered halo around a crack
ROOT_SHADOW_PX = 4.0     # blur giving the density (thickness, shadow) of a root mass
OBSTACLE_SHADOW_PX = 4.0
RESIDUE_RAG_PX = 6.0     # amplitude of the ragged 2-D edge of a deposit
_PLACEMENT_MARGIN_M = 0.05


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class WallObject:
    """Common to all objects: class, identity, position and the pixel bounding box.

    ``row0:row1`` are wall rows (from the wall start), ``col0:col1`` unwrapped columns
    (``col0`` may be negative; ``col1 − col0 <= cols``); ``z0_m:z1_m`` is the same extent in
    metres (what :meth:`WallLayout.objects_in` tests).
    """

    cls: int
    kind: str
    index: int
    seed: int
    z_m: float
    theta_deg: float
    row0: int
    row1: int
    col0: int
    col1: int
    z0_m: float
    z1_m: float

    @property
    def name(self) -> str:
        return CLASS_NAMES[self.cls]


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Joint(WallObject):
    """A ring all around the pipe at ``z_m + tilt_mm · sin(θ − tilt_phase)``: styles ``gap``
    (dark open gap), ``socket`` (lighter socket band with a dark line), ``mortar`` (lighter
    mortar band, slightly protruding)."""

    width_mm: float
    tilt_mm: float
    tilt_phase_deg: float
    depth_mm: float        # relief inside the band: − gap, + mortar
    edge_mm: float         # amplitude of the irregular edges
    core_frac: float       # dark core as a fraction of the band (gap style)
    band_mul: float        # brightness of the band outside the core


@dataclasses.dataclass(frozen=True)
class PipeSection:
    """One pipe piece between joints: its own shade and a small radial offset (a joint step)."""

    z0_m: float
    z1_m: float
    brightness: float
    tint: RGB
    offset_mm: float
    offset_dir_deg: float


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Connection(WallObject):
    """A lateral opening: the intersection of a branch pipe (``branch_mm``, meeting the main
    pipe at ``angle_deg`` to its axis) with the wall, a rim (``cut``, mortar ``collar`` or
    ``protruding`` lateral) and a dark interior down to ``depth_mm``."""

    branch_mm: float
    angle_deg: float
    depth_mm: float
    rim_mm: float
    rim_height_mm: float
    rim_rgb: RGB
    lateral_rgb: RGB
    edge_amp: float


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Residue(WallObject):
    """A deposit along the invert from ``z_m`` for ``length_m``, ``width_frac`` of the
    circumference wide, up to ``thickness_mm`` thick."""

    length_m: float
    width_frac: float
    thickness_mm: float
    rgb: RGB
    gloss: float
    grain: float
    meander_px: float


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Crack(WallObject):
    """Random-walk polylines (``longitudinal``, ``circumferential`` or a ``complex``
    branching network)."""

    width_mm: float
    depth_mm: float
    darkness: float
    strokes: tuple[Stroke, ...]


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Root(WallObject):
    """A fibrous root mass: many thin coloured strands, optionally over a dense core,
    hanging ``height_mm`` into the pipe. ``kind`` = ``mass`` or ``fibrous``."""

    anchor: str
    height_mm: float
    strokes: tuple[Stroke, ...]
    cores: tuple[np.ndarray, ...]
    core_rgb: RGB


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Obstacle(WallObject):
    """A stone, brick or piece of debris lying in the invert: an outline and a height."""

    polygon: np.ndarray
    height_mm: float
    rgb: RGB
    gloss: float


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Spalling(WallObject):
    """A rough patch of exposed aggregate: an irregular blob with semi-axes ``radii_mm``
    (around, along) turned by ``angle_deg``, recessed by up to ``depth_mm``."""

    radii_mm: tuple[float, float]
    angle_deg: float
    depth_mm: float
    matrix_rgb: RGB


@dataclasses.dataclass(frozen=True, eq=False, kw_only=True)
class Stain(WallObject):
    """A background discolouration streak (rust, dark run-off, lime) flowing towards the
    invert; class background, painted first."""

    strokes: tuple[Stroke, ...]
    rgb: RGB
    strength: float
    blur_mm: float


@dataclasses.dataclass(frozen=True)
class SurfaceParams:
    """Wall-wide look: base colour, the invert water-line stain, the water, the chambers."""

    base_rgb: RGB
    band_deg: float          # half-width of the stained wetted perimeter around the invert
    band_strength: float
    line_strength: float     # the high-water line at its edge
    blot_strength: float
    water_deg: float         # half-width of the water trickle in the invert (0 = dry)
    wet_strength: float
    shaft_style: str         # "brick" or "concrete"
    bench_deg: float         # half-width of the benching in the chamber


@dataclasses.dataclass(frozen=True, eq=False)
class WallLayout:
    """Every object of the wall, placed once from the seed; painting reads only this.

    ``objects`` are in paint order (see ``PAINT_ORDER``); ``joints`` and ``stains`` are
    painted first. ``sections`` are the pipe pieces between the joints.
    """

    spec: WallSpec
    joints: tuple[Joint, ...]
    objects: tuple[WallObject, ...]
    stains: tuple[Stain, ...] = ()
    sections: tuple[PipeSection, ...] = ()
    surface: SurfaceParams | None = None
    cache: "PatchCache" = dataclasses.field(default_factory=lambda: PatchCache(), repr=False,
                                            compare=False)

    def objects_in(self, z0_m: float, z1_m: float) -> list[WallObject]:
        """Objects (not joints or stains) whose z-extent intersects ``[z0_m, z1_m)``."""
        return [o for o in self.objects if o.z0_m < z1_m and o.z1_m > z0_m]

    def joints_in(self, z0_m: float, z1_m: float) -> list[Joint]:
        return [j for j in self.joints if j.z0_m < z1_m and j.z1_m > z0_m]

    @functools.cached_property
    def paint_items(self) -> tuple[WallObject, ...]:
        """Stains, joints and objects in the order they are painted."""
        items = (*self.stains, *self.joints, *self.objects)
        return tuple(sorted(items, key=lambda o: (PRIORITY[o.cls], o.index)))

    def items_in_rows(self, row0: int, row1: int) -> list[WallObject]:
        return [o for o in self.paint_items if o.row0 < row1 and o.row1 > row0]

    def counts(self) -> dict[str, int]:
        """Number of objects per class name (joints included)."""
        out = {name: 0 for name in CLASS_NAMES[1:-1]}
        for o in (*self.joints, *self.objects):
            out[o.name] += 1
        return out


class PatchCache:
    """Least-recently-used object patches, bounded in bytes. A patch is a pure function of
    its (immutable) object, so caching never changes a pixel; entries are keyed by the object
    itself (identity), so a layout copied with other objects never sees stale patches."""

    def __init__(self, max_bytes: int = 256 << 20) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[int, tuple[Any, Any]] = OrderedDict()
        self._bytes = 0
        self.extra: dict[str, Any] = {}

    def get(self, obj: Any, make: Callable[[], Any]) -> Any:
        entry = self._items.get(id(obj))
        if entry is not None and entry[0] is obj:
            self._items.move_to_end(id(obj))
            return entry[1]
        self.drop([obj])
        value = make()
        self._items[id(obj)] = (obj, value)
        self._bytes += value.nbytes
        while self._bytes > self.max_bytes and len(self._items) > 1:
            _, (_, old) = self._items.popitem(last=False)
            self._bytes -= old.nbytes
        return value

    def drop(self, objects) -> None:
        """Forget the patches of these objects (a sequential painter has passed them)."""
        for obj in objects:
            entry = self._items.pop(id(obj), None)
            if entry is not None:
                self._bytes -= entry[1].nbytes


# -- building ---------------------------------------------------------------------------------

class _Builder:
    """Shared state while placing objects: the spec, the usable pipe, running indices."""

    def __init__(self, spec: WallSpec, look: MaterialLook) -> None:
        self.spec, self.look = spec, look
        margin = _PLACEMENT_MARGIN_M if spec.shaft_m > 0 else 0.0
        self.z_lo = spec.z_start_m + spec.shaft_m + margin
        self.z_hi = spec.z_end_m - spec.shaft_m - margin
        self.usable_m = max(0.0, self.z_hi - self.z_lo)
        self.next_index = 0
        self.joints: list[Joint] = []
        self.connections: list[Connection] = []
        self.residues: list[Residue] = []

    def rng(self, *tags: int | str) -> np.random.Generator:
        return np.random.default_rng(seed_words(self.spec.seed, *tags))

    def count(self, tag: str, per_m: float) -> int:
        return int(self.rng(tag, "count").poisson(per_m * self.usable_m)) if per_m > 0 else 0

    def defect_count(self, tag: str) -> int:
        return self.count(tag, self.look.rates[tag] * self.spec.defect_rate)

    def uniform_z(self, rng: np.random.Generator, half_m: float = 0.0) -> float:
        lo, hi = self.z_lo + half_m, self.z_hi - half_m
        return float(rng.uniform(lo, hi)) if hi > lo else 0.5 * (self.z_lo + self.z_hi)

    def place_connection(self, rng: np.random.Generator, half_m: float,
                         clock: Callable[[np.random.Generator], float]) -> tuple[float, float]:
        """``(z, theta_deg)`` whose ``±half_m`` misses every joint (a connection sits in a
        pipe body) and whose box misses the connections placed so far."""
        joint_z = np.array([j.z_m for j in self.joints])
        for _ in range(40):
            z, theta = self.uniform_z(rng, half_m), clock(rng)
            clear = len(joint_z) == 0 or np.min(np.abs(joint_z - z)) > half_m
            for c in self.connections:
                apart_deg = abs(float(np.mod(theta - c.theta_deg + 180, 360) - 180))
                if abs(c.z_m - z) < half_m + 0.5 * (c.z1_m - c.z0_m) and apart_deg < 60:
                    clear = False
            if clear:
                break
        return z, theta

    def box(self, box: tuple[int, int, int, int]) -> dict[str, Any]:
        """Keyword fields of a bounding box (rows, unwrapped cols, z-extent)."""
        r0, r1, c0, c1 = box
        if c1 - c0 > self.spec.cols:  # safeguard: a patch must never overlap itself around
            c1 = c0 + self.spec.cols   # the pipe (the size limits below keep objects smaller)
        return dict(row0=r0, row1=r1, col0=c0, col1=c1, z0_m=self.spec.z_of(r0),
                    z1_m=self.spec.z_of(r1))

    def ident(self, tag: str, k: int) -> dict[str, int]:
        self.next_index += 1
        return dict(index=self.next_index, seed=derive_key(self.spec.seed, tag, k))

    def centre_of(self, points: np.ndarray) -> dict[str, float]:
        mid = 0.5 * (points.min(axis=0) + points.max(axis=0))
        return dict(z_m=self.spec.z_of(float(mid[0])),
                    theta_deg=float(np.mod(mid[1] * 360.0 / self.spec.cols, 360.0)))


def _choice(rng: np.random.Generator, options: Sequence[tuple[str, float]]) -> str:
    names = [o[0] for o in options]
    p = np.array([o[1] for o in options], np.float64)
    return str(names[rng.choice(len(names), p=p / p.sum())])


def _jitter(rng: np.random.Generator, rgb: RGB, amount: float) -> RGB:
    scale = rng.uniform(1 - amount, 1 + amount)
    return tuple(float(np.clip(c * scale * rng.uniform(0.97, 1.03), 0, 255)) for c in rgb)


def _lerp_rgb(a: RGB, b: RGB, t: float) -> RGB:
    return tuple(float(x + (y - x) * t) for x, y in zip(a, b))


def _surface(b: _Builder) -> SurfaceParams:
    rng = b.rng("surface")
    palette = b.look.palette
    base = _lerp_rgb(palette[rng.integers(len(palette))], palette[rng.integers(len(palette))],
                     rng.random())
    stains, wet = b.spec.stains, b.spec.wet_patches
    return SurfaceParams(
        base_rgb=_jitter(rng, base, 0.05),
        band_deg=float(rng.uniform(35, 60)),
        band_strength=float(rng.uniform(0.06, 0.22)) if stains else 0.0,
        line_strength=float(rng.uniform(0.08, 0.25)) if stains else 0.0,
        blot_strength=float(rng.uniform(0.08, 0.2)) if stains else 0.0,
        water_deg=float(rng.uniform(8, 22)) if wet else 0.0,
        wet_strength=float(rng.uniform(0.5, 1.0)) if wet else 0.0,
        shaft_style="brick" if rng.random() < 0.5 else "concrete",
        bench_deg=float(rng.uniform(50, 70)),
    )


def _joints(b: _Builder) -> tuple[list[Joint], list[PipeSection]]:
    spec, look = b.spec, b.look
    rng = b.rng("joints")
    nominal = float(rng.uniform(*look.section_m))
    if spec.shaft_m > 0:
        pipe_lo, pipe_hi = spec.z_start_m + spec.shaft_m, spec.z_end_m - spec.shaft_m
        first = rng.uniform(0.5, 1.0) if rng.random() < 0.6 else nominal  # short piece at the shaft
    else:
        pipe_lo, pipe_hi = spec.z_start_m - rng.uniform(0, nominal), spec.z_end_m + nominal
        first = nominal
    positions, z = [], pipe_lo + first
    while z < pipe_hi - 0.15:
        positions.append(z)
        length = nominal + rng.normal(0, 0.01)
        if rng.random() < 0.06:
            length = rng.uniform(0.4, nominal)  # a cut piece
        z += length
    width_wall = rng.uniform(*look.joint_width_mm)
    main_style = _choice(rng, look.joint_styles)
    joints = [_joint(b, k, z, width_wall, main_style) for k, z in enumerate(positions)]
    bounds = [-math.inf, *positions, math.inf]
    sections = []
    for k in range(len(bounds) - 1):
        r = b.rng("section", k)
        offset = abs(r.normal(0, 0.8)) if r.random() > 0.08 else r.uniform(3, 8)
        offset *= b.spec.joint_offset_scale
        warm = float(np.clip(r.normal(0, 1), -2.5, 2.5))  # batches differ warmer / cooler
        tint = tuple(float(1 + warm * w + r.normal(0, 0.006)) for w in (0.02, 0.0, -0.025))
        sections.append(PipeSection(z0_m=bounds[k], z1_m=bounds[k + 1],
                                    brightness=float(np.clip(r.normal(1, 0.05), 0.85, 1.15)),
                                    tint=tint,
                                    offset_mm=float(offset),
                                    offset_dir_deg=float(r.uniform(0, 360))))
    return joints, sections


def _joint(b: _Builder, k: int, z: float, width_wall: float, main_style: str) -> Joint:
    spec, look = b.spec, b.look
    r = b.rng("joint", k)
    width = width_wall * r.uniform(0.85, 1.15)
    style = main_style if r.random() < 0.85 else _choice(r, look.joint_styles)
    if style == "gap" and r.random() < 0.05:
        width *= r.uniform(1.5, 2.0)  # an open joint
    edge = r.uniform(0.4, 1.5) * spec.mm_per_px
    tilt = r.uniform(0, 1) * max(0.0, min(4.0, 0.5 * width - 1.5 * spec.mm_per_px - edge))
    depth = {"gap": -r.uniform(2, 8), "socket": -r.uniform(0.5, 2), "mortar": r.uniform(1, 4)}
    reach = spec.px(0.5 * width + tilt + edge) + 3
    row = spec.row_of(z)
    return Joint(cls=JOINT, kind=style, **b.ident("joint", k), z_m=z, theta_deg=0.0,
                 **b.box((math.floor(row - reach), math.ceil(row + reach) + 1, 0, spec.cols)),
                 width_mm=width, tilt_mm=tilt, tilt_phase_deg=float(r.uniform(0, 360)),
                 depth_mm=depth[style], edge_mm=edge, core_frac=float(r.uniform(0.35, 0.7)),
                 band_mul=float(r.uniform(0.8, 1.2)))


def _connection_clock(rng: np.random.Generator) -> float:
    """Mostly the upper half (laterals come in from above: 10 and 2 o'clock), never the invert."""
    if rng.random() < 0.65:
        theta = rng.choice([-1.0, 1.0]) * rng.normal(60, 25)
    else:
        theta = rng.choice([-1.0, 1.0]) * rng.uniform(90, 135)
    theta = float(np.mod(theta, 360))
    if abs(theta - 180) < 45:
        theta = 180 + math.copysign(45, theta - 180)
    return theta


def _connections(b: _Builder) -> list[Connection]:
    spec = b.spec
    out = b.connections = []
    for k in range(b.count("connection", spec.connections_per_m)):
        r = b.rng("connection", k)
        style = _choice(r, (("cut", 0.5), ("collar", 0.3), ("protruding", 0.2)))
        rim = {"cut": r.uniform(3, 8), "collar": r.uniform(10, 25),
               "protruding": r.uniform(6, 12)}[style]
        branch = min(r.uniform(100, 200), 2 * (0.85 * spec.radius_mm - rim))
        angle = 90.0 if r.random() < 0.6 else float(r.uniform(40, 60))
        edge_amp = 0.03 if style == "cut" else 0.08
        half_z_mm = (0.5 * branch + rim) * (1 + edge_amp) / math.sin(math.radians(angle))
        z, theta = b.place_connection(r, half_z_mm / 1000 + 0.03, _connection_clock)
        reach_u = spec.radius_mm * math.asin(min(1.0, (0.5 * branch + rim) * (1 + edge_amp)
                                                 / spec.radius_mm))
        row, col = spec.row_of(z), spec.col_of(theta)
        hz, hu = spec.px(half_z_mm) + 3, spec.px(reach_u) + 3
        lateral = _choice(r, (("stoneware", 0.45), ("concrete", 0.25), ("pvc", 0.3)))
        rim_rgb = {"cut": b.look.body_rgb, "collar": (150, 145, 135),
                   "protruding": LATERAL_RGB[lateral]}[style]
        rim_height = {"cut": -1.0, "collar": r.uniform(3, 8),
                      "protruding": r.uniform(10, 30)}[style]
        out.append(Connection(
            cls=CONNECTION, kind=style, **b.ident("connection", k), z_m=z, theta_deg=theta,
            **b.box((math.floor(row - hz), math.ceil(row + hz) + 1, math.floor(col - hu),
                     math.ceil(col + hu) + 1)),
            branch_mm=branch, angle_deg=angle, depth_mm=float(r.uniform(40, 150)), rim_mm=rim,
            rim_height_mm=float(rim_height), rim_rgb=_jitter(r, rim_rgb, 0.08),
            lateral_rgb=_jitter(r, LATERAL_RGB[lateral], 0.1), edge_amp=edge_amp))
    return out


def _residues(b: _Builder) -> list[Residue]:
    spec = b.spec
    out = []
    for k in range(b.defect_count("residue")):
        r = b.rng("residue", k)
        length = min(float(np.clip(r.lognormal(math.log(0.7), 0.8), 0.3, 5.0)), b.usable_m)
        z0 = float(r.uniform(b.z_lo, max(b.z_lo, b.z_hi - length)))
        width = float(r.uniform(0.05, 0.30))
        kind = _choice(r, [(name, v[3]) for name, v in RESIDUE_KINDS.items()])
        rgb, gloss, grain, _ = RESIDUE_KINDS[kind]
        theta = float(180 + r.normal(0, 4))
        half = 0.5 * width * spec.cols
        meander = float(r.uniform(0, 0.3)) * half
        reach = half * 1.45 + meander + RESIDUE_RAG_PX + 6
        col = spec.col_of(theta)
        out.append(Residue(
            cls=RESIDUE, kind=kind, **b.ident("residue", k), z_m=z0, theta_deg=theta,
            **b.box((math.floor(spec.row_of(z0)) - 2, math.ceil(spec.row_of(z0 + length)) + 3,
                     math.floor(col - reach), math.ceil(col + reach) + 1)),
            length_m=length, width_frac=width, thickness_mm=float(r.uniform(3, 20)),
            rgb=_jitter(r, rgb, 0.12), gloss=gloss, grain=grain, meander_px=meander))
    b.residues = out
    return out


def _crack_clock(rng: np.random.Generator) -> float:
    """Ring bending cracks a pipe at the crown, the invert and the springlines most often."""
    if rng.random() < 0.6:
        return float(np.mod(rng.choice([0.0, 90.0, 180.0, 270.0]) + rng.normal(0, 8), 360))
    return float(rng.uniform(0, 360))


def _crack_strokes(b: _Builder, r: np.random.Generator, kind: str, width_px: float
                   ) -> list[Stroke]:
    spec = b.spec
    step = max(0.8, spec.px(1.2))
    joint_z = [j.z_m for j in b.joints]
    if kind == "longitudinal":
        length = spec.px(1000 * r.uniform(0.1, max(0.1, min(1.5, 0.8 * b.usable_m))))
        col = spec.col_of(_crack_clock(r))
        if joint_z and r.random() < 0.3:  # a socket crack running out of a joint
            sign = r.choice([-1.0, 1.0])
            row = spec.row_of(joint_z[r.integers(len(joint_z))])
            heading = 0.0 if sign > 0 else math.pi
        else:
            row = spec.row_of(b.uniform_z(r, spec.m_per_px * length / 2)) - length / 2
            heading = 0.0
        trunk = (np.array([row, col]), heading + r.normal(0, 0.1), length)
        turn, pull = 0.10, 0.06
    elif kind == "circumferential":
        length = spec.px(spec.circumference_mm * r.uniform(0.1, 0.7))
        z = b.uniform_z(r)
        if joint_z and r.random() < 0.35:
            z = joint_z[r.integers(len(joint_z))] + r.choice([-1, 1]) * r.uniform(0.01, 0.04)
        trunk = (np.array([spec.row_of(z), r.uniform(0, spec.cols)]),
                 r.choice([-1.0, 1.0]) * math.pi / 2 + r.normal(0, 0.05), length)
        turn, pull = 0.08, 0.1
    else:
        length = spec.px(r.uniform(80, 350))
        trunk = (np.array([spec.row_of(b.uniform_z(r, 0.2)), r.uniform(0, spec.cols)]),
                 r.uniform(0, 2 * math.pi), length)
        turn, pull = 0.14, 0.03
    branch_rate = {"longitudinal": 0.3, "circumferential": 0.3, "complex": 4.0}[kind]
    strokes: list[Stroke] = []
    queue = [(trunk, width_px, 0)]
    while queue and len(strokes) < 30:
        (start, heading, length), width, depth = queue.pop(0)
        steps = max(2, int(length / step))
        pts = random_walks(r, start[None], np.array([heading]), steps, step, turn, pull,
                           kink_prob=0.01)[0]
        strokes.append(Stroke(points=pts.astype(np.float32),
                              widths=(width * taper(len(pts), r)).astype(np.float32)))
        if depth >= 2:
            continue
        for _ in range(r.poisson(branch_rate * length / spec.px(250))):
            at = pts[r.integers(len(pts) // 5, len(pts))]
            child_heading = heading + r.choice([-1.0, 1.0]) * r.uniform(0.4, 1.4)
            queue.append(((at, child_heading, length * r.uniform(0.2, 0.6)), width * 0.65,
                          depth + 1))
    return _fit_around(strokes, spec.cols)


def _fit_around(strokes: list[Stroke], cols: int, frac: float = 0.9) -> list[Stroke]:
    """Cut strokes so the object spans at most ``frac`` of the circumference (a patch must not
    overlap itself around the pipe)."""
    origin = float(strokes[0].points[0, 1])
    out = []
    for s in strokes:
        inside = np.abs(s.points[:, 1] - origin) < frac * cols / 2
        keep = int(np.argmin(inside)) if not inside.all() else len(inside)
        if keep >= 2:
            out.append(Stroke(points=s.points[:keep], widths=s.widths[:keep], rgb=s.rgb))
    return out


def _cracks(b: _Builder) -> list[Crack]:
    spec = b.spec
    out = []
    for k in range(b.defect_count("crack")):
        r = b.rng("crack", k)
        kind = _choice(r, (("longitudinal", 0.4), ("circumferential", 0.3), ("complex", 0.3)))
        width_mm = math.exp(r.uniform(math.log(0.5), math.log(5.0 if kind != "complex" else 2.5)))
        strokes = _crack_strokes(b, r, kind, spec.px(width_mm))
        pts = np.concatenate([s.points for s in strokes])
        out.append(Crack(cls=CRACK, kind=kind, **b.ident("crack", k), **b.centre_of(pts),
                         **b.box(stroke_bounds(strokes, 3 * CRACK_HALO_PX + 2)),
                         width_mm=width_mm, depth_mm=float(r.uniform(0.5, 3.0)),
                         darkness=float(r.uniform(0.6, 0.92)), strokes=tuple(strokes)))
    return out


def _root_anchors(b: _Builder, r: np.random.Generator, anchor: str, size_px: float
                  ) -> np.ndarray:
    """Where the strands start: along a joint ring, around a connection's rim, or one spot."""
    spec = b.spec
    if anchor == "joint":
        joint = b.joints[r.integers(len(b.joints))]
        theta = r.normal(0, 60) if r.random() < 0.6 else r.uniform(0, 360)
        arc = r.uniform(0.3, 1.0) * size_px
        n = 24
        rows = spec.row_of(joint.z_m) + r.normal(0, 1.5, n)
        cols = spec.col_of(float(np.mod(theta, 360))) + r.uniform(-arc / 2, arc / 2, n)
        return np.stack([rows, cols], axis=-1)
    if anchor == "connection":
        c = b.connections[r.integers(len(b.connections))]
        phi0 = r.uniform(0, 2 * math.pi)
        phi = phi0 + r.uniform(0, r.uniform(0.3, 1.0) * 2 * math.pi, 24)
        reach = 0.5 * c.branch_mm + 0.5 * c.rim_mm
        s = np.clip(reach * np.cos(phi) / spec.radius_mm, -1, 1)
        u = spec.radius_mm * np.arcsin(s)
        v = reach * np.sin(phi) / math.sin(math.radians(c.angle_deg))
        return np.stack([spec.row_of(c.z_m) + v / spec.mm_per_px,
                         spec.col_of(c.theta_deg) + u / spec.mm_per_px], axis=-1)
    centre = np.array([spec.row_of(b.uniform_z(r, 0.2)), r.uniform(0, spec.cols)])
    return centre + r.normal(0, 0.08 * size_px, (12, 2))


def _root_strokes(b: _Builder, r: np.random.Generator, anchors: np.ndarray, mass: bool,
                  size_px: float) -> list[Stroke]:
    spec = b.spec
    theta = math.radians(float(np.mod(anchors[:, 1].mean() * 360 / spec.cols, 360)))
    n = int(np.clip((r.uniform(120, 280) if mass else r.uniform(30, 90)) * size_px
                    / spec.px(200), 15, 400))
    step = max(1.0, spec.px(2.0))
    starts = anchors[r.integers(len(anchors), size=n)]
    # Gravity pulls strands towards the invert (around the pipe), the flow drags them along +z.
    gravity = 0.8 * abs(math.sin(theta)) * (1.0 if math.sin(theta) >= 0 else -1.0)
    rand = r.normal(0, 1, (n, 2))
    base = np.arctan2(gravity + rand[:, 1], 0.4 + rand[:, 0])
    lengths = size_px * r.uniform(0.25, 1.0, n) ** 0.7
    steps = int(lengths.max() / step) + 2
    walks = random_walks(r, starts, base + r.normal(0, 0.4, n), steps, step, 0.18, 0.05, base)
    widths_mm = r.uniform(0.6, 2.5, n) if mass else r.uniform(0.3, 1.3, n)
    strokes = []
    for i in range(n):
        m = max(2, int(lengths[i] / step))
        pts = walks[i, :m]
        t = np.linspace(0, 1, m)
        a, c = (ROOT_PALETTE[i] for i in r.integers(len(ROOT_PALETTE), size=2))
        rgb = _jitter(r, _lerp_rgb(a, c, r.random()), 0.06)
        strokes.append(Stroke(points=pts.astype(np.float32), rgb=rgb,
                              widths=(spec.px(widths_mm[i]) * (1 - 0.7 * t)).astype(np.float32)))
        for _ in range(r.integers(0, 4) if r.random() < 0.5 else 0):  # fine side hairs
            at = r.integers(m)
            hair_len = spec.px(r.uniform(8, 35))
            hair = random_walks(r, pts[at][None], np.array([base[i] + r.choice([-1, 1])
                                                            * r.uniform(0.5, 1.3)]),
                                max(2, int(hair_len / step)), step, 0.25)[0]
            strokes.append(Stroke(points=hair.astype(np.float32),
                                  widths=np.full(len(hair), spec.px(r.uniform(0.25, 0.5)),
                                                 np.float32),
                                  rgb=_lerp_rgb(rgb, ROOT_PALETTE[0], 0.4)))
    return strokes


def _roots(b: _Builder) -> list[Root]:
    spec = b.spec
    out = []
    for k in range(b.defect_count("root")):
        r = b.rng("root", k)
        options = [("joint", 0.55 if b.joints else 0.0),
                   ("connection", 0.25 if b.connections else 0.0), ("free", 0.2)]
        anchor = _choice(r, options)
        mass = r.random() < 0.45
        size_px = spec.px(min(r.uniform(60, 300) if mass else r.uniform(50, 220),
                              0.3 * spec.circumference_mm))
        anchors = _root_anchors(b, r, anchor, size_px)
        strokes = _root_strokes(b, r, anchors, mass, size_px)
        centre_col = float(anchors[:, 1].mean())
        for i, s in enumerate(strokes):  # keep the mass within one patch around the pipe
            pts = s.points.copy()
            pts[:, 1] = np.clip(pts[:, 1], centre_col - 0.45 * spec.cols,
                                centre_col + 0.45 * spec.cols)
            strokes[i] = Stroke(points=pts, widths=s.widths, rgb=s.rgb)
        cores = ()
        if mass and anchor != "connection":  # a dense mat over the joint gap (not in a hole)
            centre = anchors.mean(axis=0)
            cores = (blob_polygon(r, (centre[0], centre[1]), (0.2 * size_px, 0.3 * size_px),
                                  r.uniform(0, math.pi), 0.4).astype(np.float32),)
        pts = np.concatenate([s.points for s in strokes] + list(cores))
        margin = 3 * ROOT_SHADOW_PX + 2 + max(float(s.widths.max()) for s in strokes)
        out.append(Root(cls=ROOT, kind="mass" if mass else "fibrous", **b.ident("root", k),
                        **b.centre_of(pts), **b.box(box_of(pts, margin)), anchor=anchor,
                        height_mm=float(r.uniform(25, 60) if mass else r.uniform(10, 25)),
                        strokes=tuple(strokes), cores=cores,
                        core_rgb=_jitter(r, (108, 82, 56), 0.1)))
    return out


def _obstacles(b: _Builder) -> list[Obstacle]:
    spec = b.spec
    out = []
    for k in range(b.defect_count("obstacle")):
        r = b.rng("obstacle", k)
        kind = _choice(r, [(name, v[1]) for name, v in OBSTACLE_KINDS.items()])
        limit = 0.35 * spec.circumference_mm
        if b.residues and r.random() < 0.4:  # lying on a deposit
            res = b.residues[r.integers(len(b.residues))]
            z = float(r.uniform(res.z_m, res.z_m + res.length_m))
        else:
            z = b.uniform_z(r, 0.15)
        centre = (spec.row_of(z), spec.col_of(180 + r.uniform(-35, 35)))
        angle = r.uniform(0, math.pi)
        if kind == "brick":
            length = min(240.0 if r.random() < 0.6 else r.uniform(110, 240), limit)
            poly = _brick_outline(r, centre, spec.px(0.5 * length), spec.px(57.5), angle)
            height = r.uniform(20, 71)
        elif kind == "stone":
            size = min(r.uniform(40, 150), limit)
            poly = blob_polygon(r, centre, (spec.px(size / 2) * r.uniform(0.6, 1.0),
                                            spec.px(size / 2)), angle, 0.25)
            height = float(np.clip(r.uniform(0.35, 0.6) * size, 20, 80))
        else:
            size = min(r.uniform(50, 200), limit)
            poly = blob_polygon(r, centre, (spec.px(size / 2) * r.uniform(0.4, 1.0),
                                            spec.px(size / 2)), angle, 0.45, 28, jagged=0.15)
            height = r.uniform(20, 50)
        colours = OBSTACLE_KINDS[kind][0]
        out.append(Obstacle(cls=OBSTACLE, kind=kind, **b.ident("obstacle", k),
                            **b.centre_of(poly), **b.box(box_of(poly, 3 * OBSTACLE_SHADOW_PX + 2)),
                            polygon=poly.astype(np.float32), height_mm=float(height),
                            rgb=_jitter(r, colours[r.integers(len(colours))], 0.1),
                            gloss=0.1 if kind == "brick" else float(r.uniform(0.15, 0.45))))
    return out


def _brick_outline(r: np.random.Generator, centre: tuple[float, float], half_len: float,
                   half_wid: float, angle: float) -> np.ndarray:
    """A rectangle with randomly chipped corners (a brick lying in the invert)."""
    corners = np.array([(1, 1), (-1, 1), (-1, -1), (1, -1)], np.float64) * (half_len, half_wid)
    points = []
    for k, corner in enumerate(corners):
        for neighbour in (corners[k - 1], corners[(k + 1) % 4]):
            towards = (neighbour - corner) / np.linalg.norm(neighbour - corner)
            points.append(corner + towards * r.uniform(0, 0.25) * half_wid)
    c, s = math.cos(angle), math.sin(angle)
    return np.array(points) @ np.array([[c, s], [-s, c]]) + np.asarray(centre)


def _spallings(b: _Builder, surface: SurfaceParams) -> list[Spalling]:
    spec = b.spec
    concrete = spec.material == "concrete"
    out = []
    for k in range(b.defect_count("spalling")):
        r = b.rng("spalling", k)
        a = float(np.clip(r.lognormal(math.log(70), 0.6), 25, 0.22 * spec.circumference_mm))
        radii = (a, a * float(r.uniform(0.5, 1.3)))
        u = r.random()
        if concrete and u < 0.35:
            theta = r.normal(0, 30)           # crown: sulphuric-acid corrosion
        elif concrete and u < 0.7:
            theta = 180 + r.choice([-1, 1]) * (surface.band_deg + r.normal(0, 6))  # water line
        else:
            theta = r.uniform(0, 360)
        z = b.uniform_z(r, 0.1)
        if not concrete and b.joints and r.random() < 0.5:  # chipped socket
            z = b.joints[r.integers(len(b.joints))].z_m + r.uniform(-0.03, 0.03)
        reach = spec.px(1.75 * max(radii)) + 2
        row, col = spec.row_of(z), spec.col_of(float(np.mod(theta, 360)))
        matrix = (_jitter(r, (160, 154, 140) if r.random() < 0.5 else (100, 96, 88), 0.08)
                  if concrete else _jitter(r, b.look.body_rgb, 0.1))
        out.append(Spalling(cls=SPALLING, kind="concrete" if concrete else "glaze",
                            **b.ident("spalling", k), z_m=z, theta_deg=float(np.mod(theta, 360)),
                            **b.box((math.floor(row - reach), math.ceil(row + reach) + 1,
                                     math.floor(col - reach), math.ceil(col + reach) + 1)),
                            radii_mm=radii, angle_deg=float(r.uniform(0, 180)),
                            depth_mm=float(r.uniform(2, 10) if concrete else r.uniform(1, 3)),
                            matrix_rgb=matrix))
    return out


_STAIN_COLOURS: tuple[tuple[str, RGB, float], ...] = (
    ("rust", (150, 88, 40), 0.35), ("dark", (58, 48, 38), 0.4), ("green", (52, 58, 44), 0.15),
    ("lime", (196, 190, 170), 0.1))


def _stains(b: _Builder) -> list[Stain]:
    """Run-off streaks below joints and connections, flowing round the wall to the invert."""
    spec = b.spec
    sources = []
    for k in range(b.count("stain", 0.25)):
        r = b.rng("stain", k)
        if not b.joints:
            break
        sources.append((r, b.joints[r.integers(len(b.joints))].z_m, float(r.uniform(-120, 120))))
    for k, c in enumerate(b.connections):
        r = b.rng("stain-connection", k)
        if r.random() < 0.5:
            sources.append((r, c.z_m, c.theta_deg))
    out = []
    for k, (r, z, theta) in enumerate(sources):
        theta = float(np.mod(theta, 360))
        side = 1.0 if 0 < theta < 180 else -1.0
        if abs(math.sin(math.radians(theta))) < 0.1:
            side = float(r.choice([-1.0, 1.0]))
        to_invert = (180 - theta) if side > 0 else (theta - 180)
        length = spec.px(abs(to_invert) / 360 * spec.circumference_mm * r.uniform(0.4, 1.0))
        step = max(1.0, spec.px(4.0))
        heading = side * math.pi / 2 + r.normal(0, 0.15)
        pts = random_walks(r, np.array([[spec.row_of(z), spec.col_of(theta)]]),
                           np.array([heading]), max(2, int(length / step)), step, 0.05, 0.2)[0]
        width = spec.px(r.uniform(10, 60))
        t = np.linspace(0, 1, len(pts))
        stroke = Stroke(points=pts.astype(np.float32),
                        widths=(width * (1 - 0.6 * t) * r.uniform(0.8, 1.2)).astype(np.float32))
        strokes = _fit_around([stroke], spec.cols, 0.8)
        if not strokes:
            continue
        name = _choice(r, [(n, p) for n, _, p in _STAIN_COLOURS])
        rgb = {n: c for n, c, _ in _STAIN_COLOURS}[name]
        blur_mm = float(r.uniform(2, 8))
        out.append(Stain(cls=BACKGROUND, kind=name, **b.ident("stain", k),
                         **b.centre_of(strokes[0].points),
                         **b.box(stroke_bounds(strokes, 3 * spec.px(blur_mm) + 2)),
                         strokes=tuple(strokes), rgb=_jitter(r, rgb, 0.1),
                         strength=float(r.uniform(0.15, 0.45)), blur_mm=blur_mm))
    return out


def make_layout(spec: WallSpec) -> WallLayout:
    """Place every object of the wall from ``spec.seed`` (validates the spec first)."""
    spec.validate()
    b = _Builder(spec, LOOKS[spec.material])
    surface = _surface(b)
    b.joints, sections = _joints(b)
    b.connections = _connections(b)
    objects: list[WallObject] = [*b.connections, *_residues(b), *_cracks(b), *_roots(b),
                                 *_obstacles(b), *_spallings(b, surface)]
    objects.sort(key=lambda o: (PRIORITY[o.cls], o.index))
    stains = _stains(b) if spec.stains else []
    return WallLayout(spec=spec, joints=tuple(b.joints), objects=tuple(objects),
                      stains=tuple(stains), sections=tuple(sections), surface=surface,
                      cache=PatchCache())
