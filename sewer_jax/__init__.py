"""sewer-jax: unrolled pipe-wall images and defect maps from sewer-robot fisheye frames.

Stages (data flows one way): :mod:`sewer_jax.geometry` → :mod:`sewer_jax.tracking` (features,
pair poses, the global chain) → :mod:`sewer_jax.unroll` and :mod:`sewer_jax.stitch` (the
mosaic) → :mod:`sewer_jax.segment` (the FRRN) → :mod:`sewer_jax.report` (observations,
report.html), with :mod:`sewer_jax.synth` (a synthetic pipe world with exact ground truth)
beside them, :mod:`sewer_jax.io` at the edges, :mod:`sewer_jax.pipeline` and
:mod:`sewer_jax.run` joining the stages into a resumable run, and :mod:`sewer_jax.cli` on top.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sewer-jax")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
