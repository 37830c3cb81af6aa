"""The global chain solver: convergence, the structured linear algebra against dense
references, the robust loss, weak pairs and the marginal covariance."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from sewer_jax.tracking.chain import (
    BlockTridiagonalNormalCholesky,
    ChainConfig,
    block_cholesky,
    block_solve,
    chain_gradient,
    chain_residuals,
    closed_form_normal,
    gauged_poses,
    hessian_product,
    make_problem,
    marginal_covariance,
    newton_cg,
    normal_equations,
    pair_residuals,
    solve_chain,
)
from sewer_jax.tracking.residuals import match_residuals
from sewer_jax.tracking.synthetic import perturb, synthetic_chain

K, M, RADIUS = 8, 40, 0.15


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
    return solve_chain(initial, rays_a, rays_b, mask, RADIUS)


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


def dense_normal(dense: np.ndarray) -> np.ndarray:
    """``JᵀJ`` with frame 0's gauge slots (αz, Δtz) as identity rows and columns."""
    h = dense.T @ dense
    for slot in (2, 5):
        h[slot, :] = h[:, slot] = 0.0
        h[slot, slot] = 1.0
    return h


def test_noise_free_chain_converges_to_truth_in_spec_gauge():
    truth, rays_a, rays_b, mask = synthetic_chain(K, M, seed=5, pixel_noise_px=0.0)
    result = solve_chain(perturb(truth, seed=6), rays_a, rays_b, mask, RADIUS)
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
    again = solve_chain(truth, rays_a, rays_b, mask, RADIUS)
    np.testing.assert_allclose(again.poses.t, noisy_result.poses.t, atol=1e-8)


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


def test_closed_form_normal_equations_equal_dense(linearised):
    """The hand-written match Jacobians give the same JᵀJ and Jᵀr as autodiff."""
    dense, r = linearised["dense"], linearised["r"]
    h = dense_normal(dense)
    g = dense.T @ r
    g[[2, 5]] = 0.0
    with jax.enable_x64(True):
        diag, upper, rhs = closed_form_normal(linearised["y"], linearised["problem"],
                                              linearised["residual"])
        solution = block_solve(block_cholesky(diag, upper), rhs)
    for k in range(K):
        np.testing.assert_allclose(np.asarray(diag[k]), h[6 * k:6 * k + 6, 6 * k:6 * k + 6],
                                   rtol=1e-10, atol=1e-8 * np.abs(h).max())
    for k in range(K - 1):
        np.testing.assert_allclose(np.asarray(upper[k]), h[6 * k:6 * k + 6, 6 * k + 6:6 * k + 12],
                                   rtol=1e-10, atol=1e-8 * np.abs(h).max())
    np.testing.assert_allclose(np.asarray(rhs).ravel(), g, rtol=1e-10,
                               atol=1e-9 * np.abs(g).max())
    expected = np.linalg.solve(h, g)
    np.testing.assert_allclose(np.asarray(solution).ravel(), expected, rtol=1e-8,
                               atol=1e-9 * np.abs(expected).max())


def test_both_jacobian_routes_solve_the_same(noisy, noisy_result):
    _, rays_a, rays_b, mask, initial = noisy
    generic = solve_chain(initial, rays_a, rays_b, mask, RADIUS,
                          config=ChainConfig(jacobian="coloured-jvp"))
    np.testing.assert_allclose(np.asarray(generic.poses.t), np.asarray(noisy_result.poses.t),
                               atol=1e-9)
    np.testing.assert_allclose(np.asarray(generic.poses.R), np.asarray(noisy_result.poses.R),
                               atol=1e-9)
    np.testing.assert_allclose(generic.covariance, noisy_result.covariance, rtol=1e-6,
                               atol=1e-14)


def test_rms_and_max_termination_reach_the_same_poses(noisy, noisy_result):
    _, rays_a, rays_b, mask, initial = noisy
    strict = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=ChainConfig(norm="max"))
    assert noisy_result.iterations <= strict.iterations
    np.testing.assert_allclose(np.asarray(strict.poses.t), np.asarray(noisy_result.poses.t),
                               atol=2e-6)
    with pytest.raises(ValueError, match="norm"):
        ChainConfig(norm="l1").validate()


def test_gradient_and_hessian_products_equal_autodiff(linearised):
    """The closed-form gradient and its JVP are ∇f and ∇²f·v of f = ½‖r‖² (gauge slots 0)."""
    y, problem = linearised["y"], linearised["problem"]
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
            diag, upper, rhs = closed_form_normal(y, problem, chain_residuals(y, problem))
            factor = block_cholesky(diag, upper)
            gauss_newton = block_solve(factor, rhs) * jnp.asarray(free.reshape(K, 6), rhs.dtype)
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
    plain = ChainConfig(rounds=1, loss="none", min_inliers=0)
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
    robust = solve_chain(initial, rays_a, rays_b, mask, RADIUS)
    dt, dr = pose_errors(robust.poses, truth)
    clean_dt, clean_dr = pose_errors(noisy_result.poses, truth)
    # Outliers cost a little information (fewer inliers), never the solution.
    assert np.abs(dt - clean_dt).max() < 0.6 and np.abs(dr - clean_dr).max() < 0.25
    assert np.abs(dt).max() < 2.5
    assert 0.6 * 2 * M < robust.inliers[1:-1].min() < 0.9 * 2 * M
    plain = solve_chain(initial, rays_a, rays_b, mask, RADIUS, config=ChainConfig(loss="none", rounds=1))
    plain_dt, _ = pose_errors(plain.poses, truth)
    assert np.abs(plain_dt).max() > 3 * np.abs(dt).max()


@pytest.mark.parametrize("empty_pairs, flagged", [((3,), (3, 4)), ((3, 4), (3, 4, 5))])
def test_pairs_without_matches_are_bridged_and_flagged(noisy, empty_pairs, flagged):
    truth, rays_a, rays_b, mask, initial = noisy
    mask = mask.copy()
    mask[list(empty_pairs)] = False
    result = solve_chain(initial, rays_a, rays_b, mask, RADIUS)
    assert np.all(np.isfinite(result.poses.t)) and np.all(np.isfinite(result.poses.R))
    assert np.all(np.isfinite(result.covariance))
    assert np.flatnonzero(result.weak).tolist() == list(flagged)
    dt, dr = pose_errors(result.poses, truth)
    assert np.abs(dt).max() < 6.0 and np.abs(dr).max() < 1.5
    # The gap shows in the uncertainty: the far side's z and roll lean on the prior only.
    clean = solve_chain(initial, rays_a, rays_b, noisy[3], RADIUS)
    assert np.all(result.sigma[flagged[-1]:, [2, 5]] > 1.5 * clean.sigma[flagged[-1]:, [2, 5]])


def test_a_diverged_round_keeps_the_last_finite_solution(noisy, monkeypatch):
    """Whatever a Gauss-Newton round returns, the chain never hands back NaN poses."""
    from sewer_jax.tracking import chain as chain_module

    _, rays_a, rays_b, mask, initial = noisy
    real = chain_module._gauss_newton
    calls = []

    def diverging(y, problem, config):
        calls.append(1)
        y, steps, ok = real(y, problem, config)
        return (y * jnp.nan if len(calls) == 2 else y), steps, ok
    monkeypatch.setattr(chain_module, "_gauss_newton", diverging)
    result = solve_chain(initial, rays_a, rays_b, mask, RADIUS)
    assert len(calls) == 2 and not result.converged
    assert np.isfinite(np.asarray(result.poses.t)).all() and np.isfinite(result.covariance).all()
