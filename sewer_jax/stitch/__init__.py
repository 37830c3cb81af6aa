"""From unrolled frames to one mosaic of the pipe wall (SPEC §2, §4)."""

from sewer_jax.stitch.plain import frame_bands, plain_mosaic

__all__ = ["frame_bands", "plain_mosaic"]
