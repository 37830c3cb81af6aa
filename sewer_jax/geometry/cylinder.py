"""The pipe wall: ray–cylinder intersection and wall coordinates (SPEC §1–2).

The wall is ``x² + y² = r²`` around the world z axis. A wall point is addressed by its clock
angle ``theta = atan2(x, −y)`` (0 at the crown, clockwise looking along +z) and its axial
position ``z``; a :class:`WallGrid` maps those to rows and columns of an unrolled image.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from sewer_jax.errors import InputError
from sewer_jax.geometry.fastmath import atan2
from sewer_jax.validate import require_int, require_number

TWO_PI = 2.0 * math.pi


@jax.jit
def ray_cylinder(origins: jax.Array, directions: jax.Array, radius) -> jax.Array:
    """Forward distance ``λ ≥ 0`` at which ``origins + λ · directions`` meets the wall.

    Args:
        origins: ``[..., 3]`` points strictly inside the pipe (``x² + y² < r²``).
        directions: ``[..., 3]`` ray directions (need not be unit; ``λ`` is in their units).
        radius: pipe radius ``r`` in metres.

    Returns ``λ[...]``; ``inf`` for a ray parallel to the axis. The root is taken in the form
    that avoids cancellation for each sign of ``b``, so it is accurate for rays nearly
    parallel to the axis too, and it is differentiable w.r.t. all inputs.
    """
    return ray_cylinder_xy(origins[..., 0], origins[..., 1], directions[..., 0],
                           directions[..., 1], radius)


def ray_cylinder_xy(ox: jax.Array, oy: jax.Array, dx: jax.Array, dy: jax.Array,
                    radius) -> jax.Array:
    """:func:`ray_cylinder` on separate coordinate arrays (only x and y matter): for
    struct-of-arrays code, where stacking ``[..., 3]`` vectors would cost a copy."""
    a = dx * dx + dy * dy
    half_b = ox * dx + oy * dy
    c = ox * ox + oy * oy - radius * radius  # < 0 inside the pipe
    disc = jnp.maximum(half_b * half_b - a * c, 0.0)
    sqrt_disc = jnp.sqrt(jnp.where(disc > 0, disc, 1.0)) * (disc > 0)
    # λ = (−b' + √disc)/a = −c/(b' + √disc): the first form for b' < 0, the second for b' ≥ 0.
    den_outward = half_b + sqrt_disc
    den_outward_safe = jnp.where(den_outward > 0, den_outward, 1.0)
    a_safe = jnp.where(a > 0, a, 1.0)
    lam_outward = jnp.where(den_outward > 0, -c / den_outward_safe, jnp.inf)
    lam_inward = (sqrt_disc - half_b) / a_safe
    return jnp.where(half_b >= 0, lam_outward, lam_inward)


@jax.jit
def wall_point(theta: jax.Array, z: jax.Array, radius) -> jax.Array:
    """Clock angle (rad) and axial position (m) → world point ``[..., 3]`` on the wall."""
    theta, z = jnp.broadcast_arrays(jnp.asarray(theta), jnp.asarray(z))
    return jnp.stack([radius * jnp.sin(theta), -radius * jnp.cos(theta), z], axis=-1)


@jax.jit
def wall_coords(p_world: jax.Array) -> tuple[jax.Array, jax.Array]:
    """World point ``[..., 3]`` → ``(theta in [0, 2π), z)``: clock angle and axial position."""
    theta = atan2(p_world[..., 0], -p_world[..., 1])
    return wrap_below(theta, TWO_PI), p_world[..., 2]


def wrap_below(x: jax.Array, period) -> jax.Array:
    """``x`` wrapped into ``[0, period)``: ``jnp.mod`` alone rounds a hair below 0 up to
    ``period`` itself in float32."""
    wrapped = jnp.mod(x, period)
    return jnp.where(wrapped >= period, wrapped - period, wrapped)


def clock_hour(theta: jax.Array) -> jax.Array:
    """Clock angle (rad) → clock hour in ``(0, 12]`` (12 at the crown, 3 at +x), SPEC §1."""
    hours = jnp.mod(jnp.asarray(theta), TWO_PI) / (TWO_PI / 12.0)
    return jnp.where(hours < 1e-9, 12.0, hours)


@dataclasses.dataclass(frozen=True)
class WallGrid:
    """A regular (z, theta) grid on the wall: the pixel grid of an unrolled image (SPEC §2).

    Row ``i`` lies at ``z0_m + i · mm_per_px / 1000``, column ``j`` at
    ``theta0_deg + j · 360 / cols``; pixels are square, ``mm_per_px = π · diameter_mm / cols``.
    ``z0_m`` is a pytree leaf (it may be traced, e.g. a camera's z under ``vmap``); the rest is
    static.
    """

    rows: int
    cols: int
    mm_per_px: float
    z0_m: Any = 0.0
    theta0_deg: float = 0.0

    @property
    def diameter_mm(self) -> float:
        """The pipe diameter the square pixels imply (``mm_per_px · cols / π``)."""
        return self.mm_per_px * self.cols / math.pi

    @classmethod
    def for_pipe(cls, diameter_mm: float, rows: int, z0_m: float = 0.0, cols: int = 1200,
                 theta0_deg: float = 0.0) -> "WallGrid":
        return cls(rows=int(rows), cols=int(cols), mm_per_px=math.pi * diameter_mm / cols,
                   z0_m=z0_m, theta0_deg=float(theta0_deg))

    @classmethod
    def spanning(cls, diameter_mm: float, z_start_m: float, z_end_m: float, cols: int = 1200,
                 theta0_deg: float = 0.0) -> "WallGrid":
        """The grid whose rows start at ``z_start_m`` and cover ``[z_start_m, z_end_m)``."""
        mm_per_px = math.pi * diameter_mm / cols
        rows = max(1, math.ceil((z_end_m - z_start_m) * 1000.0 / mm_per_px - 1e-9))
        return cls(rows=rows, cols=int(cols), mm_per_px=mm_per_px, z0_m=float(z_start_m),
                   theta0_deg=float(theta0_deg))

    @property
    def m_per_px(self) -> float:
        return self.mm_per_px / 1000.0

    def theta(self) -> jax.Array:
        """Clock angles of the columns, radians ``[cols]``."""
        return jnp.deg2rad(self.theta0_deg) + jnp.arange(self.cols) * (TWO_PI / self.cols)

    def z(self) -> jax.Array:
        """Axial positions of the rows, metres ``[rows]``."""
        return self.z0_m + jnp.arange(self.rows) * self.m_per_px

    def pixel_of(self, theta: jax.Array, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Wall coordinates → fractional ``(row, col)``; ``col`` wrapped into ``[0, cols)``."""
        row = (jnp.asarray(z) - self.z0_m) / self.m_per_px
        col = wrap_below((jnp.asarray(theta) - math.radians(self.theta0_deg))
                         * (self.cols / TWO_PI), self.cols)
        return row, col

    def coords_of(self, row: jax.Array, col: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Fractional ``(row, col)`` → wall coordinates ``(theta, z)``."""
        theta = math.radians(self.theta0_deg) + jnp.asarray(col) * (TWO_PI / self.cols)
        return wrap_below(theta, TWO_PI), self.z0_m + jnp.asarray(row) * self.m_per_px

    def to_sidecar(self, diameter_mm: float, **extra: Any) -> dict[str, Any]:
        """The JSON sidecar of SPEC §2 (plus ``extra`` keys)."""
        return {"mm_per_px": float(self.mm_per_px), "z0_m": float(self.z0_m),
                "theta0_deg": float(self.theta0_deg), "rows": int(self.rows),
                "cols": int(self.cols), "diameter_mm": float(diameter_mm), **extra}

    @classmethod
    def from_sidecar(cls, meta: Mapping[str, Any], *, file=None) -> "WallGrid":
        """Read the grid from a SPEC §2 sidecar; missing or malformed keys raise InputError."""
        values = {key: require_number(meta, key, file=file, positive=positive)
                  for key, positive in (("mm_per_px", True), ("z0_m", False), ("theta0_deg", False))}
        values.update(rows=require_int(meta, "rows", file=file, positive=False),
                      cols=require_int(meta, "cols", file=file))
        if values["rows"] < 0:
            raise InputError(f"must not be negative, got {values['rows']}", file=file, key="rows")
        diameter_mm = require_number(meta, "diameter_mm", file=file)
        square = math.pi * diameter_mm / values["cols"]  # SPEC §2: square pixels
        if not math.isclose(values["mm_per_px"], square, rel_tol=1e-6):
            raise InputError(f"{values['mm_per_px']!r} does not give square pixels: a DN"
                             f"{diameter_mm:g} pipe in {values['cols']} columns has "
                             f"{square!r} mm per pixel", file=file, key="mm_per_px")
        return cls(**values)


jax.tree_util.register_dataclass(
    WallGrid, data_fields=["z0_m"], meta_fields=["rows", "cols", "mm_per_px", "theta0_deg"])
