"""The Gauss-Newton / Levenberg-Marquardt solve of the warping cost, given to optimistix.

optimistix sees the 3N (robust) residuals reduced to 7 with the same cost and Gauss-Newton
model (:func:`reduced_terms`), as a function of the whitened tangent ``y = W delta``
(:func:`metric`), so its loop never carries the (3N, 6) Jacobian and its damping
``lambda I`` acts as ``lambda W^T W`` on ``delta`` (Marquardt's scaling by the curvature).

Termination (optimistix's Cauchy test, on the step and on the change of the residuals) is
measured by :func:`termination_norm`: the step in ``y`` is the RMS change that it makes to the
valid residuals, in colour units (the test of ``RefineConfig.atol``); of the reduced
residual only its remainder, about the cost's square root, counts. The reduced residual is
its own type (:class:`ReducedResidual`), so the norm knows which of the two it measures.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Bool, Float

from jaxloc.refine.config import RefineConfig
from jaxloc.refine.robust import robust_residual_and_jacobian
from jaxloc.warp import WarpProblem, residual_and_jacobian

step_norm = optx.rms_norm
"""The norm of a step in the whitened tangent (RMS over its entries)."""


class ReducedResidual(NamedTuple):
    """The 7 residuals optimistix minimises: ``whitened_gradient = L^-1 J^T r`` (6,) and the
    ``remainder = sqrt(|r|^2 - |L^-1 J^T r|^2)`` () that the Gauss-Newton model cannot
    reduce (:func:`reduced_terms`)."""

    whitened_gradient: Float[Array, "p"]
    remainder: Float[Array, ""]


def termination_norm(x) -> Float[Array, ""]:
    """The norm of optimistix's Cauchy test, applied to the scaled step in ``y`` (an array)
    and to the scaled change of a :class:`ReducedResidual`. The step's RMS is the test; of the
    residual only the remainder counts: at the first step optimistix compares it with zero,
    which keeps a solve from stopping before its first step, and later it only asks the cost
    to have settled to ``rtol``."""
    if isinstance(x, ReducedResidual):
        return jnp.abs(x.remainder)
    return step_norm(x)


def normal_matrix(J: Float[Array, "p 3 n"]) -> Float[Array, "p p"]:
    """``J^T J`` (p, p) of a Jacobian (p, 3, n) as a broadcast product summed over residuals:
    XLA CPU fuses it into the loop that computes J, where a matrix product of the reshaped
    (6, 3n) J would wait for J in memory, in its own layout."""
    return jnp.sum(J[:, None] * J[None], axis=(2, 3))


def _cholesky(H: Float[Array, "p p"]) -> Float[Array, "p p"]:
    """Lower Cholesky factor of a symmetric PSD matrix, with a relative jitter of 1e-7 (and an
    absolute floor) so that a singular H (no valid pixel) gives a finite factor."""
    p = H.shape[0]
    jitter = 1e-7 * jnp.trace(H) / p + 1e-30
    return jnp.linalg.cholesky(H + jitter * jnp.eye(p, dtype=H.dtype))


def photometric_prior(delta: Float[Array, "p"], problem: WarpProblem, config: RefineConfig):
    """The prior on the query's photometric parameters as ``(lam, e)``: the cost
    ``lam |e|^2`` with ``e = theta - problem.photometric_start``, ``lam =
    RefineConfig.photometric_prior`` times the pixels (so its weight against the data does
    not change with ``num_pixels``); None without photometric parameters."""
    if delta.shape[0] == 6 or problem.photometric_start is None:
        return None
    lam = config.photometric_prior * problem.weight.shape[0]
    return jnp.asarray(lam, delta.dtype), delta[6:] - problem.photometric_start


def reduced_terms(delta: Float[Array, "p"], problem: WarpProblem, k, config: RefineConfig
                  ) -> tuple[ReducedResidual, Float[Array, "p p"]]:
    """The least-squares problem of :func:`jaxloc.refine.robust.lsq_residual` at ``delta``
    reduced to 7 residuals -> (f, L (6, 6)): ``f = [L^-1 J^T r, sqrt(|r|^2 - |L^-1 J^T r|^2)]``
    with ``L L^T = J^T J``; its Jacobian is ``[L^T; 0]``.

    With the thin QR ``J = Q R`` (``R = L^T``), ``L^-1 J^T r = Q^T r`` and
    ``|r + J s|^2 = |Q^T r + R s|^2 + |r - Q Q^T r|^2`` for every step ``s``: the 7 residuals
    have the same cost, gradient ``J^T r`` and Gauss-Newton model as the 3n, so
    Levenberg-Marquardt takes the same steps and accepts the same ones. What it no longer does
    is carry, copy and multiply the (6, 3n) Jacobian inside its loop (its copies, products and
    materialisation cost more than computing it).

    With the photometric parameters, their prior (:func:`photometric_prior`) adds
    ``lam |e|^2`` to the cost, ``lam I`` to their block of ``J^T J`` and ``lam e`` to the
    gradient: the residuals ``sqrt(lam) e``, appended, without being materialised."""
    r, J = robust_residual_and_jacobian(delta, problem, k, config)
    H = normal_matrix(J)
    g = jnp.sum(J * r, axis=(1, 2))
    cost = jnp.sum(r * r)
    prior = photometric_prior(delta, problem, config)
    if prior is not None:
        lam, e = prior
        H = H.at[6:, 6:].add(lam * jnp.eye(e.shape[0], dtype=H.dtype))
        g = g.at[6:].add(lam * e)
        cost = cost + lam * jnp.sum(e * e)
    L = _cholesky(H)
    c = jax.scipy.linalg.solve_triangular(L, g, lower=True)
    s = jnp.sqrt(jnp.maximum(cost - jnp.sum(c * c), 0.0))
    return ReducedResidual(c, s), L


def _unwhiten(W: Float[Array, "p p"], y: Float[Array, "p"]) -> Float[Array, "p"]:
    return jax.scipy.linalg.solve_triangular(W, y, lower=False)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def reduced_residual(y: Float[Array, "p"], args, config: RefineConfig) -> ReducedResidual:
    """What optimistix minimises: :func:`reduced_terms` as a function of the whitened tangent
    ``y = W delta`` (``args = (problem, k, W)``, ``W`` upper triangular, see :func:`metric`);
    its JVP is ``[L^T W^-1; 0]``."""
    problem, k, W = args
    return reduced_terms(_unwhiten(W, y), problem, k, config)[0]


@reduced_residual.defjvp
def _reduced_residual_jvp(config, primals, tangents):
    (y, (problem, k, W)), (dy, _) = primals, tangents
    f, L = reduced_terms(_unwhiten(W, y), problem, k, config)
    d_delta = _unwhiten(W, dy)
    return f, ReducedResidual(L.T @ d_delta, jnp.zeros_like(f.remainder))


def metric(J: Float[Array, "p 3 n"], valid: Bool[Array, "n"]) -> Float[Array, "p p"]:
    """``W`` (p, p, upper triangular) with ``W^T W = J^T J / (3 n_valid)`` from a Jacobian
    (p, 3, n) of the plain warping residual: ``|W s|`` is the RMS change that a step ``s``
    makes to the valid residuals (to first order), in colour units."""
    n_res = 3 * jnp.maximum(jnp.sum(valid), 1)
    return _cholesky(normal_matrix(J) / n_res).T


def solve_lm(problem: WarpProblem, delta0: Float[Array, "p"], config: RefineConfig,
             max_steps: int, k=None, coarse: bool = False, W=None):
    """One optimistix solve ("lm" or "gauss_newton") from ``delta0`` -> (delta, ok,
    num_steps); ``k``: robust scale (None: plain residual); ``coarse``: a blurred level, at
    ``RefineConfig.coarse_tol_factor`` times looser tolerances; ``W``: the metric (None: from
    the Jacobian at ``delta0``). ``ok`` is False on a solver error; running out of steps is
    not one."""
    if W is None:
        _, J0, valid0 = residual_and_jacobian(delta0, problem)
        W = metric(J0, valid0)
    cls = optx.LevenbergMarquardt if config.solver == "lm" else optx.GaussNewton
    loose = config.coarse_tol_factor if coarse else 1.0
    solver = cls(rtol=config.rtol * loose, atol=config.atol * loose, norm=termination_norm,
                 linear_solver=lx.QR())
    fn = functools.partial(reduced_residual, config=config)
    sol = optx.least_squares(fn, solver, W @ delta0, args=(problem, k, W), max_steps=max_steps,
                             throw=False)
    ok = ((sol.result == optx.RESULTS.successful)
          | (sol.result == optx.RESULTS.nonlinear_max_steps_reached))
    return _unwhiten(W, sol.value), ok, sol.stats["num_steps"]


__all__ = ["ReducedResidual", "reduced_terms", "photometric_prior", "reduced_residual", "metric", "normal_matrix",
           "termination_norm", "step_norm", "solve_lm"]
