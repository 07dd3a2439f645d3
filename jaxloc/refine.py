"""Rendering-based pose refinement (paper Sec. 3.3), solved as nonlinear least squares.

The map is rendered **once** at the initial (PnP) pose, at ``N`` sampled pixels only; pixels
with rendered depth >= ``min_depth`` are kept (the paper's blank-depth mask) and back-projected,
and the pose update ``delta`` (SE(3) tangent, translation first) minimises the warping residual
of :mod:`jaxloc.warp` (Eq. 10-11). The perturbation is on the left of the world-to-camera pose:

    T_cam_world = se3_exp(delta) @ T_cam_world_init,  i.e.
    T_world_cam = T_world_cam_init @ inv(se3_exp(delta)).

Where the paper runs 250-500 Adam steps on Eq. 10, we solve the squared form with
Levenberg-Marquardt (``optimistix``; ``jaxopt`` as a second backend, Gauss-Newton as a third),
with a robust loss (Geman-McClure by default, re-weighted at every iterate, adaptive scale), a
blurred query pyramid solved coarse to fine (default one level, sigma 4 px, built at a quarter
of the resolution, on a quarter of the pixels), and optionally R re-renders. The solvers'
linearisation uses the warp's closed-form Jacobian (:func:`jaxloc.warp.residual_and_jacobian`)
through a custom JVP, and optimistix sees the 3N residuals reduced to 7 with the same cost and
Gauss-Newton model (:func:`_reduced_terms`), so its loop never carries the (3N, 6) Jacobian.
The refined pose is kept only if the cost went down on the pixels valid before and after and
enough pixels stayed valid; otherwise the PnP pose is returned with a status code saying why.
A 6x6 covariance of ``delta`` (same tangent convention, at the returned
pose) comes from the Gauss-Newton normal matrix: ``Sigma = sigma^2 (J^T W J)^-1`` with
``sigma^2 = r^T W r / (3 n_valid - 6)`` (three colour residuals per pixel).

Ablations (``RefineConfig.solver``): ``"adam"`` = the paper's optimiser on the same warping loss
(optax Adam, lr 1e-3, 250 steps, best-loss pose kept); ``"photometric"`` = the iNeRF-style loss,
re-rendering at every step and back-propagating through ``render_fn``; ``depth_mask=False`` =
no blank-depth mask.

``render_fn(camera, T_world_cam, uv_pixels) -> (rgb (N, 3), depth_z (N,))``: camera-z depth,
0 = blank. Pass the neural map as ``jax.tree_util.Partial(render_pixels, nmap)`` so that its
arrays travel as jit arguments instead of being baked into the compiled code as constants.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Callable

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optax
import optimistix as optx
from flax import struct
from jaxtyping import Array, Float, Int

from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, invert_pose, se3_exp, se3_log
from jaxloc.warp import (WarpProblem, bilinear_sample, gaussian_blur, make_problem, residual,
                         residual_and_jacobian, residual_and_mask)

RenderFn = Callable[[Camera, Array, Array], tuple[Array, Array]]

STATUS_REFINED = 0
STATUS_TOO_FEW_VALID = 1
STATUS_COST_INCREASED = 2
STATUS_SOLVER_FAILED = 3
STATUS_NAMES = ("refined", "fallback: too few valid pixels", "fallback: cost increased",
                "fallback: solver failed")

SOLVERS = ("lm", "gauss_newton", "jaxopt_lm", "adam", "photometric")
ROBUST_LOSSES = ("none", "huber", "cauchy", "geman_mcclure")
ADAPTIVE_FACTORS = {"none": 0.0, "huber": 1.5, "cauchy": 1.5, "geman_mcclure": 3.0}
SAMPLINGS = ("uniform", "gradient")
_SCALE_SAMPLE = 1024  # pixels whose median residual sets the adaptive robust scale
_SCALE_CHANGE = 0.25  # a further robust round runs only if the adaptive scale moved by this much
_NORM = optx.rms_norm  # termination norm (see RefineConfig.rtol)
_GRADIENT_FLOOR = 0.05  # gradient sampling: density ~ |grad| + this times its mean
_UNINFORMATIVE_VARIANCE = 1e6  # covariance diagonal reported when too few pixels constrain the pose


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Options of the refinement (hashable: it is a static jit argument)."""

    num_pixels: int = 4096
    """N, pixels rendered at the initial pose (the paper's code: 250k on Replica)."""
    margin_px: int = 16
    """Pixels are sampled at least this far from the image border (paper code: 50 at 1200x680)."""
    sampling: str = "uniform"
    """"uniform" (uniform inside the margin) or "gradient" (a pixel drawn with probability ~
    query-image gradient magnitude, plus a floor, then a uniform position inside it); both
    sub-pixel (see :func:`sample_pixels`). Deterministic given the key.
    Measured on the textured box: gradient 0.17 mm / 0.0036 deg vs uniform 0.40 mm / 0.0081 deg,
    but gradient sampling piles pixels onto the edges of an occluder in the query (the occluder
    test fails with it), so uniform is the default."""
    min_depth: float = 0.01
    """Blank-depth mask threshold (metres, camera z): N_v = {p_i | D(p_i) >= min_depth}."""
    depth_mask: bool = True
    """False = ablation without the blank-depth mask (blank pixels are kept)."""
    solver: str = "lm"
    """"lm" (optimistix LevenbergMarquardt), "gauss_newton" (optimistix), "jaxopt_lm",
    "adam" (paper's optimiser on the warping loss), "photometric" (iNeRF-style, Adam)."""
    max_steps: int = 12
    """Iteration cap of one least-squares solve on the sharp image (per robust-scale round).
    Reaching it is not a failure: the acceptance test (cost and valid pixels) judges the pose.
    Measured on the default scene (56 queries from PnP, 8192 pixels): 10 -> 0.51 mm in 13.5
    steps, 12 -> 0.45 mm in 14.5, 15 -> 0.46 mm in 16.5 (under a robust loss a solve often
    runs to the cap; the box from 3-10 cm starts needs 10 steps with any of them)."""
    coarse_max_steps: int = 10
    """Iteration cap of one solve on each blurred pyramid level."""
    coarse_tol_factor: float = 10.0
    """Blurred levels stop at ``rtol`` and ``atol`` times this: they only need to bring the
    pose into the sharp level's basin, not to their own (blur-biased) optimum. Measured
    (benchmarks/bench_refine.py variants, 12 box queries from 3-10 cm starts and 8 scene
    queries from PnP): 1 -> 10 cut the median steps 13 -> 9 (box) and 15.5 -> 8-9.5 (scene)
    at the same error; 30 let the box's coarse level stop too early (26 steps, 0.21 mm)."""
    coarse_pixel_fraction: float = 0.25
    """Blurred levels use this fraction of the N pixels (the first ones of the random draw)."""
    rtol: float = 1e-2
    atol: float = 2e-4
    """Convergence tolerances of the optimistix solvers, in colour units: a solve stops once
    its last step changed the valid residuals by less than ``atol + rtol |y|`` RMS (to first
    order; ``|y|`` is the RMS change from where the solve started, see :func:`_metric`), and
    the cost by less than ``rtol``. (optimistix's own test is on the step in the tangent
    coordinates, which the solve whitens for this, and on the change of the residuals, which
    it no longer sees one by one: see :func:`_reduced_terms`.) A robust loss makes the
    convergence linear on a rendered scene (each step closes ~30 % of the gap: Gauss-Newton
    overrates the curvature of the pixels beyond the robust scale), so the last step still
    says how far the pose is from the optimum. Measured on the default scene, Geman-McClure,
    8192 pixels, PnP starts, ``max_steps`` 10 (queries 0-24 | 24-56): atol 1e-4 0.52 | 0.49 mm in 15.5 | 18
    steps, 2e-4 0.52 | 0.47 mm in 13.5 | 12.5, 4e-4 0.51 | 0.51 mm in 12 | 12, 1e-3 0.57 |
    0.65 mm in 10.5 | 8. jaxopt's LM reads ``rtol`` as its step tolerance and
    ``atol * 1e-3`` as its gradient tolerance."""
    robust_loss: str = "geman_mcclure"
    """"none", "huber", "cauchy" or "geman_mcclure" on the per-pixel colour residual norm
    (against occluders and badly rendered pixels). With x = e^2 / k^2: Huber is linear beyond
    k, Cauchy k^2 log(1 + x) grows logarithmically, Geman-McClure k^2 x / (1 + x) saturates
    (an outlier's pull falls as 1 / e^3). Measured on the default scene, 8192 pixels, PnP starts
    (queries 0-24 | 24-56): plain L2 2.0 mm (no better than PnP: rendering outliers dominate),
    Cauchy 0.64 | 0.56 mm, Geman-McClure 0.49 | 0.48 mm and rotation 0.012 | 0.016 deg against
    0.018; on the textured box from 3-10 cm starts 0.12 mm against Cauchy's 0.10."""
    robust_scale: float = 0.02
    """Robust loss scale k, in colour units (images in [0, 1])."""
    robust_iterations: int = 5
    """Most robust solves on the sharp image when a robust loss is on, each with the scale taken
    afresh where it starts (they stop early once a solve no longer moves the pose, or once the
    scale has settled: within 25 % of the last round's); each blurred level gets one. The
    robust cost sum_i rho(|r_i|^2) is minimised directly: the residual is scaled by
    sqrt(rho(e^2) / e^2), i.e. re-weighted at every iterate. Measured on the textured
    box from 3-10 cm / 1-3 deg starts: 0.14 mm in 14-27 steps, against 0.40 mm in 30-36 steps
    when each solve kept the weights fixed from its start (classic IRLS)."""
    robust_adaptive: float | None = None
    """Scale k_t = max(robust_scale, robust_adaptive * median_i |r_i|) from the residuals where a
    solve starts: mild far from the optimum (wide basin), robust_scale once aligned. 0 = fixed k;
    None = the loss's own default (``ADAPTIVE_FACTORS``), measured on the default scene:
    Geman-McClure 3 (queries 24-56: 2 -> 0.54 mm, 3 -> 0.48, 4 -> 0.55, 6 -> 0.65; queries
    0-24: 1.5 -> 0.64, 3 -> 0.49), Cauchy and Huber 1.5 (Cauchy, queries 0-24: 1.5 -> 0.64 mm,
    2.5 -> 0.74, 4 -> 0.86)."""
    rerenders: int = 1
    """R: render at the current pose and solve again, R times in all (paper: 1)."""
    pyramid_sigmas: tuple[float, ...] = (4.0,)
    """Gaussian blur sigmas (pixels) of the query pyramid levels solved coarse to fine before
    the sharp image, e.g. (8.0, 4.0); () = sharp image only. The rendered colours stay sharp."""
    min_valid_pixels: int = 32
    """Fall back to the PnP pose with fewer valid pixels than this (initial or final)."""
    min_valid_fraction: float = 0.3
    """... or when fewer than this fraction of the initially valid pixels stay in the image."""
    adam_lr: float = 1e-3
    adam_steps: int = 250
    """Adam settings of the "adam" and "photometric" ablations (the paper's)."""

    def adaptive_factor(self) -> float:
        """``robust_adaptive``, or the robust loss's default when it is None."""
        if self.robust_adaptive is None:
            return ADAPTIVE_FACTORS[self.robust_loss]
        return self.robust_adaptive

    def __post_init__(self):
        def bad(what):
            raise JaxlocError(f"RefineConfig: {what}")
        if self.solver not in SOLVERS:
            bad(f"solver {self.solver!r} is unknown; use one of {', '.join(SOLVERS)}")
        if self.robust_loss not in ROBUST_LOSSES:
            bad(f"robust_loss {self.robust_loss!r} is unknown; use one of {', '.join(ROBUST_LOSSES)}")
        if self.sampling not in SAMPLINGS:
            bad(f"sampling {self.sampling!r} is unknown; use one of {', '.join(SAMPLINGS)}")
        if self.num_pixels < 7:
            bad(f"num_pixels={self.num_pixels} is too small; use at least 7 (a few thousand is typical)")
        counts = (self.rerenders, self.max_steps, self.coarse_max_steps, self.robust_iterations,
                  self.adam_steps)
        if min(counts) < 1:
            bad("rerenders, max_steps, coarse_max_steps, robust_iterations and adam_steps "
                "must be >= 1")
        if self.robust_scale <= 0:
            bad(f"robust_scale={self.robust_scale} must be > 0")
        if not isinstance(self.pyramid_sigmas, tuple):
            bad("pyramid_sigmas must be a tuple of floats, e.g. (4.0, 2.0)")


@struct.dataclass
class RefineResult:
    """Refined pose and diagnostics (batched along a leading axis by :func:`refine_batch`).

    ``cost_initial`` / ``cost_final``: mean robust cost (squared colour residual norm without a
    robust loss) of the first rendering's pixels that are valid at both the initial and the
    candidate pose, at the initial and at the candidate (refined, possibly rejected) pose.
    ``num_valid``: pixels valid at the candidate pose. ``covariance``: (6, 6) of the tangent
    (translation first) at the returned pose, left perturbation of T_cam_world.
    """

    T_world_cam: Float[Array, "... 4 4"]
    status: Int[Array, "..."]
    cost_initial: Float[Array, "..."]
    cost_final: Float[Array, "..."]
    num_valid: Int[Array, "..."]
    covariance: Float[Array, "... 6 6"]
    num_steps: Int[Array, "..."]

    def status_names(self) -> list[str] | str:
        """Human-readable status (a list for a batched result)."""
        codes = np.asarray(self.status)
        if codes.ndim == 0:
            return STATUS_NAMES[int(codes)]
        return [STATUS_NAMES[int(c)] for c in codes.ravel()]


# ----------------------------------------------------------------------------- pixel sampling

def sample_pixels(query_rgb: Float[Array, "h w 3"], config: RefineConfig, key
                  ) -> Float[Array, "n 2"]:
    """N sub-pixel positions (u, v) inside the margin; see ``RefineConfig.sampling``.

    Continuous, not integer: at an integer position a bilinear read returns the raw texel,
    half a pixel away it averages four. Had the pixels sat on integers, the warping cost at
    ``delta = 0`` would read the sharp query exactly while any other ``delta`` reads it
    smoothed, and the rendering (smoother than a photograph) then matches every pose but the
    start better: the cost had a spike at the start pose and the solve left it in a random
    direction (scene: LM from the true pose drifted 1-5 mm; now 0.2-1 mm)."""
    h, w = query_rgb.shape[0], query_rgb.shape[1]
    m, n = config.margin_px, config.num_pixels
    if config.sampling == "uniform":
        ku, kv = jax.random.split(key)
        u = jax.random.uniform(ku, (n,), query_rgb.dtype, m, w - 1 - m)
        v = jax.random.uniform(kv, (n,), query_rgb.dtype, m, h - 1 - m)
    else:
        grey = gaussian_blur(jnp.mean(query_rgb, -1, keepdims=True), 1.0)[..., 0]
        gx = jnp.zeros_like(grey).at[:, 1:-1].set(0.5 * (grey[:, 2:] - grey[:, :-2]))
        gy = jnp.zeros_like(grey).at[1:-1].set(0.5 * (grey[2:] - grey[:-2]))
        g = jnp.sqrt(gx**2 + gy**2)[m:h - m, m:w - m]
        g = g + _GRADIENT_FLOOR * jnp.mean(g) + 1e-12  # keep flat regions reachable
        # inverse-CDF draw (categorical() would build an (N, pixels) Gumbel array)
        cdf = jnp.cumsum(g.ravel())
        idx = jnp.searchsorted(cdf, jax.random.uniform(key, (n,), cdf.dtype) * cdf[-1])
        idx = jnp.minimum(idx, cdf.shape[0] - 1)
        wc = w - 2 * m
        u, v = idx % wc + m, idx // wc + m
        # a uniform position inside the drawn pixel's cell
        jitter = jax.random.uniform(jax.random.fold_in(key, 1), (2, n), query_rgb.dtype,
                                    -0.5, 0.5)
        u = jnp.clip(u + jitter[0], m, w - 1 - m)
        v = jnp.clip(v + jitter[1], m, h - 1 - m)
    return jnp.stack([u, v], -1).astype(query_rgb.dtype)


# ----------------------------------------------------------------------------- robust loss

def _robust_rho(e2, config: RefineConfig):
    """rho of the squared residual norm e2 = |r_i|^2 at the fixed ``robust_scale``
    (``e2 s2(e2 / k^2)``, :func:`_robust_s2`); rho ~ e^2 for small e."""
    k = config.robust_scale
    return e2 * _robust_s2(e2 / (k * k), config)[0]


def _robust_weight(e2, config: RefineConfig, k):
    """Robust weight w = d rho / d(e^2) = s2 + x ds2/dx at scale ``k`` (the Gauss-Newton weight
    of pixel i at the optimum)."""
    x = e2 / (k * k)
    s2, ds2 = _robust_s2(x, config)
    return s2 + x * ds2


def _scale_from(e2, valid, config: RefineConfig):
    """Robust scale k_t = max(robust_scale, robust_adaptive * median |r_i|) from squared
    residual norms ``e2`` (n,) and their mask; the pixels are a random draw, so the first
    ``_SCALE_SAMPLE`` suffice for the median."""
    k = jnp.asarray(config.robust_scale, e2.dtype)
    factor = config.adaptive_factor()
    if factor > 0:
        e = jax.lax.stop_gradient(jnp.sqrt(e2[:_SCALE_SAMPLE]))
        med = jnp.nanmedian(jnp.where(valid[:_SCALE_SAMPLE], e, jnp.nan))
        k = jnp.maximum(k, factor * jnp.where(jnp.isfinite(med), med, 0.0))
    return k


def _first_pixels(problem: WarpProblem, n: int) -> WarpProblem:
    """The problem on its first ``n`` pixels (a random subset: the pixels are a random draw)."""
    return problem.replace(xyz_cam=problem.xyz_cam[:n], rgb_rendered=problem.rgb_rendered[:n],
                           weight=problem.weight[:n])


def _adaptive_scale(delta, problem: WarpProblem, config: RefineConfig):
    """:func:`_scale_from` the residuals at ``delta`` (of the first ``_SCALE_SAMPLE`` pixels)."""
    r, valid = residual_and_mask(delta, _first_pixels(problem, _SCALE_SAMPLE))
    return _scale_from(jnp.sum(r * r, -1), valid, config)


def _robust_s2(x, config: RefineConfig):
    """``s2 = rho(e^2) / e^2`` as a function of ``x = e^2 / k^2``, and ``d s2 / d x``: the one
    definition of each robust loss (rho and its weight derive from it)."""
    if config.robust_loss == "none":
        return jnp.ones_like(x), jnp.zeros_like(x)
    small = x < 1e-3
    xs = jnp.where(small, 1.0, x)
    if config.robust_loss == "cauchy":  # rho = k^2 log(1 + x)
        s2 = jnp.where(small, 1.0 - 0.5 * x + x * x / 3.0, jnp.log1p(xs) / xs)
        ds2 = jnp.where(small, -0.5 + 2.0 * x / 3.0, (xs / (1.0 + xs) - jnp.log1p(xs)) / (xs * xs))
        return s2, ds2
    if config.robust_loss == "geman_mcclure":  # rho = k^2 x / (1 + x)
        return 1.0 / (1.0 + x), -1.0 / (1.0 + x) ** 2
    # huber: rho = 2 k e - k^2 beyond k
    big = x > 1.0
    xb = jnp.where(big, x, 1.0)
    s2 = jnp.where(big, (2.0 * jnp.sqrt(xb) - 1.0) / xb, 1.0)
    ds2 = jnp.where(big, (1.0 - jnp.sqrt(xb)) / (xb * xb), 0.0)
    return s2, ds2


def _robust_residual(delta, args, config: RefineConfig):
    """The warping residual scaled so that its squared norm is the robust cost:
    ``r_i sqrt(rho(e_i^2) / e_i^2)`` (re-weighted at every iterate, so one least-squares solve
    minimises sum_i rho(|r_i|^2) at the fixed scale ``k``)."""
    problem, k = args
    r = residual(delta, problem)
    s2, _ = _robust_s2(jnp.sum(r * r, -1) / (k * k), config)
    return r * jnp.sqrt(s2)[:, None]


def _robust_residual_and_jacobian(delta, problem: WarpProblem, k, config: RefineConfig):
    """:func:`_lsq_residual` (3, n) and its exact Jacobian (6, 3, n),
    ``d(s r)/d delta = s J + r (ds/dx) (2 r^T J / k^2)``, from the warp's analytic one."""
    r, J, _ = residual_and_jacobian(delta, problem)
    if k is None:
        return r, J
    # explicit sums over the 3 channels: XLA CPU reduces a middle axis slowly
    s2, ds2 = _robust_s2((r[0] * r[0] + r[1] * r[1] + r[2] * r[2]) / (k * k), config)  # (n,)
    s = jnp.sqrt(s2)
    dx = (2.0 / (k * k)) * (r[0] * J[:, 0] + r[1] * J[:, 1] + r[2] * J[:, 2])  # dx/d delta (6, n)
    J = s * J + r * ((0.5 * ds2 / s) * dx)[:, None]
    return r * s, J


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _lsq_residual(delta, args, config: RefineConfig):
    """What the least-squares solvers minimise, channel-first (3, n): ``args = (problem, k)``,
    the robust residual at scale ``k`` (``k = None``: the plain warping residual). Its JVP
    comes from the analytic Jacobian (:func:`jaxloc.warp.residual_and_jacobian`): a solver's
    linearisation then costs about 1.5 residual evaluations instead of 6 tangents through the
    chain. Differentiable in ``delta`` only."""
    problem, k = args
    r = residual(delta, problem) if k is None else _robust_residual(delta, args, config)
    return r.T


@_lsq_residual.defjvp
def _lsq_residual_jvp(config, primals, tangents):
    (delta, (problem, k)), (d_delta, _) = primals, tangents
    r, J = _robust_residual_and_jacobian(delta, problem, k, config)
    return r, jnp.tensordot(d_delta, J, 1)


# ----------------------------------------------------------------------------- solvers

def _adam(loss_fn, delta0, config: RefineConfig):
    """Adam on a scalar loss, keeping the best-loss iterate (the paper's optimiser)."""
    opt = optax.adam(config.adam_lr)
    value_and_grad = jax.value_and_grad(loss_fn)

    def step(carry, _):
        delta, state, best_delta, best_loss = carry
        loss, g = value_and_grad(delta)
        better = loss < best_loss
        best_delta = jnp.where(better, delta, best_delta)
        best_loss = jnp.where(better, loss, best_loss)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        updates, state = opt.update(g, state, delta)
        return (optax.apply_updates(delta, updates), state, best_delta, best_loss), None

    init = (delta0, opt.init(delta0), delta0, jnp.asarray(jnp.inf, delta0.dtype))
    (delta, _, best_delta, best_loss), _ = jax.lax.scan(step, init, None, length=config.adam_steps)
    final_loss = loss_fn(delta)
    best_delta = jnp.where(final_loss < best_loss, delta, best_delta)
    return best_delta


def _warping_loss(delta, problem: WarpProblem):
    """Eq. 10: mean over valid pixels of the colour-difference L2 norm (Adam ablation)."""
    r, valid = residual_and_mask(delta, problem)
    e = jnp.sqrt(jnp.sum(r * r, -1) + 1e-12) * problem.weight
    return jnp.sum(jnp.where(valid, e, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def _normal_matrix(J):
    """``J^T J`` (6, 6) of a Jacobian (6, 3, n) as a broadcast product summed over residuals:
    XLA CPU fuses it into the loop that computes J. As a matrix product of the reshaped
    (6, 3n) J it cost 1.1 ms more at 8192 pixels, when J is computed in the same program (the
    product waits for J in memory, in its own layout)."""
    return jnp.sum(J[:, None] * J[None], axis=(2, 3))


def _cholesky(H):
    """Lower Cholesky factor of a symmetric PSD 6x6, with a relative jitter of 1e-7 (and an
    absolute floor) so that a singular H (no valid pixel) gives a finite factor."""
    jitter = 1e-7 * jnp.trace(H) / 6 + 1e-30
    return jnp.linalg.cholesky(H + jitter * jnp.eye(6, dtype=H.dtype))


def _reduced_terms(delta, problem: WarpProblem, k, config: RefineConfig):
    """The least-squares problem of :func:`_lsq_residual` at ``delta`` reduced to 7 residuals
    -> (f (7,), L (6, 6)): ``f = [L^-1 J^T r, sqrt(|r|^2 - |L^-1 J^T r|^2)]`` with
    ``L L^T = J^T J``; its Jacobian is ``[L^T; 0]``.

    With the thin QR ``J = Q R`` (``R = L^T``), ``L^-1 J^T r = Q^T r`` and
    ``|r + J s|^2 = |Q^T r + R s|^2 + |r - Q Q^T r|^2`` for every step ``s``: the 7 residuals
    have the same cost, gradient ``J^T r`` and Gauss-Newton model as the 3n, so
    Levenberg-Marquardt takes the same steps and accepts the same ones. What it no longer does
    is carry, copy and multiply the (6, 3n) Jacobian inside its loop (its copies, products and
    materialisation cost more than computing it). Measured at 8192 pixels on the default
    scene, timed side by side: an LM step 1.15 -> 0.78 ms, a whole refinement 16.8 -> 11.4
    ms."""
    r, J = _robust_residual_and_jacobian(delta, problem, k, config)
    H = _normal_matrix(J)
    g = jnp.sum(J * r, axis=(1, 2))
    L = _cholesky(H)
    c = jax.scipy.linalg.solve_triangular(L, g, lower=True)
    s = jnp.sqrt(jnp.maximum(jnp.sum(r * r) - jnp.sum(c * c), 0.0))
    return jnp.concatenate([c, s[None]]), L


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def _reduced_residual(y, args, config: RefineConfig):
    """What optimistix minimises: :func:`_reduced_terms` as a function of the whitened tangent
    ``y = W delta`` (``args = (problem, k, W)``, ``W`` upper triangular, see :func:`_metric`);
    its JVP is ``[L^T W^-1; 0]``."""
    problem, k, W = args
    delta = jax.scipy.linalg.solve_triangular(W, y, lower=False)
    return _reduced_terms(delta, problem, k, config)[0]


@_reduced_residual.defjvp
def _reduced_residual_jvp(config, primals, tangents):
    (y, (problem, k, W)), (dy, _) = primals, tangents
    delta = jax.scipy.linalg.solve_triangular(W, y, lower=False)
    f, L = _reduced_terms(delta, problem, k, config)
    d_delta = jax.scipy.linalg.solve_triangular(W, dy, lower=False)
    return f, jnp.concatenate([L.T @ d_delta, jnp.zeros((1,), f.dtype)])


def _metric(J, valid):
    """``W`` (6, 6, upper triangular) with ``W^T W = J^T J / (3 n_valid)`` from a Jacobian
    (6, 3, n) of the plain warping residual: ``|W s|`` is the RMS change that a step ``s``
    makes to the valid residuals (to first order), in colour units."""
    n_res = 3 * jnp.maximum(jnp.sum(valid), 1)
    return _cholesky(_normal_matrix(J) / n_res).T


def _termination_norm(x):
    """optimistix's Cauchy test applies one norm to the scaled step (6,) and to the scaled
    change of the residuals (7,). The step, in whitened units, is the test (see
    ``RefineConfig.atol``); of the 7 residuals only the last, about the cost's square root,
    counts: at the first step optimistix compares it with zero, which keeps a solve from
    stopping before its first step, and later it only asks the cost to have settled to
    ``rtol``."""
    return _NORM(x) if x.shape == (6,) else jnp.abs(x[6])


def _solve(problem: WarpProblem, delta0, config: RefineConfig, max_steps: int, k=None,
           coarse: bool = False, W=None):
    """One least-squares solve from ``delta0`` -> (delta, ok, num_steps); ``k`` = robust scale
    of :func:`_robust_residual` (None: plain residual); ``coarse``: a blurred pyramid level,
    solved to ``RefineConfig.coarse_tol_factor`` times looser tolerances; ``W``: the metric
    of the termination test (:func:`_metric`; None: from the Jacobian at ``delta0``).
    optimistix solves for the whitened ``y = W delta``, so LM's damping ``lambda I`` acts as
    ``lambda W^T W`` on ``delta`` (Marquardt's scaling by the curvature).

    ``ok`` is False on a solver error (singular system, non-finite values, divergence); running
    out of steps is not an error here (the caller's acceptance test judges the result).
    """
    if config.solver in ("lm", "gauss_newton"):
        if W is None:
            _, J0, valid0 = residual_and_jacobian(delta0, problem)
            W = _metric(J0, valid0)
        cls = optx.LevenbergMarquardt if config.solver == "lm" else optx.GaussNewton
        loose = config.coarse_tol_factor if coarse else 1.0
        solver = cls(rtol=config.rtol * loose, atol=config.atol * loose,
                     norm=_termination_norm, linear_solver=lx.QR())
        fn = functools.partial(_reduced_residual, config=config)
        sol = optx.least_squares(fn, solver, W @ delta0, args=(problem, k, W),
                                 max_steps=max_steps, throw=False)
        ok = ((sol.result == optx.RESULTS.successful)
              | (sol.result == optx.RESULTS.nonlinear_max_steps_reached))
        delta = jax.scipy.linalg.solve_triangular(W, sol.value, lower=False)
        steps = sol.stats["num_steps"]
    elif config.solver == "jaxopt_lm":
        import jaxopt
        fn, args = (lambda d, a: _lsq_residual(d, a, config).ravel()), (problem, k)
        lm = jaxopt.LevenbergMarquardt(fn, maxiter=max_steps,
                                       stop_criterion="madsen-nielsen", xtol=config.rtol,
                                       gtol=config.atol * 1e-3, materialize_jac=True,
                                       solver="cholesky", implicit_diff=False)
        delta, state = lm.run(delta0, args)
        ok, steps = jnp.asarray(True), state.iter_num
    else:  # adam on the warping loss
        delta = _adam(lambda d: _warping_loss(d, problem), delta0, config)
        ok, steps = jnp.asarray(True), jnp.asarray(config.adam_steps)
    finite = jnp.all(jnp.isfinite(delta))
    return jnp.where(finite, delta, delta0), ok & finite, jnp.asarray(steps, jnp.int32)


def _robust_solve(problem: WarpProblem, delta, config: RefineConfig, robust: bool,
                  max_steps: int, coarse: bool = False):
    """One solve of the warping cost from ``delta``; with a robust loss, of the robust cost at
    the adaptive scale taken from the residuals at ``delta``."""
    k = _adaptive_scale(delta, problem, config) if robust else None
    return _solve(problem, delta, config, max_steps, k, coarse)


def _sharp_rounds(problem: WarpProblem, delta, ok, steps, config: RefineConfig, robust: bool,
                  W, k0):
    """Up to ``robust_iterations`` robust solves on the sharp image (one without a robust
    loss), with the termination metric ``W`` (:func:`_metric`), the first at the robust scale
    ``k0`` (:func:`_scale_from` the residuals at ``delta``). A round runs only while the
    previous one moved the pose by more than the solver tolerance (in that metric) and the
    adaptive scale where it starts differs by more than ``_SCALE_CHANGE`` from the previous
    round's: with the same scale the solve would repeat the converged one (and cost two LM
    steps to say so)."""
    if not robust:
        new, ok_i, steps_i = _solve(problem, delta, config, config.max_steps, W=W)
        return new, ok & ok_i, steps + steps_i
    rounds = config.robust_iterations

    def cond(carry):
        _, _, _, i, go, _ = carry
        return (i < rounds) & go

    def body(carry):
        delta, ok, steps, i, _, k = carry
        new, ok_i, steps_i = _solve(problem, delta, config, config.max_steps, k, W=W)
        moved = _NORM(W @ (new - delta)) > config.atol + config.rtol * _NORM(W @ new)
        k_next = _adaptive_scale(new, problem, config)
        rescaled = jnp.abs(k_next - k) > _SCALE_CHANGE * k
        return new, ok & ok_i, steps + steps_i, i + 1, moved & rescaled, k_next

    carry = (delta, ok, steps, jnp.asarray(0, jnp.int32), jnp.asarray(True), k0)
    delta, ok, steps, _, _, _ = jax.lax.while_loop(cond, body, carry)
    return delta, ok, steps


def _photometric(render_fn, query_rgb, camera, T_world_cam_init, uv, config: RefineConfig):
    """iNeRF-style ablation: re-render at every Adam step and back-propagate through render_fn."""
    target, _ = bilinear_sample(query_rgb, uv)

    def loss_fn(delta):
        T = T_world_cam_init @ invert_pose(se3_exp(delta))
        rgb, depth = render_fn(camera, T, uv)
        keep = (depth >= config.min_depth) if config.depth_mask else jnp.ones_like(depth, bool)
        e = jnp.sqrt(jnp.sum((rgb - target) ** 2, -1) + 1e-12)
        return jnp.sum(jnp.where(keep, e, 0.0)) / jnp.maximum(jnp.sum(keep), 1)

    delta = _adam(loss_fn, jnp.zeros(6, T_world_cam_init.dtype), config)
    return T_world_cam_init @ invert_pose(se3_exp(delta))


# ----------------------------------------------------------------------------- covariance

def _log_left_jacobian(T_new_init):
    """``D = d log(exp(eps) T_new_init) / d eps`` at ``eps = 0`` (6x6)."""
    zero = jnp.zeros(6, T_new_init.dtype)
    return jax.jacfwd(lambda eps: se3_log(se3_exp(eps) @ T_new_init))(zero)


def _covariance_from(r, J_delta, valid, D):
    """sigma^2 (J^T W J)^-1 of the left perturbation at ``T_new_init`` (module docstring) from
    the weighted residuals ``r`` (3, n) at ``delta = log(T_new_init)``, their Jacobian
    ``J_delta`` (6, 3, n) in ``delta`` (:func:`jaxloc.warp.residual_and_jacobian`) and mask
    (n,): ``J = J_delta D``, with ``D`` from :func:`_log_left_jacobian` (the identity at
    ``delta = 0``) and ``n_valid`` the pixels valid there."""
    num_valid = jnp.sum(valid)
    H = D.T @ _normal_matrix(J_delta) @ D
    dof = jnp.maximum(3 * num_valid - 6, 1)
    sigma2 = jnp.sum(r * r) / dof
    scale = jnp.trace(H) / 6 + 1e-30
    cov = sigma2 * jnp.linalg.inv(H + 1e-9 * scale * jnp.eye(6, dtype=H.dtype))
    cov = 0.5 * (cov + cov.T)
    ok = (num_valid >= 7) & jnp.all(jnp.isfinite(cov))
    return jnp.where(ok, cov, _UNINFORMATIVE_VARIANCE * jnp.eye(6, dtype=cov.dtype))


# ----------------------------------------------------------------------------- one query

def _render_problem(render_fn, query_rgb, camera, T_world_cam, uv, config):
    rgb, depth = render_fn(camera, T_world_cam, uv)
    return _problem_from(query_rgb, camera, uv, rgb, depth, config)


def _problem_from(query_rgb, camera, uv, rgb, depth, config):
    rgb = rgb.astype(query_rgb.dtype)
    depth = depth.astype(query_rgb.dtype)
    keep = (depth >= config.min_depth) if config.depth_mask else jnp.ones_like(depth, bool)
    return make_problem(query_rgb, camera, uv, rgb, depth, keep.astype(query_rgb.dtype))


def _half_resolution(image: Float[Array, "h w 3"], camera: Camera):
    """2x2 block average (odd last row/column dropped) and its camera: the new pixel ``i``
    averages old pixels ``2i, 2i+1``, so ``u' = (u + 0.5) / 2 - 0.5`` (pixel centres)."""
    h, w = image.shape[0] // 2, image.shape[1] // 2
    im = image[:2 * h, :2 * w]
    # strided slices, not reshape(h, 2, w, 2, c).mean: 6x faster on XLA CPU
    half = 0.25 * ((im[0::2, 0::2] + im[1::2, 0::2]) + (im[0::2, 1::2] + im[1::2, 1::2]))
    cam = Camera(camera.fx * 0.5, camera.fy * 0.5, (camera.cx + 0.5) * 0.5 - 0.5,
                 (camera.cy + 0.5) * 0.5 - 0.5, w, h)
    return half, cam


_PYRAMID_HALVE_ABOVE = 1.9  # halve the level's resolution while the blur left exceeds this (px)


def _pyramid_level(query_rgb, camera: Camera, sigma: float):
    """The query blurred by ``sigma`` pixels, with its camera, built at the coarsest
    resolution that keeps about a pixel of the blur: each halving (2x2 average, variance 0.25
    px^2) leaves ``sqrt(sigma^2 - 0.25) / 2`` new pixels of blur to apply. Sigma 4 is built
    at a quarter of the resolution with a 1-pixel blur; the full-resolution blur alone took
    longer than a robust LM step."""
    image, cam = query_rgb, camera
    while sigma > _PYRAMID_HALVE_ABOVE and min(image.shape[0], image.shape[1]) >= 16:
        image, cam = _half_resolution(image, cam)
        sigma = float(np.sqrt(sigma**2 - 0.25)) / 2
    return gaussian_blur(image, sigma), cam


def _mean_costs(e2_a, valid_a, e2_b, valid_b, config: RefineConfig):
    """Mean robust cost at two poses from their squared residual norms (n,) and masks, over
    the pixels valid at both -> (cost_a, cost_b); a non-finite cost_b is inf. The robust loss
    has the fixed ``robust_scale``, so the two poses compare on the same cost."""
    both = valid_a & valid_b
    n_both = jnp.maximum(jnp.sum(both), 1)

    def mean(e2):
        return jnp.sum(jnp.where(both, _robust_rho(e2, config), 0)) / n_both

    cost_b = mean(e2_b)
    return mean(e2_a), jnp.where(jnp.isfinite(cost_b), cost_b, jnp.inf)


def _coarse_or_start(delta, base: WarpProblem, e2_start, valid_start, n: int,
                     config: RefineConfig):
    """Where the sharp solve starts: the blurred levels' pose ``delta`` if it lowers the sharp
    cost on the first ``n`` pixels (the levels' own), else zero (the start), with the squared
    residual norms and mask there (n,), for the first robust scale.

    The blurred levels' optimum is biased and loose (few pixels, weak gradients): from a good
    start it is farther off than the start (scene, PnP starts at 0.7-9 mm: 1-19 mm after the
    level). Judged on the level's pixels, a quarter of the cost of all: the choice is rarely
    close (6 of 8 scene queries were 12-51 % apart)."""
    r_c, valid_c = residual_and_mask(delta, _first_pixels(base, n))
    e2_c = jnp.sum(r_c * r_c, -1)
    e2_s, valid_s = e2_start[:n], valid_start[:n]
    cost_start, cost_coarse = _mean_costs(e2_s, valid_s, e2_c, valid_c, config)
    take = cost_coarse < cost_start
    return (jnp.where(take, delta, jnp.zeros_like(delta)), jnp.where(take, e2_c, e2_s),
            jnp.where(take, valid_c, valid_s))


def _refine_one(render_fn, query_rgb, camera, T_world_cam_init, key, config: RefineConfig,
                rendered=None):
    if rendered is None:
        rendered = _render_reference(render_fn, query_rgb, camera, T_world_cam_init, key, config)
    uv, rgb_r, depth_r = rendered
    problem0 = _problem_from(query_rgb, camera, uv, rgb_r, depth_r, config)
    zero = jnp.zeros(6, query_rgb.dtype)
    # residuals (3, n) and Jacobian at the start: its acceptance cost and fallback covariance
    r0, J0, valid0 = residual_and_jacobian(zero, problem0)
    e2_0 = jnp.sum(r0 * r0, 0)
    ok, steps = jnp.asarray(True), jnp.asarray(0, jnp.int32)
    # The "adam" ablation is the paper's: one level, its own (L2-norm) loss, no re-weighting.
    robust = config.robust_loss != "none" and config.solver not in ("adam", "photometric")

    if config.solver == "photometric":
        T_final = _photometric(render_fn, query_rgb, camera, T_world_cam_init, uv, config)
        steps = jnp.asarray(config.adam_steps, jnp.int32)
    else:
        sigmas = () if config.solver == "adam" else config.pyramid_sigmas
        coarse = [_pyramid_level(query_rgb, camera, s) for s in sigmas]
        n_coarse = max(7, int(round(config.num_pixels * config.coarse_pixel_fraction)))
        T = T_world_cam_init
        for rnd in range(config.rerenders):
            if rnd == 0:
                base, e2_start, valid_start, J_start = problem0, e2_0, valid0, J0
            else:
                base = _render_problem(render_fn, query_rgb, camera, T, uv, config)
                r_start, J_start, valid_start = residual_and_jacobian(zero, base)
                e2_start = jnp.sum(r_start * r_start, 0)
            delta = zero
            e2_k, valid_k = e2_start, valid_start  # residuals where the sharp rounds start
            # coarse to fine: blurred levels on a subset of the pixels (one solve each), then
            # the sharp image; a robust solve takes its scale from the residuals where it
            # starts, and the sharp rounds stop once a round no longer moves the pose
            for level_rgb, level_camera in coarse:
                level = _first_pixels(base, n_coarse).replace(query_rgb=level_rgb,
                                                               camera=level_camera)
                delta, ok_i, steps_i = _robust_solve(level, delta, config, robust,
                                                     config.coarse_max_steps, coarse=True)
                ok, steps = ok & ok_i, steps + steps_i
            if coarse:
                delta, e2_k, valid_k = _coarse_or_start(delta, base, e2_start, valid_start,
                                                        n_coarse, config)
            k0 = _scale_from(e2_k, valid_k, config) if robust else None
            delta, ok, steps = _sharp_rounds(base, delta, ok, steps, config, robust,
                                             _metric(J_start, valid_start), k0)
            T = T @ invert_pose(se3_exp(delta))
        T_final = T

    # Acceptance and covariance on the first rendering, from one residual + Jacobian pass at
    # the candidate: exp(delta_total) = T_cam_world_final @ T_world_cam_init.
    T_new_init = invert_pose(T_final) @ T_world_cam_init
    delta_total = se3_log(T_new_init)
    rf, Jf, validf = residual_and_jacobian(delta_total, problem0)
    e2_f = jnp.sum(rf * rf, 0)
    cost_initial, cost_final = _mean_costs(e2_0, valid0, e2_f, validf, config)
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
            w = jnp.sqrt(_robust_weight(e2_f, config, _scale_from(e2_f, validf, config)))
            r, J = r * w, J * w
        return _covariance_from(r, J, validf, _log_left_jacobian(T_new_init))

    cov = jax.lax.cond(refined, refined_covariance,
                       lambda: _covariance_from(r0, J0, valid0, jnp.eye(6, dtype=r0.dtype)))
    return RefineResult(T_out, status, cost_initial, cost_final, nf.astype(jnp.int32), cov, steps)


def _render_reference(render_fn, query_rgb, camera, T_world_cam_init, key, config):
    """Step 1 of Sec. 3.3: sample N pixels and render the map there, once."""
    uv = sample_pixels(query_rgb, config, key)
    rgb, depth = render_fn(camera, T_world_cam_init, uv)
    return uv, rgb, depth


@functools.partial(jax.jit, static_argnames=("config",))
def _render_reference_jit(render_fn, query_rgb, camera, T_world_cam_init, key, config):
    return _render_reference(render_fn, query_rgb, camera, T_world_cam_init, key, config)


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
    pose; pass it to :func:`refine_pose` as ``rendered`` to time rendering and solving apart."""
    query_rgb = jnp.asarray(query_rgb, _float_dtype())
    T = jnp.asarray(T_world_cam_init, _float_dtype())
    _check_inputs(query_rgb, camera, T, False, config)
    key = jax.random.PRNGKey(0) if key is None else key
    return _render_reference_jit(_as_pytree_fn(render_fn), query_rgb, camera, T, key, config)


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
                 config: RefineConfig = RefineConfig(), key=None) -> RefineResult:
    """Refine B queries of one camera in one compiled call (vmap over queries).

    Query b uses the key ``jax.random.split(key, B)[b]``, so ``refine_pose`` with that key gives
    the same result. Pad a ragged set by repeating a query and dropping its result.
    """
    query_rgbs = jnp.asarray(query_rgbs, _float_dtype())
    T = jnp.asarray(T_world_cam_inits, _float_dtype())
    _check_inputs(query_rgbs, camera, T, True, config)
    key = jax.random.PRNGKey(0) if key is None else key
    keys = jax.random.split(key, query_rgbs.shape[0])
    return _refine_batch_jit(_as_pytree_fn(render_fn), query_rgbs, camera, T, keys, config)


__all__ = ["RenderFn", "RefineConfig", "RefineResult", "refine_pose", "refine_batch",
           "sample_pixels", "STATUS_NAMES", "STATUS_REFINED", "STATUS_TOO_FEW_VALID",
           "STATUS_COST_INCREASED", "STATUS_SOLVER_FAILED", "SOLVERS"]
