"""The inspection report: observations from a label map (SPEC §6) and ``report.html``.

- :mod:`sewer_jax.report.observations` — objects per class (wrap-aware connected components
  after a light morphological clean-up), their distances, clock positions, areas, flags and
  codes; ``observations.csv`` / ``observations.json``.
- :mod:`sewer_jax.report.codes` — the EN 13508-2 / PACP coding proposal.
- :mod:`sewer_jax.report.html` — the self-contained ``report.html``.
"""

from sewer_jax.report.codes import Codes, Geometry, assign_codes, crack_orientation
from sewer_jax.report.html import write_report
from sewer_jax.report.observations import (
    Observation,
    extract_observations,
    observations_csv,
    occupied_arc,
    split_observations,
    unsure_observations,
    wrap_components,
    write_observations,
)

__all__ = [
    "Codes", "Geometry", "Observation", "assign_codes", "crack_orientation",
    "extract_observations", "observations_csv", "occupied_arc", "split_observations",
    "unsure_observations", "wrap_components", "write_observations", "write_report",
]
