"""Segmentation inference speed: metres of DN300 pipe per second through ``segment_mosaic``.

The ``infer`` section of ``benchmarks/segment.py`` (run it there, or alone here). A DN300
mosaic at 1200 columns (0.785 mm per pixel, so 1274 rows per metre) is segmented whole by the
paper-sized FRRN (24/16 filters, 3 FRRUs per level; random weights — speed does not depend on
them): 600-row tiles with 150 rows of overlap (450 new rows, 0.353 m, per tile) at 256 × 512,
``batch`` tiles per call. Reported: metres per second of the whole pipeline (tiling, resizing,
normalisation, network, interpolation back, argmax), and the network's forward alone per tile
for comparison. Each setting runs in its own process, because XLA reads its flags once
(``ynn``: :func:`sewer_jax.segment.use_fast_cpu_kernels`).

    python benchmarks/segment_infer.py [--metres M] [--batch 1 4] [--repeat N] [--json FILE]
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np
from common import in_fresh_process, timed, write_results

DIAMETER_MM = 300.0
COLS = 1200


def rows_per_metre() -> float:
    return 1000.0 / (math.pi * DIAMETER_MM / COLS)


def paper_frrn():
    from flax import nnx

    from sewer_jax.segment.frrn import FRRN

    return FRRN(num_classes=9, base_filters=24, residual_filters=16, frrus_per_level=3,
                wrap=True, rngs=nnx.Rngs(0))


def infer_throughput(metres: float, batch: int, repeat: int) -> dict:
    """Metres per second of :func:`segment_mosaic` on a ``metres``-long DN300 mosaic."""
    import jax
    import jax.numpy as jnp

    from sewer_jax.segment import infer
    from sewer_jax.segment.data import NET_SIZE

    segmenter = infer.Segmenter(paper_frrn())
    rows = round(metres * rows_per_metre())
    rng = np.random.default_rng(0)
    mosaic = rng.integers(60, 200, (rows, COLS, 3), dtype=np.uint8)
    plan = infer.plan_tiles(rows, infer.DEFAULT_TILE_ROWS, infer.DEFAULT_OVERLAP_ROWS)

    start = time.perf_counter()  # compile (and one pass) on a short piece
    infer.segment_mosaic(segmenter, mosaic[:infer.DEFAULT_TILE_ROWS], batch=batch)
    compile_s = time.perf_counter() - start
    ms = timed(lambda: infer.segment_mosaic(segmenter, mosaic, batch=batch), repeat)

    model = segmenter.model
    model.eval()
    forward = jax.jit(lambda x: model(x))
    x = jnp.asarray(rng.standard_normal((batch, *NET_SIZE, 3)), jnp.float32)
    forward_ms = timed(lambda: jax.block_until_ready(forward(x)), repeat)
    return {"metres": metres, "rows": rows, "tiles": plan.count, "batch": batch,
            "seconds": ms / 1000, "metres_per_s": metres / (ms / 1000),
            "ms_per_tile": ms / plan.count, "forward_ms_per_tile": forward_ms / batch,
            "compile_s": compile_s, "xla_flags": os.environ.get("XLA_FLAGS", "")}


def in_subprocess(metres: float, batch: int, repeat: int, fast: bool) -> dict:
    """:func:`infer_throughput` in a fresh process (with or without the YNNPACK kernels)."""
    return in_fresh_process("segment_infer", "infer_throughput", (metres, batch, repeat),
                            fast_cpu_kernels=fast)


def bench_infer(args) -> dict:
    """The ``infer`` section: a table per batch size, XLA's own kernels and YNNPACK's."""
    metres = getattr(args, "metres", 2.0)
    rows = []
    for batch in args.batch:
        for fast in (False, True):
            row = in_subprocess(metres, batch, args.repeat, fast)
            rows.append({**row, "kernels": "ynn" if fast else "xla"})
    print(f"FRRN inference on a {metres:g} m DN300 mosaic ({rows[0]['rows']} x {COLS} px, "
          f"{rows[0]['tiles']} tiles of 600 rows), median of {args.repeat}")
    print(f"{'batch':>5s} {'kernels':>8s} {'m/s':>8s} {'s total':>8s} {'ms/tile':>8s} "
          f"{'forward ms/tile':>16s} {'compile s':>10s}")
    for r in rows:
        print(f"{r['batch']:5d} {r['kernels']:>8s} {r['metres_per_s']:8.3f} {r['seconds']:8.1f} "
              f"{r['ms_per_tile']:8.0f} {r['forward_ms_per_tile']:16.0f} {r['compile_s']:10.1f}")
    # A shared machine's load changes these numbers several-fold: record it with them.
    return {"diameter_mm": DIAMETER_MM, "cols": COLS, "repeat": args.repeat, "rows": rows,
            "load_average_1m_after": os.getloadavg()[0]}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--metres", type=float, default=2.0, help="mosaic length (default 2)")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    results = {"infer": bench_infer(args)}
    write_results(args.json, results)
    return results


if __name__ == "__main__":
    main()
