"""What every benchmark script shares: timing, the machine report and the JSON file."""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Callable


def timed(fn: Callable[[], object], repeat: int) -> float:
    """Median wall time of ``fn()`` in ms over ``repeat`` runs (after one warm-up)."""
    fn()
    samples = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - start) * 1000.0)
    return statistics.median(samples)


def machine() -> dict:
    """CPU, cores and library versions, recorded with every result."""
    import cv2
    import jax
    import numpy as np

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": sys.version.split()[0],
            "jax": jax.__version__, "jax_backend": jax.default_backend(),
            "opencv": cv2.__version__, "numpy": np.__version__,
            "opencv_threads": cv2.getNumThreads(),
            "openblas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "default")}


def run_child(command: list[str], env: dict | None = None) -> str:
    """A child process's stdout; if it fails, an error that carries its stderr."""
    import subprocess

    done = subprocess.run(command, env=env, text=True, capture_output=True)
    if done.returncode:
        raise RuntimeError(f"{' '.join(command)} failed:\n{done.stderr}")
    return done.stdout


def in_fresh_process(module: str, function: str, args: tuple, *, fast_cpu_kernels: bool) -> dict:
    """``module.function(*args)`` (a benchmark script's function returning a JSON-able dict)
    in a fresh Python process: XLA reads its flags once per process, so comparing kernel
    options needs one process each. ``fast_cpu_kernels`` opts into
    :func:`sewer_jax.segment.use_fast_cpu_kernels` there."""
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
            f"import json, {module}; "
            + ("from sewer_jax.segment import use_fast_cpu_kernels; use_fast_cpu_kernels(); "
               if fast_cpu_kernels else "")
            + f"print(json.dumps({module}.{function}(*{args!r})))")
    out = run_child([sys.executable, "-c", code], env)
    return json.loads(out.strip().splitlines()[-1])


def write_results(path: Path | None, results: dict) -> None:
    """Write ``results`` (plus the machine) as JSON to ``path``, if one is given, atomically:
    an interrupted run leaves the last complete file."""
    if path is None:
        return
    from sewer_jax.io import atomic_write_text

    document = json.dumps({**results, "machine": machine()}, indent=2) + "\n"
    atomic_write_text(path, document)
