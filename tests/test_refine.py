"""Tests of the rendering-based refinement on an analytic textured scene."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc import textured_planes
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, pose_error, se3_exp, se3_log
from jaxloc.refine import (PRESETS, STATUS_NAMES, STATUS_REFINED, STATUS_TOO_FEW_VALID,
                           RefineConfig, get_preset, refine_batch, refine_pose,
                           render_reference, sample_pixels)
from jaxloc.refine.solve import coarse_or_start, problem_from
from jaxloc.status import REFINE_CODES, Status
from jaxloc.warp import residual_and_mask

_RECOVER_T_M = 1e-3     # spec: a known perturbation is recovered to < 1 mm ...
_RECOVER_R_DEG = 1e-2   # ... and < 0.01 deg
_SMALL_PLANE_T_M = 2e-3  # 160x120 plane, 2048 px from a 3 cm start: the query's bilinear
                        # interpolant differs from the exact texture at sub-pixel samples
                        # (0.2-1.1 mm measured); the < 1 mm spec test runs at 320x240
_BATCH_TOL = 1e-4       # vmapped vs per-query pose entries (float32: batched reductions round
                        # differently, which can shift where LM stops by ~2e-5)

CAMERA = Camera.create(120.0, 120.0, 79.5, 59.5, 160, 120)
CONFIG = RefineConfig(num_pixels=2048, margin_px=8)
# one plain solve (no pyramid, no re-weighting): compiles fast, for tests of the plumbing
LIGHT = dataclasses.replace(CONFIG, robust_loss="none", pyramid_sigmas=())


def _perturb(T, t_m, r_deg, seed):
    rng = np.random.default_rng(seed)
    v, w = rng.normal(size=3), rng.normal(size=3)
    xi = np.r_[v / np.linalg.norm(v) * t_m, w / np.linalg.norm(w) * np.radians(r_deg)]
    return np.asarray(T, np.float64) @ np.asarray(se3_exp(jnp.asarray(xi, jnp.float32)), np.float64)


@pytest.fixture(scope="module")
def plane_case():
    planes = textured_planes.textured_plane(z=2.0, half_size=2.0, texture_size=128)
    T_gt = np.eye(4)
    query, _ = textured_planes.render_image(planes, CAMERA, T_gt)
    return textured_planes.render_fn(planes), query, T_gt


def test_recovers_known_perturbation_on_textured_plane(plane_case):
    render_fn, _, T_gt = plane_case
    # 320x240: at 160x120 the bilinear-interpolation floor is ~0.5 mm / 0.012 deg on this plane
    camera = Camera.create(240.0, 240.0, 159.5, 119.5, 320, 240)
    query, _ = textured_planes.render_image(render_fn.args[0], camera, T_gt)
    T_init = _perturb(T_gt, 0.03, 1.0, seed=0)
    # clean query: plain least squares on more pixels (the robust loss trades a little accuracy)
    cfg = dataclasses.replace(CONFIG, num_pixels=4096, robust_loss="none")
    res = refine_pose(render_fn, query, camera, T_init, cfg, jax.random.PRNGKey(0))
    t, r = pose_error(jnp.asarray(T_gt), res.T_world_cam)
    assert res.status_names() == "refined"
    assert float(t) < _RECOVER_T_M and float(r) < _RECOVER_R_DEG
    assert float(res.cost_final) < float(res.cost_initial)


@pytest.mark.parametrize("sampling", ["uniform", "gradient"])
def test_sampled_pixels_are_sub_pixel_and_inside_the_margin(plane_case, sampling):
    # integer positions make delta = 0 the one pose where the bilinear read is unsmoothed
    # (see sample_pixels): the positions must cover the cells, not sit on texel centres
    _, query, _ = plane_case
    cfg = dataclasses.replace(CONFIG, sampling=sampling, num_pixels=4096)
    uv = np.asarray(sample_pixels(jnp.asarray(query, jnp.float32), cfg, jax.random.PRNGKey(3)))
    m = cfg.margin_px
    assert uv.shape == (4096, 2)
    assert uv[:, 0].min() >= m and uv[:, 0].max() <= CAMERA.width - 1 - m
    assert uv[:, 1].min() >= m and uv[:, 1].max() <= CAMERA.height - 1 - m
    frac = uv - np.floor(uv)
    # fractional parts spread over [0, 1): each quarter holds about a quarter of them
    counts = np.histogram(frac.ravel(), bins=4, range=(0, 1))[0] / frac.size
    np.testing.assert_allclose(counts, 0.25, atol=0.05)


def test_all_pixels_blank_falls_back_without_nan(plane_case):
    _, query, T_gt = plane_case
    blank = lambda camera, T, uv: (jnp.zeros((uv.shape[0], 3)), jnp.zeros(uv.shape[0]))
    T_init = _perturb(T_gt, 0.03, 1.0, seed=1)
    res = refine_pose(blank, query, CAMERA, T_init, CONFIG)
    assert int(res.status) == STATUS_TOO_FEW_VALID
    assert res.status_names() == "fallback: too few valid pixels"
    assert res.status_names() is Status.FALLBACK_TOO_FEW_VALID
    np.testing.assert_allclose(np.asarray(res.T_world_cam), T_init, atol=1e-6)
    for leaf in jax.tree_util.tree_leaves(res):
        assert not np.any(np.isnan(np.asarray(leaf)))


def test_vmapped_batch_equals_per_query(plane_case):
    render_fn, query, T_gt = plane_case
    T_inits = np.stack([_perturb(T_gt, 0.02, 0.5, seed=s) for s in (2, 3)])
    key = jax.random.PRNGKey(7)
    batch = refine_batch(render_fn, np.stack([query, query]), CAMERA, T_inits, LIGHT, key)
    keys = jax.random.split(key, 2)
    for b in range(2):
        one = refine_pose(render_fn, query, CAMERA, T_inits[b], LIGHT, keys[b])
        np.testing.assert_allclose(np.asarray(batch.T_world_cam[b]), np.asarray(one.T_world_cam),
                                   atol=_BATCH_TOL)
        assert int(batch.status[b]) == int(one.status)
        assert int(batch.num_valid[b]) == int(one.num_valid)


def test_robust_loss_downweights_an_occluder(plane_case):
    render_fn, query, T_gt = plane_case
    occluded = np.array(query)
    occluded[30:70, 50:98] = np.array([1.0, 0.0, 1.0])  # a magenta box over 10 % of the image
    T_init = _perturb(T_gt, 0.03, 1.0, seed=4)
    errors = {}
    for loss in ("none", "cauchy", "geman_mcclure"):  # huber: in the slow ablation test
        cfg = dataclasses.replace(CONFIG, robust_loss=loss, pyramid_sigmas=())
        res = refine_pose(render_fn, occluded, CAMERA, T_init, cfg, jax.random.PRNGKey(0))
        errors[loss] = float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0])
    for loss in ("cauchy", "geman_mcclure"):
        assert errors[loss] < 0.1 * errors["none"], errors
        assert errors[loss] < 1e-2, errors  # from a 3 cm start (plain LM: ~20 cm, dragged off)


def test_covariance_symmetric_psd_and_shrinks_with_more_pixels(plane_case):
    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.02, 0.5, seed=5)
    traces = []
    # 2048 px: LIGHT itself, compiled once for the other tests of this file; 512: a quarter of
    # the pixels, so the covariance's trace is about four times larger
    for n in (512, LIGHT.num_pixels):
        cfg = dataclasses.replace(LIGHT, num_pixels=n)
        res = refine_pose(render_fn, query, CAMERA, T_init, cfg, jax.random.PRNGKey(0))
        cov = np.asarray(res.covariance, np.float64)
        assert int(res.status) == STATUS_REFINED
        np.testing.assert_allclose(cov, cov.T, rtol=1e-6, atol=1e-18)
        assert np.linalg.eigvalsh(cov).min() > 0
        traces.append(np.trace(cov))
    assert traces[1] < 0.5 * traces[0]


def test_bad_config_and_inputs_raise_one_line_errors(plane_case):
    render_fn, query, _ = plane_case
    with pytest.raises(JaxlocError, match="solver"):
        RefineConfig(solver="sgd")
    with pytest.raises(JaxlocError, match="robust_loss"):
        RefineConfig(robust_loss="tukey")
    with pytest.raises(JaxlocError, match="query image has shape"):
        refine_pose(render_fn, query[:50], CAMERA, np.eye(4), CONFIG)
    with pytest.raises(JaxlocError, match="initial pose"):
        refine_pose(render_fn, query, CAMERA, np.eye(3), CONFIG)


def test_render_once_then_refine_equals_refine(plane_case):
    """render_reference + refine_pose(rendered=...) is the same computation as refine_pose."""
    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.02, 0.5, seed=5)
    key = jax.random.PRNGKey(3)
    rendered = render_reference(render_fn, query, CAMERA, T_init, LIGHT, key)
    assert rendered[0].shape == (LIGHT.num_pixels, 2) and rendered[1].shape == (LIGHT.num_pixels, 3)
    a = refine_pose(render_fn, query, CAMERA, T_init, LIGHT, key)
    b = refine_pose(render_fn, query, CAMERA, T_init, LIGHT, key, rendered=rendered)
    np.testing.assert_allclose(np.asarray(a.T_world_cam), np.asarray(b.T_world_cam), atol=1e-6)
    assert int(a.status) == int(b.status)


def test_coarse_pose_is_taken_only_if_it_lowers_the_sharp_cost(plane_case):
    """The sharp solve starts from the blurred levels' pose only when that pose lowers the
    sharp cost: from a start 1 cm off, the true correction is taken (with the residuals
    there), and a pose 2 cm farther off is replaced by zero (with the start's residuals)."""
    render_fn, query, T_gt = plane_case
    config = dataclasses.replace(CONFIG, photometric=False)   # the pose's 6 parameters only
    T_init = _perturb(T_gt, 0.01, 0.3, seed=3)
    uv, rgb, depth = render_reference(render_fn, query, CAMERA, T_init, config)
    base = problem_from(jnp.asarray(query), CAMERA, uv, rgb, depth, config)
    zero = jnp.zeros(6, jnp.float32)
    r0, valid0 = residual_and_mask(zero, base)
    e2_0 = jnp.sum(r0 * r0, -1)
    n = config.num_pixels // 4
    # exp(delta) = T_cam_world_gt @ T_world_cam_init: the correction that reaches the truth
    good = jnp.asarray(se3_log(jnp.asarray(np.linalg.inv(T_gt) @ T_init, jnp.float32)))
    bad = good + jnp.asarray([0.02, -0.02, 0.0, 0.0, 0.0, 0.0], jnp.float32)
    delta, e2, valid = coarse_or_start(good, base, e2_0, valid0, n, config)
    r_good, _ = residual_and_mask(good, base)
    np.testing.assert_array_equal(np.asarray(delta), np.asarray(good))
    np.testing.assert_allclose(np.asarray(e2), np.asarray(jnp.sum(r_good * r_good, -1)[:n]),
                               rtol=1e-5)  # float32, fused differently
    delta, e2, valid = coarse_or_start(bad, base, e2_0, valid0, n, config)
    np.testing.assert_array_equal(np.asarray(delta), np.zeros(6))
    np.testing.assert_array_equal(np.asarray(e2), np.asarray(e2_0[:n]))
    assert e2.shape == valid.shape == (n,)



def test_presets_and_status_codes():
    """``default`` is today's RefineConfig(); every preset is a valid config; the integer
    codes map through the one table to the Status strings results.json carries."""
    assert PRESETS["default"] == RefineConfig() and get_preset("paper").solver == "adam"
    assert all(isinstance(c, RefineConfig) for c in PRESETS.values())
    with pytest.raises(JaxlocError, match="refine preset"):
        get_preset("fastest")
    assert STATUS_NAMES == tuple(s.value for s in REFINE_CODES)
    assert REFINE_CODES[STATUS_REFINED] is Status.REFINED
    assert REFINE_CODES[STATUS_TOO_FEW_VALID] is Status.FALLBACK_TOO_FEW_VALID
    assert len(set(Status)) == len({s.value for s in Status})  # no two names share a string


def test_failed_statuses_are_the_ones_without_a_pose():
    no_pose = {s for s in Status if s.failed}
    assert Status.ERROR in no_pose and Status.PNP_NO_CONSENSUS in no_pose
    assert not ({Status.OK, Status.REFINED, Status.PNP_ONLY, Status.FALLBACK_INCONSISTENT,
                 *REFINE_CODES} & no_pose)
    assert all(s.value.startswith("pnp failed:") for s in no_pose - {Status.ERROR})


@pytest.mark.parametrize("parts", [2, 4])
def test_render_reference_in_parts_equals_one_render(monkeypatch, parts):
    """The render-once step split over threads renders exactly what one render does: every
    ray is rendered alone (a neural map, so the marched rendering's passes are exercised)."""
    from jaxloc.refine import solve
    from jaxloc.render import render_pixels
    from _map_fixtures import camera, plane_map, render_plane

    nmap, cam = plane_map(voxel=0.02, half=1.2), camera()   # the plane fills the image
    render_fn = jax.tree_util.Partial(render_pixels, nmap)
    T = np.eye(4)
    query, _ = render_plane(T, cam)
    config = dataclasses.replace(LIGHT, num_pixels=256, margin_px=2)
    monkeypatch.setattr(solve, "render_parts", lambda n: 1)
    one = render_reference(render_fn, query, cam, T, config)
    monkeypatch.setattr(solve, "render_parts", lambda n: parts)
    split = render_reference(render_fn, query, cam, T, config)
    assert np.asarray(one[2] > 0).sum() > 200   # the pixels see the plane
    for a, b in zip(one, split):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_render_parts_are_equal_and_bounded(monkeypatch):
    from jaxloc import threads
    from jaxloc.refine import solve

    monkeypatch.setattr(threads, "cores", lambda: 3)
    assert solve.render_parts(4096) == 2          # 3 cores, but 3 does not divide 4096
    assert solve.render_parts(3072) == 3
    assert solve.render_parts(1500) == 1          # parts of at least RENDER_PART_MIN_PIXELS
    monkeypatch.setattr(threads, "cores", lambda: 16)
    assert solve.render_parts(4096) == 4
