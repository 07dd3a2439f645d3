"""Tests of the rendering-based refinement on an analytic textured scene."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc import textured_planes
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, pose_error, se3_exp
from jaxloc.refine import (STATUS_REFINED, STATUS_TOO_FEW_VALID, RefineConfig, refine_batch,
                           refine_pose, sample_pixels)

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
        cfg = dataclasses.replace(CONFIG, robust_loss=loss)
        res = refine_pose(render_fn, occluded, CAMERA, T_init, cfg, jax.random.PRNGKey(0))
        errors[loss] = float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0])
    for loss in ("cauchy", "geman_mcclure"):
        assert errors[loss] < 0.1 * errors["none"], errors
        assert errors[loss] < 1e-2, errors  # from a 3 cm start (plain LM: ~20 cm, dragged off)


def test_covariance_symmetric_psd_and_shrinks_with_more_pixels(plane_case):
    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.02, 0.5, seed=5)
    traces = []
    for n in (512, 4096):
        cfg = dataclasses.replace(LIGHT, num_pixels=n)
        res = refine_pose(render_fn, query, CAMERA, T_init, cfg, jax.random.PRNGKey(0))
        cov = np.asarray(res.covariance, np.float64)
        assert int(res.status) == STATUS_REFINED
        np.testing.assert_allclose(cov, cov.T, rtol=1e-6, atol=1e-18)
        assert np.linalg.eigvalsh(cov).min() > 0
        traces.append(np.trace(cov))
    assert traces[1] < 0.5 * traces[0]


@pytest.mark.slow
def test_backends_and_ablations_agree_on_the_plane(plane_case):
    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.03, 1.0, seed=6)
    errors = {}
    for solver in ("lm", "jaxopt_lm", "gauss_newton", "adam", "photometric"):
        cfg = dataclasses.replace(CONFIG, solver=solver, num_pixels=1024)
        res = refine_pose(render_fn, query, CAMERA, T_init, cfg, jax.random.PRNGKey(0))
        errors[solver] = float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0])
    assert max(errors.values()) < 5e-3, errors  # all improve on the 3 cm start
    assert abs(errors["lm"] - errors["jaxopt_lm"]) < 5e-4, errors
    huber = dataclasses.replace(CONFIG, robust_loss="huber", num_pixels=1024)
    res = refine_pose(render_fn, query, CAMERA, T_init, huber, jax.random.PRNGKey(0))
    assert float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0]) < 5e-3


@pytest.mark.slow
def test_no_depth_mask_flag_and_rerender_run(plane_case):
    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.03, 1.0, seed=8)
    for cfg in (dataclasses.replace(CONFIG, depth_mask=False),
                dataclasses.replace(CONFIG, rerenders=2, sampling="gradient")):
        res = refine_pose(render_fn, query, CAMERA, T_init, cfg)
        assert int(res.status) == STATUS_REFINED
        assert float(pose_error(jnp.asarray(T_gt), res.T_world_cam)[0]) < _SMALL_PLANE_T_M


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
    from jaxloc.refine import render_reference

    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.02, 0.5, seed=5)
    key = jax.random.PRNGKey(3)
    rendered = render_reference(render_fn, query, CAMERA, T_init, LIGHT, key)
    assert rendered[0].shape == (LIGHT.num_pixels, 2) and rendered[1].shape == (LIGHT.num_pixels, 3)
    a = refine_pose(render_fn, query, CAMERA, T_init, LIGHT, key)
    b = refine_pose(render_fn, query, CAMERA, T_init, LIGHT, key, rendered=rendered)
    np.testing.assert_allclose(np.asarray(a.T_world_cam), np.asarray(b.T_world_cam), atol=1e-6)
    assert int(a.status) == int(b.status)


@pytest.mark.parametrize("loss", ["cauchy", "huber", "geman_mcclure"])
def test_robust_residual_squared_norm_is_the_robust_cost(loss):
    """One least-squares solve minimises sum rho(|r_i|^2): the scaled rows' squared norms equal
    rho in closed form (Cauchy k^2 log(1 + e^2/k^2); Huber e^2 inside k, 2 k e - k^2 beyond;
    Geman-McClure e^2 / (1 + e^2/k^2)), across the small-residual series branch and large
    residuals."""
    from jaxloc.refine import _robust_residual
    from jaxloc.warp import WarpProblem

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
    out = np.asarray(_robust_residual(jnp.zeros(6), (problem, jnp.float32(k)), config), np.float64)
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
    from jaxloc.refine import _robust_rho, _robust_weight
    with jax.enable_x64(True):
        config = RefineConfig(robust_loss=loss)
        k = config.robust_scale
        e2 = np.r_[1e-10, 1e-6, 1e-4, 0.9 * k * k, 1.1 * k * k, 1e-3, 0.01, 0.5]
        e, x = np.sqrt(e2), e2 / k**2
        rho = {"none": e2, "huber": np.where(e <= k, e2, 2 * k * e - k * k),
               "cauchy": k * k * np.log1p(x), "geman_mcclure": e2 / (1 + x)}[loss]
        weight = {"none": np.ones_like(e2), "huber": np.minimum(1.0, k / e),
                  "cauchy": 1 / (1 + x), "geman_mcclure": 1 / (1 + x) ** 2}[loss]
        np.testing.assert_allclose(np.asarray(_robust_rho(jnp.asarray(e2), config)), rho,
                                   rtol=1e-12)
        np.testing.assert_allclose(np.asarray(_robust_weight(jnp.asarray(e2), config, k)),
                                   weight, rtol=1e-12)


def _random_problem(n=300, seed=2):
    from jaxloc.warp import gaussian_blur, make_problem
    rng = np.random.default_rng(seed)
    camera = Camera.create(80.0, 80.0, 47.5, 35.5, 96, 72)
    image = gaussian_blur(jnp.asarray(rng.random((72, 96, 3))), 2.0)
    uv = jnp.asarray(np.stack([rng.uniform(-5, 100, n), rng.uniform(15, 57, n)], -1))
    weight = jnp.asarray((rng.random(n) > 0.1) * rng.uniform(0.5, 2.0, n))
    return make_problem(image, camera, uv, jnp.asarray(rng.random((n, 3))),
                        jnp.asarray(rng.uniform(1.0, 3.0, n)), weight)


@pytest.mark.parametrize("loss", ["cauchy", "huber", "geman_mcclure", "none"])
def test_solver_jacobian_matches_autodiff_x64(loss):
    """The least-squares residual's custom JVP (analytic robust chain) against jax.jacfwd of
    the plain-autodiff robust residual, at two robust scales (small- and large-x branches)."""
    from jaxloc.refine import _lsq_residual, _robust_residual
    from jaxloc.warp import residual
    with jax.enable_x64(True):
        problem = _random_problem()
        config = RefineConfig(robust_loss=loss)
        delta = jnp.asarray([0.01, -0.02, 0.015, 0.01, 0.005, -0.01])
        for k in ((None,) if loss == "none" else (0.05, 0.3)):
            kk = None if k is None else jnp.asarray(k)
            if kk is None:
                ref = jax.jacfwd(lambda d: residual(d, problem).T)(delta)
            else:
                ref = jax.jacfwd(lambda d: _robust_residual(d, (problem, kk), config).T)(delta)
            got = jax.jacfwd(lambda d: _lsq_residual(d, (problem, kk), config))(delta)
            np.testing.assert_allclose(np.asarray(got), np.asarray(ref), atol=1e-12)
            assert float(jnp.abs(ref).max()) > 0.1


def test_covariance_equals_autodiff_left_perturbation_x64():
    """sigma^2 (J^T J)^-1 with J from the analytic chain equals the one with J = jacfwd of
    eps -> residual(log(exp(eps) T)) (the definition)."""
    from jaxloc.geometry import se3_log
    from jaxloc.refine import _covariance_from, _log_left_jacobian
    from jaxloc.warp import residual, residual_and_jacobian, residual_and_mask
    with jax.enable_x64(True):
        problem = _random_problem()
        T = se3_exp(jnp.asarray([0.02, 0.01, -0.03, 0.02, -0.01, 0.03]))
        J = jax.jacfwd(lambda e: residual(se3_log(se3_exp(e) @ T), problem).ravel())(jnp.zeros(6))
        r = residual(se3_log(T), problem).ravel()
        n_valid = int(jnp.sum(residual_and_mask(se3_log(T), problem)[1]))
        H = J.T @ J
        want = jnp.sum(r * r) / (3 * n_valid - 6) * jnp.linalg.inv(H + 1e-9 * jnp.trace(H) / 6
                                                                  * jnp.eye(6))
        r_got, J_got, valid = residual_and_jacobian(se3_log(T), problem)
        got = _covariance_from(r_got, J_got, valid, _log_left_jacobian(T))
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-9,
                                   atol=1e-12 * float(jnp.abs(want).max()))


def test_half_resolution_camera_matches_the_averaged_image():
    """A 2x2-averaged image of a linear ramp, read at a point's projection with the halved
    camera, equals the full-resolution ramp at the full-resolution projection (box averaging
    keeps linear images exact at pixel centres; this pins the half-pixel offset)."""
    from jaxloc.geometry import project
    from jaxloc.refine import _half_resolution
    from jaxloc.warp import bilinear_sample
    camera = Camera.create(80.0, 75.0, 47.5, 35.5, 96, 72)
    v, u = np.mgrid[0:72, 0:96].astype(np.float32)
    ramp = np.stack([0.01 * u, 0.02 * v, 0.003 * u + 0.004 * v + 0.1], -1)
    half, cam_half = _half_resolution(jnp.asarray(ramp), camera)
    assert half.shape == (36, 48, 3) and (cam_half.width, cam_half.height) == (48, 36)
    rng = np.random.default_rng(0)
    xyz = jnp.asarray(np.c_[rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(1.5, 2.5, 50)],
                      jnp.float32)
    uv_full, _ = project(camera, xyz)
    uv_half, _ = project(cam_half, xyz)
    got, _ = bilinear_sample(half, uv_half)
    want, _ = bilinear_sample(jnp.asarray(ramp), uv_full)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5)


def test_reduced_residual_has_the_cost_and_gauss_newton_model_of_the_full_one_x64():
    """The 7 residuals optimistix minimises, f = [L^-1 J^T r, s] with Jacobian [L^T; 0]: for
    any step, |f + [L^T step; 0]|^2 equals |r + J step|^2 of the 3n robust residuals (same
    cost at step 0, same gradient, same Gauss-Newton matrix), to the Cholesky's relative
    jitter of 1e-7."""
    from jaxloc.refine import _reduced_terms, _robust_residual_and_jacobian
    with jax.enable_x64(True):
        problem = _random_problem()
        config = RefineConfig()
        delta = jnp.asarray([0.01, -0.02, 0.015, 0.01, 0.005, -0.01])
        k = jnp.asarray(0.05)
        r, J = _robust_residual_and_jacobian(delta, problem, k, config)
        f, L = _reduced_terms(delta, problem, k, config)
        M = np.asarray(J).reshape(6, -1)
        np.testing.assert_allclose(np.asarray(L @ L.T), M @ M.T,
                                   atol=1e-6 * np.abs(M @ M.T).max())
        rng = np.random.default_rng(0)
        for step in [np.zeros(6)] + [rng.normal(size=6) * 0.01 for _ in range(3)]:
            want = np.sum((np.asarray(r).ravel() + step @ M) ** 2)
            got = np.sum((np.asarray(f) + np.r_[np.asarray(L).T @ step, 0.0]) ** 2)
            np.testing.assert_allclose(got, want, rtol=1e-7)


def test_reduced_lm_takes_the_steps_of_the_full_residual_lm_x64():
    """optimistix LM on the reduced residual and on the 3n robust residuals, both in the
    whitened tangent y = W delta and run for the same fixed number of steps (tolerances 0):
    the same iterates to 1e-8 (rejected steps and damping included)."""
    import dataclasses
    import optimistix as optx
    from jaxloc.refine import _lsq_residual, _metric, _solve
    from jaxloc.warp import residual_and_jacobian
    with jax.enable_x64(True):
        problem = _random_problem(n=600)
        config = dataclasses.replace(RefineConfig(), rtol=0.0, atol=0.0)
        k = jnp.asarray(0.1)
        start = jnp.asarray([0.02, -0.01, 0.01, 0.01, -0.01, 0.005])
        _, J0, valid0 = residual_and_jacobian(start, problem)
        W = _metric(J0, valid0)

        def full_residual(y, args):
            delta = jax.scipy.linalg.solve_triangular(W, y, lower=False)
            return _lsq_residual(delta, args, config)

        moved = []
        for steps in (1, 4, 8, 12):
            got, ok, n = _solve(problem, start, config, steps, k)
            full = optx.least_squares(full_residual, optx.LevenbergMarquardt(rtol=0.0, atol=0.0),
                                      W @ start, args=(problem, k), max_steps=steps,
                                      throw=False)
            want = jax.scipy.linalg.solve_triangular(W, full.value, lower=False)
            assert bool(ok) and int(n) == steps
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-8)
            moved.append(float(jnp.max(jnp.abs(got - start))))
        assert moved[-1] > 1e-4  # the comparison covers accepted steps, not only the start


def test_metric_measures_rms_residual_change_x64():
    """|W s|^2 = |J s|^2 / (3 n_valid): the termination test's step size is the RMS change
    of the valid residuals to first order."""
    from jaxloc.refine import _metric
    from jaxloc.warp import residual_and_jacobian
    with jax.enable_x64(True):
        problem = _random_problem()
        r, J, valid = residual_and_jacobian(jnp.zeros(6), problem)
        W = _metric(J, valid)
        step = jnp.asarray([1e-3, 2e-3, -1e-3, 1e-3, 0.0, -2e-3])
        want = float(jnp.sum(jnp.tensordot(step, J, 1) ** 2) / (3 * jnp.sum(valid)))
        np.testing.assert_allclose(float(jnp.sum((W @ step) ** 2)), want, rtol=1e-6)
        assert np.allclose(np.tril(np.asarray(W), -1), 0)


def test_coarse_pose_is_taken_only_if_it_lowers_the_sharp_cost(plane_case):
    """The sharp solve starts from the blurred levels' pose only when that pose lowers the
    sharp cost: from a start 1 cm off, the true correction is taken (with the residuals
    there), and a pose 2 cm farther off is replaced by zero (with the start's residuals)."""
    from jaxloc.geometry import se3_log
    from jaxloc.refine import _coarse_or_start, _problem_from, render_reference
    from jaxloc.warp import residual_and_mask
    render_fn, query, T_gt = plane_case
    T_init = _perturb(T_gt, 0.01, 0.3, seed=3)
    uv, rgb, depth = render_reference(render_fn, query, CAMERA, T_init, CONFIG)
    base = _problem_from(jnp.asarray(query), CAMERA, uv, rgb, depth, CONFIG)
    zero = jnp.zeros(6, jnp.float32)
    r0, valid0 = residual_and_mask(zero, base)
    e2_0 = jnp.sum(r0 * r0, -1)
    n = CONFIG.num_pixels // 4
    # exp(delta) = T_cam_world_gt @ T_world_cam_init: the correction that reaches the truth
    good = jnp.asarray(se3_log(jnp.asarray(np.linalg.inv(T_gt) @ T_init, jnp.float32)))
    bad = good + jnp.asarray([0.02, -0.02, 0.0, 0.0, 0.0, 0.0], jnp.float32)
    delta, e2, valid = _coarse_or_start(good, base, e2_0, valid0, n, CONFIG)
    r_good, _ = residual_and_mask(good, base)
    np.testing.assert_array_equal(np.asarray(delta), np.asarray(good))
    np.testing.assert_allclose(np.asarray(e2), np.asarray(jnp.sum(r_good * r_good, -1)[:n]),
                               rtol=1e-5)  # float32, fused differently
    delta, e2, valid = _coarse_or_start(bad, base, e2_0, valid0, n, CONFIG)
    np.testing.assert_array_equal(np.asarray(delta), np.zeros(6))
    np.testing.assert_array_equal(np.asarray(e2), np.asarray(e2_0[:n]))
    assert e2.shape == valid.shape == (n,)
