"""Radiance field (PointNeRF aggregation) and map rendering: shapes, finiteness, closed-form
plane depth, blank rays, pose gradients, save/load."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.configs import FieldConfig
from jaxloc.errors import JaxlocError
from jaxloc.field import PointField, positional_encoding
from jaxloc.geometry import se3_exp
from jaxloc.neural_map import load_map, render_pixels, save_map

from _map_fixtures import PLANE_Z, camera, plane_map

_DEPTH_TOL_VOXELS = 2.5   # untrained field (opaque from its first sample, which lies up to one
# radius = 2 voxels before the surface): depth within 2.5 voxels of the plane; the trained tiny map
# in test_train.py is held to a tighter median error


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
    return [jnp.asarray(a) for a in (x, d, p, f, gamma, c, valid)]


@pytest.mark.parametrize("residual", [True, False])
def test_field_shapes_finite_and_empty(residual):
    cfg = FieldConfig(feature_dim=8, width=16, colour_residual=residual)
    field = PointField(cfg, radius=0.04, sigma_scale=50.0)
    args = _field_inputs()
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
    x, d, p, f, gamma, c, valid = _field_inputs()
    params = field.init(jax.random.PRNGKey(0), x, d, p, f, gamma, c, valid)
    _, rgb = field.apply(params, x, d, p, f, gamma, c, valid)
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


def _pose(x, y):
    T = np.eye(4, dtype=np.float32)
    T[:3, 3] = [x, y, 0.0]
    return jnp.asarray(T)


def test_render_pixels_plane_depth_and_blank():
    nmap = plane_map(voxel=0.01, half=0.3)
    cam = camera()
    # pixels looking at the patch (|x|, |y| < 0.3 at z = 2 -> within ~ +-6 px of the centre)
    uv_on = jnp.asarray([[23.5, 17.5], [20.0, 15.0], [27.0, 20.0]], jnp.float32)
    uv_off = jnp.asarray([[1.0, 1.0], [46.0, 34.0]], jnp.float32)  # far outside the patch
    rgb, depth = jax.jit(render_pixels)(nmap, cam, _pose(0.0, 0.0), jnp.concatenate([uv_on, uv_off]))
    depth = np.asarray(depth)
    np.testing.assert_allclose(depth[:3], PLANE_Z, atol=_DEPTH_TOL_VOXELS * nmap.voxel_size)
    np.testing.assert_array_equal(depth[3:], 0.0)
    np.testing.assert_array_equal(np.asarray(rgb)[3:], 0.0)
    assert np.all(np.asarray(rgb)[:3] > 0.05)


def test_render_pixels_gradient_wrt_pose_finite():
    nmap = plane_map(voxel=0.02, half=0.4)
    cam = camera()
    uv = jnp.asarray([[23.5, 17.5], [20.0, 15.0], [1.0, 1.0]], jnp.float32)
    T0 = _pose(0.01, -0.02)

    def f(xi):
        rgb, depth = render_pixels(nmap, cam, T0 @ se3_exp(xi), uv)
        return jnp.sum(rgb) + jnp.sum(depth)

    g = jax.jit(jax.grad(f))(jnp.zeros(6))
    assert np.all(np.isfinite(np.asarray(g)))
    assert np.abs(np.asarray(g)[2]) > 1e-3  # moving along z changes the rendering


def test_save_load_roundtrip_and_corrupt(tmp_path):
    nmap = plane_map(voxel=0.02, half=0.2)
    kp = np.arange(nmap.num_points) % 3 == 0
    nmap = nmap.replace(is_keypoint=jnp.asarray(kp))
    path = save_map(nmap, tmp_path)
    back = load_map(tmp_path)
    # only the keypoint points' descriptors are kept (int8: within 1e-2 of the unit rows)
    np.testing.assert_allclose(np.asarray(back.descriptors)[kp], np.asarray(nmap.descriptors)[kp],
                               atol=1e-2)
    np.testing.assert_array_equal(np.asarray(back.descriptors)[~kp], 0.0)
    uv = jnp.asarray([[23.5, 17.5], [21.0, 16.0]], jnp.float32)
    a = render_pixels(nmap, camera(), _pose(0, 0), uv)
    b = render_pixels(back, camera(), _pose(0, 0), uv)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), atol=1e-2)  # float16 storage
    np.testing.assert_allclose(np.asarray(back.scores), np.asarray(nmap.scores), atol=1e-3)
    # a map of an older format version names the cause, not "corrupt"
    with np.load(path) as z:
        arrays = dict(z)
    meta = json.loads(arrays["meta"].tobytes().decode())
    arrays["meta"] = np.frombuffer(json.dumps({**meta, "version": 1}).encode(), np.uint8)
    stale = tmp_path / "stale.npz"
    np.savez(stale, **arrays)
    with pytest.raises(JaxlocError, match="older jaxloc"):
        load_map(stale)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(JaxlocError, match="truncated or corrupt") as e:
        load_map(tmp_path)
    assert "\n" not in str(e.value)
    with pytest.raises(JaxlocError, match="not found"):
        load_map(tmp_path / "nowhere")


def test_point_colours_patch_closed_form():
    from jaxloc.neural_map import point_colours

    n, half = 5, 2
    u, v = np.meshgrid(np.arange(n), np.arange(n))                 # patch[row v, col u]
    patch = np.repeat((10 * u + 20 * v)[..., None], 3, -1).astype(np.uint8)
    A = np.array([[100.0, 0, 0], [0, 100.0, 0]], np.float32)        # pixels per metre
    p = np.zeros(3, np.float32)
    rel = np.array([[0.01, -0.005, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, 0.3]], np.float32)
    x = jnp.asarray(rel[:, None, :])                                 # (r=3, s=1, 3)
    shp = (3, 1, 1)
    c, w, own = point_colours(x, jnp.broadcast_to(p, shp + (3,)), jnp.zeros(shp + (3,)),
                         jnp.zeros(shp + (3, 3)), jnp.broadcast_to(jnp.asarray(patch), shp + patch.shape),
                         jnp.broadcast_to(jnp.asarray(A), shp + (2, 3)), half)
    c, w = np.asarray(c)[:, 0, 0, 0] * 255, np.asarray(w)[:, 0, 0]
    np.testing.assert_allclose(c[0], 10 * 3 + 20 * 1.5, atol=1e-3)  # q = (3, 1.5)
    np.testing.assert_allclose(c[1], 10 * 4 + 20 * 2, atol=1e-3)    # clamped to the border
    np.testing.assert_allclose(w, [1.0, np.exp(-2.0 * 9.0), 1.0], rtol=1e-5)
    np.testing.assert_allclose(c[2], 10 * 2 + 20 * 2, atol=1e-3)    # along the view axis: centre
    np.testing.assert_array_equal(np.asarray(own), 1.0)              # no mask: all own surface
    # a mask that keeps only the texels of columns u <= 2 (another surface beyond): the read at
    # q = (3, 1.5) lies wholly beyond (own 0, weight floored), the centre is own, and the read
    # clamped outside the patch has no evidence (1)
    from jaxloc.pointcloud import pack_bits
    keep = (u <= 2).reshape(1, -1)
    mask = jnp.asarray(pack_bits(keep))
    _, w2, own2 = point_colours(x, jnp.broadcast_to(p, shp + (3,)), jnp.zeros(shp + (3,)),
                                jnp.zeros(shp + (3, 3)),
                                jnp.broadcast_to(jnp.asarray(patch), shp + patch.shape),
                                jnp.broadcast_to(jnp.asarray(A), shp + (2, 3)), half,
                                patch_mask=jnp.broadcast_to(mask, shp + mask.shape[1:]))
    np.testing.assert_allclose(np.asarray(own2)[:, 0, 0], [0.0, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(w2)[:, 0, 0], [0.02, np.exp(-18.0), 1.0], rtol=1e-5)


def test_descriptor_quantisation_error_bound():
    from jaxloc.neural_map import dequantise_descriptors, quantise_descriptors

    rng = np.random.default_rng(0)
    d = np.abs(rng.normal(size=(500, 128))).astype(np.float32) ** 2   # SIFT-like, peaky rows
    d[0] = 0.0                                                         # an empty row stays empty
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = d / np.where(n > 0, n, 1)
    z = quantise_descriptors(d)
    assert z["descriptors_q"].dtype == np.int8 and z["descriptors_scale"].dtype == np.float16
    back = dequantise_descriptors(z["descriptors_q"], z["descriptors_scale"])
    np.testing.assert_array_equal(back[0], 0.0)
    other = rng.normal(size=(128,)).astype(np.float32)
    other /= np.linalg.norm(other)
    bound = np.sqrt(128) * np.abs(d).max(1) / 127
    dcos = np.abs(back @ other - d @ other)
    assert np.all(dcos[1:] <= bound[1:] + 1e-4)
    assert np.median(np.abs(np.sum(back * d, 1)[1:] - 1)) < 1e-4   # rows barely turn


def test_plane_shift_meets_the_tangent_plane():
    from jaxloc.neural_map import plane_shift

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


def test_render_plane_depth_exact_and_no_fattening_beyond_its_edge():
    # plane |x|, |y| <= 0.3 at z = 2; a camera at (0.5, 0, 0): pixels that hit the plane render
    # its depth to within the untrained field's leftover transmittance (< 1 %: the depth is
    # where each ray meets the points' planes, not where its samples lie), the rays that pass
    # 1.8-1.9 voxels beside its edge (x = 0.318, 0.319 at z = 2: inside the 2-voxel search
    # radius of the edge points, so only the coverage term keeps them empty) render almost blank
    nmap = plane_map(voxel=0.01, half=0.3)
    cam = camera()
    x_at_plane = np.array([0.25, 0.28, 0.318, 0.319]) - 0.5
    uv = np.stack([float(cam.cx) + float(cam.fx) * x_at_plane / PLANE_Z,
                   np.full(4, float(cam.cy))], -1).astype(np.float32)
    _, depth = jax.jit(render_pixels)(nmap, cam, _pose(0.5, 0.0), jnp.asarray(uv))
    depth = np.asarray(depth)
    np.testing.assert_allclose(depth[:2], PLANE_Z, rtol=1e-2)
    np.testing.assert_array_less(depth[2:], 0.15 * PLANE_Z)
