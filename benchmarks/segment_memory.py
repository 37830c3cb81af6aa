"""Segmentation memory by pipe length: `segment_run`'s section stream against the whole mosaic.

A user segmenting a 100 m inspection would otherwise read the whole mosaic, segment it as one
array (:func:`sewer_jax.segment.infer.segment_mosaic`), clean it up and write the three maps
(what ``segment_run`` did before session 30). Here both run on the same stored DN300 mosaics
(1200 columns, 25 m sections as ``sewer-jax unroll`` writes them, a smooth random texture),
each length and method in its own process, so its peak memory (VmHWM) is that run's alone.
A third process then runs ``report`` on the maps (observations and report.html), the stage
after segmentation, which reads the whole mosaic, labels and confidence.

The network is a per-pixel linear map (9 classes, about 3 % of the pixels not background),
not the FRRN: the pipeline around it (tiles, resize, normalisation, logits interpolated
back, argmax, clean-up, overlay, PNG encoding) is what grows with the length, and it runs
for real; the FRRN's own activations are the same for every length (one batch of tiles),
and its weights 24 MB, so they add a constant. That keeps a 100 m run at minutes, not the
12–15 min of the FRRN on this CPU (``benchmarks/segment_infer.py``).

    python benchmarks/segment_memory.py [--metres 10 50 100] [--json FILE]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from common import run_child, write_results

DIAMETER_MM = 300.0
COLS = 1200
SECTION_M = 25.0
METHODS = ("streamed", "whole", "report")
BACKGROUND_BIAS = 3.5


def _wall_rows(row0: int, rows: int) -> np.ndarray:
    """Rows ``row0..row0+rows`` of a smooth random wall, the same whoever asks for them."""
    import cv2

    rng = np.random.default_rng(row0)
    noise = rng.normal(0.0, 1.0, (rows, COLS, 3)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), 4) * 300
    return np.clip(120 + smooth, 0, 255).astype(np.uint8)


def write_run(folder: Path, metres: float) -> Path:
    """A run folder holding a ``metres``-long mosaic in 25 m sections (one at a time)."""
    from sewer_jax import io
    from sewer_jax.geometry import WallGrid

    grid = WallGrid.for_pipe(DIAMETER_MM, rows=round(metres / (np.pi * DIAMETER_MM / COLS
                                                               / 1000.0)), cols=COLS)
    if (folder / "mosaic.json").is_file():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    writer = io.MosaicWriter(folder, grid, DIAMETER_MM,
                             section_rows=io.rows_per_section(grid, SECTION_M))
    for row0, rows in writer.pieces:
        writer.write(_wall_rows(row0, rows))
    writer.finish()
    return folder


def per_pixel_segmenter():
    import jax.numpy as jnp

    from sewer_jax.segment.infer import Segmenter

    weights = np.random.default_rng(0).normal(0, 1, (3, 9)).astype(np.float32)
    # Background favoured: about 3 % of the pixels get another class, in specks and blobs
    # that follow the texture, the clean-up's regions everywhere along the pipe.
    bias = np.array([BACKGROUND_BIAS] + [0.0] * 8, np.float32)
    return Segmenter(lambda x: x @ jnp.asarray(weights) + jnp.asarray(bias))


def segment_whole(run_dir: Path, segmenter, cleanup) -> None:
    """What segment_run did before it streamed: everything as one array."""
    from sewer_jax import io
    from sewer_jax.segment import infer

    mosaic, grid, meta = io.read_mosaic(run_dir)
    labels, confidence = infer.segment_mosaic(segmenter, mosaic)
    labels = cleanup(labels)
    sections = [s["rows"] for s in meta["sections"]] if "sections" in meta else None
    for stem, array in (("labels", labels), ("overlay", infer.overlay(mosaic, labels)),
                        ("confidence", np.round(confidence * 255).astype(np.uint8))):
        io.write_mosaic(run_dir, array, grid, DIAMETER_MM, stem=stem, section_rows=sections)


def peak_rss_mb() -> float:
    """This process's peak resident memory. VmHWM, not ``ru_maxrss``: Linux carries the
    latter across exec, so a child would report its parent's peak (here: the one that wrote
    the mosaics)."""
    try:
        with open("/proc/self/status") as status:
            line = next(line for line in status if line.startswith("VmHWM:"))
        return int(line.split()[1]) / 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(run_dir: str, method: str) -> dict:
    """One method on one stored mosaic, in this process: seconds and peak RSS."""
    from sewer_jax import io
    from sewer_jax.segment import infer
    from sewer_jax.segment.cleanup import OpeningCleanup

    run_dir = Path(run_dir)
    segmenter, cleanup = per_pixel_segmenter(), OpeningCleanup()
    infer.segment_mosaic(segmenter, _wall_rows(0, 600))  # compile outside the timing
    before = peak_rss_mb()
    started = time.perf_counter()
    if method == "streamed":
        infer.segment_run(run_dir, model=segmenter, cleanup=cleanup)
    elif method == "whole":
        segment_whole(run_dir, segmenter, cleanup)
    else:  # the next stage, on those maps: observations and report.html
        from sewer_jax.report.run import report_run
        report_run(run_dir)
    seconds = time.perf_counter() - started
    layout = io.mosaic_layout(run_dir)
    return {"method": method, "rows": layout.grid.rows, "sections": len(layout.files),
            "seconds": seconds, "peak_rss_mb_before": before,
            "peak_rss_mb": peak_rss_mb()}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--metres", type=float, nargs="+", default=[10.0, 50.0, 100.0])
    parser.add_argument("--work-dir", type=Path, help="where the mosaics are kept (default: "
                        "a temporary folder, removed at the end)")
    parser.add_argument("--one", nargs=2, help=argparse.SUPPRESS)  # child: RUN_DIR METHOD
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args(argv)
    if args.one is not None:
        print(json.dumps(measure(*args.one)))
        return {}

    with tempfile.TemporaryDirectory() as scratch:
        work = args.work_dir or Path(scratch)
        runs = []
        for metres in args.metres:
            run_dir = write_run(work / f"mosaic-{metres:g}m", metres)
            for method in METHODS:
                child = [sys.executable, __file__, "--one", str(run_dir), method]
                runs.append({"metres": metres,
                             **json.loads(run_child(child).strip().splitlines()[-1])})
                row = runs[-1]
                print(f"{metres:6g} m {method:>9s}: {row['rows']:7d} rows, "
                      f"{row['sections']} sections, {row['seconds']:7.1f} s, "
                      f"peak {row['peak_rss_mb']:6.0f} MB (before {row['peak_rss_mb_before']:.0f})",
                      flush=True)
    results = {"diameter_mm": DIAMETER_MM, "cols": COLS, "section_m": SECTION_M,
               "model": f"per-pixel linear, 9 classes, background bias {BACKGROUND_BIAS}", "runs": runs}
    write_results(args.json, results)
    return results


if __name__ == "__main__":
    main()
