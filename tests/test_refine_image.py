"""Tests of the refinement's image operations (jaxloc.refine.image): blur, pyramid."""

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from jaxloc.geometry import Camera, project
from jaxloc.refine.image import gaussian_blur, half_resolution, pyramid_level
from jaxloc.warp import bilinear_sample

_BLUR_TOL = 1e-6  # float32 separable sums vs scipy's float64 filter, values in [0, 1]


def test_half_resolution_camera_matches_the_averaged_image():
    """A 2x2-averaged image of a linear ramp, read at a point's projection with the halved
    camera, equals the full-resolution ramp at the full-resolution projection (box averaging
    keeps linear images exact at pixel centres; this pins the half-pixel offset)."""
    camera = Camera.create(80.0, 75.0, 47.5, 35.5, 96, 72)
    v, u = np.mgrid[0:72, 0:96].astype(np.float32)
    ramp = np.stack([0.01 * u, 0.02 * v, 0.003 * u + 0.004 * v + 0.1], -1)
    half, cam_half = half_resolution(jnp.asarray(ramp), camera)
    assert half.shape == (36, 48, 3) and (cam_half.width, cam_half.height) == (48, 36)
    rng = np.random.default_rng(0)
    xyz = jnp.asarray(np.c_[rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(1.5, 2.5, 50)],
                      jnp.float32)
    uv_full, _ = project(camera, xyz)
    uv_half, _ = project(cam_half, xyz)
    got, _ = bilinear_sample(half, uv_half)
    want, _ = bilinear_sample(jnp.asarray(ramp), uv_full)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)


@pytest.mark.parametrize("sigma", [0.3, 1.0, 2.5])
def test_gaussian_blur_matches_scipy_gaussian_filter(sigma):
    """The blur is scipy's Gaussian filter with edge replication (mode "nearest") and the
    kernel truncated at 3 sigma: same kernel, same borders, on a random image."""
    rng = np.random.default_rng(0)
    image = rng.random((23, 31, 3)).astype(np.float32)
    want = gaussian_filter(image.astype(np.float64), sigma=(sigma, sigma, 0), mode="nearest",
                           truncate=3.0)
    got = np.asarray(gaussian_blur(jnp.asarray(image), sigma))
    np.testing.assert_allclose(got, want, atol=_BLUR_TOL)
    assert np.abs(got - image).max() > 10 * _BLUR_TOL  # it did blur


def test_gaussian_blur_keeps_a_ramp_and_spreads_an_impulse_as_the_kernel():
    """Closed forms: a symmetric kernel leaves a linear ramp unchanged away from the borders,
    and an impulse comes out as the normalised sampled Gaussian (outer product of 1D ones)."""
    sigma = 1.5
    radius = int(3 * sigma + 0.5)
    v, u = np.mgrid[0:30, 0:40].astype(np.float32)
    ramp = np.stack([0.01 * u, 0.02 * v, 0.003 * u + 0.004 * v + 0.1], -1)
    got = np.asarray(gaussian_blur(jnp.asarray(ramp), sigma))
    inner = (slice(radius, -radius), slice(radius, -radius))
    np.testing.assert_allclose(got[inner], ramp[inner], atol=_BLUR_TOL)
    impulse = np.zeros((21, 21, 1), np.float32)
    impulse[10, 10] = 1.0
    x = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    got = np.asarray(gaussian_blur(jnp.asarray(impulse), sigma))[..., 0]
    want = np.zeros((21, 21))
    want[10 - radius:11 + radius, 10 - radius:11 + radius] = np.outer(k, k)
    np.testing.assert_allclose(got, want, atol=_BLUR_TOL)


def test_gaussian_blur_identity_at_zero_and_needs_channels():
    img = jnp.asarray(np.random.default_rng(1).random((8, 9, 3)), jnp.float32)
    np.testing.assert_array_equal(np.asarray(gaussian_blur(img, 0.0)), np.asarray(img))
    with pytest.raises(Exception):
        gaussian_blur(jnp.zeros((3, 3)), 1.0)  # needs (H, W, C)


def test_pyramid_level_halves_while_the_blur_left_is_wide():
    """sigma 4 at 96x72: two halvings (4 -> 1.98 -> 0.96 px of blur left), so the level is
    24x18 with the camera halved twice; a sigma under the threshold stays at full size."""
    camera = Camera.create(80.0, 75.0, 47.5, 35.5, 96, 72)
    img = jnp.asarray(np.random.default_rng(2).random((72, 96, 3)), jnp.float32)
    level, cam = pyramid_level(img, camera, 4.0)
    assert level.shape == (18, 24, 3) and (cam.width, cam.height) == (24, 18)
    np.testing.assert_allclose(float(cam.fx), 80.0 / 4)
    half, cam_half = half_resolution(*half_resolution(img, camera))
    s = float(np.sqrt((np.sqrt(4.0**2 - 0.25) / 2) ** 2 - 0.25)) / 2
    np.testing.assert_allclose(np.asarray(level), np.asarray(gaussian_blur(half, s)), atol=1e-7)
    level, cam = pyramid_level(img, camera, 1.5)
    assert level.shape == img.shape and (cam.width, cam.height) == (96, 72)
