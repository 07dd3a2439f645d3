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


@pytest.mark.parametrize("kind", ["patch", "pointnerf"])
def test_field_shapes_finite_and_empty(kind):
    cfg = FieldConfig(feature_dim=8, width=16, kind=kind)
    field = PointField(cfg, radius=0.04, sigma_scale=50.0)
    args, _ = _field_inputs()
    params = field.init(jax.random.PRNGKey(0), *args)
    sigma, rgb = field.apply(params, *args)
    assert sigma.shape == (5, 6) and rgb.shape == (5, 6, 3)
    assert np.all(np.isfinite(sigma)) and np.all(np.isfinite(rgb))
    assert np.all(np.asarray(sigma) >= 0) and np.all((np.asarray(rgb) >= 0) & (np.asarray(rgb) <= 1))
    np.testing.assert_array_equal(np.asarray(sigma[0]), 0.0)   # no neighbours -> no density
    np.testing.assert_array_equal(np.asarray(rgb[0]), 0.0)


# the residual head starts small but not zero (a zero kernel would starve the layer before it)
_RESIDUAL_START_ATOL = 5e-3


def test_residual_colour_starts_at_inverse_distance_weighted_colour():
    cfg = FieldConfig(feature_dim=8, width=16, kind="patch")
    field = PointField(cfg, radius=0.04, sigma_scale=50.0)
    (x, d, p, f, w_idw, c, valid), gamma = _field_inputs()
    params = field.init(jax.random.PRNGKey(0), x, d, p, f, w_idw, c, valid)
    _, rgb = field.apply(params, x, d, p, f, w_idw, c, valid)
    dist = np.linalg.norm(np.asarray(x)[:, :, None] - np.asarray(p), axis=-1)
    w = np.where(valid, gamma / np.maximum(dist, 1e-4), 0)
    ok = w.sum(-1) > 0
    want = (w[..., None] * np.asarray(c)).sum(-2) / np.where(ok, w.sum(-1), 1)[..., None]
    np.testing.assert_allclose(np.asarray(rgb)[ok], want[ok], atol=_RESIDUAL_START_ATOL)


def test_positional_encoding():
    x = jnp.asarray([[0.25, -0.5, 1.0]])
    e = positional_encoding(x, 2)
    assert e.shape == (1, 3 * 5)
    np.testing.assert_allclose(e[0, 3:6], np.sin(np.pi * np.asarray(x[0])), atol=1e-6)


_SIN_COS_ATOL = 5e-7  # the polynomials' truncation (< 1e-7) plus float32 rounding of the result


def test_positional_encoding_matches_float64_sines_at_every_frequency():
    # the float32 inputs taken exactly, sin / cos of 2^l pi x in float64 as the reference;
    # integers, half-integers and large arguments included (range reduction, signs)
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.uniform(-3, 3, 4000), np.arange(-6, 6.5, 0.5),
                        rng.uniform(-300, 300, 1000)]).astype(np.float32)
    n_freqs = 6
    e = np.asarray(positional_encoding(jnp.asarray(x[:, None]), n_freqs), np.float64)
    arg = np.pi * x.astype(np.float64)[:, None] * 2.0 ** np.arange(n_freqs)
    np.testing.assert_array_equal(e[:, 0], x)
    np.testing.assert_allclose(e[:, 1:1 + n_freqs], np.sin(arg), atol=_SIN_COS_ATOL)
    np.testing.assert_allclose(e[:, 1 + n_freqs:], np.cos(arg), atol=_SIN_COS_ATOL)


def test_point_colours_patch_closed_form():
    n, half = 5, 2
    u, v = np.meshgrid(np.arange(n), np.arange(n))                 # patch[row v, col u]
    patch = np.repeat((10 * u + 20 * v)[..., None], 3, -1).astype(np.uint8)
    A = np.array([[100.0, 0, 0], [0, 100.0, 0]], np.float32)        # pixels per metre
    rel = np.array([[0.01, -0.005, 0.0], [0.05, 0.0, 0.0], [0.0, 0.0, 0.3]], np.float32)
    shp = (1, 1, 3)                                                  # one sample, 3 neighbours
    offset = jnp.asarray(rel[None, None, :, :])                      # (r=1, s=1, k=3, 3)
    patches = jnp.broadcast_to(jnp.asarray(patch), shp + patch.shape)
    As = jnp.broadcast_to(jnp.asarray(A), shp + (2, 3))
    assert patch.shape[0] == 2 * half + 1
    c, w, own = point_colours(offset, patches, As)
    c, w = np.asarray(c)[0, 0, :, 0] * 255, np.asarray(w)[0, 0]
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
    np.testing.assert_allclose(np.asarray(own2)[0, 0], [0.0, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(np.asarray(w2)[0, 0], [0.02, np.exp(-18.0), 1.0], rtol=1e-5)


def test_point_colours_weight_relative_to_the_nearest_patch():
    """Reads that fall outside every neighbour's patch (real depth: a patch covers less than
    the gap to the next point) keep the nearest patch's weight 1 instead of all underflowing
    (exp(-2 e^2) is 0 in float32 beyond ~7 pixels), so the blend is not black."""
    n = 5
    patch = jnp.full((1, 1, 2, n, n, 3), 200, jnp.uint8)
    A = jnp.broadcast_to(jnp.asarray([[100.0, 0, 0], [0, 100.0, 0]], jnp.float32), (1, 1, 2, 2, 3))
    # q = 2 + 100 x: 10 and 10.5 pixels beyond the border
    offset = jnp.asarray([[[[0.12, 0.0, 0.0], [0.125, 0.0, 0.0]]]], jnp.float32)
    c, w, _ = point_colours(offset, patch, A)
    np.testing.assert_allclose(np.asarray(w)[0, 0], [1.0, np.exp(-2.0 * (10.5 ** 2 - 100))], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(c)[0, 0] * 255, 200.0, atol=1e-3)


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


# ----------------------------------------------------------------------------- both field kinds
# trained by the loop on a tiny plane scene

def _tiny(kind: str):
    from jaxloc.configs import PointCloudConfig, TrainConfig, with_field

    cfg = TrainConfig(
        name="tiny", points=PointCloudConfig(voxel_size=0.06, pixel_stride=1,
                                             keypoints_per_frame=40),
        field=FieldConfig(width=16, adapt_width=16, feature_dim=8, n_samples=6, near=0.5,
                          far=4.0, candidate_step_voxels=0.5),
        steps=80, rays_per_step=256, holdout_every=3, holdout_pixels=400, checkpoint_every=80,
        label_points=1500, score_batch=128)
    return with_field(cfg, kind)


def _tiny_setup(kind, out):
    from jaxloc.train import build_cloud, load_references, sampling_for
    from jaxloc.train_state import init_state, ray_data

    from _map_fixtures import PatchExtractor, plane_scene

    cfg = _tiny(kind)
    refs = load_references(plane_scene(9), cfg)
    cloud, labels = build_cloud(refs, cfg, out, PatchExtractor())
    sampling = sampling_for(cloud, refs, cfg)
    data = ray_data(cloud, refs.rgbs, refs.depths, refs.cameras, refs.T_world_cams, labels.idx,
                    labels.value)
    return cfg, refs, cloud, labels, sampling, data, init_state(cloud, cfg, jax.random.PRNGKey(0))


@pytest.mark.parametrize("kind", ["patch", "pointnerf"])
def test_every_trainable_parameter_gets_gradient(kind, tmp_path):
    """One loss gradient at initialisation reaches every leaf of the trainable tree: a parameter
    that the loss cannot see is optimised and stored for nothing."""
    from jaxloc.train_state import make_loss

    cfg, _, _, _, sampling, data, state = _tiny_setup(kind, tmp_path)
    # jitted as in training: one compilation, not an eager dispatch per operation
    grads = jax.jit(jax.grad(lambda p: make_loss(cfg, sampling)(p, data, sampling.grid,
                                                                jax.random.PRNGKey(1))[0]))(
        state.params)
    flat = jax.tree_util.tree_flatten_with_path(grads)[0]
    dead = [jax.tree_util.keystr(path) for path, g in flat if not np.any(np.asarray(g) != 0)]
    assert not dead, f"{kind}: no gradient reaches {dead}"
    assert ("colour" in state.params["points"]) == (kind == "pointnerf")


@pytest.fixture(scope="module")
def pointnerf_run(tmp_path_factory):
    from jaxloc.train import train_map

    from _map_fixtures import PatchExtractor, plane_scene

    out = tmp_path_factory.mktemp("pointnerf")
    nmap = train_map(plane_scene(9), _tiny("pointnerf"), out, PatchExtractor(), progress=False)
    return out, nmap


# held-out photometric and depth loss of the trained pointnerf state as a fraction of the
# initial one's on the same rays (a no-op optimiser leaves both at 1)
_POINTNERF_MAX_RATIO = {"mse": 0.5, "depth_l1": 0.7}


def test_pointnerf_trains_on_held_out_rays(pointnerf_run, tmp_path):
    from jaxloc.train import CHECKPOINT_FILE, load_checkpoint

    from _map_fixtures import assert_heldout_loss_ratios

    out, _ = pointnerf_run
    cfg, refs, cloud, labels, sampling, _, initial = _tiny_setup("pointnerf", out)
    trained = load_checkpoint(out / CHECKPOINT_FILE, initial)
    assert trained.step == cfg.steps
    assert_heldout_loss_ratios(cfg, sampling, cloud, labels, refs.holdout, initial.params,
                               trained.params, _POINTNERF_MAX_RATIO)
    # the colours moved: they are learned from the views, not kept as copied
    moved = np.abs(np.asarray(trained.params["points"]["colour"])
                   - np.asarray(initial.params["points"]["colour"]))
    assert moved.max() > 0.05


def test_pointnerf_map_round_trip_keeps_the_field(pointnerf_run):
    import json

    from jaxloc.neural_map import load_map
    from jaxloc.render import render_pixels
    from jaxloc.train import TRAIN_JSON

    from _map_fixtures import plane_frame

    out, nmap = pointnerf_run
    report = json.loads((out / TRAIN_JSON).read_text())
    assert report["field"] == "pointnerf" and report["config"]["field"]["kind"] == "pointnerf"
    back = load_map(out)
    assert back.field_config == nmap.field_config and back.field_config.kind == "pointnerf"
    assert back.patch_half == 0 and back.patch.shape[1:3] == (1, 1)
    f = plane_frame(50, 0.04, 0.05)
    uv = jnp.asarray(np.stack(np.meshgrid(np.arange(8.0, 40.0, 4), np.arange(8.0, 28.0, 4)),
                              -1).reshape(-1, 2), jnp.float32)
    T = jnp.asarray(f.T_world_cam, jnp.float32)
    render = jax.jit(render_pixels)  # one compile, not one per primitive (eager dispatch)
    rgb_a, dep_a = render(nmap, f.camera, T, uv)
    rgb_b, dep_b = render(back, f.camera, T, uv)
    # the map stores features, colours and confidences as float16
    np.testing.assert_allclose(np.asarray(rgb_b), np.asarray(rgb_a), atol=1e-2)
    np.testing.assert_allclose(np.asarray(dep_b), np.asarray(dep_a), atol=2e-3)


def test_pointnerf_config_refuses_patches():
    import dataclasses

    from jaxloc.configs import TrainConfig
    from jaxloc.errors import JaxlocError

    with pytest.raises(JaxlocError, match="patch_half"):
        TrainConfig(field=FieldConfig(kind="pointnerf"))
    with pytest.raises(JaxlocError, match="field kind"):
        dataclasses.replace(TrainConfig(), field=FieldConfig(kind="nerf"))


def test_cli_field_flag():
    from jaxloc.train import _parser

    assert _parser().parse_args(["--out", "run"]).field is None     # the preset's field
    assert _parser().parse_args(["--out", "run", "--field", "pointnerf"]).field == "pointnerf"
    with pytest.raises(SystemExit):
        _parser().parse_args(["--out", "run", "--field", "nerf"])


@pytest.mark.parametrize("residual", [True, False])
def test_map_of_before_field_kinds_loads_as_patch_field(residual, tmp_path):
    """A map written before field kinds records ``colour_residual`` instead of ``kind``: True
    (every trained map) loads as the patch field, False (a mode no longer rendered) is
    refused in one line."""
    import json

    from jaxloc.errors import JaxlocError
    from jaxloc.neural_map import _checksum, load_map, save_map

    from _map_fixtures import plane_map

    path = save_map(plane_map(voxel=0.05, half=0.2), tmp_path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays["meta"].tobytes().decode())
    del meta["field_config"]["kind"]
    meta["field_config"]["colour_residual"] = residual
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    arrays["checksum"] = _checksum(arrays)
    np.savez(path, **arrays)
    if residual:
        assert load_map(tmp_path).field_config.kind == "patch"
    else:
        with pytest.raises(JaxlocError, match="non-residual"):
            load_map(tmp_path)
