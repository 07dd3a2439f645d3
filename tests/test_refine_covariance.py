"""Tests of the refined pose's covariance (jaxloc.refine.covariance)."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxloc.geometry import se3_exp, se3_log
from jaxloc.refine.covariance import covariance_from, log_left_jacobian
from jaxloc.warp import residual, residual_and_jacobian, residual_and_mask

from _refine_fixtures import random_problem


def test_covariance_equals_autodiff_left_perturbation_x64():
    """sigma^2 (J^T J)^-1 with J from the analytic chain equals the one with J = jacfwd of
    eps -> residual(log(exp(eps) T)) (the definition)."""
    with jax.enable_x64(True):
        problem = random_problem()
        T = se3_exp(jnp.asarray([0.02, 0.01, -0.03, 0.02, -0.01, 0.03]))
        J = jax.jacfwd(lambda e: residual(se3_log(se3_exp(e) @ T), problem).ravel())(jnp.zeros(6))
        r = residual(se3_log(T), problem).ravel()
        n_valid = int(jnp.sum(residual_and_mask(se3_log(T), problem)[1]))
        H = J.T @ J
        want = jnp.sum(r * r) / (3 * n_valid - 6) * jnp.linalg.inv(H + 1e-9 * jnp.trace(H) / 6
                                                                  * jnp.eye(6))
        r_got, J_got, valid = residual_and_jacobian(se3_log(T), problem)
        got = covariance_from(r_got, J_got, valid, log_left_jacobian(T))
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9,
                                   atol=1e-12 * float(jnp.abs(want).max()))
