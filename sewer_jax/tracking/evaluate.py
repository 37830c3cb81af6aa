"""How far an estimated camera path is from the truth, after removing what no method can see.

A cylinder does not tell where along its axis, or at what roll about it, the path sits; so the
estimate is first turned about and shifted along the axis to fit the truth best (the gauge
alignment), then compared frame by frame: lateral (x, y) distance, axial (z) distance and the
rotation angle between the camera orientations.

Real pipes are not one cylinder: each piece between two joints may sit a few millimetres off
(a displaced joint). A camera can only be located relative to the wall it sees, so for a
synthetic inspection whose truth lists its pipe sections (``truth/sections.json``, written by
:mod:`sewer_jax.synth.inspection`) the truth can also be expressed relative to the *local*
pipe axis: the axis of the section the camera's sharp ring looks at
(:func:`local_axis_truth`). Both are reported; the nominal axis stays the default.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from sewer_jax.geometry import Pose


#: where along the pipe, ahead of a camera, the wall that locates it lies (the middle of the
#: band the features are tracked in, tracking.features: 2–20 cm)
LOCAL_AXIS_LOOKAHEAD_M = 0.1


def section_axis_offsets(sections: list[dict], z: np.ndarray) -> np.ndarray:
    """World (x, y) of the pipe axis at axial positions ``z`` (metres) → ``[N, 2]`` metres.

    ``sections``: ``{"z0_m", "z1_m", "axis_offset_mm": [x, y]}`` in order along the pipe
    (``z0_m`` of the first and ``z1_m`` of the last may be None: open-ended).
    """
    z = np.asarray(z, np.float64)
    starts = np.array([-np.inf if s["z0_m"] is None else s["z0_m"] for s in sections])
    offsets = np.array([s["axis_offset_mm"] for s in sections], np.float64) / 1000.0
    index = np.clip(np.searchsorted(starts, z, side="right") - 1, 0, len(sections) - 1)
    return offsets[index]


def local_axis_truth(truth: Pose, sections: list[dict],
                     lookahead_m: float = LOCAL_AXIS_LOOKAHEAD_M) -> Pose:
    """The true poses relative to the axis of the pipe section each camera looks at."""
    t = np.array(truth.t, np.float64)
    t[:, :2] -= section_axis_offsets(sections, t[:, 2] + lookahead_m)
    return Pose(np.asarray(truth.R, np.float64), t)


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def align_gauge(estimate: Pose, truth: Pose) -> Pose:
    """The estimate turned about the z-axis and shifted along it to match the truth best.

    The turn is the circular mean of the per-frame roll differences (robust enough for paths
    that are close, which is what an evaluation compares); the shift is the median z offset.
    """
    R_est, t_est = np.asarray(estimate.R, np.float64), np.asarray(estimate.t, np.float64)
    R_true, t_true = np.asarray(truth.R, np.float64), np.asarray(truth.t, np.float64)
    difference = R_true @ np.swapaxes(R_est, -1, -2)  # ≈ Rz(φ) for every frame
    angles = np.arctan2(difference[:, 1, 0] - difference[:, 0, 1],
                        difference[:, 0, 0] + difference[:, 1, 1])
    turn = _rot_z(float(np.arctan2(np.sin(angles).mean(), np.cos(angles).mean())))
    t = t_est @ turn.T
    t[:, 2] += float(np.median(t_true[:, 2] - t[:, 2]))
    return Pose(turn @ R_est, t)


@dataclasses.dataclass(frozen=True)
class PoseErrors:
    """Gauge-aligned errors of an estimated path (per frame and summarised)."""

    lateral_mm: np.ndarray
    axial_mm: np.ndarray
    rotation_deg: np.ndarray
    distance_m: float  # distance travelled (truth), for the relative axial error

    def summary(self) -> dict[str, float]:
        axial_percent = 100.0 * np.max(self.axial_mm) / 1000.0 / max(self.distance_m, 1e-9)
        return {
            "frames": int(self.lateral_mm.size),
            "lateral_mm_median": float(np.median(self.lateral_mm)),
            "lateral_mm_max": float(np.max(self.lateral_mm)),
            "axial_mm_median": float(np.median(self.axial_mm)),
            "axial_mm_max": float(np.max(self.axial_mm)),
            "axial_percent_of_distance_max": float(axial_percent),
            "rotation_deg_median": float(np.median(self.rotation_deg)),
            "rotation_deg_max": float(np.max(self.rotation_deg)),
            "distance_m": float(self.distance_m),
        }


def pose_errors(estimate: Pose, truth: Pose) -> PoseErrors:
    """Compare two paths of the same length (gauge-aligned first)."""
    if np.shape(estimate.t) != np.shape(truth.t):
        raise ValueError(f"paths differ in length: {np.shape(estimate.t)[0]} estimated frames, "
                         f"{np.shape(truth.t)[0]} true ones")
    aligned = align_gauge(estimate, truth)
    t_est, t_true = np.asarray(aligned.t), np.asarray(truth.t, np.float64)
    relative = np.swapaxes(np.asarray(aligned.R), -1, -2) @ np.asarray(truth.R, np.float64)
    # The angle from sin (the skew part) and cos (the trace): accurate near 0, unlike arccos.
    skew = relative - np.swapaxes(relative, -1, -2)
    sin_angle = np.linalg.norm(np.stack([skew[:, 2, 1], skew[:, 0, 2], skew[:, 1, 0]], -1), axis=-1) / 2
    cos_angle = (np.trace(relative, axis1=-2, axis2=-1) - 1.0) / 2.0
    return PoseErrors(
        lateral_mm=1000.0 * np.hypot(*(t_est[:, :2] - t_true[:, :2]).T),
        axial_mm=1000.0 * np.abs(t_est[:, 2] - t_true[:, 2]),
        rotation_deg=np.degrees(np.arctan2(sin_angle, cos_angle)),
        distance_m=float(t_true[-1, 2] - t_true[0, 2]))
