"""Robust losses on the warping residual: rho, its weight, the adaptive scale, and the robust
residual (with its analytic Jacobian) that the least-squares solvers minimise.

Every loss is defined once, as ``s2(x) = rho(e^2) / e^2`` with ``x = e^2 / k^2``
(:func:`robust_s2`); rho, the weight and the residual scaling derive from it. The robust cost
sum_i rho(|r_i|^2) is minimised directly: the residual is scaled by ``sqrt(s2)``, i.e.
re-weighted at every iterate.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxloc.refine.config import RefineConfig
from jaxloc.warp import (WarpProblem, first_pixels, residual, residual_and_jacobian,
                         residual_and_mask)

SCALE_SAMPLE = 1024  # pixels whose median residual sets the adaptive robust scale


def robust_s2(x: Float[Array, "n"], config: RefineConfig
              ) -> tuple[Float[Array, "n"], Float[Array, "n"]]:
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


def robust_rho(e2: Float[Array, "n"], config: RefineConfig) -> Float[Array, "n"]:
    """rho of the squared residual norm e2 = |r_i|^2 at the fixed ``robust_scale``
    (``e2 s2(e2 / k^2)``); rho ~ e^2 for small e."""
    k = config.robust_scale
    return e2 * robust_s2(e2 / (k * k), config)[0]


def robust_weight(e2: Float[Array, "n"], config: RefineConfig, k) -> Float[Array, "n"]:
    """Robust weight w = d rho / d(e^2) = s2 + x ds2/dx at scale ``k`` (the Gauss-Newton weight
    of pixel i at the optimum)."""
    x = e2 / (k * k)
    s2, ds2 = robust_s2(x, config)
    return s2 + x * ds2


def scale_from(e2: Float[Array, "n"], valid: Bool[Array, "n"], config: RefineConfig):
    """Robust scale k_t = max(robust_scale, robust_adaptive * median |r_i|) from squared
    residual norms ``e2`` (n,) and their mask; the pixels are a random draw, so the first
    ``SCALE_SAMPLE`` suffice for the median."""
    k = jnp.asarray(config.robust_scale, e2.dtype)
    factor = config.adaptive_factor()
    if factor > 0:
        e = jax.lax.stop_gradient(jnp.sqrt(e2[:SCALE_SAMPLE]))
        med = jnp.nanmedian(jnp.where(valid[:SCALE_SAMPLE], e, jnp.nan))
        k = jnp.maximum(k, factor * jnp.where(jnp.isfinite(med), med, 0.0))
    return k


def adaptive_scale(delta: Float[Array, "p"], problem: WarpProblem, config: RefineConfig):
    """:func:`scale_from` the residuals at ``delta`` (of the first ``SCALE_SAMPLE`` pixels)."""
    r, valid = residual_and_mask(delta, first_pixels(problem, SCALE_SAMPLE))
    return scale_from(jnp.sum(r * r, -1), valid, config)


def robust_residual(delta: Float[Array, "p"], args, config: RefineConfig) -> Float[Array, "n 3"]:
    """The warping residual scaled so that its squared norm is the robust cost:
    ``r_i sqrt(rho(e_i^2) / e_i^2)`` at the fixed scale ``k`` (``args = (problem, k)``)."""
    problem, k = args
    r = residual(delta, problem)
    s2, _ = robust_s2(jnp.sum(r * r, -1) / (k * k), config)
    return r * jnp.sqrt(s2)[:, None]


def robust_residual_and_jacobian(delta: Float[Array, "p"], problem: WarpProblem, k,
                                 config: RefineConfig
                                 ) -> tuple[Float[Array, "3 n"], Float[Array, "p 3 n"]]:
    """:func:`lsq_residual` (3, n) and its exact Jacobian (p, 3, n),
    ``d(s r)/d delta = s J + r (ds/dx) (2 r^T J / k^2)``, from the warp's analytic one."""
    r, J, _ = residual_and_jacobian(delta, problem)
    if k is None:
        return r, J
    # explicit sums over the 3 channels: XLA CPU reduces a middle axis slowly
    s2, ds2 = robust_s2((r[0] * r[0] + r[1] * r[1] + r[2] * r[2]) / (k * k), config)  # (n,)
    s = jnp.sqrt(s2)
    dx = (2.0 / (k * k)) * (r[0] * J[:, 0] + r[1] * J[:, 1] + r[2] * J[:, 2])  # dx/d delta (p, n)
    J = s * J + r * ((0.5 * ds2 / s) * dx)[:, None]
    return r * s, J


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def lsq_residual(delta: Float[Array, "p"], args, config: RefineConfig) -> Float[Array, "3 n"]:
    """What the least-squares solvers minimise, channel-first (3, n): ``args = (problem, k)``,
    the robust residual at scale ``k`` (``k = None``: the plain warping residual). Its JVP
    comes from the analytic Jacobian (:func:`jaxloc.warp.residual_and_jacobian`): a solver's
    linearisation then costs about 1.5 residual evaluations instead of 6 tangents through the
    chain. Differentiable in ``delta`` only."""
    problem, k = args
    r = residual(delta, problem) if k is None else robust_residual(delta, args, config)
    return r.T


@lsq_residual.defjvp
def _lsq_residual_jvp(config, primals, tangents):
    (delta, (problem, k)), (d_delta, _) = primals, tangents
    r, J = robust_residual_and_jacobian(delta, problem, k, config)
    return r, jnp.tensordot(d_delta, J, 1)


__all__ = ["robust_s2", "robust_rho", "robust_weight", "scale_from", "adaptive_scale",
           "robust_residual", "robust_residual_and_jacobian", "lsq_residual", "SCALE_SAMPLE"]
