"""The global chain solver: convergence, the structured linear algebra against dense
references, the robust loss, weak pairs and the marginal covariance."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from sewer_jax.geometry import Pose
from sewer_jax.geometry.cylinder import ray_cylinder, wall_coords, wall_point
from sewer_jax.tracking.chain import (
    _covariance,
    BlockTridiagonalNormalCholesky,
    ChainConfig,
    block_cholesky,
    chain_covariance,
    chain_gradient,
    chain_residuals,
    chain_solve,
    closed_form_normal,
    factor_chain,
    gauged_poses,
    hessian_product,
    make_problem,
    marginal_covariance,
    match_basis,
    newton_cg,
    noise_inflation,
    normal_equations,
    pair_residuals,
    solve_chain,
)
from sewer_jax.tracking.residuals import match_residuals, to_spec_gauge
from sewer_jax.tracking.synthetic import perturb, synthetic_chain

K, M, RADIUS = 8, 40, 0.15
#: the paper's objective: the matches alone (the motion prior off)
# The paper's objective: no motion prior, and no noise calibration (without the prior it only
# scales the covariance; its own tests below): every test of the solver proper shares it.
PLAIN = dataclasses.replace(ChainConfig().without_motion_prior(), calibrate_noise=False)


def pose_errors(result_poses, truth):
    """Per frame: position error (mm, [K, 3]) and rotation error (deg, [K, 3] small angles)."""
    dt = (np.asarray(result_poses.t) - truth.t) * 1000.0
    d = np.einsum("kji,kjl->kil", np.asarray(result_poses.R), truth.R)
    w = np.stack([d[:, 2, 1] - d[:, 1, 2], d[:, 0, 2] - d[:, 2, 0], d[:, 1, 0] - d[:, 0, 1]], 1) / 2
    return dt, np.degrees(w)


@pytest.fixture(scope="module")
def noisy():
    truth, rays_a, rays_b, mask = synthetic_chain(K, M, seed=3, pixel_noise_px=0.3)
    return truth, rays_a, rays_b, mask, perturb(truth, seed=4)


@pytest.fixture(scope="module")
def noisy_result(noisy):
    truth, rays_a, rays_b, mask, initial = noisy
    return solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=PLAIN)


@pytest.fixture(scope="module")
def linearised(noisy):
    """A chain operator at a non-trivial point, its structured state and the dense Jacobian."""
    _, rays_a, rays_b, mask, initial = noisy
    with jax.enable_x64(True):
        problem, _ = make_problem(initial, rays_a, rays_b, mask, RADIUS)
        weights = np.random.default_rng(1).uniform(0.2, 1.0, np.shape(mask)) * mask
        problem = problem._replace(step_weight=jnp.linspace(0.01, 1.0, K - 1),
                                   tikhonov=jnp.asarray(0.05), sqrt_weight=jnp.asarray(weights))
        y = jnp.asarray(np.random.default_rng(0).normal(scale=1e-3, size=(K, 6)))
        fn = lambda v: chain_residuals(v, problem)  # noqa: E731
        residual, linear = jax.linearize(fn, y)
        operator = lx.FunctionLinearOperator(linear, jax.ShapeDtypeStruct(y.shape, y.dtype))
        state = BlockTridiagonalNormalCholesky().init(operator, {})
        flat = lambda v: jnp.concatenate([r.ravel() for r in fn(v)])  # noqa: E731
        dense = np.asarray(jax.jacfwd(flat)(y)).reshape(-1, K * 6)
        r = np.concatenate([np.asarray(x).ravel() for x in residual])
        yield dict(operator=operator, state=state, dense=dense, residual=residual, r=r, y=y,
                   problem=problem)


@pytest.fixture(scope="module")
def smoothed(linearised):
    """The same point with the motion prior on (random robust weights per frame triple)."""
    problem = linearised["problem"]
    with jax.enable_x64(True):
        problem = problem._replace(
            smooth_scale=jnp.asarray(ChainConfig(smooth_lateral_mm=0.05, smooth_tilt_deg=0.02,
                                                 smooth_roll_deg=0.01).smooth_scale()),
            smooth_weight=jnp.asarray(np.random.default_rng(5).uniform(0.3, 1.0, K - 2)))
        y = linearised["y"]
        fn = lambda v: chain_residuals(v, problem)  # noqa: E731
        residual = fn(y)
        flat = lambda v: jnp.concatenate([r.ravel() for r in fn(v)])  # noqa: E731
        dense = np.asarray(jax.jacfwd(flat)(y)).reshape(-1, K * 6)
        r = np.concatenate([np.asarray(x).ravel() for x in residual])
    return dict(dense=dense, residual=residual, r=r, y=y, problem=problem)


def dense_normal(dense: np.ndarray) -> np.ndarray:
    """``JᵀJ`` with frame 0's gauge slots (αz, Δtz) as identity rows and columns."""
    h = dense.T @ dense
    for slot in (2, 5):
        h[slot, :] = h[:, slot] = 0.0
        h[slot, slot] = 1.0
    return h


def test_noise_free_chain_converges_to_truth_in_spec_gauge():
    truth, rays_a, rays_b, mask = synthetic_chain(K, M, seed=5, pixel_noise_px=0.0)
    result = solve_chain(perturb(truth, seed=6), rays_a, rays_b, mask, RADIUS, config=PLAIN)
    dt, dr = pose_errors(result.poses, truth)
    assert np.abs(dt).max() < 1e-3 and np.abs(dr).max() < 1e-5
    assert result.poses.t[0, 2] == pytest.approx(0.0, abs=1e-12)
    assert result.poses.R[0, 1, 0] == pytest.approx(0.0, abs=1e-12)
    assert result.converged and not result.weak.any()


def test_noisy_chain_reaches_its_information_limit(noisy, noisy_result):
    truth = noisy[0]
    dt, dr = pose_errors(noisy_result.poses, truth)
    sigma_mm, sigma_deg = noisy_result.sigma[:, 3:] * 1000.0, np.degrees(noisy_result.sigma[:, :3])
    # The errors are what the data allow (40 matches a pair: ~0.2–0.6 mm, 0.1–0.2° at 1σ,
    # largest at the chain's ends): within 4σ of the reported uncertainty. The floor covers
    # frame 0's gauge-fixed roll, whose small-angle error is not zero when its tilt differs.
    assert np.all(np.abs(dt) <= 4 * sigma_mm + 0.01) and np.all(np.abs(dr) <= 4 * sigma_deg + 0.05)
    assert np.abs(dt[:, :2]).max() < 2.0 and np.abs(dr).max() < 0.6
    assert 0.05 < noisy_result.sigma0_mm < 0.5
    assert np.all(noisy_result.inliers[1:-1] == 2 * M)
    assert np.all(noisy_result.rms_mm < 0.5)
    # From the truth itself it finds the same optimum: the start does not matter.
    _, rays_a, rays_b, mask, _ = noisy
    again = solve_chain(truth, rays_a, rays_b, mask, RADIUS, config=PLAIN)
    np.testing.assert_allclose(again.poses.t, noisy_result.poses.t, atol=1e-8)


def test_sigma0_is_the_noise_of_one_component_along_the_wall():
    """Matches whose second wall point is moved along the wall by white noise of 0.3 mm in
    each of its two directions (around and along the pipe): σ̂ is 0.3 mm and a frame's RMS
    match distance is about √2 · 0.3 mm (a residual has two components, not three)."""
    noise_m = 0.3e-3
    truth, rays_a, rays_b, mask = synthetic_chain(K, M, seed=11, pixel_noise_px=0.0)
    rng = np.random.default_rng(12)
    with jax.enable_x64(True):
        R, t = jnp.asarray(truth.R[1:, None]), jnp.asarray(truth.t[1:, None])
        directions = jnp.einsum("kmij,kmj->kmi", R, jnp.asarray(rays_b))
        hits = t + ray_cylinder(t, directions, RADIUS)[..., None] * directions
        theta, z = wall_coords(hits)
        moved = wall_point(theta + rng.standard_normal(theta.shape) * noise_m / RADIUS,
                           z + rng.standard_normal(z.shape) * noise_m, RADIUS)
        seen = jnp.einsum("kmji,kmj->kmi", R, moved - t)
        noisy_rays_b = np.asarray(seen / jnp.linalg.norm(seen, axis=-1, keepdims=True))
    result = solve_chain(perturb(truth, seed=13), rays_a, noisy_rays_b, mask, RADIUS,
                         config=PLAIN)
    assert abs(result.sigma0_mm / 0.3 - 1.0) < 0.1
    np.testing.assert_allclose(result.rms_mm, np.sqrt(2.0) * 0.3, rtol=0.2)


def test_jacobian_blocks_equal_jacfwd(linearised):
    dense, blocks = linearised["dense"], linearised["state"].blocks
    rows = blocks.JaT.shape[2]
    with jax.enable_x64(True):
        rebuilt = np.zeros_like(dense)
        for k in range(K - 1):
            rebuilt[k * rows:(k + 1) * rows, 6 * k:6 * k + 6] = np.asarray(blocks.JaT[k]).T
            rebuilt[k * rows:(k + 1) * rows, 6 * k + 6:6 * k + 12] = np.asarray(blocks.JbT[k]).T
        offset = (K - 1) * rows
        for k in range(K):
            rebuilt[offset + 6 * k:offset + 6 * k + 6, 6 * k:6 * k + 6] = np.asarray(blocks.DT[k]).T
    np.testing.assert_allclose(rebuilt, dense, rtol=1e-10, atol=1e-9)


def test_block_solve_equals_dense_solve(linearised):
    dense, r = linearised["dense"], linearised["r"]
    h = dense_normal(dense)
    g = dense.T @ r
    g[[2, 5]] = 0.0
    expected = np.linalg.solve(h, g)
    with jax.enable_x64(True):
        solution, _, _ = BlockTridiagonalNormalCholesky().compute(
            linearised["state"], linearised["residual"], {})
    np.testing.assert_allclose(np.asarray(solution).ravel(), expected, rtol=1e-9,
                               atol=1e-9 * np.abs(expected).max())
    # And it is the least-squares solution that lineax.linear_solve would hand optimistix.
    with jax.enable_x64(True):
        via_lineax = lx.linear_solve(linearised["operator"], linearised["residual"],
                                     BlockTridiagonalNormalCholesky()).value
    np.testing.assert_allclose(np.asarray(via_lineax).ravel(), expected, rtol=1e-9,
                               atol=1e-9 * np.abs(expected).max())


def test_chain_residuals_are_the_pair_residuals_of_every_pair(noisy, linearised):
    """The chain's struct-of-arrays residuals are match_residuals, pair by pair, and the
    weighted pair rows hold them coordinate-major."""
    _, rays_a, rays_b, mask, _ = noisy
    y, problem = linearised["y"], linearised["problem"]
    with jax.enable_x64(True):
        chain = np.asarray(pair_residuals(y, problem))                # [3, K−1, M]
        poses = gauged_poses(y, problem.initial)
        for k in range(K - 1):
            real = np.asarray(mask[k], bool)
            expected = match_residuals(poses[k], poses[k + 1], jnp.asarray(rays_a[k], jnp.float64),
                                       jnp.asarray(rays_b[k], jnp.float64), RADIUS)
            np.testing.assert_allclose(chain[:, k, real].T, np.asarray(expected)[real], atol=1e-9)
        weighted = np.asarray(linearised["residual"][0])[:, :-6].reshape(K - 1, 3, -1)
        np.testing.assert_allclose(weighted, np.moveaxis(chain, 0, 1)
                                   * np.asarray(problem.sqrt_weight)[:, None], atol=1e-12)


@pytest.mark.parametrize("point", ["linearised", "smoothed"])
def test_closed_form_normal_equations_equal_dense(point, request):
    """The hand-written match and motion-prior Jacobians give the same JᵀJ (its three block
    diagonals) and Jᵀr as autodiff, and the chain factor solves with it and inverts it."""
    at = request.getfixturevalue(point)
    dense, r = at["dense"], at["r"]
    h = dense_normal(dense)
    g = dense.T @ r
    g[[2, 5]] = 0.0
    with jax.enable_x64(True):
        diag, upper, upper2, rhs = closed_form_normal(at["y"], at["problem"], at["residual"])
        factor = factor_chain(diag, upper, upper2)
        solution = chain_solve(factor, rhs)
        covariance = np.asarray(chain_covariance(factor))
    assert (upper2 is None) == (point == "linearised")
    block = lambda i, j: h[6 * i:6 * i + 6, 6 * j:6 * j + 6]  # noqa: E731
    tol = dict(rtol=1e-10, atol=1e-8 * np.abs(h).max())
    for k in range(K):
        np.testing.assert_allclose(np.asarray(diag[k]), block(k, k), **tol)
    for k in range(K - 1):
        np.testing.assert_allclose(np.asarray(upper[k]), block(k, k + 1), **tol)
    for k in range(K - 2):
        np.testing.assert_allclose(np.zeros((6, 6)) if upper2 is None else np.asarray(upper2[k]),
                                   block(k, k + 2), **tol)
    assert all(not block(i, j).any() for i in range(K) for j in range(i + 3, K))
    np.testing.assert_allclose(np.asarray(rhs).ravel(), g, rtol=1e-10,
                               atol=1e-9 * np.abs(g).max())
    expected = np.linalg.solve(h, g)
    np.testing.assert_allclose(np.asarray(solution).ravel(), expected, rtol=1e-8,
                               atol=1e-9 * np.abs(expected).max())
    inverse = np.linalg.inv(h)
    for k in range(K):
        expected_k = inverse[6 * k:6 * k + 6, 6 * k:6 * k + 6]
        np.testing.assert_allclose(covariance[k], expected_k, rtol=1e-9,
                                   atol=1e-12 * np.abs(expected_k).max())


def test_a_ray_along_the_axis_has_no_derivative_rather_than_nan(noisy):
    """A ray that never meets the wall (along the pipe axis: λ = inf) gets zero Jacobian
    columns in both tangent components; every other match keeps its own."""
    _, rays_a, rays_b, mask, initial = noisy
    with jax.enable_x64(True):
        problem, _ = make_problem(initial, rays_a, rays_b, mask, RADIUS)
        axis_ray = np.asarray(initial.R[0]).T @ np.array([0.0, 0.0, 1.0])  # camera frame
        missing = problem._replace(rays_a=problem.rays_a.at[:, 0, 0].set(axis_ray))
        y = jnp.zeros((K, 6))
        before, after = (match_basis(y, p)[0][0] for p in (problem, missing))
    for old_column, new_column in zip(before.columns, after.columns):
        for old, new in zip(old_column, new_column):
            if new is None:  # exactly 0 for every match (and so for both)
                assert old is None
                continue
            new, old = np.asarray(new), np.asarray(old)
            assert np.all(np.isfinite(new)) and new[0, 0] == 0.0
            np.testing.assert_array_equal(new.ravel()[1:], old.ravel()[1:])
    assert all(np.asarray(a)[0, 0] == 0.0 for a in after.around)


@pytest.mark.parametrize("count", [2, 3, 7, 8])
def test_paired_factor_solves_any_block_pentadiagonal_chain(count):
    """Frames taken two at a time, an odd chain padded: the solve and the marginal
    covariance equal the dense ones for short, odd and even chains."""
    rng = np.random.default_rng(count)
    n = 6 * count
    band = np.abs(np.subtract.outer(np.arange(n) // 6, np.arange(n) // 6)) <= 2
    a = rng.normal(size=(n, n)) * band
    h = a @ a.T * band + n * np.eye(n)
    def blocks(off):  # the off-th block diagonal, [count − off, 6, 6]
        found = [h[6 * k:6 * k + 6, 6 * (k + off):6 * (k + off) + 6] for k in range(count - off)]
        return np.stack(found) if found else np.zeros((0, 6, 6))
    rhs = rng.normal(size=(count, 6))
    with jax.enable_x64(True):
        factor = factor_chain(*(jnp.asarray(blocks(off)) for off in (0, 1, 2)))
        solution = np.asarray(chain_solve(factor, jnp.asarray(rhs)))
        covariance = np.asarray(chain_covariance(factor))
    np.testing.assert_allclose(solution.ravel(), np.linalg.solve(h, rhs.ravel()), rtol=1e-10)
    inverse = np.linalg.inv(h)
    expected = np.stack([inverse[6 * k:6 * k + 6, 6 * k:6 * k + 6] for k in range(count)])
    np.testing.assert_allclose(covariance, expected, rtol=1e-10, atol=1e-14)


def test_both_jacobian_routes_solve_the_same(noisy, noisy_result):
    _, rays_a, rays_b, mask, initial = noisy
    closed = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=PLAIN)
    generic = solve_chain(initial, rays_a, rays_b, mask, RADIUS,
                          config=dataclasses.replace(PLAIN, jacobian="coloured-jvp"))
    np.testing.assert_allclose(np.asarray(generic.poses.t), np.asarray(closed.poses.t),
                               atol=1e-9)
    np.testing.assert_allclose(np.asarray(generic.poses.R), np.asarray(closed.poses.R),
                               atol=1e-9)
    np.testing.assert_allclose(generic.covariance, closed.covariance, rtol=1e-6, atol=1e-14)


def test_rms_and_max_termination_reach_the_same_poses(noisy, noisy_result):
    _, rays_a, rays_b, mask, initial = noisy
    strict = solve_chain(initial, rays_a, rays_b, mask, RADIUS,
                         config=dataclasses.replace(PLAIN, norm="max"))
    assert noisy_result.iterations <= strict.iterations
    np.testing.assert_allclose(np.asarray(strict.poses.t), np.asarray(noisy_result.poses.t),
                               atol=2e-6)
    with pytest.raises(ValueError, match="norm"):
        ChainConfig(norm="l1").validate()


@pytest.mark.parametrize("point", ["linearised", "smoothed"])
def test_gradient_and_hessian_products_equal_autodiff(point, request):
    """The closed-form gradient and its JVP are ∇f and ∇²f·v of f = ½‖r‖² (gauge slots 0),
    with and without the motion prior."""
    at = request.getfixturevalue(point)
    y, problem = at["y"], at["problem"]
    free = np.ones((K, 6))
    free[0, [2, 5]] = 0.0
    v = np.random.default_rng(2).normal(size=(K, 6)) * free
    with jax.enable_x64(True):
        cost = lambda z: 0.5 * sum(jnp.sum(r ** 2) for r in chain_residuals(z, problem))  # noqa: E731
        autodiff = jax.jit(lambda z, u: jax.jvp(jax.grad(cost), (z,), (u,)))
        ours = jax.jit(lambda z, u: (chain_gradient(z, problem), hessian_product(z, problem, u)))
        gradient, product = (np.asarray(x) * free for x in autodiff(y, jnp.asarray(v)))
        closed_gradient, closed_product = ours(y, jnp.asarray(v))
        np.testing.assert_allclose(np.asarray(closed_gradient), gradient,
                                   rtol=1e-10, atol=1e-10 * np.abs(gradient).max())
        np.testing.assert_allclose(np.asarray(closed_product), product,
                                   rtol=1e-10, atol=1e-10 * np.abs(product).max())


def test_newton_cg_approaches_the_exact_newton_step(linearised):
    """Preconditioned CG from the Gauss–Newton step towards ∇²f⁻¹∇f: closer with every
    iteration, exact (to rounding) with as many iterations as unknowns."""
    y, problem = linearised["y"], linearised["problem"]
    free = np.ones(K * 6, bool)
    free[[2, 5]] = False
    with jax.enable_x64(True):
        cost = lambda z: 0.5 * sum(jnp.sum(r ** 2) for r in chain_residuals(z, problem))  # noqa: E731
        hessian = np.asarray(jax.jit(jax.hessian(cost))(y)).reshape(K * 6, K * 6)[np.ix_(free, free)]

        @jax.jit
        def refined(iterations):
            diag, upper, upper2, rhs = closed_form_normal(y, problem, chain_residuals(y, problem))
            factor = factor_chain(diag, upper, upper2)
            gauss_newton = chain_solve(factor, rhs) * jnp.asarray(free.reshape(K, 6), rhs.dtype)
            return newton_cg(y, problem, factor, rhs, gauss_newton, iterations), rhs

        exact = np.linalg.solve(hessian, np.asarray(refined(0)[1]).ravel()[free])
        errors = [np.abs(np.asarray(refined(n)[0]).ravel()[free] - exact).max() for n in (0, 2, K * 6)]
    assert errors[0] > 1e-3 * np.abs(exact).max()  # the second-order term matters here
    assert errors[1] < 0.5 * errors[0]
    assert errors[2] < 1e-8 * np.abs(exact).max()


def test_newton_cg_converges_a_chain_where_gauss_newton_crawls():
    """600 frames, 20 noisy matches a pair: Gauss–Newton alone stops at max_steps, still
    creeping along the chain's weak drift; finished with steps refined towards the Newton
    step it converges, in a few more, to a lower cost."""
    truth, rays_a, rays_b, mask = synthetic_chain(600, 20, seed=0, pixel_noise_px=2.0)
    initial = perturb(truth, seed=1)
    plain = dataclasses.replace(PLAIN, rounds=1, loss="none", min_inliers=0)
    crawl = solve_chain(initial, rays_a, rays_b, mask, RADIUS,
                        config=dataclasses.replace(plain, newton_iterations=0))
    newton = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=plain)
    assert not crawl.converged and crawl.iterations == plain.max_steps
    assert newton.converged and newton.iterations - plain.max_steps < plain.max_steps // 2
    assert newton.cost < crawl.cost - 1e-3


def test_marginal_covariance_equals_dense_inverse(linearised):
    inverse = np.linalg.inv(dense_normal(linearised["dense"]))
    with jax.enable_x64(True):
        blocks = linearised["state"].blocks
        sigma = np.asarray(marginal_covariance(block_cholesky(*normal_equations(blocks))))
    for k in range(K):
        expected = inverse[6 * k:6 * k + 6, 6 * k:6 * k + 6]
        np.testing.assert_allclose(sigma[k], expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())


def test_outliers_are_handled_by_the_robust_loss(noisy, noisy_result):
    truth, _, _, _, initial = noisy
    _, rays_a, rays_b, mask = synthetic_chain(K, M, seed=3, pixel_noise_px=0.3, outlier_fraction=0.2)
    robust = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=PLAIN)
    dt, dr = pose_errors(robust.poses, truth)
    clean_dt, clean_dr = pose_errors(noisy_result.poses, truth)
    # Outliers cost a little information (fewer inliers), never the solution.
    assert np.abs(dt - clean_dt).max() < 0.6 and np.abs(dr - clean_dr).max() < 0.25
    assert np.abs(dt).max() < 2.5
    assert 0.6 * 2 * M < robust.inliers[1:-1].min() < 0.9 * 2 * M
    plain = solve_chain(initial, rays_a, rays_b, mask, RADIUS,
                        config=dataclasses.replace(PLAIN, loss="none", rounds=1))
    plain_dt, _ = pose_errors(plain.poses, truth)
    assert np.abs(plain_dt).max() > 3 * np.abs(dt).max()


@pytest.mark.parametrize("empty_pairs, flagged", [((3,), (3, 4)), ((3, 4), (3, 4, 5))])
def test_pairs_without_matches_are_bridged_and_flagged(noisy, empty_pairs, flagged):
    truth, rays_a, rays_b, mask, initial = noisy
    mask = mask.copy()
    mask[list(empty_pairs)] = False
    result = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=PLAIN)
    assert np.all(np.isfinite(result.poses.t)) and np.all(np.isfinite(result.poses.R))
    assert np.all(np.isfinite(result.covariance))
    assert np.flatnonzero(result.weak).tolist() == list(flagged)
    dt, dr = pose_errors(result.poses, truth)
    assert np.abs(dt).max() < 6.0 and np.abs(dr).max() < 1.5
    # The gap shows in the uncertainty: the far side's z and roll lean on the prior only.
    clean = solve_chain(initial, rays_a, rays_b, noisy[3], RADIUS, config=PLAIN)
    assert np.all(result.sigma[flagged[-1]:, [2, 5]] > 1.5 * clean.sigma[flagged[-1]:, [2, 5]])
    # As far as the odometer's guess may be off (bridge_sigma_mm), not as exact as the
    # weak pair's prior would be as a measurement (it had said 0.3 mm).
    beyond_mm = result.sigma[flagged[-1]:, 5] * 1000.0
    assert np.all(beyond_mm > 0.95 * np.sqrt(len(empty_pairs)) * PLAIN.bridge_sigma_mm)
    assert np.all(result.sigma[1:flagged[0], 5] < 1.5 * clean.sigma[1:flagged[0], 5])


def test_a_chain_without_any_match_reports_the_odometers_uncertainty(noisy):
    """No match anywhere (every frame dark): the poses are the start's, and their
    uncertainty grows along the chain like a random walk of bridged steps (it had been 0)."""
    _, rays_a, rays_b, mask, initial = noisy
    result = solve_chain(initial, rays_a, rays_b, np.zeros_like(mask), RADIUS, config=PLAIN)
    steps = [np.linalg.norm(np.diff(np.asarray(p.t), axis=0), axis=1)
             for p in (result.poses, initial)]
    np.testing.assert_allclose(*steps, atol=1e-9)  # the start's path, in the SPEC gauge
    along_mm = result.sigma[:, 5] * 1000.0
    assert along_mm[0] < 1e-9 and result.weak.all()
    np.testing.assert_allclose(along_mm[1:] / np.sqrt(np.arange(1, K)),
                               PLAIN.bridge_sigma_mm, rtol=0.05)


def test_a_still_pair_holds_its_frames_together(noisy):
    """Frame 3 stored twice (the robot stood): the pair between the copies has no matches
    and says nothing of where they are, but with ``still`` the two copies keep one pose,
    located by the pairs before and after, as exact as the chain's other frames."""
    truth, rays_a, rays_b, mask, initial = noisy
    frames = [0, 1, 2, 3, 3] + list(range(4, K - 1))  # K frames again: nothing recompiles
    pairs = [0, 1, 2, 0] + list(range(3, K - 2))      # pair 3 is the still one, emptied

    def take(pose):
        return Pose(np.asarray(pose.R)[frames], np.asarray(pose.t)[frames])
    still = np.arange(K - 1) == 3
    empty = mask[pairs] & ~still[:, None]
    result = solve_chain(take(initial), rays_a[pairs], rays_b[pairs], empty, RADIUS,
                         config=PLAIN, still=still)
    dt, dr = pose_errors(result.poses, take(truth))
    clean_dt, clean_dr = pose_errors(solve_chain(initial, rays_a, rays_b, mask, RADIUS,
                                                 config=PLAIN).poses, truth)
    t, R = np.asarray(result.poses.t), np.asarray(result.poses.R)
    assert np.abs(t[4] - t[3]).max() * 1000 < 0.01
    assert np.degrees(np.abs(R[4] - R[3]).max()) < 0.005
    assert not result.weak.any()  # the empty still pair is held, not bridged
    assert np.abs(dt).max() < 2 * np.abs(clean_dt).max() + 0.1
    assert np.abs(dr).max() < 2 * np.abs(clean_dr).max() + 0.01
    with pytest.raises(ValueError, match="still of shape"):
        solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=PLAIN, still=still[:-1])


def test_early_rounds_stop_sooner_and_the_last_one_lands_in_the_same_place(monkeypatch):
    """The rounds before the last only set the next round's weights: at ten times the
    tolerance they take fewer steps, and the last round, at full tolerance, ends where
    solving every round to full tolerance ends (15 % outliers, so the weights matter)."""
    from sewer_jax.tracking import chain as chain_module

    truth, rays_a, rays_b, mask = synthetic_chain(K, M, seed=3, pixel_noise_px=0.3,
                                                  outlier_fraction=0.15)
    initial = perturb(truth, seed=4)
    real = chain_module._gauss_newton
    steps = []

    def counted(*args, **options):
        y, taken, ok, normal = real(*args, **options)
        steps.append((options.get("final", True), int(taken)))
        return y, taken, ok, normal
    monkeypatch.setattr(chain_module, "_gauss_newton", counted)
    results, early_steps = [], []
    for factor in (1.0, 10.0):
        steps.clear()
        results.append(solve_chain(initial, rays_a, rays_b, mask, RADIUS,
                                   config=dataclasses.replace(PLAIN, early_tolerance=factor)))
        assert [final for final, _ in steps] == [False] * (PLAIN.rounds - 1) + [True]
        early_steps.append(sum(taken for final, taken in steps if not final))
    full, early = results
    assert early.converged and early_steps[1] < early_steps[0], early_steps  # measured 21, 26
    np.testing.assert_allclose(np.asarray(early.poses.t), np.asarray(full.poses.t), atol=1e-6)
    with pytest.raises(ValueError, match="early_tolerance"):
        dataclasses.replace(PLAIN, early_tolerance=0.5).validate()


def test_sums_and_blocks_taken_from_where_they_were_computed_change_nothing(noisy):
    """The noise calibration's pair sums serve the round's first Gauss–Newton step, and the
    solve's last JᵀJ (a weak pair's prior swapped for the bridge) the covariance: the same
    steps, poses and covariance as computing each again."""
    from sewer_jax.tracking import chain as chain_module

    _, rays_a, rays_b, mask, initial = noisy
    mask = mask.copy()
    mask[3, 2:] = False  # a weak pair: bridged in the covariance
    config = ChainConfig()
    with jax.enable_x64(True):
        problem, weights = make_problem(initial, rays_a, rays_b, mask, RADIUS)
        problem = problem._replace(
            tikhonov=jnp.asarray(config.tikhonov_weight),
            smooth_scale=jnp.asarray(config.smooth_scale()), smooth_weight=jnp.ones(K - 2))
        y = jnp.zeros((K, 6))
        reweighted, sums = chain_module._reweight(y, problem, weights,
                                                  jnp.asarray(config.scales_mm()[0]), config)
        shared = chain_module._gauss_newton(y, reweighted, config, start_sums=sums)
        again = chain_module._gauss_newton(y, reweighted, config)
        assert sums is not None and int(shared[1]) == int(again[1])
        np.testing.assert_allclose(np.asarray(shared[0]), np.asarray(again[0]), atol=1e-12)
        finished = [chain_module._finish(shared[0], reweighted, weights, config, normal)
                    for normal in (shared[3], None)]
    assert np.asarray(finished[0]["weak"]).any()
    np.testing.assert_allclose(np.asarray(finished[0]["covariance"]),
                               np.asarray(finished[1]["covariance"]), rtol=1e-9,
                               atol=1e-12 * np.abs(np.asarray(finished[1]["covariance"])).max())


def test_a_diverged_round_keeps_the_last_finite_solution(noisy, monkeypatch):
    """Whatever a Gauss-Newton round returns, the chain never hands back NaN poses: a round
    that diverges leaves the one before it."""
    from sewer_jax.tracking import chain as chain_module

    _, rays_a, rays_b, mask, initial = noisy
    real = chain_module._gauss_newton
    calls = []

    first_round = []

    def diverging(y, problem, config, **options):
        calls.append(1)
        y, steps, ok, normal = real(y, problem, config, **options)
        if len(calls) == 1:
            first_round.append(to_spec_gauge(gauged_poses(y, problem.initial)))
        return (y * jnp.nan if len(calls) == 2 else y), steps, ok, normal
    monkeypatch.setattr(chain_module, "_gauss_newton", diverging)
    result = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=PLAIN)
    assert len(calls) == 2 and not result.converged
    assert np.isfinite(np.asarray(result.poses.t)).all() and np.isfinite(result.covariance).all()
    np.testing.assert_allclose(np.asarray(result.poses.t), np.asarray(first_round[0].t),
                               atol=1e-12)
    assert np.abs(np.asarray(result.poses.t) - initial.t).max() > 1e-4  # not the start


def test_motion_prior_averages_frame_noise_and_lets_jolts_go():
    """A robot drive with jolts (sudden 2–3 mm sideways kicks), 100 matches a pair with 2 px
    of noise: the default (robust) motion prior brings the lateral error down, the worst
    frame's most; the same prior without its robust loss bends the path through the jolts
    and is worse than none."""
    truth, rays_a, rays_b, mask = synthetic_chain(40, 100, seed=1, pixel_noise_px=2.0)
    second = np.hypot(*np.diff(truth.t[:, :2] * 1000.0, 2, axis=0).T)
    assert second.max() > 10 * np.median(second)  # the drive has a jolt
    initial = perturb(truth, seed=10)

    def errors(config):
        poses = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=config).poses
        lateral = np.hypot(*((np.asarray(poses.t) - truth.t)[:, :2] * 1000.0).T)
        return np.median(lateral), lateral.max()

    plain, smooth = errors(PLAIN), errors(ChainConfig())
    stiff = errors(ChainConfig(smooth_outlier_sigma=1e3))
    assert smooth[0] < 0.8 * plain[0] and smooth[1] < 0.5 * plain[1]
    assert stiff[0] > 1.5 * smooth[0] and stiff[0] > plain[0]


def test_noise_calibration_sees_matches_that_overstate_their_information():
    """Every match reported four times over (perfectly correlated errors in groups of four):
    the residual noise is the same, but the matches claim four times the information. The
    two pairs of each frame then disagree four times more than their covariances allow, so
    λ ≈ 4 against ≈ 1 for the matches once each; the calibrated posterior is (nearly) the
    one of the matches once each, the uncalibrated one is not; the covariance grows by λ and,
    with the prior off, the poses do not move."""
    truth, rays_a, rays_b, mask = synthetic_chain(40, 25, seed=1, pixel_noise_px=0.5)
    initial = perturb(truth, seed=10)
    uncalibrated = dataclasses.replace(ChainConfig(), calibrate_noise=False)

    def solve(arrays, config, times=4):  # [39, 100] as the jolty drive's: nothing recompiles
        pad = [(0, 0), (0, 100 - times * 25), (0, 0)]
        rays = [np.pad(np.concatenate([a] * times, axis=1), pad[:a.ndim]) for a in arrays]
        return solve_chain(initial, *rays, RADIUS, config=config)

    data = (rays_a, rays_b, mask)
    once, once_calibrated = solve(data, uncalibrated, 1), solve(data, ChainConfig(), 1)
    assert 1.0 <= once_calibrated.noise_inflation < 1.5
    calibrated, plain = solve(data, ChainConfig()), solve(data, uncalibrated)
    assert 2.5 < calibrated.noise_inflation < 6.0 and plain.noise_inflation == 1.0
    off_calibrated = np.abs(calibrated.poses.t - once.poses.t).max()
    assert off_calibrated < 0.5 * np.abs(plain.poses.t - once.poses.t).max()
    np.testing.assert_allclose(calibrated.covariance[1:, 3, 3], once.covariance[1:, 3, 3],
                               rtol=0.5)
    prior_off = [solve(data, c.without_motion_prior()) for c in (ChainConfig(), uncalibrated)]
    np.testing.assert_allclose(prior_off[0].poses.t, prior_off[1].poses.t, atol=1e-12)
    # (atol: the gauge slots' rounding, 1e-17 of the largest entry, spread by the re-gauging)
    np.testing.assert_allclose(prior_off[0].covariance,
                               prior_off[0].noise_inflation * prior_off[1].covariance,
                               rtol=1e-9, atol=1e-12 * np.abs(prior_off[1].covariance).max())


def test_noise_inflation_is_at_least_one_and_needs_enough_frames():
    chi2 = jnp.asarray([8.0, 9.0, 10.0, 0.5, 7.0, 6.0, 50.0])
    valid = jnp.asarray([True] * 5 + [False] * 2)
    assert float(noise_inflation(chi2, valid)) == pytest.approx(8.0 / 3.356694)
    assert float(noise_inflation(chi2, jnp.asarray([True] * 4 + [False] * 3))) == 1.0
    assert float(noise_inflation(chi2 / 10.0, jnp.ones(7, bool))) == 1.0
    assert float(noise_inflation(jnp.full(7, jnp.nan), jnp.ones(7, bool))) == 1.0


def test_motion_prior_needs_the_closed_form_route():
    with pytest.raises(ValueError, match="closed-form"):
        ChainConfig(smooth_tilt_deg=0.02, jacobian="coloured-jvp").validate()
    with pytest.raises(ValueError, match="negative"):
        ChainConfig(smooth_lateral_mm=-1.0).validate()
    assert ChainConfig().smoothed and not PLAIN.smoothed
    np.testing.assert_allclose(dataclasses.replace(PLAIN, smooth_tilt_deg=0.5).smooth_scale(),
                               [0, 0, 2, 2, 0])


def test_a_degenerate_normal_matrix_still_gets_a_finite_covariance():
    """Grazing rays make JᵀJ conditioned beyond 10¹⁶ and rounding leaves it a slightly
    negative eigenvalue: the covariance is taken with a relative ridge instead of NaN. A
    positive definite one is the plain block-Cholesky covariance, untouched."""
    rng = np.random.default_rng(5)
    v = rng.normal(size=6)
    lifted = 1e14 * np.outer(v, v) - 1e-3 * np.eye(6)  # the rounding's negative eigenvalue
    upper = jnp.asarray(rng.normal(size=(1, 6, 6)))
    with jax.enable_x64(True):
        plain = np.asarray(chain_covariance(factor_chain(jnp.asarray(np.stack([lifted] * 2)),
                                                         upper)))
        guarded = np.asarray(_covariance(jnp.asarray(np.stack([lifted] * 2)), upper, None))
        a = rng.normal(size=(12, 12))
        h = a @ a.T + 12 * np.eye(12)
        diag = jnp.asarray(np.stack([h[:6, :6], h[6:, 6:]]))
        well = jnp.asarray(h[None, :6, 6:])
        untouched = np.asarray(_covariance(diag, well, None))
        expected = np.asarray(chain_covariance(factor_chain(diag, well)))
    assert not np.isfinite(plain).all() and np.isfinite(guarded).all()
    np.testing.assert_array_equal(untouched, expected)


def test_a_chain_of_failed_pairs_from_an_axis_start_stays_finite():
    # Every pair failed: the start is the odometer's line (R = I exactly), and nearly every
    # slot is padding; padded rays must meet the wall from such a camera too.
    count, slots = 3, 6
    initial = Pose(np.broadcast_to(np.eye(3), (count, 3, 3)).copy(),
                   np.array([[0.0, 0.0, 0.05 * k] for k in range(count)]))
    rays = np.broadcast_to([0.6, 0.0, 0.8], (count - 1, slots, 3)).copy()
    mask = np.zeros((count - 1, slots), bool)
    mask[:, :2] = True  # a rejected pair's few matches
    result = solve_chain(initial, rays, rays, mask, RADIUS)
    assert np.isfinite(np.asarray(result.poses.t)).all()
    assert np.isfinite(result.sigma).all() and np.isfinite(result.cost)
    assert result.weak.all()
