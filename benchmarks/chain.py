"""Benchmark the global chain solver (optimistix Gauss-Newton with the block-tridiagonal
normal-equation solver) against scipy.optimize.least_squares (trf, jac_sparsity from the
chain structure, the same jitted residuals), on synthetic chains with 200 matches a pair.

Both minimise the same plain least-squares objective (one round, no robust loss), so the
comparison is per iteration and per solve. scipy is timed for K ≤ 1000 only (it takes
minutes beyond). Peak RSS is the process's high-water mark after each case (it only grows).
"""

from __future__ import annotations

import argparse
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize
import scipy.sparse

from common import write_results  # the script's folder is on sys.path when run as a script

from sewer_jax.tracking.chain import ChainConfig, chain_residuals, make_problem, solve_chain
from sewer_jax.tracking.synthetic import perturb, synthetic_chain

MATCHES = 200
RADIUS = 0.15
SCIPY_MAX_FRAMES = 1000
PLAIN = ChainConfig(rounds=1, loss="none", min_inliers=0)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def time_jax(initial, rays_a, rays_b, mask, config: ChainConfig) -> dict:
    """Warm (compiled) solve time; ms per GN iteration = solve time / iterations."""
    solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=config)  # compile
    start = time.perf_counter()
    result = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=config)
    total = (time.perf_counter() - start) * 1000.0
    return {"solve_ms": total, "iterations": result.iterations,
            "ms_per_iteration": total / max(result.iterations, 1), "cost": result.cost}


def chain_sparsity(count: int, rows_per_pair: int) -> scipy.sparse.csr_matrix:
    """Which unknowns (6K − 2: frame 0 without αz, Δtz) each residual depends on."""
    pattern = scipy.sparse.lil_matrix(((count - 1) * rows_per_pair + 6 * count, 6 * count), dtype=bool)
    for k in range(count - 1):
        pattern[k * rows_per_pair:(k + 1) * rows_per_pair, 6 * k:6 * k + 12] = True
    offset = (count - 1) * rows_per_pair
    for k in range(count):
        pattern[offset + 6 * k:offset + 6 * k + 6, 6 * k:6 * k + 6] = True
    return pattern.tocsr()[:, np.r_[0, 1, 3, 4, 6:6 * count]]


def time_scipy(initial, rays_a, rays_b, mask) -> dict:
    count = len(initial.t)
    with jax.enable_x64(True):
        problem, _ = make_problem(initial, rays_a, rays_b, mask, RADIUS)
        problem = problem._replace(step_weight=jnp.full(count - 1, PLAIN.step_prior_weight),
                                   tikhonov=jnp.asarray(PLAIN.tikhonov_weight))
        free = np.r_[0, 1, 3, 4, 6:6 * count]

        @jax.jit
        def flat(x):
            y = jnp.zeros(6 * count, x.dtype).at[free].set(x).reshape(count, 6)
            return jnp.concatenate([r.ravel() for r in chain_residuals(y, problem)])

        fun = lambda x: np.asarray(flat(jnp.asarray(x)))  # noqa: E731
        x0 = np.zeros(len(free))
        fun(x0)
        rows = (flat(x0).shape[0] - 6 * count) // (count - 1)
        sparsity = chain_sparsity(count, rows)
        start = time.perf_counter()
        out = scipy.optimize.least_squares(fun, x0, jac_sparsity=sparsity, method="trf",
                                           x_scale="jac")
        total = (time.perf_counter() - start) * 1000.0
    return {"solve_ms": total, "iterations": int(out.njev),
            "ms_per_iteration": total / max(int(out.njev), 1), "cost": float(out.cost)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, nargs="*", default=[100, 1000, 5000])
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--no-scipy", action="store_true")
    args = parser.parse_args(argv)
    rows = []
    for count in args.frames:
        truth, rays_a, rays_b, mask = synthetic_chain(count, MATCHES, seed=0, pixel_noise_px=0.5)
        initial = perturb(truth, seed=1)
        row = {"frames": count, "matches_per_pair": MATCHES,
               "jax_plain": time_jax(initial, rays_a, rays_b, mask, PLAIN),
               "jax_robust_default": time_jax(initial, rays_a, rays_b, mask, ChainConfig())}
        row["rss_after_jax_mb"] = peak_rss_mb()
        if not args.no_scipy and count <= SCIPY_MAX_FRAMES:
            row["scipy_trf"] = time_scipy(initial, rays_a, rays_b, mask)
            row["rss_after_scipy_mb"] = peak_rss_mb()
        rows.append(row)
        print_row(row)
    write_results(args.json, {"benchmark": "chain", "results": rows})


def print_row(row: dict) -> None:
    def cell(key):
        r = row.get(key)
        return "—" if r is None else f"{r['ms_per_iteration']:9.1f} ms/it {r['solve_ms']:9.0f} ms ({r['iterations']} it)"
    print(f"K={row['frames']:5d}  jax GN plain: {cell('jax_plain')} | jax robust (4 rounds): "
          f"{cell('jax_robust_default')} | scipy trf: {cell('scipy_trf')} | peak RSS "
          f"{max(row['rss_after_jax_mb'], row.get('rss_after_scipy_mb', 0)):.0f} MB", flush=True)


if __name__ == "__main__":
    main()
