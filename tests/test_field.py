"""Radiance field (PointNeRF aggregation) and the points' colour model: shapes, finiteness,
empty samples, closed-form patch reads and plane crossings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.configs import FieldConfig
from jaxloc.field import (PointField, idw_weights, plane_shift, point_colours,
                          positional_encoding)
from jaxloc.pointcloud import pack_bits


def _field_inputs(R=5, S=6, K=4, F=8, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(R, S, 3)).astype(np.float32)
    d = rng.normal(size=(R, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p = x[:, :, None] + 0.01 * rng.normal(size=(R, S, K, 3)).astype(np.float32)
    f = rng.normal(size=(R, S, K, F)).astype(np.float32)
    gamma = rng.uniform(0.1, 1, (R, S, K)).astype(np.float32)
    c = rng.uniform(0.1, 0.9, (R, S, K, 3)).astype(np.float32)
    valid = rng.uniform(size=(R, S, K)) > 0.3
    valid[0] = False  # ray 0 meets no point
    x, d, p, f, gamma, c, valid = (jnp.asarray(a) for a in (x, d, p, f, gamma, c, valid))
    w = idw_weights(x[:, :, None] - p, gamma, valid)
    return [x, d, p, f, w, c, valid], gamma


@pytest.mark.parametrize("residual", [True, False])
def test_field_shapes_finite_and_empty(residual):
    cfg = FieldConfig(feature_dim=8, width=16, colour_residual=residual)
    field = PointField(cfg, radius=0.04, sigma_scale=50.0)
    args, _ = _field_inputs()
    params = field.init(jax.random.PRNGKey(0), *args)
    sigma, rgb = field.apply(params, *args)
    assert sigma.shape == (5, 6) and rgb.shape == (5, 6, 3)
    assert np.all(np.isfinite(sigma)) and np.all(np.isfinite(rgb))
    assert np.all(np.asarray(sigma) >= 0) and np.all((np.asarray(rgb) >= 0) & (np.asarray(rgb) <= 1))
    np.testing.assert_array_equal(np.asarray(sigma[0]), 0.0)   # no neighbours -> no density
    np.testing.assert_array_equal(np.asarray(rgb[0]), 0.0)


def test_residual_colour_starts_at_inverse_distance_weighted_colour():
    cfg = FieldConfig(feature_dim=8, width=16, colour_residual=True)
    field = PointField(cfg, radius=0.04, sigma_scale=50.0)
    (x, d, p, f, w_idw, c, valid), gamma = _field_inputs()
    params = field.init(jax.random.PRNGKey(0), x, d, p, f, w_idw, c, valid)
    _, rgb = field.apply(params, x, d, p, f, w_idw, c, valid)
    dist = np.linalg.norm(np.asarray(x)[:, :, None] - np.asarray(p), axis=-1)
    w = np.where(valid, gamma / np.maximum(dist, 1e-4), 0)
    ok = w.sum(-1) > 0
    want = (w[..., None] * np.asarray(c)).sum(-2) / np.where(ok, w.sum(-1), 1)[..., None]
    np.testing.assert_allclose(np.asarray(rgb)[ok], want[ok], atol=1e-5)


def test_positional_encoding():
    x = jnp.asarray([[0.25, -0.5, 1.0]])
    e = positional_encoding(x, 2)
    assert e.shape == (1, 3 * 5)
    np.testing.assert_allclose(e[0, 3:6], np.sin(np.pi * np.asarray(x[0])), atol=1e-6)


def test_point_colours_patch_closed_form():
    n, half = 5, 2
    u, v = np.meshgrid(np.arange(n), np.arange(n))                 # patch[row v, col u]
    patch = np.repeat((10 * u + 20 * v)[..., None], 3, -1).astype(np.uint8)
    A = np.array([[100.0, 0, 0], [0, 100.0, 0]], np.float32)        # pixels per metre
    rel = np.array([[0.01, -0.005, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, 0.3]], np.float32)
    shp = (3, 1, 1)
    offset = jnp.asarray(rel[:, None, None, :])                      # (r=3, s=1, k=1, 3)
    patches = jnp.broadcast_to(jnp.asarray(patch), shp + patch.shape)
    As = jnp.broadcast_to(jnp.asarray(A), shp + (2, 3))
    assert patch.shape[0] == 2 * half + 1
    c, w, own = point_colours(offset, patches, As)
    c, w = np.asarray(c)[:, 0, 0, 0] * 255, np.asarray(w)[:, 0, 0]
    np.testing.assert_allclose(c[0], 10 * 3 + 20 * 1.5, atol=1e-3)  # q = (3, 1.5)
    np.testing.assert_allclose(c[1], 10 * 4 + 20 * 2, atol=1e-3)    # clamped to the border
    np.testing.assert_allclose(w, [1.0, np.exp(-2.0 * 9.0), 1.0], rtol=1e-5)
    np.testing.assert_allclose(c[2], 10 * 2 + 20 * 2, atol=1e-3)    # along the view axis: centre
    np.testing.assert_array_equal(np.asarray(own), 1.0)              # no mask: all own surface
    # a mask that keeps only the texels of columns u <= 2 (another surface beyond): the read at
    # q = (3, 1.5) lies wholly beyond (own 0, weight floored), the centre is own, and the read
    # clamped outside the patch has no evidence (1)
    keep = (u <= 2).reshape(1, -1)
    mask = jnp.asarray(pack_bits(keep))
    _, w2, own2 = point_colours(offset, patches, As,
                                jnp.broadcast_to(mask, shp + mask.shape[1:]))
    np.testing.assert_allclose(np.asarray(own2)[:, 0, 0], [0.0, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(w2)[:, 0, 0], [0.02, np.exp(-18.0), 1.0], rtol=1e-5)


def test_plane_shift_meets_the_tangent_plane():
    rng = np.random.default_rng(3)
    rel = rng.normal(size=(4, 2, 3, 3)).astype(np.float32) * 0.02     # x - p
    n = rng.normal(size=(4, 2, 3, 3)).astype(np.float32)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    d = rng.normal(size=(4, 3)).astype(np.float32)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    n[0, 0, 0] = np.cross(d[0], [0.0, 0.0, 1.0])                       # a plane along the ray
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    s, facing = plane_shift(jnp.asarray(rel), jnp.asarray(n), jnp.asarray(d))
    s, facing = np.asarray(s), np.asarray(facing)
    dn = np.einsum("rc,rskc->rsk", d, n)
    on_plane = np.einsum("rskc,rskc->rsk", rel + s[..., None] * d[:, None, None], n)
    np.testing.assert_array_equal(facing, np.abs(dn) >= 0.1)
    assert not facing[0, 0, 0] and np.isfinite(s).all()
    ok = np.abs(dn) >= 1e-3
    np.testing.assert_allclose(on_plane[ok], 0.0, atol=1e-5)
    clipped, _ = plane_shift(jnp.asarray(rel), jnp.asarray(n), jnp.asarray(d), 0.01)
    np.testing.assert_allclose(np.asarray(clipped), np.clip(s, -0.01, 0.01), atol=1e-7)
