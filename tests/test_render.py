"""Rendering: compositing (Eq. 1-2) closed forms, weight bounds, masking, extreme-value
finiteness; occupancy ray sampling against a numpy reference; the map rendered at pixels
(closed-form plane depth, blank rays, pose gradient against finite differences)."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.geometry import pixel_rays, se3_exp
from jaxloc.neighbours import build_grid, query_neighbours
from jaxloc.render import (LEFT_OUT_TRANSMITTANCE, PASS_SAMPLES, composite, march_rays, render_pixels,
                           render_pixels_reference, render_rays, render_rays_marched,
                           sample_deltas, sample_rays)

from _map_fixtures import PLANE_Z, camera, plane_map

CLOSED_FORM_RTOL = 1e-4  # float32 sums of S terms vs the analytic slab integral
_DEPTH_TOL_VOXELS = 2.5   # untrained field (opaque from its first sample, which lies up to one
# radius = 2 voxels before the surface): depth within 2.5 voxels of the plane; the trained tiny map
# in test_train.py is held to a tighter median error
_MARCHED_RGB_ATOL = LEFT_OUT_TRANSMITTANCE + 1e-5  # the marched rendering vs the reference: a
# ray it leaves out loses at most that transmittance of colour (in [0, 1]), plus float32 noise
_FD_STEP = 5e-5  # pose step (m, rad) of the central differences of the float32 rendering
_FD_ATOL = 0.03  # their rounding noise ulp(2 m) / (2 step) ~ 2.4e-3, plus the kinks of the
_FD_RTOL = 0.02  # clipped plane shifts inside +-step; the Jacobian's entries reach ~1.5


def slab(sigma: float, a: float, b: float, n: int):
    """n samples at the left ends of n equal intervals tiling [a, b] (last delta = spacing)."""
    t = a + (b - a) * np.arange(n) / n
    return (jnp.full((1, n), sigma, jnp.float32), jnp.asarray(t[None], jnp.float32),
            jnp.ones((1, n), bool))


@pytest.mark.parametrize("sigma", [0.3, 2.0, 25.0])
def test_single_slab_closed_form(sigma):
    """Constant density over [a, b]: acc = 1 - exp(-sigma (b - a)); the discrete depth sum
    sum_k T_k alpha_k t_k has the closed form of a geometric series."""
    a, b, n = 1.5, 2.5, 64
    s, t, v = slab(sigma, a, b, n)
    rgb = jnp.broadcast_to(jnp.array([0.2, 0.5, 0.9]), (1, n, 3))
    out_rgb, depth, w, acc = composite(s, rgb, t, v)
    acc_true = 1 - np.exp(-sigma * (b - a))
    np.testing.assert_allclose(float(acc[0]), acc_true, rtol=CLOSED_FORM_RTOL)
    np.testing.assert_allclose(np.asarray(out_rgb[0]), acc_true * np.array([0.2, 0.5, 0.9]),
                               rtol=CLOSED_FORM_RTOL)
    # discrete: w_k = q^k (1 - q), q = exp(-sigma d), t_k = a + k d
    d = (b - a) / n
    q = np.exp(-sigma * d)
    k = np.arange(n)
    depth_discrete = np.sum(q**k * (1 - q) * (a + k * d))
    np.testing.assert_allclose(float(depth[0]), depth_discrete, rtol=CLOSED_FORM_RTOL)
    # continuous limit: int_a^b sigma e^{-sigma (t - a)} t dt, within one interval d
    depth_cont = a * acc_true + (1 - np.exp(-sigma * (b - a)) * (1 + sigma * (b - a))) / sigma
    assert abs(float(depth[0]) - depth_cont) <= d * acc_true


def test_weights_bounded_and_masked():
    rng = np.random.default_rng(0)
    r, s = 256, 24
    t = np.sort(rng.uniform(0.1, 5.0, (r, s)), 1).astype(np.float32)
    valid = rng.uniform(size=(r, s)) < 0.6
    valid[:8] = False  # rays that meet no point
    sigma = rng.exponential(5.0, (r, s)).astype(np.float32)
    rgb = rng.uniform(size=(r, s, 3)).astype(np.float32)
    out = composite(jnp.asarray(sigma), jnp.asarray(rgb), jnp.asarray(t), jnp.asarray(valid))
    c, depth, w, acc = (np.asarray(x) for x in out)
    assert np.all(w >= 0) and np.all(acc <= 1 + 1e-6)
    np.testing.assert_allclose(acc, w.sum(1), rtol=1e-5)
    assert np.all(w[~valid] == 0)
    np.testing.assert_array_equal(c[:8], 0.0)
    np.testing.assert_array_equal(depth[:8], 0.0)
    np.testing.assert_array_equal(acc[:8], 0.0)
    # garbage in invalid samples changes nothing
    sigma_bad = np.where(valid, sigma, np.nan)
    rgb_bad = np.where(valid[..., None], rgb, np.inf)
    t_bad = np.where(valid, t, -1e30)
    out_bad = composite(jnp.asarray(sigma_bad), jnp.asarray(rgb_bad), jnp.asarray(t_bad),
                        jnp.asarray(valid))
    for x, y in zip(out, out_bad):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # compacted (valid first) equals interleaved: only the valid samples' order matters
    order = np.argsort(~valid, axis=1, kind="stable")
    take = lambda a: np.take_along_axis(a, order if a.ndim == 2 else order[..., None], 1)
    out_c = composite(jnp.asarray(take(sigma)), jnp.asarray(take(rgb)), jnp.asarray(take(t)),
                      jnp.asarray(take(valid)))
    np.testing.assert_allclose(np.asarray(out_c[1]), depth, rtol=1e-5)


def test_deltas_policy():
    t = jnp.array([[1.0, 1.1, 1.2, 2.0, 0.0], [3.0, 0, 0, 0, 0], [1.0, 0, 1.5, 0, 2.5]])
    v = jnp.array([[1, 1, 1, 1, 0], [1, 0, 0, 0, 0], [1, 0, 1, 0, 1]], bool)
    d = np.asarray(sample_deltas(t, v))
    np.testing.assert_allclose(d[0], [0.1, 0.1, 0.8, 0.8, 0.0], atol=1e-6)  # last: previous
    np.testing.assert_allclose(d[2], [0.5, 0, 1.0, 0, 1.0], atol=1e-6)  # next valid sample
    np.testing.assert_allclose(d[1, 0], 0.9, atol=1e-6)  # single sample: batch mean of lasts
    d = np.asarray(sample_deltas(t, v, last_delta=0.05, max_delta=0.2))
    np.testing.assert_allclose(d[0], [0.1, 0.1, 0.2, 0.05, 0.0], atol=1e-6)
    np.testing.assert_allclose(d[1, 0], 0.05)


@pytest.mark.parametrize("sigma", [0.0, 1e-6, 1.0, 1e4, 1e10])
@pytest.mark.parametrize("t_scale", [1e-4, 1.0, 1e4])
def test_outputs_and_gradients_finite_at_extremes(sigma, t_scale):
    rng = np.random.default_rng(1)
    t = jnp.asarray(np.sort(rng.uniform(1, 2, (4, 16)), 1) * t_scale, jnp.float32)
    valid = jnp.asarray(rng.uniform(size=(4, 16)) < 0.7).at[0].set(False)
    s = jnp.full((4, 16), sigma, jnp.float32)
    rgb = jnp.full((4, 16, 3), 0.5, jnp.float32)

    def loss(s, rgb, t):
        c, d, w, a = composite(s, rgb, t, valid)
        return jnp.sum(c) + jnp.sum(d) / t_scale + jnp.sum(w) + jnp.sum(a)

    out = composite(s, rgb, t, valid)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in out)
    grads = jax.grad(loss, argnums=(0, 1, 2))(s, rgb, t)
    assert all(np.all(np.isfinite(np.asarray(g))) for g in grads)
    if sigma >= 1e4 and t_scale >= 1.0:  # opaque: the first valid sample takes all weight
        np.testing.assert_allclose(np.asarray(out[3][1:]), 1.0, rtol=1e-6)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(2)
    t = jnp.asarray(np.sort(rng.uniform(1, 2, (3, 8)), 1), jnp.float32)
    valid = jnp.ones((3, 8), bool).at[1, 5:].set(False)
    rgb = jnp.asarray(rng.uniform(size=(3, 8, 3)), jnp.float32)
    s0 = jnp.asarray(rng.uniform(0.5, 3, (3, 8)), jnp.float32)
    f = lambda s: jnp.sum(composite(s, rgb, t, valid)[0]) + jnp.sum(composite(s, rgb, t, valid)[1])
    g = np.asarray(jax.grad(f)(s0))
    eps = 1e-2
    for idx in [(0, 0), (0, 7), (1, 2), (2, 4)]:
        fd = (f(s0.at[idx].add(eps)) - f(s0.at[idx].add(-eps))) / (2 * eps)
        np.testing.assert_allclose(g[idx], float(fd), rtol=1e-2, atol=1e-4)
    assert np.all(g[1, 5:] == 0)


def reference_samples(grid, xyz, origins, dirs, near, far, n_samples, n_candidates, u):
    """numpy: candidates at near + (j + u) step, kept when their cell holds a point."""
    origin, inv = np.asarray(grid.origin), np.float32(1.0 / grid.cell_size)
    occupied_cells = {tuple(c) for c in np.floor((xyz - origin) * inv).astype(np.int64)}
    step = (far - near) / n_candidates
    ts, vs = [], []
    for r in range(len(origins)):
        t_c = near + (np.arange(n_candidates) + u[r]) * step
        x = origins[r] + t_c[:, None] * dirs[r]
        cells = np.floor((x.astype(np.float32) - origin) * inv).astype(np.int64)
        keep = t_c[[tuple(c) in occupied_cells for c in cells]][:n_samples]
        t = np.full(n_samples, far, np.float32)
        t[: len(keep)] = keep
        ts.append(t)
        vs.append(np.arange(n_samples) < len(keep))
    return np.array(ts), np.array(vs)


def _wall_scene():
    rng = np.random.default_rng(6)
    xyz = np.concatenate([  # two walls, x = 1.013 and x = 2.027, 1 m x 1 m
        np.column_stack([np.full(2000, 1.013), rng.uniform(0, 1, (2000, 2))]),
        np.column_stack([np.full(2000, 2.027), rng.uniform(0, 1, (2000, 2))])]).astype(np.float32)
    n_rays = 64
    origins = np.column_stack([np.zeros(n_rays), rng.uniform(0.2, 0.8, (n_rays, 2))])
    dirs = np.column_stack([np.ones(n_rays), rng.normal(0, 0.1, (n_rays, 2))])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs[-1] = [-1, 0, 0]  # looks away: no samples
    return xyz, origins.astype(np.float32), dirs.astype(np.float32)


def test_sample_rays_matches_reference():
    xyz, origins, dirs = _wall_scene()
    grid = build_grid(xyz, 0.05)
    t, valid = sample_rays(grid, jnp.asarray(origins), jnp.asarray(dirs), 0.1, 3.0, 16, 200)
    t, valid = np.asarray(t), np.asarray(valid)
    assert grid.dense_dims is not None  # small box: dense occupancy mask; the hash agrees
    t_h, v_h = sample_rays(grid.replace(dense_dims=None), jnp.asarray(origins),
                           jnp.asarray(dirs), 0.1, 3.0, 16, 200)
    np.testing.assert_array_equal(np.asarray(t_h), t)
    np.testing.assert_array_equal(np.asarray(v_h), valid)
    t_ref, v_ref = reference_samples(grid, xyz, origins, dirs, 0.1, 3.0, 16, 200,
                                     np.full((len(origins), 200), 0.5))
    # a candidate exactly on a cell boundary may round differently in float32: allow 1 ray
    agree = np.all((valid == v_ref) & (np.abs(t - t_ref) < 1e-4), 1)
    assert agree.mean() > 0.98, agree.mean()
    assert not valid[-1].any() and np.all(t[-1] == 3.0)
    assert valid[:-1, 0].mean() > 0.9  # nearly every other ray hits the first wall
    tv = np.where(valid, t, 1e9)
    assert np.all(np.diff(tv, axis=1)[valid[:, 1:]] > 0)  # increasing along the ray


def test_march_rays_finds_the_samples_of_sample_rays():
    """Skipping empty space keeps every sample of the dense occupancy test, exactly (same
    candidates), also with more samples than the walls give and on a finer cell grid."""
    xyz, origins, dirs = _wall_scene()
    for cell, n_s in ((None, 16), (0.02, 4)):
        grid = build_grid(xyz, 0.05, cell_size=cell)
        args = (grid, jnp.asarray(origins), jnp.asarray(dirs), 0.1, 3.0, n_s, 200)
        t, valid = (np.asarray(a) for a in sample_rays(*args))
        t_m, v_m, done = (np.asarray(a) for a in march_rays(*args, max_steps=200))
        np.testing.assert_array_equal(v_m, valid)
        np.testing.assert_array_equal(t_m, t)
        assert done.all() and valid.sum() > len(origins)
    cut = np.asarray(march_rays(*args, max_steps=2)[2])  # a budget too small: rays cut, said so
    assert not cut.all()


def test_sample_rays_jitter_stays_in_strata():
    xyz, origins, dirs = _wall_scene()
    grid = build_grid(xyz, 0.05)
    near, far, n_c = 0.1, 3.0, 100
    t, valid = sample_rays(grid, jnp.asarray(origins), jnp.asarray(dirs), near, far, 24, n_c,
                           key=jax.random.PRNGKey(0))
    t0, _ = sample_rays(grid, jnp.asarray(origins), jnp.asarray(dirs), near, far, 24, n_c)
    t, valid = np.asarray(t), np.asarray(valid)
    assert valid.sum() > 0
    assert not np.allclose(t[valid], np.asarray(t0)[valid])
    s = (t[valid] - near) / ((far - near) / n_c)
    assert np.all((s >= 0) & (s < n_c))
    # every jittered sample lies in an occupied cell: it has a point within sqrt(3) cell sizes
    x = origins[:, None] + t[..., None] * dirs[:, None]
    d = np.sqrt(((x[valid][:, None] - xyz[None]) ** 2).sum(-1)).min(1)
    assert np.all(d <= np.sqrt(3) * 0.05 + 1e-5)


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


def test_render_pixels_jacobian_wrt_pose_matches_finite_differences():
    # The derivative holds sample placement and neighbour sets fixed; central differences of
    # the float32 rendering agree with it where the +-step poses keep that placement (checked
    # first). Pose and pixels are generic: off the grid's ties and cell boundaries.
    nmap = plane_map(voxel=0.02, half=0.4)
    cam = camera()
    uv = jnp.asarray([[23.3, 17.6], [20.2, 15.1], [26.1, 19.4], [1.0, 1.0]], jnp.float32)
    T0 = _pose(0.0137, -0.0171)

    @jax.jit
    def render(xi):
        rgb, depth = render_pixels(nmap, cam, T0 @ se3_exp(xi), uv)
        return jnp.concatenate([rgb.reshape(-1), depth])

    @jax.jit
    def placement(xi):
        o, d, _ = pixel_rays(cam, T0 @ se3_exp(xi), uv)
        t, valid = sample_rays(nmap.grid, o, d, nmap.near, nmap.far,
                               nmap.field_config.n_samples, nmap.n_candidates)
        idx, _, nvalid = query_neighbours(nmap.grid, o[:, None] + t[..., None] * d[:, None])
        return t, valid, idx, nvalid & valid[..., None]

    jac = np.asarray(jax.jacfwd(render)(jnp.zeros(6)))                 # (4 * 3 + 4, 6)
    base = placement(jnp.zeros(6))
    for i in range(6):
        step = np.zeros(6, np.float32)
        step[i] = _FD_STEP
        for xi in (step, -step):
            for a, b in zip(base, placement(jnp.asarray(xi))):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        fd = (np.asarray(render(jnp.asarray(step)), np.float64)
              - np.asarray(render(jnp.asarray(-step)), np.float64)) / (2 * _FD_STEP)
        np.testing.assert_allclose(jac[:, i], fd, rtol=_FD_RTOL, atol=_FD_ATOL,
                                   err_msg=f"d render / d xi[{i}]")
    np.testing.assert_array_equal(jac[-1], 0.0)      # the blank ray stays blank
    assert np.all(jac[12:15, 2] < -0.25)   # moving towards the plane shortens the depths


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


def _two_layer_map():
    """The plane map plus a sparse second layer in front of it (every 4th point, 10 cm nearer):
    rays cross a thin surface before the plane, so later samples carry weight."""
    nmap = plane_map(voxel=0.02, half=0.4)
    xyz = np.asarray(nmap.xyz_world)
    front = xyz[::4] - np.array([0.0, 0.0, 0.1], np.float32)
    idx = np.concatenate([np.arange(len(xyz)), np.arange(len(xyz))[::4]])
    every = {k: jnp.asarray(np.asarray(getattr(nmap, k))[idx])
             for k in ("scores", "is_keypoint", "features", "rgb", "patch",
                       "patch_A", "normal", "patch_mask", "confidence")}
    both = np.concatenate([xyz, front])
    return nmap.replace(xyz_world=jnp.asarray(both), **every,
                        grid=build_grid(both, nmap.grid.radius, nmap.grid.k,
                                        cell_size=nmap.grid.cell_size))


@pytest.mark.parametrize("pass_samples,left_out", [
    (PASS_SAMPLES, LEFT_OUT_TRANSMITTANCE), ((1 / 8, 1.0), LEFT_OUT_TRANSMITTANCE),
    ((1 / 8, 2 / 8, 5 / 8), LEFT_OUT_TRANSMITTANCE), (PASS_SAMPLES, 1e-2)])
def test_marched_rendering_equals_the_reference(pass_samples, left_out):
    """render_rays_marched against render_rays on a two-layer map: colour within
    ``left_out`` (the transmittance at which a ray is left out) plus float32 noise, depth
    within that times far; a first pass of one sample puts nearly every ray through the
    second; the third case runs four passes; the last leaves rays out 100 times earlier.
    With the default threshold, render_pixels (marched) against render_pixels_reference."""
    from jaxloc.field import make_field

    nmap = _two_layer_map()
    cam = camera()
    rng = np.random.default_rng(4)
    uv = np.column_stack([rng.uniform(0, cam.width, 512), rng.uniform(0, cam.height, 512)])
    uv[:384] = uv[:384] * [16 / cam.width, 16 / cam.height] + [16, 10]  # on the patch
    uv = jnp.asarray(uv, jnp.float32)
    o, d, _ = pixel_rays(cam, _pose(0.013, -0.021), uv)

    def attrs(idx):
        return (nmap.features[idx], nmap.confidence[idx], nmap.rgb[idx], nmap.patch[idx],
                nmap.patch_A[idx], nmap.normal[idx], nmap.patch_mask[idx])

    args = (make_field(nmap.field_config, nmap.voxel_size), nmap.field_params, nmap.grid, attrs,
            o, d, nmap.near, nmap.far, nmap.field_config.n_samples, nmap.n_candidates)
    rgb, depth, acc = (np.asarray(a) for a in render_rays(*args))
    rgb_m, depth_m, acc_m, done = (np.asarray(a) for a in jax.jit(
        lambda o, d: render_rays_marched(*args[:4], o, d, *args[6:], pass_samples=pass_samples,
                                         left_out_transmittance=left_out))(o, d))
    assert done.all()
    assert (acc > 0.5).mean() > 0.3 and (depth == 0).any()  # surfaces and blank rays
    atol = _MARCHED_RGB_ATOL - LEFT_OUT_TRANSMITTANCE + left_out
    np.testing.assert_allclose(rgb_m, rgb, atol=atol)
    np.testing.assert_allclose(acc_m, acc, atol=atol)
    np.testing.assert_allclose(depth_m, depth, atol=atol * nmap.far)
    if left_out > LEFT_OUT_TRANSMITTANCE:  # the looser threshold does leave rays out
        assert np.abs(acc_m - acc).max() > LEFT_OUT_TRANSMITTANCE
    if left_out == LEFT_OUT_TRANSMITTANCE:  # render_pixels' (it has no threshold argument)
        # render_pixels takes the marched path on this (dense-box) grid
        rgb_p, depth_p = jax.jit(partial(render_pixels, pass_samples=pass_samples))(
            nmap, cam, _pose(0.013, -0.021), uv)
        rgb_r, depth_r = jax.jit(render_pixels_reference)(nmap, cam, _pose(0.013, -0.021), uv)
        np.testing.assert_allclose(np.asarray(rgb_p), np.asarray(rgb_r), atol=atol)
        np.testing.assert_allclose(np.asarray(depth_p), np.asarray(depth_r),
                                   atol=atol * nmap.far)
