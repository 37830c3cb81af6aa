"""sewer-jax: unrolled pipe-wall images and defect maps from sewer-robot fisheye frames.

Stages (data flows one way): :mod:`sewer_jax.geometry` → :mod:`sewer_jax.unroll` →
:mod:`sewer_jax.stitch`, with :mod:`sewer_jax.synth` (a synthetic pipe world with exact ground
truth) beside them, :mod:`sewer_jax.io` at the edges and :mod:`sewer_jax.cli` on top.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sewer-jax")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
