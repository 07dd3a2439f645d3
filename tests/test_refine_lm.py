"""Tests of the reduced Gauss-Newton problem given to optimistix (jaxloc.refine.lm)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from jaxloc.refine import RefineConfig
from jaxloc.refine.lm import ReducedResidual, metric, reduced_terms, termination_norm
from jaxloc.refine.robust import lsq_residual, robust_residual_and_jacobian
from jaxloc.refine.solve import solve
from jaxloc.warp import residual_and_jacobian

from _refine_fixtures import random_problem


def test_reduced_residual_has_the_cost_and_gauss_newton_model_of_the_full_one_x64():
    """The 7 residuals optimistix minimises, f = [L^-1 J^T r, s] with Jacobian [L^T; 0]: for
    any step, |f + [L^T step; 0]|^2 equals |r + J step|^2 of the 3n robust residuals (same
    cost at step 0, same gradient, same Gauss-Newton matrix), to the Cholesky's relative
    jitter of 1e-7."""
    with jax.enable_x64(True):
        problem = random_problem()
        config = RefineConfig()
        delta = jnp.asarray([0.01, -0.02, 0.015, 0.01, 0.005, -0.01])
        k = jnp.asarray(0.05)
        r, J = robust_residual_and_jacobian(delta, problem, k, config)
        reduced, L = reduced_terms(delta, problem, k, config)
        f = np.r_[np.asarray(reduced.whitened_gradient), float(reduced.remainder)]
        M = np.asarray(J).reshape(6, -1)
        np.testing.assert_allclose(np.asarray(L @ L.T), M @ M.T,
                                   atol=1e-6 * np.abs(M @ M.T).max())
        rng = np.random.default_rng(0)
        for step in [np.zeros(6)] + [rng.normal(size=6) * 0.01 for _ in range(3)]:
            want = np.sum((np.asarray(r).ravel() + step @ M) ** 2)
            got = np.sum((f + np.r_[np.asarray(L).T @ step, 0.0]) ** 2)
            np.testing.assert_allclose(got, want, rtol=1e-7)


def test_reduced_lm_takes_the_steps_of_the_full_residual_lm_x64():
    """optimistix LM on the reduced residual and on the 3n robust residuals, both in the
    whitened tangent y = W delta and run for the same fixed number of steps (tolerances 0):
    the same iterates to 1e-8 (rejected steps and damping included)."""
    with jax.enable_x64(True):
        problem = random_problem(n=600)
        config = dataclasses.replace(RefineConfig(), rtol=0.0, atol=0.0)
        k = jnp.asarray(0.1)
        start = jnp.asarray([0.02, -0.01, 0.01, 0.01, -0.01, 0.005])
        _, J0, valid0 = residual_and_jacobian(start, problem)
        W = metric(J0, valid0)

        def full_residual(y, args):
            delta = jax.scipy.linalg.solve_triangular(W, y, lower=False)
            return lsq_residual(delta, args, config)

        moved = []
        for steps in (1, 4, 8, 12):
            got, ok, n = solve(problem, start, config, steps, k)
            full = optx.least_squares(full_residual, optx.LevenbergMarquardt(rtol=0.0, atol=0.0),
                                      W @ start, args=(problem, k), max_steps=steps,
                                      throw=False)
            want = jax.scipy.linalg.solve_triangular(W, full.value, lower=False)
            assert bool(ok) and int(n) == steps
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-8)
            moved.append(float(jnp.max(jnp.abs(got - start))))
        assert moved[-1] > 1e-4  # the comparison covers accepted steps, not only the start


def test_metric_measures_rms_residual_change_x64():
    """|W s|^2 = |J s|^2 / (3 n_valid): the termination test's step size is the RMS change
    of the valid residuals to first order."""
    with jax.enable_x64(True):
        problem = random_problem()
        r, J, valid = residual_and_jacobian(jnp.zeros(6), problem)
        W = metric(J, valid)
        step = jnp.asarray([1e-3, 2e-3, -1e-3, 1e-3, 0.0, -2e-3])
        want = float(jnp.sum(jnp.tensordot(step, J, 1) ** 2) / (3 * jnp.sum(valid)))
        np.testing.assert_allclose(float(jnp.sum((W @ step) ** 2)), want, rtol=1e-6)
        assert np.allclose(np.tril(np.asarray(W), -1), 0)


def test_termination_norm_measures_the_step_rms_and_the_residual_remainder():
    """On a step (an array) the RMS of its entries; on a ReducedResidual only |remainder|
    (the whitened gradient does not count), whatever the shapes."""
    step = jnp.asarray([3.0, -4.0, 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(float(termination_norm(step)), 5.0 / np.sqrt(6.0), rtol=1e-6)
    f = ReducedResidual(jnp.full(6, 100.0), jnp.asarray(-0.5))
    np.testing.assert_allclose(float(termination_norm(f)), 0.5)
