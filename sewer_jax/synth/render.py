"""Ray-traced fisheye rendering of the pipe wall: pixel → ray → wall point → colour.

The exact inverse of :mod:`sewer_jax.unroll` (which goes wall point → pixel), so a frame
rendered here and unrolled there must reproduce the wall: the strongest end-to-end check of the
geometry. A wall is any function ``(theta, z) → RGB[..., 3]`` in 0..255.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp

from sewer_jax.geometry import FisheyeCamera, Pose, ray_cylinder, wall_coords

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
            theta, z, _ = pixel_wall_hits(camera, pose, uv, radius)
            total = total + wall(theta, z)
    image = total / (supersample * supersample)
    seen = camera.in_image(centres)
    return jnp.where(seen[..., None], image, 0.0)
