"""Tests of the robust losses (jaxloc.refine.robust) against their closed forms and autodiff."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.geometry import Camera
from jaxloc.refine import RefineConfig
from jaxloc.refine.robust import lsq_residual, robust_residual, robust_rho, robust_weight
from jaxloc.warp import WarpProblem, residual

from _refine_fixtures import random_problem


@pytest.mark.parametrize("loss", ["cauchy", "huber", "geman_mcclure"])
def test_robust_residual_squared_norm_is_the_robust_cost(loss):
    """One least-squares solve minimises sum rho(|r_i|^2): the scaled rows' squared norms equal
    rho in closed form (Cauchy k^2 log(1 + e^2/k^2); Huber e^2 inside k, 2 k e - k^2 beyond;
    Geman-McClure e^2 / (1 + e^2/k^2)), across the small-residual series branch and large
    residuals."""
    rng = np.random.default_rng(0)
    k = 0.05
    e = np.r_[1e-4, 1e-3, 0.01, 0.049, 0.051, 0.2, 1.0]           # residual norms
    direction = rng.normal(size=(len(e), 3))
    r = direction / np.linalg.norm(direction, axis=1, keepdims=True) * e[:, None]
    # a constant query image of 0 and rendered colours -r give the residual rows r at delta = 0
    camera = Camera.create(50.0, 50.0, 15.5, 15.5, 32, 32)
    xyz = np.c_[np.zeros((len(e), 2)), np.ones(len(e))]            # all at the image centre
    problem = WarpProblem(jnp.zeros((32, 32, 3)), camera, jnp.asarray(xyz, jnp.float32),
                          jnp.asarray(-r, jnp.float32), jnp.ones(len(e), jnp.float32))
    config = RefineConfig(robust_loss=loss)
    out = np.asarray(robust_residual(jnp.zeros(6), (problem, jnp.float32(k)), config), np.float64)
    if loss == "cauchy":
        rho = k * k * np.log1p(e**2 / k**2)
    elif loss == "geman_mcclure":
        rho = e**2 / (1 + e**2 / k**2)
    else:
        rho = np.where(e <= k, e**2, 2 * k * e - k * k)
    np.testing.assert_allclose(np.sum(out**2, -1), rho, rtol=2e-5)
    np.testing.assert_allclose(out / np.linalg.norm(out, axis=1, keepdims=True),
                               r / e[:, None], atol=1e-5)             # direction kept


@pytest.mark.parametrize("loss", ["none", "huber", "cauchy", "geman_mcclure"])
def test_robust_rho_and_weight_derived_from_s2_match_closed_forms_x64(loss):
    """rho (acceptance cost) and its weight d rho / d(e^2) (covariance) both derive from
    _robust_s2; they equal each loss's closed form across the series branch and both sides of
    the scale."""
    with jax.enable_x64(True):
        config = RefineConfig(robust_loss=loss)
        k = config.robust_scale
        e2 = np.r_[1e-10, 1e-6, 1e-4, 0.9 * k * k, 1.1 * k * k, 1e-3, 0.01, 0.5]
        e, x = np.sqrt(e2), e2 / k**2
        rho = {"none": e2, "huber": np.where(e <= k, e2, 2 * k * e - k * k),
               "cauchy": k * k * np.log1p(x), "geman_mcclure": e2 / (1 + x)}[loss]
        weight = {"none": np.ones_like(e2), "huber": np.minimum(1.0, k / e),
                  "cauchy": 1 / (1 + x), "geman_mcclure": 1 / (1 + x) ** 2}[loss]
        np.testing.assert_allclose(np.asarray(robust_rho(jnp.asarray(e2), config)), rho,
                                   rtol=1e-12)
        np.testing.assert_allclose(np.asarray(robust_weight(jnp.asarray(e2), config, k)),
                                   weight, rtol=1e-12)


@pytest.mark.parametrize("loss", ["cauchy", "huber", "geman_mcclure", "none"])
def test_solver_jacobian_matches_autodiff_x64(loss):
    """The least-squares residual's custom JVP (analytic robust chain) against jax.jacfwd of
    the plain-autodiff robust residual, at two robust scales (small- and large-x branches)."""
    with jax.enable_x64(True):
        problem = random_problem()
        config = RefineConfig(robust_loss=loss)
        delta = jnp.asarray([0.01, -0.02, 0.015, 0.01, 0.005, -0.01])
        for k in ((None,) if loss == "none" else (0.05, 0.3)):
            kk = None if k is None else jnp.asarray(k)
            if kk is None:
                ref = jax.jacfwd(lambda d: residual(d, problem).T)(delta)
            else:
                ref = jax.jacfwd(lambda d: robust_residual(d, (problem, kk), config).T)(delta)
            got = jax.jacfwd(lambda d: lsq_residual(d, (problem, kk), config))(delta)
            np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-12)
            assert float(jnp.abs(ref).max()) > 0.1
