"""Fisheye camera models: equidistant (the paper's ``α/d = Γ/D``) and Kannala–Brandt.

Both map a ray at incidence angle ``θ`` (to the optical axis) and azimuth ``φ`` to the pixel

    u = cx + fx · θ_d(θ) · cos φ,    v = cy + fy · θ_d(θ) · sin φ

with ``θ_d = θ`` for ``equidistant`` and ``θ_d = θ (1 + k1 θ² + k2 θ⁴ + k3 θ⁶ + k4 θ⁸)`` for
``kannala_brandt`` (OpenCV's ``cv2.fisheye`` model, but computed from ``atan2(r, z)`` so it stays
valid past 90°, behind the image plane, up to ``fov/2``). For the equidistant model
``fx = fy = D / Γ`` (``D`` = ``circle_diameter_px``, ``Γ`` = ``fov_deg`` in radians, SPEC §1).

Every function is pure, jittable, vmappable and differentiable; the optical axis (``ρ → 0``) is
handled with a series expansion so values and gradients stay finite there. Pixel centres are at
integer coordinates (OpenCV's convention). Computation happens in the dtype of the input
points, so callers that need float64 enable it locally (``with jax.enable_x64(True)``).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Mapping

import jax
import jax.numpy as jnp

from sewer_jax.errors import InputError
from sewer_jax.geometry.fastmath import atan2
from sewer_jax.validate import require_int, require_number

MODELS = ("equidistant", "kannala_brandt")
_KB_KEYS = ("k1", "k2", "k3", "k4")
# Below this radius (in normalised image units, i.e. radians of θ_d) the closed forms divide
# by ~0; the second-order series used instead is exact to ~1e-16 there.
_AXIS_EPS = 1e-6
_NEWTON_STEPS = 12


@dataclasses.dataclass(frozen=True)
class FisheyeCamera:
    """Intrinsics of a fisheye camera; a JAX pytree (numbers are leaves, model and size static).

    Attributes:
        model: ``"equidistant"`` or ``"kannala_brandt"``.
        width, height: image size in pixels.
        cx, cy: principal point in pixels (pixel centres at integers).
        circle_diameter_px: diameter ``D`` of the image circle (the ray at ``fov/2``).
        fov_deg: full field of view ``Γ`` in degrees.
        fx, fy: focal lengths in pixels per radian of ``θ_d``.
        k: Kannala–Brandt coefficients ``(k1, k2, k3, k4)`` (zeros for ``equidistant``).
    """

    cx: Any
    cy: Any
    fx: Any
    fy: Any
    k: Any
    circle_diameter_px: Any
    fov_deg: Any
    model: str = "equidistant"
    width: int = 1024
    height: int = 1024

    # ------------------------------------------------------------------ construction
    @classmethod
    def equidistant(
        cls, width: int, height: int, cx: float, cy: float, circle_diameter_px: float, fov_deg: float
    ) -> "FisheyeCamera":
        """The paper's lens: ``ρ = α · D / Γ``."""
        f = circle_diameter_px / math.radians(fov_deg)
        return cls(
            cx=float(cx), cy=float(cy), fx=f, fy=f, k=(0.0, 0.0, 0.0, 0.0),
            circle_diameter_px=float(circle_diameter_px), fov_deg=float(fov_deg),
            model="equidistant", width=int(width), height=int(height),
        )

    @classmethod
    def from_dict(cls, block: Mapping[str, Any], *, prefix: str = "camera") -> "FisheyeCamera":
        """Build a camera from the ``camera`` block of ``inspection.json`` (SPEC §3).

        ``kannala_brandt`` additionally reads ``k1``…``k4`` (required) and ``fx``/``fy``
        (optional, default ``D / Γ``), the values ``cv2.fisheye.calibrate`` reports.
        Raises :class:`InputError` naming the offending key (``prefix.key``).
        """
        if not isinstance(block, Mapping):
            raise InputError(f"expected an object, got {type(block).__name__}", key=prefix)

        def number(key: str, positive: bool = False) -> float:
            return require_number(block, key, file=None, prefix=prefix, positive=positive)

        if "model" not in block:
            raise InputError("missing required key", key=f"{prefix}.model")
        model = block["model"]
        if model not in MODELS:
            raise InputError(f"unknown camera model {model!r}; expected one of {', '.join(MODELS)}",
                             key=f"{prefix}.model")
        width = require_int(block, "width", file=None, prefix=prefix)
        height = require_int(block, "height", file=None, prefix=prefix)
        cx, cy = number("cx"), number("cy")
        diameter = number("circle_diameter_px", positive=True)
        fov = number("fov_deg", positive=True)
        if fov >= 360.0:
            raise InputError(f"must be below 360, got {fov!r}", key=f"{prefix}.fov_deg")
        # The image circle may be cropped by the sensor (a 185° lens on a 16:9 sensor loses
        # its top and bottom; in_image masks what is not there), but its centre is on it.
        if not (-0.5 <= cx <= width - 0.5 and -0.5 <= cy <= height - 0.5):
            raise InputError(f"the image centre ({cx:g}, {cy:g}) lies outside the "
                             f"{width}x{height} image", key=f"{prefix}.cx")
        f_default = diameter / math.radians(fov)
        if model == "equidistant":
            return cls.equidistant(width, height, cx, cy, diameter, fov)
        k = tuple(number(name) for name in _KB_KEYS)
        fx = number("fx", positive=True) if "fx" in block else f_default
        fy = number("fy", positive=True) if "fy" in block else f_default
        return cls(cx=cx, cy=cy, fx=fx, fy=fy, k=k, circle_diameter_px=diameter, fov_deg=fov,
                   model=model, width=width, height=height)

    def to_dict(self) -> dict[str, Any]:
        """The ``camera`` block of ``inspection.json`` (inverse of :meth:`from_dict`)."""
        d = {"model": self.model, "width": self.width, "height": self.height,
             "cx": float(self.cx), "cy": float(self.cy),
             "circle_diameter_px": float(self.circle_diameter_px), "fov_deg": float(self.fov_deg)}
        if self.model == "kannala_brandt":
            d.update({"fx": float(self.fx), "fy": float(self.fy)})
            d.update({name: float(v) for name, v in zip(_KB_KEYS, self.k)})
        return d

    # ------------------------------------------------------------------ derived values
    @property
    def max_incidence(self) -> jax.Array:
        """Largest incidence angle the lens images, ``fov/2``, in radians."""
        return jnp.deg2rad(self.fov_deg) / 2.0

    # ------------------------------------------------------------------ model
    # The public maps are jitted (once per input shape): eager callers pay one compile rather
    # than one per primitive, and inside an outer jit they inline.
    def distort(self, theta: jax.Array) -> jax.Array:
        """``θ_d(θ)``: the radial image coordinate (in units of the focal length) of incidence θ."""
        if self.model == "equidistant":
            return theta
        k1, k2, k3, k4 = (jnp.asarray(c, theta.dtype) for c in self.k)
        t2 = theta * theta
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def undistort(self, theta_d: jax.Array) -> jax.Array:
        """Inverse of :meth:`distort` (Newton's method, exact first-order gradients)."""
        if self.model == "equidistant":
            return theta_d

        def newton_step(theta, target):
            slope = jax.grad(lambda t: jnp.sum(self.distort(t)))(theta)
            return theta - (self.distort(theta) - target) / slope

        target = jax.lax.stop_gradient(theta_d)
        theta = jax.lax.fori_loop(0, _NEWTON_STEPS, lambda _, t: newton_step(t, target), target)
        # One differentiable step from the converged value yields the implicit-function
        # derivative dθ/dθ_d = 1/θ_d'(θ) (and the right derivative w.r.t. k) without
        # differentiating through the loop.
        return newton_step(jax.lax.stop_gradient(theta), theta_d)

    @jax.jit
    def project(self, p_cam: jax.Array) -> jax.Array:
        """Camera-frame points ``[..., 3]`` → pixel coordinates ``[..., 2]``.

        Valid for incidence up to ``fov/2`` (points behind the image plane included). Points
        further out still get a finite pixel (outside the circle); use :meth:`sees` to mask.
        """
        p_cam = jnp.asarray(p_cam)
        x, y, z = p_cam[..., 0], p_cam[..., 1], p_cam[..., 2]
        r2 = x * x + y * y
        near_axis = (z > 0) & (r2 < (_AXIS_EPS * z) ** 2)
        r = jnp.sqrt(jnp.where(near_axis | (r2 == 0), 1.0, r2))
        theta = atan2(r, z)
        scale_far = self.distort(theta) / r
        # Near the axis θ ≈ r/z: θ_d/r → (1/z)(1 - r²/3z²)(1 + k1 θ²), θ ≈ r/z.
        z_safe = jnp.where(near_axis, z, 1.0)
        t2 = r2 / (z_safe * z_safe)
        k1 = jnp.asarray(self.k[0], p_cam.dtype)
        scale_axis = (1.0 - t2 / 3.0 + k1 * t2) / z_safe
        scale = jnp.where(near_axis, scale_axis, scale_far)
        # Straight behind (or the centre itself) has no direction: put it at θ = π, on the
        # +u side, so that it lands outside the circle like every other unseen point.
        behind = (r2 == 0) & (z <= 0)
        u_behind = jnp.where(behind, self.fx * self.distort(jnp.asarray(math.pi, p_cam.dtype)), 0.0)
        return jnp.stack([self.cx + self.fx * scale * x + u_behind, self.cy + self.fy * scale * y],
                         axis=-1)

    @jax.jit
    def unproject(self, uv: jax.Array) -> jax.Array:
        """Pixel coordinates ``[..., 2]`` → unit rays in the camera frame ``[..., 3]``."""
        uv = jnp.asarray(uv)
        if not jnp.issubdtype(uv.dtype, jnp.floating):
            uv = uv.astype(jnp.result_type(float))
        mx = (uv[..., 0] - self.cx) / self.fx
        my = (uv[..., 1] - self.cy) / self.fy
        rho2 = mx * mx + my * my
        near_axis = rho2 < _AXIS_EPS ** 2
        rho = jnp.sqrt(jnp.where(near_axis, 1.0, rho2))
        theta = self.undistort(jnp.where(near_axis, 1.0, rho))
        sin_over_rho_far = jnp.sin(theta) / rho
        # sin θ / θ_d ≈ 1 - (k1 + 1/6) ρ² near the axis.
        k1 = jnp.asarray(self.k[0], uv.dtype)
        sin_over_rho_axis = 1.0 - (k1 + 1.0 / 6.0) * rho2
        sin_over_rho = jnp.where(near_axis, sin_over_rho_axis, sin_over_rho_far)
        cos_theta = jnp.where(near_axis, 1.0 - rho2 / 2.0, jnp.cos(theta))
        return jnp.stack([sin_over_rho * mx, sin_over_rho * my, cos_theta], axis=-1)

    @jax.jit
    def sees(self, p_cam: jax.Array) -> jax.Array:
        """Whether camera-frame points ``[..., 3]`` lie within the field of view (bool ``[...]``)."""
        p_cam = jnp.asarray(p_cam)
        r = jnp.hypot(p_cam[..., 0], p_cam[..., 1])
        # θ = atan2(r, z) ≤ θmax  ⟺  sin(θmax − θ) ≥ 0  ⟺  z sin θmax ≥ r cos θmax (θ, θmax ∈ [0, π])
        limit = self.max_incidence
        seen = p_cam[..., 2] * jnp.sin(limit) >= r * jnp.cos(limit)
        return seen & ((r > 0) | (p_cam[..., 2] > 0))  # the centre itself has no direction

    @functools.partial(jax.jit, static_argnames=("margin",))
    def in_image(self, uv: jax.Array, margin: float = 0.0) -> jax.Array:
        """Whether pixels ``[..., 2]`` lie inside the image circle and on the sensor (bool ``[...]``).

        ``margin`` shrinks both by that many pixels (e.g. 1 for bilinear interpolation).
        """
        uv = jnp.asarray(uv)
        du, dv = uv[..., 0] - self.cx, uv[..., 1] - self.cy
        radius = self.circle_diameter_px / 2.0 - margin
        inside_circle = du * du + dv * dv <= radius * radius
        on_sensor = ((uv[..., 0] >= -0.5 + margin) & (uv[..., 0] <= self.width - 0.5 - margin)
                     & (uv[..., 1] >= -0.5 + margin) & (uv[..., 1] <= self.height - 0.5 - margin))
        return inside_circle & on_sensor


jax.tree_util.register_dataclass(
    FisheyeCamera,
    data_fields=["cx", "cy", "fx", "fy", "k", "circle_diameter_px", "fov_deg"],
    meta_fields=["model", "width", "height"],
)
