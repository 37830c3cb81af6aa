"""Random geometry for the layout: random-walk polylines and irregular blobs.

Headings are angles on the unrolled wall: 0 = +row (downstream along z), π/2 = +column
(clockwise around the pipe). Everything draws from a caller-supplied ``np.random.Generator``
(one per object, seeded from the wall seed), never from global state.
"""

from __future__ import annotations

import math

import numpy as np

from sewer_jax.synth.wall.noise import angle_wrap


def random_walks(rng: np.random.Generator, starts: np.ndarray, headings: np.ndarray,
                 steps: int, step_px: float, turn_sigma: float, pull: float = 0.0,
                 base: np.ndarray | None = None, kink_prob: float = 0.0,
                 kink_rad: float = 0.6) -> np.ndarray:
    """``M`` walks of ``steps`` steps at once → ``[M, steps + 1, 2]`` ``(row, col)`` points.

    The heading diffuses by ``turn_sigma`` per step and is pulled back towards ``base`` (the
    initial heading by default) by ``pull`` per step; ``kink_prob`` adds rare sharp turns
    (cracks change direction abruptly at aggregate grains).
    """
    starts = np.atleast_2d(np.asarray(starts, np.float64))
    heading = np.asarray(headings, np.float64).copy()
    base = heading.copy() if base is None else np.asarray(base, np.float64)
    m = len(starts)
    turns = rng.normal(0.0, turn_sigma, (steps, m))
    if kink_prob > 0:
        kinks = (rng.random((steps, m)) < kink_prob) * rng.choice([-1.0, 1.0], (steps, m))
        turns += kinks * rng.uniform(0.5, 1.0, (steps, m)) * kink_rad
    all_heading = np.empty((steps, m))
    for k in range(steps):
        heading = heading + turns[k] + pull * angle_wrap(base - heading)
        all_heading[k] = heading
    moves = np.stack([np.cos(all_heading), np.sin(all_heading)], axis=-1) * step_px
    points = np.concatenate([starts[None], starts[None] + np.cumsum(moves, axis=0)], axis=0)
    return np.transpose(points, (1, 0, 2))


def taper(n: int, rng: np.random.Generator, floor: float = 0.3) -> np.ndarray:
    """Width profile along a polyline: thin at both ends, with a gentle random waviness."""
    t = np.linspace(0.0, 1.0, n)
    wave = 1.0 + 0.2 * np.sin(2 * math.pi * (t * rng.uniform(1, 4) + rng.random()))
    return (floor + (1 - floor) * np.sin(math.pi * t) ** 0.6) * wave


def blob_polygon(rng: np.random.Generator, centre: tuple[float, float], radii: tuple[float, float],
                 angle: float, roughness: float, vertices: int = 64, jagged: float = 0.0
                 ) -> np.ndarray:
    """An irregular closed outline ``[vertices, 2]`` ``(row, col)``: an ellipse with semi-axes
    ``radii`` (rows, cols) turned by ``angle``, its radius perturbed by low harmonics
    (``roughness``) and per-vertex noise (``jagged``, for broken debris)."""
    phi = np.linspace(0.0, 2 * math.pi, vertices, endpoint=False)
    radius = np.ones(vertices)
    for k in range(2, 7):
        radius += roughness / k * rng.normal() * np.cos(k * phi + rng.uniform(0, 2 * math.pi))
    if jagged > 0:
        radius += jagged * rng.uniform(-1, 1, vertices)
    radius = np.clip(radius, 0.35, None)
    local = np.stack([radii[0] * radius * np.cos(phi), radii[1] * radius * np.sin(phi)], axis=-1)
    c, s = math.cos(angle), math.sin(angle)
    turned = local @ np.array([[c, s], [-s, c]])
    return turned + np.asarray(centre, np.float64)
