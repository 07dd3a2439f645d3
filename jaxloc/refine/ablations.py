"""The refinement's ablations and second backend: jaxopt's Levenberg-Marquardt on the same
residuals, the paper's Adam on the warping loss (Eq. 10), and the iNeRF-style photometric loss
that re-renders at every step and back-propagates through ``render_fn``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import optax
from jaxtyping import Array, Float

from jaxloc.geometry import invert_pose, se3_exp
from jaxloc.refine.config import RefineConfig
from jaxloc.refine.robust import lsq_residual
from jaxloc.warp import WarpProblem, bilinear_sample, residual_and_mask


def adam(loss_fn, delta0: Float[Array, "p"], config: RefineConfig) -> Float[Array, "p"]:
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
    return jnp.where(final_loss < best_loss, delta, best_delta)


def warping_loss(delta: Float[Array, "p"], problem: WarpProblem) -> Float[Array, ""]:
    """Eq. 10: mean over valid pixels of the colour-difference L2 norm (Adam ablation)."""
    r, valid = residual_and_mask(delta, problem)
    e = jnp.sqrt(jnp.sum(r * r, -1) + 1e-12) * problem.weight
    return jnp.sum(jnp.where(valid, e, 0.0)) / jnp.maximum(jnp.sum(valid), 1)


def solve_adam(problem: WarpProblem, delta0, config: RefineConfig):
    """The "adam" solver -> (delta, ok, num_steps), as :func:`jaxloc.refine.lm.solve_lm`."""
    delta = adam(lambda d: warping_loss(d, problem), delta0, config)
    return delta, jnp.asarray(True), jnp.asarray(config.adam_steps)


def solve_jaxopt_lm(problem: WarpProblem, delta0, config: RefineConfig, max_steps: int, k=None):
    """The "jaxopt_lm" solver on the same residuals -> (delta, ok, num_steps); it reads
    ``rtol`` as its step tolerance and ``atol * 1e-3`` as its gradient tolerance."""
    import jaxopt

    fn = lambda d, a: lsq_residual(d, a, config).ravel()  # noqa: E731
    lm = jaxopt.LevenbergMarquardt(fn, maxiter=max_steps, stop_criterion="madsen-nielsen",
                                   xtol=config.rtol, gtol=config.atol * 1e-3,
                                   materialize_jac=True, solver="cholesky", implicit_diff=False)
    delta, state = lm.run(delta0, (problem, k))
    return delta, jnp.asarray(True), state.iter_num


def photometric(render_fn, query_rgb, camera, T_world_cam_init, uv, config: RefineConfig):
    """iNeRF-style ablation: re-render at every Adam step and back-propagate through render_fn
    -> the refined T_world_cam."""
    target, _ = bilinear_sample(query_rgb, uv)

    def loss_fn(delta):
        T = T_world_cam_init @ invert_pose(se3_exp(delta))
        rgb, depth = render_fn(camera, T, uv)
        keep = (depth >= config.min_depth) if config.depth_mask else jnp.ones_like(depth, bool)
        e = jnp.sqrt(jnp.sum((rgb - target) ** 2, -1) + 1e-12)
        return jnp.sum(jnp.where(keep, e, 0.0)) / jnp.maximum(jnp.sum(keep), 1)

    delta = adam(loss_fn, jnp.zeros(6, T_world_cam_init.dtype), config)
    return T_world_cam_init @ invert_pose(se3_exp(delta))


__all__ = ["adam", "warping_loss", "solve_adam", "solve_jaxopt_lm", "photometric"]
