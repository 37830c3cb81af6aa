"""Robot drives: where the camera really was when each frame was taken.

A crawler robot advances about one frame spacing between shots, but its odometer drifts and
its wheels slip; it drives below the pipe axis (it sits on the invert) and wanders sideways;
it pitches, yaws and rolls with the ground, smoothly, with an occasional jerk when a wheel
climbs a joint or a deposit. The result is the exact truth pose of every frame (SPEC §1 gauge:
frame 0 at z = 0 with roll 0).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import numpy as np

from sewer_jax.geometry.pose import Pose, from_roll_yaw_pitch
from sewer_jax.synth.wall.noise import check_seed

_MAX_LATERAL_M = 0.025
_MAX_TILT_DEG = 5.0
_JERK_SIZE = 0.3  # a jerk, relative to the wander amplitude


@dataclasses.dataclass(frozen=True)
class TrajectorySpec:
    """How the robot drives (all amplitudes are the largest excursion, not a deviation)."""

    count: int
    spacing_m: float = 0.05
    odometry_noise: float = 0.03     # relative error of each step (1 sigma)
    slip_probability: float = 0.02   # steps in which the wheels slip: the robot barely moves
    offset_below_axis_m: float = 0.012  # mean camera position below the axis (+y, SPEC §1)
    wander_m: float = 0.008          # smooth sideways and vertical wander around that
    tilt_deg: float = 3.0            # pitch and yaw
    roll_deg: float = 3.0
    jerk_probability: float = 0.03   # sudden small pose jumps that decay over a few frames
    smoothness_frames: float = 12.0  # correlation length of the wander, in frames
    seed: int = 0

    def validate(self) -> None:
        if self.count < 1:
            raise ValueError(f"count must be at least 1, got {self.count}")
        if not self.spacing_m > 0:
            raise ValueError(f"spacing_m must be positive, got {self.spacing_m}")
        if abs(self.offset_below_axis_m) + self.wander_m > _MAX_LATERAL_M + 1e-12:
            raise ValueError(f"offset_below_axis_m + wander_m must stay within "
                             f"{_MAX_LATERAL_M * 1000:.0f} mm")
        if not (0 <= self.tilt_deg <= _MAX_TILT_DEG and 0 <= self.roll_deg <= _MAX_TILT_DEG):
            raise ValueError(f"tilt_deg and roll_deg must be within 0..{_MAX_TILT_DEG}")
        check_seed(self.seed)
        for name in ("odometry_noise", "slip_probability", "jerk_probability", "wander_m",
                     "smoothness_frames"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must not be negative")


def _smooth_signal(rng: np.random.Generator, count: int, length: float) -> np.ndarray:
    """Zero-mean noise low-passed with a Gaussian of ``length`` frames, scaled into [−1, 1]."""
    pad = int(4 * length) + 1
    white = rng.standard_normal(count + 2 * pad)
    taps = np.exp(-0.5 * (np.arange(-pad, pad + 1) / max(length, 1e-6)) ** 2)
    smooth = np.convolve(white, taps / taps.sum(), mode="same")[pad:pad + count]
    smooth -= smooth.mean()
    peak = np.abs(smooth).max()
    return smooth / peak if peak > 0 else smooth


def _jerks(rng: np.random.Generator, count: int, probability: float) -> np.ndarray:
    """Sparse jumps (±1) that decay exponentially over ~3 frames."""
    kicks = (rng.random(count) < probability) * rng.choice([-1.0, 1.0], count)
    decay = np.exp(-np.arange(12) / 3.0)
    return np.convolve(kicks, decay)[:count]


def robot_trajectory(spec: TrajectorySpec) -> Pose:
    """The true camera poses ``[count]`` (float64 NumPy arrays) of one drive."""
    spec.validate()
    rng = np.random.default_rng([spec.seed, 0x5E3E])
    k = spec.count
    steps = spec.spacing_m * (1.0 + spec.odometry_noise * rng.standard_normal(k - 1))
    slipping = rng.random(k - 1) < spec.slip_probability
    steps = np.where(slipping, steps * rng.uniform(0.0, 0.3, k - 1), steps)
    z = np.concatenate([[0.0], np.cumsum(np.maximum(steps, 0.0))])

    def wander(amplitude: float) -> np.ndarray:
        signal = _smooth_signal(rng, k, spec.smoothness_frames)
        signal += _JERK_SIZE * _jerks(rng, k, spec.jerk_probability)
        return amplitude * np.clip(signal, -1.0, 1.0)

    x = wander(spec.wander_m)
    y = spec.offset_below_axis_m + wander(spec.wander_m)
    lateral = np.hypot(x, y)
    too_far = lateral > _MAX_LATERAL_M
    x = np.where(too_far, x * _MAX_LATERAL_M / np.maximum(lateral, 1e-12), x)
    y = np.where(too_far, y * _MAX_LATERAL_M / np.maximum(lateral, 1e-12), y)
    pitch = np.radians(wander(spec.tilt_deg))
    yaw = np.radians(wander(spec.tilt_deg))
    roll = np.radians(wander(spec.roll_deg))
    roll = np.clip(roll - roll[0], -math.radians(_MAX_TILT_DEG), math.radians(_MAX_TILT_DEG))
    with jax.enable_x64(True):
        R = np.asarray(from_roll_yaw_pitch(np.stack([roll, yaw, pitch], axis=-1)), np.float64)
    return Pose(R, np.stack([x, y, z], axis=-1))
