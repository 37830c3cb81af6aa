"""Benchmark the global chain solver (optimistix Gauss-Newton with the block-tridiagonal
normal-equation solver) against scipy.optimize.least_squares (trf, jac_sparsity from the
chain structure, the same jitted residuals), on synthetic chains with 200 matches a pair.

Both minimise the same plain least-squares objective (one round, no robust loss), so the
comparison is per iteration and per solve. Side by side: plain Gauss–Newton
(``ChainGaussNewton`` with closed-form Jacobians, no Newton–CG refinement: the per-iteration
number), the default (the same, but a solve that does not converge within ``max_steps`` is
finished by steps refined towards the exact Newton step: long chains), the robust default
(4 reweighting rounds, with the motion prior and the noise calibration), the same without
the calibration and without the prior, the generic route (``optx.GaussNewton`` + the lineax
block solver, Jacobian blocks from 12 coloured JVPs), optimistix's default Gauss-Newton
(lineax's AutoLinearSolver: a dense QR, K ≤ 100 only: ~29 GB at K = 1000) and scipy
(above K = 1000 its whole solve would take hours, so only its first 5 function evaluations
run: its time per iteration, ``capped`` in the results). Peak RSS is the process's high-water mark after each case.

    python benchmarks/chain.py [--frames K ...] [--out FILE] [--json] [--no-scipy]
                               [--scipy-max-nfev N] [--repeat R]

Times are the median of ``--repeat`` warm runs, except for the generic route and the dense
QR, one warm run each (they are slow); the fastest run is reported beside the median
(``best_*``): on a shared machine the median swings by 1.5× from one run to the next, the
best run much less. SciPy runs with OpenBLAS on one thread (unless
``OPENBLAS_NUM_THREADS`` says otherwise): its LSMR iterations work on vectors of 10⁴–10⁶
elements, which OpenBLAS splits over threads that fight for the two cores whenever anything
else runs (K = 100 took 17.5 s against 6.0 s on one thread under load; 3.6 s against 3.5 s
at a load of 2). ``--scipy-max-nfev`` caps SciPy's
iterations (it needs 151 and 15 minutes at K = 1000): its time per iteration is then
measured on the capped run and its solve time is not a converged one.

``--json`` prints, as the last line, one JSON object for the last K with at least
``ms_per_iteration`` and ``scipy_ms_per_iteration`` (null with ``--no-scipy``;
``scipy_capped`` says whether SciPy's solve was cut short).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before NumPy loads OpenBLAS (docstring)

import argparse
import dataclasses
import json
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import scipy.optimize
import scipy.sparse

from common import write_results  # the script's folder is on sys.path when run as a script

from sewer_jax.tracking.chain import ChainConfig, chain_residuals, make_problem, solve_chain
from sewer_jax.tracking.synthetic import perturb, synthetic_chain

MATCHES = 200
RADIUS = 0.15
SCIPY_MAX_FRAMES = 1000  # above it SciPy's whole solve takes hours: its iterations are timed
SCIPY_CAPPED_NFEV = 5    # (a few function evaluations, ``capped`` in the results)
DENSE_MAX_FRAMES = 100
# SciPy's objective: the matches alone, one plain round (no robust loss, no motion prior)
NEWTON = ChainConfig(rounds=1, loss="none", min_inliers=0).without_motion_prior()
PLAIN = dataclasses.replace(NEWTON, newton_iterations=0)
GENERIC = dataclasses.replace(PLAIN, jacobian="coloured-jvp")
# the robust default without its motion prior: what the prior costs
ROBUST_NO_PRIOR = ChainConfig().without_motion_prior()
# ... and without the noise calibration (its χ² of each frame's two pairs): what that costs
ROBUST_UNCALIBRATED = ChainConfig(calibrate_noise=False)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def time_jax(initial, rays_a, rays_b, mask, config: ChainConfig, repeat: int) -> dict:
    """Warm (compiled) solve time, the median of ``repeat`` runs; ms per iteration = solve
    time / iterations (so the set-up and the closing covariance count against it)."""
    solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=config)  # compile
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        result = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=config)
        times.append((time.perf_counter() - start) * 1000.0)
    total = float(np.median(times))
    iterations = max(result.iterations, 1)
    return {"solve_ms": total, "iterations": result.iterations, "converged": result.converged,
            "ms_per_iteration": total / iterations, "best_solve_ms": float(np.min(times)),
            "best_ms_per_iteration": float(np.min(times)) / iterations, "cost": result.cost}


def chain_sparsity(count: int, rows_per_pair: int) -> scipy.sparse.csr_matrix:
    """Which unknowns (6K − 2: frame 0 without αz, Δtz) each residual depends on."""
    pattern = scipy.sparse.lil_matrix(((count - 1) * rows_per_pair + 6 * count, 6 * count), dtype=bool)
    for k in range(count - 1):
        pattern[k * rows_per_pair:(k + 1) * rows_per_pair, 6 * k:6 * k + 12] = True
    offset = (count - 1) * rows_per_pair
    for k in range(count):
        pattern[offset + 6 * k:offset + 6 * k + 6, 6 * k:6 * k + 6] = True
    return pattern.tocsr()[:, np.r_[0, 1, 3, 4, 6:6 * count]]


def _flat_problem(initial, rays_a, rays_b, mask):
    """The plain objective as a function of the 6K − 2 free unknowns → one residual vector."""
    count = len(initial.t)
    problem, _ = make_problem(initial, rays_a, rays_b, mask, RADIUS)
    problem = problem._replace(step_weight=jnp.full(count - 1, PLAIN.step_prior_weight),
                               tikhonov=jnp.asarray(PLAIN.tikhonov_weight))
    free = np.r_[0, 1, 3, 4, 6:6 * count]

    def flat(x):
        y = jnp.zeros(6 * count, x.dtype).at[jnp.asarray(free)].set(x).reshape(count, 6)
        return jnp.concatenate([r.ravel() for r in chain_residuals(y, problem)])
    return flat, len(free)


def time_optx_dense(initial, rays_a, rays_b, mask) -> dict:
    """optimistix's Gauss-Newton as it comes (dense QR of the materialised Jacobian)."""
    with jax.enable_x64(True):
        flat, unknowns = _flat_problem(initial, rays_a, rays_b, mask)
        solver = optx.GaussNewton(rtol=PLAIN.rtol, atol=PLAIN.atol)
        @jax.jit
        def solve(x0):
            sol = optx.least_squares(lambda x, _: flat(x), solver, x0,
                                     max_steps=PLAIN.max_steps, throw=False)
            return sol.value, sol.stats["num_steps"]

        x0 = jnp.zeros(unknowns)
        jax.block_until_ready(solve(x0))
        start = time.perf_counter()
        value, steps = jax.block_until_ready(solve(x0))
        total = (time.perf_counter() - start) * 1000.0
        steps = int(steps)
        cost = float(0.5 * jnp.sum(flat(value) ** 2))
    return {"solve_ms": total, "iterations": steps, "ms_per_iteration": total / max(steps, 1),
            "cost": cost}


def time_scipy(initial, rays_a, rays_b, mask, max_nfev: int | None) -> dict:
    count = len(initial.t)
    with jax.enable_x64(True):
        flat, unknowns = _flat_problem(initial, rays_a, rays_b, mask)
        flat = jax.jit(flat)

        fun = lambda x: np.asarray(flat(jnp.asarray(x)))  # noqa: E731
        x0 = np.zeros(unknowns)
        fun(x0)
        rows = (flat(x0).shape[0] - 6 * count) // (count - 1)
        sparsity = chain_sparsity(count, rows)
        start = time.perf_counter()
        out = scipy.optimize.least_squares(fun, x0, jac_sparsity=sparsity, method="trf",
                                           x_scale="jac", max_nfev=max_nfev)
        total = (time.perf_counter() - start) * 1000.0
    return {"solve_ms": total, "iterations": int(out.njev), "converged": bool(out.status > 0),
            "ms_per_iteration": total / max(int(out.njev), 1), "cost": float(out.cost)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, nargs="+", default=[100, 1000, 5000])
    parser.add_argument("--out", type=Path, default=None, help="write all results as JSON here")
    parser.add_argument("--json", action="store_true",
                        help="print the last K's numbers as one JSON object (last line)")
    parser.add_argument("--no-scipy", action="store_true")
    parser.add_argument("--scipy-max-nfev", type=int, default=None,
                        help="cap SciPy's function evaluations (its per-iteration time only)")
    parser.add_argument("--repeat", type=int, default=3, help="warm runs per case (median)")
    args = parser.parse_args(argv)
    rows = []
    for count in args.frames:
        truth, rays_a, rays_b, mask = synthetic_chain(count, MATCHES, seed=0, pixel_noise_px=0.5)
        initial = perturb(truth, seed=1)
        row = {"frames": count, "matches_per_pair": MATCHES,
               "jax_plain": time_jax(initial, rays_a, rays_b, mask, PLAIN, args.repeat),
               "jax_newton": time_jax(initial, rays_a, rays_b, mask, NEWTON, args.repeat),
               "jax_generic": time_jax(initial, rays_a, rays_b, mask, GENERIC, 1),
               "jax_robust_default": time_jax(initial, rays_a, rays_b, mask, ChainConfig(),
                                              args.repeat),
               "jax_robust_uncalibrated": time_jax(initial, rays_a, rays_b, mask,
                                                   ROBUST_UNCALIBRATED, args.repeat),
               "jax_robust_no_prior": time_jax(initial, rays_a, rays_b, mask, ROBUST_NO_PRIOR,
                                               args.repeat)}
        row["rss_after_jax_mb"] = peak_rss_mb()
        if count <= DENSE_MAX_FRAMES:
            row["optx_dense_qr"] = time_optx_dense(initial, rays_a, rays_b, mask)
        if not args.no_scipy:
            capped = count > SCIPY_MAX_FRAMES and args.scipy_max_nfev is None
            row["scipy_trf"] = time_scipy(initial, rays_a, rays_b, mask,
                                          SCIPY_CAPPED_NFEV if capped else args.scipy_max_nfev)
            row["scipy_trf"]["capped"] = capped or args.scipy_max_nfev is not None
            row["rss_after_scipy_mb"] = peak_rss_mb()
        rows.append(row)
        print_row(row)
    write_results(args.out, {"benchmark": "chain", "results": rows})
    if args.json:
        last = rows[-1]
        print(json.dumps({
            "frames": last["frames"], "matches_per_pair": MATCHES,
            "ms_per_iteration": last["jax_plain"]["ms_per_iteration"],
            "best_ms_per_iteration": last["jax_plain"]["best_ms_per_iteration"],
            "solve_ms": last["jax_plain"]["solve_ms"],
            "converged": last["jax_plain"]["converged"],
            "newton_solve_ms": last["jax_newton"]["solve_ms"],
            "newton_iterations": last["jax_newton"]["iterations"],
            "newton_converged": last["jax_newton"]["converged"],
            "generic_ms_per_iteration": last["jax_generic"]["ms_per_iteration"],
            "scipy_ms_per_iteration": last.get("scipy_trf", {}).get("ms_per_iteration"),
            "scipy_solve_ms": last.get("scipy_trf", {}).get("solve_ms"),
            "scipy_converged": last.get("scipy_trf", {}).get("converged"),
            "scipy_capped": last.get("scipy_trf", {}).get("capped"),
            "optx_dense_ms_per_iteration": last.get("optx_dense_qr", {}).get("ms_per_iteration"),
            "peak_rss_mb": peak_rss_mb()}))


def print_row(row: dict) -> None:
    def cell(key):
        r = row.get(key)
        if r is None:
            return "—"
        done = "" if r.get("converged", True) else ", not converged"
        best = r.get("best_ms_per_iteration")
        best = "" if best is None else f", best {best:.1f} ms/it"
        return (f"{r['ms_per_iteration']:9.1f} ms/it {r['solve_ms']:9.0f} ms ({r['iterations']} "
                f"it{done}{best})")
    print(f"K={row['frames']:5d}  jax GN plain: {cell('jax_plain')} | with Newton-CG: "
          f"{cell('jax_newton')} | generic (JVP blocks): "
          f"{cell('jax_generic')} | jax robust (4 rounds): {cell('jax_robust_default')} | "
          f"without the noise calibration: {cell('jax_robust_uncalibrated')} | "
          f"without the motion prior: {cell('jax_robust_no_prior')} | "
          f"optx dense QR: {cell('optx_dense_qr')} | scipy trf: {cell('scipy_trf')} | peak RSS "
          f"{max(row['rss_after_jax_mb'], row.get('rss_after_scipy_mb', 0)):.0f} MB", flush=True)


if __name__ == "__main__":
    main()
