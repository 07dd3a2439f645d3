"""Tests of the refined pose's covariance (jaxloc.refine.covariance)."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxloc.geometry import se3_exp, se3_log
from jaxloc.refine.covariance import block_ids, covariance_from, log_left_jacobian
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


def _linear_trials(noise_fn, trials: int = 150, n: int = 2048, seed: int = 0):
    """Linear least squares r(x) = A x - y with y = A x_true + noise: the empirical covariance
    of the estimate over ``trials`` noise draws, and the i.i.d. and block-sandwich estimates
    (mean over the draws) from :func:`covariance_from` at each draw's optimum."""
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.uniform(0, 640, n), rng.uniform(0, 480, n)], -1)
    # Jacobians alike within a block (neighbouring pixels see the same image gradients), as
    # in an image: only then does noise shared by a block add up in the estimate
    _, block = np.unique(np.asarray(block_ids(jnp.asarray(uv))), return_inverse=True)
    A = rng.normal(size=(6, 3, block.max() + 1))[..., block] + 0.5 * rng.normal(size=(6, 3, n))
    A_mat = A.reshape(6, -1).T                           # (3n, 6)
    est, iid, sand = [], [], []
    with jax.enable_x64(True):
        for t in range(trials):
            noise = noise_fn(rng, uv)                   # (3, n)
            x_hat = np.linalg.lstsq(A_mat, noise.ravel(), rcond=None)[0]   # x_true = 0
            r = (A_mat @ x_hat - noise.ravel()).reshape(3, n)
            args = (jnp.asarray(r), jnp.asarray(A), jnp.ones(n, bool), jnp.eye(6))
            iid.append(np.asarray(covariance_from(*args)))
            sand.append(np.asarray(covariance_from(*args, uv_pixels=jnp.asarray(uv))))
            est.append(x_hat)
    return np.cov(np.array(est).T), np.mean(iid, 0), np.mean(sand, 0)


def test_sandwich_matches_iid_on_independent_noise():
    """Independent pixel noise: the block sandwich, the i.i.d. estimate and the empirical
    covariance of the least-squares estimate agree (the sandwich is E[M] = sigma^2 H)."""
    emp, iid, sand = _linear_trials(lambda rng, uv: 0.05 * rng.normal(size=(3, len(uv))))
    for got in (iid, sand):
        ratio = np.trace(got) / np.trace(emp)
        assert 0.75 < ratio < 1.33, ratio


def test_sandwich_inflates_on_block_correlated_noise():
    """Noise shared by the pixels of each 32 px block (a map error moving neighbours together):
    the i.i.d. estimate is far too small, the block sandwich matches the empirical covariance."""
    def correlated(rng, uv):
        _, block = np.unique(np.asarray(block_ids(jnp.asarray(uv))), return_inverse=True)
        shared = rng.normal(size=(3, block.max() + 1))[:, block]
        return 0.05 * shared + 0.01 * rng.normal(size=(3, len(uv)))

    emp, iid, sand = _linear_trials(correlated)
    assert np.trace(iid) / np.trace(emp) < 0.3
    ratio = np.trace(sand) / np.trace(emp)
    assert 0.6 < ratio < 1.5, ratio
