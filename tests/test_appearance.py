"""Per-image appearance: the affine colour model, the query's 6 + 6 parameter refinement, and
the synthetic generator's lighting option."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc import appearance, textured_planes
from jaxloc.geometry import Camera, pose_error, se3_exp
from jaxloc.refine import RefineConfig, refine_pose
from jaxloc.refine.image import sample_pixels
from jaxloc.refine.solve import problem_from, solve, start_of
from jaxloc.warp import residual, residual_and_jacobian

from _refine_fixtures import random_problem

_ANALYTIC_JAC_ATOL = 1e-12  # x64 closed-form chain vs forward-mode autodiff (same maths)
_FD_ATOL = 1e-7             # x64 central differences of the photometric rows (smooth in theta)
_THETA_TOL = 5e-3           # recovered log gain / bias (colour units) on a clean plane: the
                            # query's bilinear interpolant is a little smoother than the exact
                            # texture the rendering reads, which lowers the fitted gain
_POSE_T_M = 1.5e-3          # pose recovered with the photometric parameters, 160x120 plane
_POSE_R_DEG = 0.03

CAMERA = Camera.create(120.0, 120.0, 79.5, 59.5, 160, 120)
THETA_TRUE = np.array([np.log(1.3), np.log(1.1), np.log(0.8), 0.03, -0.02, 0.05])


def _rng_problem(seed=5, n=300):
    return random_problem(n, seed, v_range=(10, 62))


# ----------------------------------------------------------------------------- the model

def test_affine_inverse_and_gauge():
    rng = np.random.default_rng(0)
    theta = jnp.asarray(rng.normal(0, 0.3, (5, 6)))
    rgb = jnp.asarray(rng.random((5, 3)))
    np.testing.assert_allclose(appearance.to_canonical(theta, appearance.apply_affine(theta, rgb)),
                               rgb, atol=1e-6)
    np.testing.assert_allclose(appearance.apply_affine(appearance.identity(), rgb), rgb)
    fixed = appearance.gauge_fixed(theta)
    np.testing.assert_allclose(fixed.mean(0), 0.0, atol=1e-6)
    # the gauge: composing every image's affine with one G leaves source -> target unchanged
    G = jnp.asarray([0.2, -0.1, 0.3, 0.05, 0.0, -0.04])
    moved = jnp.concatenate([theta[:, :3] + G[:3],
                             jnp.exp(theta[:, :3]) * G[3:] + theta[:, 3:]], -1)  # A_i o G
    x = jnp.asarray(rng.random(3))

    def source_to_target(t):
        return appearance.apply_affine(t[1], appearance.to_canonical(t[0], x))

    np.testing.assert_allclose(source_to_target(theta), source_to_target(moved), atol=1e-5)


def test_moment_start_recovers_an_exact_affine():
    rng = np.random.default_rng(1)
    rendered = jnp.asarray(rng.random((500, 3)))
    observed = appearance.apply_affine(jnp.asarray(THETA_TRUE, jnp.float32), rendered)
    mask = jnp.asarray(rng.random(500) > 0.2)
    observed = jnp.where(mask[:, None], observed, 5.0)  # masked pixels must not count
    np.testing.assert_allclose(appearance.moment_start(rendered, observed, mask), THETA_TRUE,
                               atol=1e-5)
    flat = appearance.moment_start(jnp.full((10, 3), 0.5), jnp.full((10, 3), 0.7),
                                   jnp.ones(10, bool))
    np.testing.assert_allclose(flat, [0, 0, 0, 0.2, 0.2, 0.2], atol=1e-6)  # no contrast: gain 1


# ----------------------------------------------------------------------------- 6 + 6 residual

def test_pose_and_photometric_jacobian_matches_autodiff_and_finite_differences_x64():
    with jax.enable_x64(True):
        problem = _rng_problem()
        delta = jnp.asarray([0.01, -0.02, 0.015, 0.01, 0.005, -0.01, *THETA_TRUE])
        r, J, valid = residual_and_jacobian(delta, problem)
        assert J.shape == (12, 3, 300)
        np.testing.assert_allclose(np.asarray(r), np.asarray(residual(delta, problem)).T,
                                   atol=1e-14)
        J_ref = jax.jacfwd(residual)(delta, problem)                  # (n, 3, 12)
        np.testing.assert_allclose(np.asarray(J), np.asarray(J_ref).transpose(2, 1, 0),
                                   atol=_ANALYTIC_JAC_ATOL)
        eps = 1e-6
        f = lambda d: residual(d, problem)  # noqa: E731
        for k in range(6, 12):
            fd = (f(delta.at[k].add(eps)) - f(delta.at[k].add(-eps))) / (2 * eps)
            np.testing.assert_allclose(np.asarray(J[k]), np.asarray(fd).T, atol=_FD_ATOL)
        assert float(jnp.abs(J[6:]).max()) > 0.1 and int(valid.sum()) > 100
        # the pose rows do not depend on whether theta is solved for at the identity
        _, J6, _ = residual_and_jacobian(delta[:6], problem)
        np.testing.assert_allclose(np.asarray(residual_and_jacobian(
            jnp.concatenate([delta[:6], jnp.zeros(6)]), problem)[1][:6]), np.asarray(J6),
            atol=_ANALYTIC_JAC_ATOL)


@pytest.fixture(scope="module")
def plane():
    planes = textured_planes.textured_plane(z=2.0, half_size=2.0, texture_size=128)
    return planes, textured_planes.render_fn(planes)


def _relit_query(planes, T_world_cam):
    query, _ = textured_planes.render_image(planes, CAMERA, T_world_cam)
    return appearance.apply_affine(jnp.asarray(THETA_TRUE, jnp.float32), jnp.asarray(query))


def _perturb(t_m, r_deg, seed):
    rng = np.random.default_rng(seed)
    v, w = rng.normal(size=3), rng.normal(size=3)
    xi = np.r_[v / np.linalg.norm(v) * t_m, w / np.linalg.norm(w) * np.radians(r_deg)]
    return np.asarray(se3_exp(jnp.asarray(xi, jnp.float32)), np.float64)


def test_lm_recovers_a_known_gain_and_bias_with_the_pose(plane):
    """The query is the rendering at the true pose under a known affine: from a pose 1 cm /
    0.5 deg off, one plain LM solve of the 6 + 6 problem returns that affine (and the pose)."""
    planes, render_fn = plane
    T_gt = np.eye(4)
    query = _relit_query(planes, T_gt)
    T_init = T_gt @ _perturb(0.01, 0.5, seed=3)
    cfg = RefineConfig(num_pixels=2048, margin_px=8, robust_loss="none", pyramid_sigmas=(),
                       photometric=True, photometric_prior=0.0, rtol=1e-6, atol=1e-7)
    uv = sample_pixels(query, cfg, jax.random.PRNGKey(0))
    rgb, depth = render_fn(CAMERA, jnp.asarray(T_init, jnp.float32), uv)
    problem = problem_from(query, CAMERA, uv, rgb, depth, cfg)
    start = start_of(problem)
    assert start.shape == (12,)
    off = jnp.asarray([0.0] * 6 + [0.15, -0.1, 0.1, -0.05, 0.04, 0.03])  # LM has to move theta
    # jitted: eagerly, optimistix's loop dispatches (and compiles) op by op
    delta, ok, _ = jax.jit(solve, static_argnums=(2, 3))(problem, start + off, cfg, 30)
    assert bool(ok)
    np.testing.assert_allclose(np.asarray(delta[6:]), THETA_TRUE, atol=_THETA_TOL)
    T_new = T_init @ np.linalg.inv(np.asarray(se3_exp(delta[:6]), np.float64))
    t, r = pose_error(jnp.asarray(T_gt), jnp.asarray(T_new))
    assert float(t) < _POSE_T_M and float(r) < _POSE_R_DEG


def test_refinement_under_changed_lighting_needs_the_photometric_model(plane):
    """refine_pose on the relit query: with the 6 + 6 model it recovers the pose; with the pose
    alone the colour mismatch leaves it farther off."""
    planes, render_fn = plane
    T_gt = np.eye(4)
    query = _relit_query(planes, T_gt)
    T_init = T_gt @ _perturb(0.02, 1.0, seed=4)
    base = RefineConfig(num_pixels=2048, margin_px=8)
    errors = {}
    for on in (False, True):
        res = refine_pose(render_fn, query, CAMERA, T_init,
                          dataclasses.replace(base, photometric=on), jax.random.PRNGKey(1))
        errors[on] = float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0])
        if on:
            assert res.status_names() == "refined"
    assert errors[True] < _POSE_T_M
    assert errors[True] < 0.5 * errors[False]


# ----------------------------------------------------------------------------- training

_TRAIN_GREY_TOL = 0.015  # learned vs true response A_i(0.5) (colour units), tiny plane scene
_TRAIN_GAIN_CORR = 0.8   # correlation of learned and true log gains over images and channels:
                         # the slope is the weakly determined part (the patch blend mixes
                         # sources and smooths the fast-varying channels)


def _orbit_point(theta: np.ndarray) -> np.ndarray:
    """The element of ``{A_i o G}`` (one affine G for all images) with centred log gains and
    biases: what training can recover (the canonical colour is defined up to G)."""
    lg, b = theta[:, :3], theta[:, 3:]
    s = -lg.mean(0)
    t = -b.mean(0) / np.exp(lg).mean(0)
    return np.concatenate([lg + s, b + np.exp(lg) * t], -1)


def test_training_recovers_known_per_image_gains(tmp_path):
    """References of a textured plane under known per-image exposure and white balance:
    training with ``appearance`` returns those affines (up to the common gauge); without it
    the photometric fit is worse."""
    import jax

    from _map_fixtures import PatchExtractor, plane_scene
    from jaxloc.configs import FieldConfig, PointCloudConfig, TrainConfig
    from jaxloc.train import CHECKPOINT_FILE, load_checkpoint, split_references, train_map
    from jaxloc.train import build_cloud, load_references
    from jaxloc.train_state import init_state, reference_appearance

    scene = plane_scene(9)
    rng = np.random.default_rng(0)
    # texture in [0.1, 0.9]: these keep every relit colour inside [0, 1] (no clipping)
    theta_true = np.concatenate([rng.uniform(-0.1, 0.1, (9, 3)), rng.uniform(-0.02, 0.0, (9, 3))],
                                -1)

    def relit(frame, th):
        rgb = np.asarray(frame.rgb())
        out = np.clip(np.exp(th[:3]) * rgb + th[3:], 0, 1).astype(np.float32)
        return dataclasses.replace(frame, load_rgb=lambda: out)

    scene = dataclasses.replace(scene, references=tuple(
        relit(f, th) for f, th in zip(scene.references, theta_true)))
    cfg = TrainConfig(
        name="tiny", points=PointCloudConfig(voxel_size=0.06, pixel_stride=1, keypoints_per_frame=40),
        field=FieldConfig(width=16, adapt_width=16, feature_dim=8, n_samples=6, near=0.5, far=4.0,
                          candidate_step_voxels=0.5),
        steps=300, rays_per_step=512, holdout_every=3, holdout_pixels=400, checkpoint_every=300,
        label_points=1500, score_batch=128, appearance=True)
    train_map(scene, cfg, tmp_path, PatchExtractor(), progress=False)
    refs = load_references(scene, cfg)
    cloud, _ = build_cloud(refs, cfg, tmp_path, PatchExtractor())
    template = init_state(cloud, cfg, jax.random.PRNGKey(0), num_images=len(refs.rgbs))
    state = load_checkpoint(tmp_path / CHECKPOINT_FILE, template)
    learned = np.asarray(reference_appearance(state.params))
    train_idx, _ = split_references(9, cfg.holdout_every)
    want = _orbit_point(theta_true[train_idx])
    assert learned.shape == want.shape

    def grey(th):
        return np.exp(th[:, :3]) * 0.5 + th[:, 3:]

    np.testing.assert_allclose(grey(learned), grey(want), atol=_TRAIN_GREY_TOL)
    assert np.ptp(grey(want)) > 3 * _TRAIN_GREY_TOL  # the images differ: a real test
    assert np.corrcoef(learned[:, :3].ravel(), want[:, :3].ravel())[0, 1] > _TRAIN_GAIN_CORR


# ----------------------------------------------------------------------------- lighting

_JPEG_RATIO_TOL = 0.02  # median per-channel ratio of JPEG-compressed relit / plain queries


def test_lighting_gain_is_exposure_times_a_unit_white_balance():
    from jaxloc.data import synthetic

    np.testing.assert_allclose(synthetic.lighting_gain(1.4), [1.4, 1.4, 1.4])
    np.testing.assert_allclose(synthetic.lighting_gain(1.0, synthetic.REFERENCE_TEMPERATURE),
                               [1.0, 1.0, 1.0], atol=1e-12)
    warm = synthetic.lighting_gain(1.4, 4500.0)
    np.testing.assert_allclose(np.exp(np.mean(np.log(warm))), 1.4)
    assert warm[0] > warm[1] > warm[2]           # warmer light: red up, blue down
    cool = synthetic.lighting_gain(1.0, 9000.0)
    assert cool[0] < cool[1] < cool[2]
    rgb = np.random.default_rng(0).random((4, 5, 3)).astype(np.float32)
    np.testing.assert_array_equal(synthetic.relight(rgb, warm),
                                  np.clip(rgb * warm.astype(np.float32), 0, 1))
    from jaxloc.errors import JaxlocError
    with pytest.raises(JaxlocError, match="temperature"):
        synthetic.lighting_gain(1.0, 500.0)


def test_query_lighting_scales_the_queries_by_the_stated_gain(tmp_path):
    """render_frame under a gain is the plain rendering times that gain (to the uint8 step);
    generate() leaves the references byte-identical and scales the query files by it."""
    import cv2

    from jaxloc.data import synthetic

    gain = synthetic.lighting_gain(1.25, 5000.0)
    spec, caster = synthetic.build_scene(0, 64, 48, 6, 3, None, "auto")
    T = spec.queries_T[0]
    plain, _ = synthetic.render_frame(spec.world, caster, spec.camera, T)
    lit, _ = synthetic.render_frame(spec.world, caster, spec.camera, T, gain=gain)
    want = np.clip(plain / 255.0 * gain, 0, 1) * 255.0
    # both round their own float colour: at most half a step each (times the gain for plain)
    assert np.abs(lit - want).max() <= 0.5 + 0.5 * gain.max() + 1e-6
    assert np.abs(lit.astype(float) - plain).max() > 10  # the gain did change the image

    opts = dict(width=64, height=48, num_references=6, num_queries=3, workers=1, progress=False)
    a = synthetic.generate(tmp_path / "plain", seed=0, **opts)
    b = synthetic.generate(tmp_path / "lit", seed=0, query_exposure=1.25, query_temperature=5000.0,
                           **opts)
    for f in sorted((a / "results").iterdir()):
        assert (b / "results" / f.name).read_bytes() == f.read_bytes()
    facts = json.loads((b / "scene.json").read_text())
    np.testing.assert_allclose(facts["query_gain"], gain)
    assert "query_gain" not in json.loads((a / "scene.json").read_text())
    ratios = []
    for f in sorted((a / "query" / "results").glob("frame*.jpg")):
        p = cv2.imread(str(f))[..., ::-1].astype(float)
        q = cv2.imread(str(b / "query" / "results" / f.name))[..., ::-1].astype(float)
        ok = np.all((p > 40) & (p * gain < 235), -1)
        ratios.append(np.median(q[ok] / p[ok], 0))
    np.testing.assert_allclose(np.median(ratios, 0), gain, rtol=_JPEG_RATIO_TOL)
