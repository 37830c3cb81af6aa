"""Defect segmentation of the unrolled pipe wall (FRRN, SPEC §5 classes): data, model, training,
evaluation and inference."""

from __future__ import annotations

import os

# XLA:CPU's own kernels compute a convolution's weight gradient ≈ 5-14x slower than its
# forward; with dots (and the convolutions XLA rewrites into them) handed to YNNPACK the FRRN
# training step is ≈ 2x faster on this CPU (benchmarks/segment.py, RESULTS.md). The flag is
# experimental, so it is opt-in per process rather than set on import.
FAST_CPU_FLAG = "--xla_cpu_experimental_ynn_fusion_type=dot"


def use_fast_cpu_kernels() -> bool:
    """Add :data:`FAST_CPU_FLAG` to ``XLA_FLAGS`` unless the user chose a YNN setting.

    Only takes effect if called before JAX starts its backend (before the first computation);
    returns whether the flag is now in ``XLA_FLAGS``. It has no effect on GPUs.
    """
    flags = os.environ.get("XLA_FLAGS", "")
    if "ynn_fusion_type" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {FAST_CPU_FLAG}".strip()
    return FAST_CPU_FLAG in os.environ["XLA_FLAGS"]
