"""Tests of the warping residual (Eq. 10-11) and the bilinear lookup."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy.ndimage import map_coordinates

from jaxloc import textured_planes
from jaxloc.geometry import Camera, se3_exp
from jaxloc.refine.image import gaussian_blur
from jaxloc.warp import (WarpProblem, bilinear_sample, first_pixels, make_problem, residual,
                         residual_and_jacobian, residual_and_mask)

_SAMPLE_TOL = 1e-5      # float32 bilinear vs scipy's order-1 spline
_FD_JAC_RTOL = 1e-6     # x64 forward-mode Jacobian vs central differences
_SELF_WARP_TOL = 1e-5   # float32 unproject -> project round trip moves a pixel by ~1e-5 px
_ANALYTIC_JAC_ATOL = 1e-12  # x64 closed-form chain vs forward-mode autodiff (same maths)


def _camera():
    return Camera.create(80.0, 80.0, 47.5, 35.5, 96, 72)


def test_bilinear_matches_scipy_and_masks_outside():
    rng = np.random.default_rng(0)
    image = rng.random((20, 30, 3)).astype(np.float32)
    uv = np.stack([rng.uniform(-2, 31, 500), rng.uniform(-2, 21, 500)], -1).astype(np.float32)
    values, inside = bilinear_sample(jnp.asarray(image), jnp.asarray(uv))
    want_inside = (uv[:, 0] >= 0) & (uv[:, 0] <= 29) & (uv[:, 1] >= 0) & (uv[:, 1] <= 19)
    np.testing.assert_array_equal(np.asarray(inside), want_inside)
    ref = np.stack([map_coordinates(image[..., c], [uv[:, 1], uv[:, 0]], order=1) for c in range(3)], -1)
    np.testing.assert_allclose(np.asarray(values)[want_inside], ref[want_inside], atol=_SAMPLE_TOL)
    assert np.all(np.isfinite(np.asarray(values)))


def test_bilinear_gradient_matches_finite_differences():
    with jax.enable_x64(True):
        rng = np.random.default_rng(1)
        image = jnp.asarray(rng.random((12, 14, 2)))
        uv = jnp.asarray(np.stack([rng.uniform(0.2, 12.8, 50), rng.uniform(0.2, 10.8, 50)], -1))
        f = lambda x: jnp.sum(bilinear_sample(image, x)[0] * jnp.arange(1.0, 3.0))
        g = jax.grad(f)(uv)
        eps = 1e-7
        fd = np.zeros_like(np.asarray(uv))
        for i in range(2):
            e = jnp.zeros_like(uv).at[:, i].set(eps)
            fd[:, i] = [(f(uv.at[k].add(e[k])) - f(uv.at[k].add(-e[k]))) / (2 * eps) for k in range(50)]
        np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5, atol=1e-6)


def _self_warp_problem(num_pixels=600, seed=0):
    camera = _camera()
    planes = textured_planes.textured_box(texture_size=64)
    T_world_cam = np.asarray(se3_exp(jnp.array([0.05, -0.02, 0.1, 0.02, -0.03, 0.01])))
    query, _ = textured_planes.render_image(planes, camera, T_world_cam)
    rng = np.random.default_rng(seed)
    uv = np.stack([rng.integers(4, 92, num_pixels), rng.integers(4, 68, num_pixels)], -1)
    uv = jnp.asarray(uv, jnp.float32)
    rgb, depth = textured_planes.render(planes, camera, jnp.asarray(T_world_cam, jnp.float32), uv)
    return make_problem(jnp.asarray(query), camera, uv, rgb, depth, (depth >= 0.01).astype(jnp.float32))


def test_identity_self_warp_has_zero_residual():
    problem = _self_warp_problem()
    r, valid = residual_and_mask(jnp.zeros(6), problem)
    assert int(valid.sum()) == 600
    assert float(jnp.abs(r).max()) < _SELF_WARP_TOL


def test_residual_jacobian_matches_finite_differences_x64():
    with jax.enable_x64(True):
        rng = np.random.default_rng(2)
        camera = _camera()
        image = gaussian_blur(jnp.asarray(rng.random((72, 96, 3))), 2.0)
        uv = jnp.asarray(np.stack([rng.uniform(20, 76, 200), rng.uniform(15, 57, 200)], -1))
        depth = jnp.asarray(rng.uniform(1.0, 3.0, 200))
        problem = make_problem(image, camera, uv, jnp.asarray(rng.random((200, 3))), depth,
                               jnp.ones(200))
        delta = jnp.asarray([0.01, -0.02, 0.015, 0.01, 0.005, -0.01])
        f = lambda d: residual(d, problem).ravel()
        J = jax.jacfwd(f)(delta)
        eps = 1e-7
        fd = jnp.stack([(f(delta.at[i].add(eps)) - f(delta.at[i].add(-eps))) / (2 * eps)
                        for i in range(6)], -1)
        # a pixel whose warp crosses a texel boundary within +-eps has a kinked derivative
        err = np.linalg.norm(np.asarray(J - fd), axis=1)
        assert np.mean(err > 1e-4 * np.abs(np.asarray(J)).max()) < 0.02
        ok = err <= 1e-4 * np.abs(np.asarray(J)).max()
        np.testing.assert_allclose(np.asarray(J)[ok], np.asarray(fd)[ok], rtol=_FD_JAC_RTOL * 1e3,
                                   atol=1e-6)


def test_pixels_warped_outside_are_masked_not_dropped():
    problem = _self_warp_problem()
    big = jnp.array([3.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # 3 m sideways: most points leave the image
    r, valid = residual_and_mask(big, problem)
    assert r.shape == (600, 3) and valid.shape == (600,)
    assert int(valid.sum()) < 600
    assert float(jnp.abs(r[~valid]).max()) == 0.0
    assert np.all(np.isfinite(np.asarray(residual(big, problem))))


def test_bilinear_reads_the_last_row_and_column():
    """The two-window texel read at the far border (u0 = W-2, v0 = H-2, weight 1 on the last
    texel) and at texel centres returns the image exactly."""
    image = jnp.arange(4 * 5 * 2, dtype=jnp.float32).reshape(4, 5, 2)
    uv = jnp.asarray([[4.0, 3.0], [0.0, 0.0], [4.0, 0.0], [0.0, 3.0], [2.0, 1.0]])
    values, inside = bilinear_sample(image, uv)
    want = np.asarray(image)[[3, 0, 0, 3, 1], [4, 0, 4, 0, 2]]
    np.testing.assert_array_equal(np.asarray(values), want)
    assert bool(jnp.all(inside))
    assert isinstance(make_problem(image[..., :1].repeat(3, -1), _camera(), jnp.zeros((1, 2)),
                                   jnp.zeros((1, 3)), jnp.ones(1), jnp.ones(1)), WarpProblem)


def test_analytic_jacobian_matches_autodiff_x64():
    """residual_and_jacobian (channel-first) against jax.jacfwd of the residual, at a nonzero
    delta, with pixels warped outside the image and unequal weights (some zero)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(5)
        camera = _camera()
        image = gaussian_blur(jnp.asarray(rng.random((72, 96, 3))), 2.0)
        n = 300
        uv = jnp.asarray(np.stack([rng.uniform(-5, 100, n), rng.uniform(10, 62, n)], -1))
        weight = jnp.asarray((rng.random(n) > 0.1) * rng.uniform(0.5, 2.0, n))
        problem = make_problem(image, camera, uv, jnp.asarray(rng.random((n, 3))),
                               jnp.asarray(rng.uniform(1.0, 3.0, n)), weight)
        delta = jnp.asarray([0.01, -0.02, 0.015, 0.01, 0.005, -0.01])
        r, J, valid = residual_and_jacobian(delta, problem)
        np.testing.assert_array_equal(np.asarray(valid),
                                      np.asarray(residual_and_mask(delta, problem)[1]))
        J_ref = jax.jacfwd(residual)(delta, problem)                  # (n, 3, 6)
        np.testing.assert_allclose(np.asarray(r), np.asarray(residual(delta, problem)).T,
                                   atol=1e-14)
        np.testing.assert_allclose(np.asarray(J), np.asarray(J_ref).transpose(2, 1, 0),
                                   atol=_ANALYTIC_JAC_ATOL)
        assert float(jnp.abs(J).max()) > 0.1  # a real test, not all-masked zeros


def test_first_pixels_is_the_problem_on_a_prefix():
    problem = _self_warp_problem(num_pixels=50)
    sub = first_pixels(problem, 20)
    delta = jnp.asarray([0.01, 0.0, -0.01, 0.005, 0.0, 0.01])
    r, valid = residual_and_mask(delta, problem)
    r_sub, valid_sub = residual_and_mask(delta, sub)
    np.testing.assert_array_equal(np.asarray(r_sub), np.asarray(r)[:20])
    np.testing.assert_array_equal(np.asarray(valid_sub), np.asarray(valid)[:20])
