"""Ray-traced fisheye rendering of the pipe wall: pixel → ray → wall point → colour.

The exact inverse of :mod:`sewer_jax.unroll` (which goes wall point → pixel), so a frame
rendered here and unrolled there must reproduce the wall: the strongest end-to-end check of the
geometry. A wall is any function ``(theta, z) → RGB[..., 3]`` in 0..255.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from sewer_jax.geometry import FisheyeCamera, Pose, ray_cylinder, wall_coords
from sewer_jax.geometry.cylinder import TWO_PI

WallFunction = Callable[[jax.Array, jax.Array], jax.Array]


def pixel_wall_hits(camera: FisheyeCamera, pose: Pose, uv: jax.Array, radius
                    ) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Where the rays of pixels ``uv[..., 2]`` meet the wall: ``(theta, z, distance)``."""
    rays_world = pose.rotate(camera.unproject(uv))
    origin = jnp.broadcast_to(pose.t, rays_world.shape)
    distance = ray_cylinder(origin, rays_world, radius)
    theta, z = wall_coords(origin + distance[..., None] * rays_world)
    return theta, z, distance


def pixel_grid(camera: FisheyeCamera, dtype=jnp.float32) -> jax.Array:
    """Pixel-centre coordinates ``[H, W, 2]`` (x, y) of the camera's sensor."""
    u = jnp.arange(camera.width, dtype=dtype)
    v = jnp.arange(camera.height, dtype=dtype)
    uu, vv = jnp.meshgrid(u, v)
    return jnp.stack([uu, vv], axis=-1)


@functools.partial(jax.jit, static_argnames=("wall", "supersample"))
def render_wall(camera: FisheyeCamera, pose: Pose, radius, wall: WallFunction,
                supersample: int = 1) -> jax.Array:
    """Render the fisheye frame ``[H, W, 3]`` float32 (0..255; black outside the image circle).

    ``supersample = s`` averages an ``s × s`` grid of sub-pixel rays per pixel (anti-aliasing);
    ``1`` samples the wall exactly at pixel centres.
    """
    centres = pixel_grid(camera)
    total = jnp.zeros((camera.height, camera.width, 3), jnp.float32)
    offsets = [(i + 0.5) / supersample - 0.5 for i in range(supersample)]
    for du in offsets:
        for dv in offsets:
            uv = centres + jnp.array([du, dv], jnp.float32)
            theta, z, distance = pixel_wall_hits(camera, pose, uv, radius)
            # A ray along the axis never meets the wall: it sees the far pipe, black.
            total = total + jnp.where(jnp.isfinite(distance)[..., None], wall(theta, z), 0.0)
    image = total / (supersample * supersample)
    seen = camera.in_image(centres)
    return jnp.where(seen[..., None], image, 0.0)


# ====================================================================== the robot's camera
@dataclasses.dataclass(frozen=True)
class RenderSettings:
    """What the robot's camera does to the light: flash, lens, sensor. Hashable (static).

    Brightness is ``exposure · (albedo · cos β + specular) · (r / d)²`` (the flash sits at the
    camera: inverse-square falloff with the distance ``d``, times the incidence cosine) times
    the lens vignetting, plus sensor noise, clipped at 255 — the wall beside the camera is
    over-exposed, the far pipe fades to black, as in real inspections.
    """

    exposure: float = 1.25          # grey level (/255) of a white wall at d = r, head-on
    specular: float = 0.6           # strength of flash highlights on glossy (wet, glazed) wall
    shininess: int = 40             # Blinn–Phong exponent (an integer: x ** n is n multiplies, not exp∘log)
    vignetting: float = 0.35        # brightness lost at the image circle's edge
    read_noise: float = 2.0         # sensor noise, grey levels (1 sigma) ...
    shot_noise: float = 0.6         # ... plus this × brightness in variance (photon noise)
    relief_iterations: int = 3      # fixed-point steps of the height-field intersection
    view_distance_m: float = 2.0    # the wall further than this ahead is black (flash ≈ 0)


@dataclasses.dataclass(frozen=True)
class WallTexture:
    """A wall region on the device, ready to be sampled by the renderer (a pytree).

    ``channels[rows, cols, 7]``: albedo RGB (0..1), height (mm, + into the pipe), gloss, and the
    height slopes along z and along the circumference (dimensionless). ``z0_m`` is a leaf.
    """

    channels: jax.Array
    height_mm: jax.Array
    z0_m: jax.Array
    rows_valid: jax.Array  # rows past this are padding (seen as "beyond the wall": black)
    mm_per_px: float

    @classmethod
    def from_arrays(cls, rgb, height_mm, gloss, z0_m: float, mm_per_px: float,
                    pad_to_rows: int | None = None) -> "WallTexture":
        """``pad_to_rows`` pads the region with unseen rows so that windows of different length
        share one shape (and one compiled renderer)."""
        rows = np.shape(height_mm)[0]
        if pad_to_rows is not None and pad_to_rows > rows:
            pad = pad_to_rows - rows
            rgb, height_mm, gloss = (np.pad(a, ((0, pad),) + ((0, 0),) * (np.ndim(a) - 1))
                                     for a in (rgb, height_mm, gloss))
        height = jnp.asarray(height_mm, jnp.float32)
        # Slopes by central differences; around the pipe they wrap (column cols−1 meets 0).
        slope_z = jnp.gradient(height, axis=0) / mm_per_px
        slope_s = (jnp.roll(height, -1, axis=1) - jnp.roll(height, 1, axis=1)) / (2 * mm_per_px)
        channels = jnp.concatenate([
            jnp.asarray(rgb, jnp.float32) / 255.0, height[..., None],
            jnp.asarray(gloss, jnp.float32)[..., None], slope_z[..., None], slope_s[..., None],
        ], axis=-1)
        return cls(channels=channels, height_mm=height, z0_m=jnp.asarray(z0_m, jnp.float32),
                   rows_valid=jnp.asarray(rows, jnp.int32), mm_per_px=float(mm_per_px))

    @classmethod
    def from_region(cls, region) -> "WallTexture":
        """From a :class:`sewer_jax.synth.wall.WallRegion` (painted wall arrays + grid)."""
        return cls.from_arrays(region.rgb, region.height_mm, region.gloss,
                               float(region.grid.z0_m), region.grid.mm_per_px)

    def lookup_coordinates(self, theta: jax.Array, z: jax.Array):
        """Bilinear taps for wall coordinates: (rows, cols, weights, inside-the-region)."""
        n_rows, n_cols = self.height_mm.shape
        row = (z - self.z0_m) * (1000.0 / self.mm_per_px)
        col = jnp.mod(theta, TWO_PI) * (n_cols / TWO_PI)
        inside = (row >= 0) & (row <= self.rows_valid - 1)
        row = jnp.clip(row, 0.0, n_rows - 1.001)
        r0, c0 = jnp.floor(row), jnp.floor(col)
        wr, wc = row - r0, col - c0
        r0 = r0.astype(jnp.int32)
        c0 = c0.astype(jnp.int32) % n_cols
        c1 = (c0 + 1) % n_cols
        return (r0, r0 + 1), (c0, c1), (wr, wc), inside

    def sample(self, table: jax.Array, theta: jax.Array, z: jax.Array):
        """Bilinear sample of ``table[rows, cols, ...]`` (wrapping around) → values, inside."""
        # Materialise the taps once: otherwise XLA fuses their computation (atan2 and all)
        # into each of the four gathers and repeats it.
        (r0, r1), (c0, c1), (wr, wc), inside = jax.lax.optimization_barrier(
            self.lookup_coordinates(theta, z))
        if table.ndim == 3:
            wr, wc = wr[..., None], wc[..., None]
        top = table[r0, c0] * (1 - wc) + table[r0, c1] * wc
        bottom = table[r1, c0] * (1 - wc) + table[r1, c1] * wc
        return top * (1 - wr) + bottom * wr, inside


jax.tree_util.register_dataclass(WallTexture,
                                 data_fields=["channels", "height_mm", "z0_m", "rows_valid"],
                                 meta_fields=["mm_per_px"])


@dataclasses.dataclass(frozen=True)
class SensorRays:
    """The pixels inside the image circle, their unit camera rays and their radius (a pytree).

    The renderer traces only these (≈ 78 % of a square sensor), and computes the rays once per
    camera rather than once per frame.
    """

    index: jax.Array          # flat pixel indices [P]
    rays: jax.Array           # unit rays in the camera frame [P, 3]
    radius_fraction: jax.Array  # distance from the principal point / circle radius [P]
    height: int
    width: int

    @classmethod
    def of(cls, camera: FisheyeCamera) -> "SensorRays":
        uv = pixel_grid(camera).reshape(-1, 2)
        inside = np.asarray(camera.in_image(uv))
        index = np.flatnonzero(inside)
        uv = uv[index]
        centre = jnp.array([camera.cx, camera.cy], jnp.float32)
        return cls(index=jnp.asarray(index, jnp.int32), rays=camera.unproject(uv),
                   radius_fraction=jnp.linalg.norm(uv - centre, axis=-1)
                   / (camera.circle_diameter_px / 2.0),
                   height=camera.height, width=camera.width)


jax.tree_util.register_dataclass(SensorRays, data_fields=["index", "rays", "radius_fraction"],
                                 meta_fields=["height", "width"])


def _shade(pose: Pose, sensor: SensorRays, texture: WallTexture, radius,
           settings: RenderSettings) -> jax.Array:
    """Noise-free brightness ``[P, 3]`` (0..255, unclipped) of the sensor's rays."""
    direction = pose.rotate(sensor.rays)
    origin = jnp.broadcast_to(pose.t, direction.shape)
    distance = ray_cylinder(origin, direction, radius)
    # The wall is a height field r − h(theta, z): refine the hit by fixed-point iteration
    # (exact where the relief is locally flat; good for the gentle slopes of real walls).
    # A loop, not unrolled steps: XLA:CPU compiles unrolled gather chains several times slower.
    def refine(_, distance):
        theta, z = wall_coords(origin + distance[..., None] * direction)
        height, _ = texture.sample(texture.height_mm, theta, z)
        return ray_cylinder(origin, direction, radius - height / 1000.0)

    distance = jax.lax.fori_loop(0, settings.relief_iterations, refine, distance)
    hit = origin + distance[..., None] * direction
    theta, z = wall_coords(hit)
    # Materialised once: each channel below would otherwise get its own copy of the gathers.
    values, inside = jax.lax.optimization_barrier(texture.sample(texture.channels, theta, z))
    albedo, gloss = values[..., :3], values[..., 4]
    slope_z, slope_s = values[..., 5], values[..., 6]
    # Inward surface normal of the height field, −(e_rho + h_s e_theta + h_z e_z) normalised,
    # with e_rho = (sin θ, −cos θ, 0) and e_theta = (cos θ, sin θ, 0) read off the hit point.
    # Written per component: stacking [P, 3] vectors made this step 5× slower on XLA:CPU.
    rho = jnp.maximum(jnp.hypot(hit[..., 0], hit[..., 1]), 1e-9)
    sin_t, minus_cos_t = hit[..., 0] / rho, hit[..., 1] / rho
    nx = -(sin_t - slope_s * minus_cos_t)
    ny = -(minus_cos_t + slope_s * sin_t)
    nz = -slope_z
    towards_camera = -(nx * direction[..., 0] + ny * direction[..., 1] + nz * direction[..., 2])
    cos_incidence = jnp.clip(towards_camera * jax.lax.rsqrt(nx * nx + ny * ny + nz * nz), 0.0, 1.0)
    falloff = (radius / jnp.maximum(distance, 1e-3)) ** 2
    highlight = settings.specular * gloss * cos_incidence ** settings.shininess
    light = falloff * settings.exposure * 255.0
    vignetting = 1.0 - settings.vignetting * sensor.radius_fraction ** 2
    visible = inside & (z - pose.t[2] <= settings.view_distance_m)
    brightness = (albedo * cos_incidence[..., None] + highlight[..., None]) * light[..., None]
    return jnp.where(visible[..., None], brightness * vignetting[..., None], 0.0)


@functools.partial(jax.jit, static_argnames=("settings",))
def render_photos(poses: Pose, sensor: SensorRays, texture: WallTexture, radius, keys: jax.Array,
                  settings: RenderSettings) -> jax.Array:
    """Render a batch of frames as the robot's camera sees them → uint8 ``[B, H, W, 3]``.

    ``keys[B]`` seed each frame's sensor noise. JPEG compression happens when the frames are
    written (:func:`sewer_jax.io.write_image`).
    """
    def one(pose, key):
        clean = _shade(pose, sensor, texture, radius, settings)
        sigma = jnp.sqrt(settings.read_noise ** 2 + settings.shot_noise * jnp.maximum(clean, 0.0))
        noisy = clean + sigma * jax.random.normal(key, clean.shape, jnp.float32)
        pixels = jnp.clip(jnp.round(noisy), 0, 255).astype(jnp.uint8)
        frame = jnp.zeros((sensor.height * sensor.width, 3), jnp.uint8).at[sensor.index].set(pixels)
        return frame.reshape(sensor.height, sensor.width, 3)
    return jax.lax.map(lambda args: one(*args), (poses, keys))
