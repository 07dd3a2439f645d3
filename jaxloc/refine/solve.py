"""The refinement driver: one query from the render-once step to the accepted pose.

Per query (paper Sec. 3.3): sample N pixels and render the map there once, at the initial
(PnP) pose (:func:`render_reference`); solve for the pose update ``delta`` (SE(3) tangent,
translation first, a left perturbation of the world-to-camera pose) that minimises the
warping residual of :mod:`jaxloc.warp` (Eq. 10-11),

    T_cam_world = se3_exp(delta) @ T_cam_world_init,  i.e.
    T_world_cam = T_world_cam_init @ inv(se3_exp(delta)),

coarse to fine over a blurred query pyramid (:func:`jaxloc.refine.image.pyramid_level`), each
blurred level's pose kept only if it lowers the sharp cost (:func:`coarse_or_start`), then
up to ``robust_iterations`` robust solves on the sharp image, optionally R re-renders. The
refined pose is kept only if the cost went down on the pixels valid before and after and
enough pixels stayed valid; otherwise the PnP pose is returned with a status code saying why
(:data:`jaxloc.status.REFINE_CODES`), with the covariance of the returned pose
(:mod:`jaxloc.refine.covariance`). With ``RefineConfig.photometric`` the unknowns are
``[delta, theta]``, theta the query's affine colour (:mod:`jaxloc.appearance`), started from
the moment match of the rendered and observed colours (:func:`start_of`); the initial cost
of the acceptance test compares the initial and the refined pose each with its own best
affine (:func:`best_photometric`), so a refined pose is kept for a better alignment, not for
a better colour fit alone.

``render_fn(camera, T_world_cam, uv_pixels) -> (rgb (N, 3), depth_z (N,))``: camera-z depth,
0 = blank. Pass the neural map as ``jax.tree_util.Partial(render_pixels, nmap)`` so that its
arrays travel as jit arguments instead of being baked into the compiled code as constants.
"""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Float, Int

from jaxloc import threads
from jaxloc.appearance import affine_fit, apply_affine, moment_start
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, invert_pose, se3_exp, se3_log
from jaxloc.refine import ablations, lm
from jaxloc.refine.config import RefineConfig
from jaxloc.refine.covariance import covariance_from, log_left_jacobian
from jaxloc.refine.image import pyramid_level, sample_pixels
from jaxloc.refine.robust import adaptive_scale, robust_rho, robust_weight, scale_from
from jaxloc.status import REFINE_CODES, Status
from jaxloc.warp import (WarpProblem, bilinear_sample, first_pixels, make_problem,
                         residual_and_jacobian, residual_and_mask)

RenderFn = Callable[[Camera, Array, Array], tuple[Array, Array]]

# the integer codes of RefineResult.status (jit returns integers): indices into REFINE_CODES
STATUS_REFINED = REFINE_CODES.index(Status.REFINED)
STATUS_TOO_FEW_VALID = REFINE_CODES.index(Status.FALLBACK_TOO_FEW_VALID)
STATUS_COST_INCREASED = REFINE_CODES.index(Status.FALLBACK_COST_INCREASED)
STATUS_SOLVER_FAILED = REFINE_CODES.index(Status.FALLBACK_SOLVER_FAILED)
STATUS_NAMES = tuple(s.value for s in REFINE_CODES)

_SCALE_CHANGE = 0.25  # a further robust round runs only if the adaptive scale moved by this much


@struct.dataclass
class RefineResult:
    """Refined pose and diagnostics (batched along a leading axis by :func:`refine_batch`).

    ``status``: integer code, an index into :data:`jaxloc.status.REFINE_CODES`
    (:meth:`status_names` gives the :class:`jaxloc.status.Status`). ``cost_initial`` /
    ``cost_final``: mean robust cost (squared colour residual norm without a robust loss) of
    the first rendering's pixels that are valid at both the initial and the candidate pose, at
    the initial and at the candidate (refined, possibly rejected) pose. ``num_valid``: pixels
    valid at the candidate pose. ``covariance``: (6, 6) of the tangent (translation first) at
    the returned pose, left perturbation of T_cam_world.
    """

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    T_world_cam: Float[Array, "... 4 4"]
    status: Int[Array, "..."]
    cost_initial: Float[Array, "..."]
    cost_final: Float[Array, "..."]
    num_valid: Int[Array, "..."]
    covariance: Float[Array, "... 6 6"]
    num_steps: Int[Array, "..."]

    def status_names(self) -> list[Status] | Status:
        """The :class:`jaxloc.status.Status` of each query (a list for a batched result)."""
        codes = np.asarray(self.status)
        if codes.ndim == 0:
            return REFINE_CODES[int(codes)]
        return [REFINE_CODES[int(c)] for c in codes.ravel()]


# ----------------------------------------------------------------------------- solves

def solve(problem: WarpProblem, delta0, config: RefineConfig, max_steps: int, k=None,
          coarse: bool = False, W=None):
    """One solve of ``config.solver`` from ``delta0`` -> (delta, ok, num_steps); ``k`` =
    robust scale (None: plain residual); ``coarse``: a blurred pyramid level, solved to
    ``RefineConfig.coarse_tol_factor`` times looser tolerances; ``W``: the metric of the
    termination test (:func:`jaxloc.refine.lm.metric`; None: from the Jacobian at ``delta0``).

    ``ok`` is False on a solver error (singular system, non-finite values, divergence); running
    out of steps is not an error here (the caller's acceptance test judges the result).
    """
    if config.solver in ("lm", "gauss_newton"):
        delta, ok, steps = lm.solve_lm(problem, delta0, config, max_steps, k, coarse, W)
    elif config.solver == "jaxopt_lm":
        delta, ok, steps = ablations.solve_jaxopt_lm(problem, delta0, config, max_steps, k)
    else:  # adam on the warping loss
        delta, ok, steps = ablations.solve_adam(problem, delta0, config)
    finite = jnp.all(jnp.isfinite(delta))
    return jnp.where(finite, delta, delta0), ok & finite, jnp.asarray(steps, jnp.int32)


def _robust_solve(problem: WarpProblem, delta, config: RefineConfig, robust: bool,
                  max_steps: int, coarse: bool = False):
    """One solve of the warping cost from ``delta``; with a robust loss, of the robust cost at
    the adaptive scale taken from the residuals at ``delta``."""
    k = adaptive_scale(delta, problem, config) if robust else None
    return solve(problem, delta, config, max_steps, k, coarse)


def _sharp_rounds(problem: WarpProblem, delta, ok, steps, config: RefineConfig, robust: bool,
                  W, k0):
    """Up to ``robust_iterations`` robust solves on the sharp image (one without a robust
    loss), with the termination metric ``W``, the first at the robust scale ``k0``
    (:func:`jaxloc.refine.robust.scale_from` the residuals at ``delta``). A round runs only
    while the previous one moved the pose by more than the solver tolerance (in that metric)
    and the adaptive scale where it starts differs by more than ``_SCALE_CHANGE`` from the
    previous round's: with the same scale the solve would repeat the converged one (and cost
    two LM steps to say so)."""
    if not robust:
        new, ok_i, steps_i = solve(problem, delta, config, config.max_steps, W=W)
        return new, ok & ok_i, steps + steps_i
    rounds = config.robust_iterations

    def cond(carry):
        _, _, _, i, go, _ = carry
        return (i < rounds) & go

    def body(carry):
        delta, ok, steps, i, _, k = carry
        new, ok_i, steps_i = solve(problem, delta, config, config.max_steps, k, W=W)
        moved = (lm.step_norm(W @ (new - delta))
                 > config.atol + config.rtol * lm.step_norm(W @ new))
        k_next = adaptive_scale(new, problem, config)
        rescaled = jnp.abs(k_next - k) > _SCALE_CHANGE * k
        return new, ok & ok_i, steps + steps_i, i + 1, moved & rescaled, k_next

    carry = (delta, ok, steps, jnp.asarray(0, jnp.int32), jnp.asarray(True), k0)
    delta, ok, steps, _, _, _ = jax.lax.while_loop(cond, body, carry)
    return delta, ok, steps


# ----------------------------------------------------------------------------- one query

def _render_problem(render_fn, query_rgb, camera, T_world_cam, uv, config):
    rgb, depth = render_fn(camera, T_world_cam, uv)
    return problem_from(query_rgb, camera, uv, rgb, depth, config)


def problem_from(query_rgb, camera: Camera, uv, rgb, depth, config: RefineConfig
                 ) -> WarpProblem:
    """The warping problem of a rendering (the blank-depth mask as the pixels' weight); with
    ``config.photometric``, the photometric start is the moment match of the rendered colours
    and the query's at the same pixels (:func:`jaxloc.appearance.moment_start`)."""
    rgb = rgb.astype(query_rgb.dtype)
    depth = depth.astype(query_rgb.dtype)
    keep = (depth >= config.min_depth) if config.depth_mask else jnp.ones_like(depth, bool)
    theta0 = None
    if config.photometric:
        observed, inside = bilinear_sample(query_rgb, uv)
        theta0 = moment_start(rgb, observed, keep & inside)
    return make_problem(query_rgb, camera, uv, rgb, depth, keep.astype(query_rgb.dtype), theta0)


def start_of(problem: WarpProblem):
    """Where a solve of ``problem`` starts: the pose tangent 0, followed by the photometric
    start when the problem has one -> (6,) or (12,)."""
    zero = jnp.zeros(6, problem.rgb_rendered.dtype)
    if problem.photometric_start is None:
        return zero
    return jnp.concatenate([zero, problem.photometric_start])


_FIT_ROUNDS = 3  # re-weighted least-squares rounds of the initial pose's affine


def best_photometric(pose: Float[Array, "6"], theta, problem: WarpProblem,
                     config: RefineConfig):
    """The query's affine colour that best fits the rendering warped by ``pose`` under the
    acceptance test's robust cost (re-weighted least squares from ``theta``,
    :func:`jaxloc.appearance.affine_fit`) -> (6,). The acceptance test compares the initial
    and the refined pose each with its own best affine: the solver's affine minimises the
    robust cost at its adaptive scale, not the acceptance test's."""
    r_pose, valid = residual_and_mask(pose, problem)
    observed = r_pose + problem.rgb_rendered  # the query's colours there (where valid)
    for _ in range(_FIT_ROUNDS):
        e = observed - apply_affine(theta, problem.rgb_rendered)
        w = robust_weight(jnp.sum(e * e, -1), config, config.robust_scale)
        theta = affine_fit(problem.rgb_rendered, observed,
                           jnp.where(valid, w * problem.weight, 0.0))
    return theta


def mean_costs(e2_a, valid_a, e2_b, valid_b, config: RefineConfig):
    """Mean robust cost at two poses from their squared residual norms (n,) and masks, over
    the pixels valid at both -> (cost_a, cost_b); a non-finite cost_b is inf. The robust loss
    has the fixed ``robust_scale``, so the two poses compare on the same cost."""
    both = valid_a & valid_b
    n_both = jnp.maximum(jnp.sum(both), 1)

    def mean(e2):
        return jnp.sum(jnp.where(both, robust_rho(e2, config), 0)) / n_both

    cost_b = mean(e2_b)
    return mean(e2_a), jnp.where(jnp.isfinite(cost_b), cost_b, jnp.inf)


def coarse_or_start(delta, base: WarpProblem, e2_start, valid_start, n: int,
                    config: RefineConfig):
    """Where the sharp solve starts: the blurred levels' pose ``delta`` if it lowers the sharp
    cost on the first ``n`` pixels (the levels' own), else the start (:func:`start_of`), with
    the squared residual norms and mask there (n,), for the first robust scale.

    The blurred levels' optimum is biased and loose (few pixels, weak gradients): from a good
    start it can be farther off than the start. Judged on the level's pixels, a fraction of
    the cost of all pixels: the two costs are rarely close enough for the subset to matter."""
    r_c, valid_c = residual_and_mask(delta, first_pixels(base, n))
    e2_c = jnp.sum(r_c * r_c, -1)
    e2_s, valid_s = e2_start[:n], valid_start[:n]
    cost_start, cost_coarse = mean_costs(e2_s, valid_s, e2_c, valid_c, config)
    take = cost_coarse < cost_start
    return (jnp.where(take, delta, start_of(base)), jnp.where(take, e2_c, e2_s),
            jnp.where(take, valid_c, valid_s))


def _refine_one(render_fn, query_rgb, camera, T_world_cam_init, key, config: RefineConfig,
                rendered=None):
    """One query, traced inside jit -> :class:`RefineResult` (module docstring)."""
    if rendered is None:
        rendered = _render_reference(render_fn, query_rgb, camera, T_world_cam_init, key, config)
    uv, rgb_r, depth_r = rendered
    problem0 = problem_from(query_rgb, camera, uv, rgb_r, depth_r, config)
    start0 = start_of(problem0)
    # residuals (3, n) and Jacobian at the start: its acceptance cost and fallback covariance
    r0, J0, valid0 = residual_and_jacobian(start0, problem0)
    e2_0 = jnp.sum(r0 * r0, 0)
    ok, steps = jnp.asarray(True), jnp.asarray(0, jnp.int32)
    # The "adam" ablation is the paper's: one level, its own (L2-norm) loss, no re-weighting.
    robust = config.robust_loss != "none" and config.solver not in ("adam", "photometric")

    if config.solver == "photometric":
        T_final = ablations.photometric(render_fn, query_rgb, camera, T_world_cam_init, uv, config)
        steps = jnp.asarray(config.adam_steps, jnp.int32)
        photometric_final = start0[6:]
    else:
        sigmas = () if config.solver == "adam" else config.pyramid_sigmas
        coarse = [pyramid_level(query_rgb, camera, s) for s in sigmas]
        n_coarse = max(7, int(round(config.num_pixels * config.coarse_pixel_fraction)))
        T = T_world_cam_init
        for rnd in range(config.rerenders):
            if rnd == 0:
                base, e2_start, valid_start, J_start = problem0, e2_0, valid0, J0
            else:
                base = _render_problem(render_fn, query_rgb, camera, T, uv, config)
                r_start, J_start, valid_start = residual_and_jacobian(start_of(base), base)
                e2_start = jnp.sum(r_start * r_start, 0)
            delta = start_of(base)
            e2_k, valid_k = e2_start, valid_start  # residuals where the sharp rounds start
            # coarse to fine: blurred levels on a subset of the pixels (one solve each), then
            # the sharp image; a robust solve takes its scale from the residuals where it
            # starts, and the sharp rounds stop once a round no longer moves the pose
            for level_rgb, level_camera in coarse:
                level = first_pixels(base, n_coarse).replace(query_rgb=level_rgb,
                                                               camera=level_camera)
                delta, ok_i, steps_i = _robust_solve(level, delta, config, robust,
                                                     config.coarse_max_steps, coarse=True)
                ok, steps = ok & ok_i, steps + steps_i
            if coarse:
                delta, e2_k, valid_k = coarse_or_start(delta, base, e2_start, valid_start,
                                                        n_coarse, config)
            k0 = scale_from(e2_k, valid_k, config) if robust else None
            delta, ok, steps = _sharp_rounds(base, delta, ok, steps, config, robust,
                                             lm.metric(J_start, valid_start), k0)
            T = T @ invert_pose(se3_exp(delta[:6]))
        T_final = T
        photometric_final = delta[6:]

    # Acceptance and covariance on the first rendering, from one residual + Jacobian pass at
    # the candidate: exp(delta_total) = T_cam_world_final @ T_world_cam_init.
    T_new_init = invert_pose(T_final) @ T_world_cam_init
    pose_total = se3_log(T_new_init)
    e2_accept, valid_accept = e2_0, valid0
    if problem0.photometric_start is not None:
        photometric_final = best_photometric(pose_total, photometric_final, problem0, config)
        start_fit = jnp.concatenate([start0[:6], best_photometric(start0[:6], start0[6:],
                                                                  problem0, config)])
        r_fit, _, valid_accept = residual_and_jacobian(start_fit, problem0)
        e2_accept = jnp.sum(r_fit * r_fit, 0)
    delta_total = jnp.concatenate([pose_total, photometric_final])
    rf, Jf, validf = residual_and_jacobian(delta_total, problem0)
    e2_f = jnp.sum(rf * rf, 0)
    cost_initial, cost_final = mean_costs(e2_accept, valid_accept, e2_f, validf, config)
    n0, nf = jnp.sum(valid0), jnp.sum(validf)
    finite = jnp.all(jnp.isfinite(T_final))
    enough_final = (nf >= config.min_valid_pixels) & (nf >= config.min_valid_fraction * n0)
    status = jnp.where(
        n0 < config.min_valid_pixels, STATUS_TOO_FEW_VALID,
        jnp.where(~(ok & finite), STATUS_SOLVER_FAILED,
                  jnp.where(~enough_final, STATUS_TOO_FEW_VALID,
                            jnp.where(cost_final < cost_initial, STATUS_REFINED,
                                      STATUS_COST_INCREASED)))).astype(jnp.int32)
    refined = status == STATUS_REFINED
    T_out = jnp.where(refined, T_final, T_world_cam_init)

    # the covariance of the returned pose; a refined one weighs its pixels by the robust
    # weights rho'(e^2) at the scale the residuals there give
    # (lax.cond: a single query computes only the one it returns)
    def refined_covariance():
        r, J = rf, Jf
        if robust:
            w = jnp.sqrt(robust_weight(e2_f, config, scale_from(e2_f, validf, config)))
            r, J = r * w, J * w
        return covariance_from(r, J, validf, log_left_jacobian(T_new_init), uv)

    cov = jax.lax.cond(refined, refined_covariance,
                       lambda: covariance_from(r0, J0, valid0, jnp.eye(6, dtype=r0.dtype), uv))
    return RefineResult(T_out, status, cost_initial, cost_final, nf.astype(jnp.int32), cov, steps)


def _render_reference(render_fn, query_rgb, camera, T_world_cam_init, key, config):
    """Step 1 of Sec. 3.3: sample N pixels and render the map there, once."""
    uv = sample_pixels(query_rgb, config, key)
    rgb, depth = render_fn(camera, T_world_cam_init, uv)
    return uv, rgb, depth


RENDER_PART_MIN_PIXELS = 1024
""":func:`render_reference` renders its pixels in parts of at least this many."""


def render_parts(num_pixels: int) -> int:
    """How many parts :func:`render_reference` splits ``num_pixels`` into, each rendered on a
    thread of its own (:mod:`jaxloc.threads`): on CPU, :func:`jaxloc.threads.even_parts` of
    at least :data:`RENDER_PART_MIN_PIXELS` pixels; 1 on other backends. XLA runs one CPU
    render on little more than one core, and each ray is rendered alone."""
    if jax.default_backend() != "cpu":
        return 1
    return threads.even_parts(num_pixels, RENDER_PART_MIN_PIXELS)


@functools.cache
def _render_jits():
    """The jitted render-once steps, compiled as renders are (:func:`jaxloc.render.jit_render`;
    made on first use, when the backend is known): the pixel sampling, and the render of one
    part of the pixels."""
    from jaxloc.render import jit_render

    sample = jax.jit(sample_pixels, static_argnames=("config",))
    render = jit_render(lambda render_fn, camera, T, uv: render_fn(camera, T, uv))
    return sample, render


@functools.partial(jax.jit, static_argnames=("config",))
def _refine_jit(render_fn, query_rgb, camera, T_world_cam_init, key, config, rendered=None):
    return _refine_one(render_fn, query_rgb, camera, T_world_cam_init, key, config, rendered)


@functools.partial(jax.jit, static_argnames=("config",))
def _refine_batch_jit(render_fn, query_rgbs, camera, T_world_cam_inits, keys, config):
    fn = functools.partial(_refine_one, config=config)
    return jax.vmap(fn, in_axes=(None, 0, None, 0, 0))(render_fn, query_rgbs, camera,
                                                       T_world_cam_inits, keys)


def _as_pytree_fn(render_fn):
    if isinstance(render_fn, jax.tree_util.Partial):
        return render_fn
    if not callable(render_fn):
        raise JaxlocError("refine: render_fn is not callable; pass "
                          "jax.tree_util.Partial(render_pixels, nmap) or a function")
    return jax.tree_util.Partial(render_fn)


def _check_inputs(query_rgb, camera: Camera, T_world_cam, batched: bool, config: RefineConfig):
    want = (camera.height, camera.width, 3)
    lead = 1 if batched else 0
    if query_rgb.ndim != 3 + lead or tuple(query_rgb.shape[lead:]) != want:
        raise JaxlocError(f"refine: query image has shape {tuple(query_rgb.shape)}, the camera "
                          f"needs {'(B, ' if batched else '('}{want[0]}, {want[1]}, 3); resize the "
                          "image or use camera.scaled()")
    if T_world_cam.shape[lead:] != (4, 4) or (batched and T_world_cam.shape[0] != query_rgb.shape[0]):
        raise JaxlocError(f"refine: initial pose has shape {tuple(T_world_cam.shape)}; expected "
                          f"{'(B, 4, 4) with B = number of query images' if batched else '(4, 4)'}")
    if 2 * config.margin_px >= min(camera.width, camera.height) - 1:
        raise JaxlocError(f"refine: margin_px={config.margin_px} leaves no pixels in a "
                          f"{camera.width}x{camera.height} image; lower RefineConfig.margin_px")


def _float_dtype():
    return jnp.result_type(float)


def render_reference(render_fn: RenderFn, query_rgb, camera: Camera, T_world_cam_init,
                     config: RefineConfig = RefineConfig(), key=None):
    """The render-once step alone: ``(uv (N, 2), rgb (N, 3), depth_z (N,))`` at the initial
    pose; pass it to :func:`refine_pose` as ``rendered`` to time rendering and solving apart.
    The pixels are rendered by :func:`render_in_parts`."""
    query_rgb = jnp.asarray(query_rgb, _float_dtype())
    T = jnp.asarray(T_world_cam_init, _float_dtype())
    _check_inputs(query_rgb, camera, T, False, config)
    key = jax.random.PRNGKey(0) if key is None else key
    sample, _ = _render_jits()
    uv = sample(query_rgb, config, key)
    rgb, depth = render_in_parts(render_fn, camera, T, uv)
    return uv, rgb, depth


def render_in_parts(render_fn: RenderFn, camera: Camera, T_world_cam, uv_pixels
                    ) -> tuple[Array, Array]:
    """``render_fn(camera, T_world_cam, uv_pixels)`` jitted as renders are, its pixels in
    :func:`render_parts` equal parts rendered at once (:mod:`jaxloc.threads`): the render of
    :func:`render_reference`. Each ray is rendered alone, so the result is the same in any
    number of parts."""
    _, render = _render_jits()
    render_fn = _as_pytree_fn(render_fn)
    T = jnp.asarray(T_world_cam, _float_dtype())
    uv = jnp.asarray(uv_pixels, _float_dtype())
    parts = render_parts(uv.shape[0])
    if parts == 1:
        return render(render_fn, camera, T, uv)
    size = uv.shape[0] // parts
    rgbs, depths = zip(*threads.run_parts(
        lambda i: jax.block_until_ready(render(render_fn, camera, T, uv[i * size:(i + 1) * size])),
        [(i,) for i in range(parts)]))
    return jnp.concatenate(rgbs), jnp.concatenate(depths)


def refine_pose(render_fn: RenderFn, query_rgb, camera: Camera, T_world_cam_init,
                config: RefineConfig = RefineConfig(), key=None, rendered=None) -> RefineResult:
    """Refine one query pose (Sec. 3.3); jit-compiled once per (config, image size, render_fn).

    Args:
        render_fn: ``(camera, T_world_cam (4,4), uv (N,2)) -> (rgb (N,3), depth_z (N,))``.
        query_rgb: (H, W, 3) float image in [0, 1] matching ``camera``.
        T_world_cam_init: (4, 4) initial (PnP) camera-to-world pose.
        key: PRNG key for the pixel sampling (default ``PRNGKey(0)``).
        rendered: optional output of :func:`render_reference` for the same inputs (then the
            map is not rendered again).
    """
    query_rgb = jnp.asarray(query_rgb, _float_dtype())
    T = jnp.asarray(T_world_cam_init, _float_dtype())
    _check_inputs(query_rgb, camera, T, False, config)
    key = jax.random.PRNGKey(0) if key is None else key
    return _refine_jit(_as_pytree_fn(render_fn), query_rgb, camera, T, key, config, rendered)


def refine_batch(render_fn: RenderFn, query_rgbs, camera: Camera, T_world_cam_inits,
                 config: RefineConfig = RefineConfig(), key=None, keys=None) -> RefineResult:
    """Refine B queries of one camera in one compiled call (vmap over queries).

    Query b uses the key ``jax.random.split(key, B)[b]``, or ``keys[b]`` when the (B,) keys
    are given (then a query's result does not depend on its place in the batch), so
    ``refine_pose`` with that key gives the same result. Pad a ragged set by repeating a query
    and dropping its result.
    """
    query_rgbs = jnp.asarray(query_rgbs, _float_dtype())
    T = jnp.asarray(T_world_cam_inits, _float_dtype())
    _check_inputs(query_rgbs, camera, T, True, config)
    if keys is None:
        key = jax.random.PRNGKey(0) if key is None else key
        keys = jax.random.split(key, query_rgbs.shape[0])
    return _refine_batch_jit(_as_pytree_fn(render_fn), query_rgbs, camera, T, keys, config)



__all__ = ["RenderFn", "RefineResult", "refine_pose", "refine_batch", "render_reference",
           "STATUS_NAMES", "STATUS_REFINED", "STATUS_TOO_FEW_VALID", "STATUS_COST_INCREASED",
           "STATUS_SOLVER_FAILED"]
