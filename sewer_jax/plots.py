"""Figures a person reads (written atomically as PNG): the camera path against the axis
assumption, like the paper's comparison figure."""

from __future__ import annotations

import io as _bytes_io
from pathlib import Path

import numpy as np

from sewer_jax.geometry import Pose, roll_yaw_pitch
from sewer_jax.io import atomic_write_bytes


def _figure_png(figure) -> bytes:
    buffer = _bytes_io.BytesIO()
    figure.savefig(buffer, format="png", dpi=110, bbox_inches="tight")
    return buffer.getvalue()


def plot_path(path: str | Path, estimate: Pose, *, truth: Pose | None = None,
              title: str = "camera path") -> Path:
    """``path.png``: lateral position (x, y), tilts (pitch, yaw) and roll against the distance
    along the pipe, for the estimate, the axis assumption (all zero) and the truth if known."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    curves = [("estimated", estimate, "tab:blue", "-")]
    if truth is not None:
        curves.append(("truth", truth, "black", "--"))
    figure, axes = plt.subplots(5, 1, figsize=(9, 10), sharex=True)
    labels = ["x (mm, right)", "y (mm, down)", "pitch (deg)", "yaw (deg)", "roll (deg)"]
    for name, poses, colour, style in curves:
        t = np.asarray(poses.t, np.float64)
        roll, yaw, pitch = np.degrees(np.asarray(roll_yaw_pitch(np.asarray(poses.R)))).T
        for axis, values in zip(axes, (t[:, 0] * 1000, t[:, 1] * 1000, pitch, yaw, roll)):
            axis.plot(t[:, 2], values, style, color=colour, label=name, linewidth=1.2)
    for axis, label in zip(axes, labels):
        axis.axhline(0.0, color="tab:red", linewidth=1.0, label="axis assumption")
        axis.set_ylabel(label)
        axis.grid(alpha=0.3)
    axes[0].legend(*axes[0].get_legend_handles_labels(), loc="upper right", fontsize=8)
    axes[-1].set_xlabel("distance along the pipe (m)")
    axes[0].set_title(title)
    data = _figure_png(figure)
    plt.close(figure)
    return atomic_write_bytes(path, data)
