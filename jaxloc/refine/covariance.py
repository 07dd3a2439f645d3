"""6x6 covariance of the refined pose from the Gauss-Newton normal matrix.

Two estimators of the covariance of the tangent (translation first) of a left perturbation of
``T_cam_world`` at the returned pose, both from the weighted residuals ``r`` and their
Jacobian ``J`` there:

* **i.i.d.** ``Sigma = sigma^2 (J^T J)^-1`` with ``sigma^2 = r^T r / (3 n_valid - p)`` (three
  colour residuals per pixel, p parameters): right when every pixel's residual is independent
  noise;
* **block-clustered sandwich** (the cluster-robust "HC" estimator; Conley's spatial HAC with
  a block kernel): ``Sigma = H^-1 M H^-1`` with ``H = J^T J`` and ``M = sum_b g_b g_b^T``,
  ``g_b = sum_{i in b} J_i^T r_i`` over square pixel blocks ``b``, times the small-sample
  factor ``G / (G - 1)`` (G occupied blocks). A rendered map's error is not independent per
  pixel: a misplaced edge, a wrong exposure or a blurred texel region moves many neighbouring
  residuals together, so N pixels carry far fewer than N independent observations and the
  i.i.d. estimate is too small by about that ratio. Summing the gradient contributions within
  a block before squaring keeps whatever correlation lives inside a block; blocks are taken as
  independent. Where the residuals are independent, ``E[M] = sigma^2 H`` and the sandwich
  reduces to the i.i.d. estimate.

With the query's photometric parameters solved for as well (p = 12), the pose covariance is the
pose block of the p x p one (marginal over them).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxloc.geometry import se3_exp, se3_log
from jaxloc.refine.lm import normal_matrix

UNINFORMATIVE_VARIANCE = 1e6  # diagonal reported when too few pixels constrain the pose
BLOCK_PX = 32
"""Edge (pixels) of the blocks whose residuals the sandwich treats as one correlated unit:
about the extent of a misregistered edge's or a blurred region's footprint at VGA size."""
_MAX_BLOCKS_PER_AXIS = 256  # block ids are bx + 256 by (images up to 256 blocks wide)


def log_left_jacobian(T_new_init: Float[Array, "4 4"]) -> Float[Array, "6 6"]:
    """``D = d log(exp(eps) T_new_init) / d eps`` at ``eps = 0`` (6x6)."""
    zero = jnp.zeros(6, T_new_init.dtype)
    return jax.jacfwd(lambda eps: se3_log(se3_exp(eps) @ T_new_init))(zero)


def block_ids(uv_pixels: Float[Array, "n 2"], block_px: float = BLOCK_PX) -> Array:
    """(n,) int32 id of the ``block_px``-square pixel block each pixel lies in."""
    b = jnp.clip(jnp.floor(uv_pixels / block_px), 0, _MAX_BLOCKS_PER_AXIS - 1).astype(jnp.int32)
    return b[:, 0] + _MAX_BLOCKS_PER_AXIS * b[:, 1]


def sandwich_meat(g: Float[Array, "n p"], ids, num_blocks: int) -> tuple[Float[Array, "p p"], Array]:
    """``M = sum_b g_b g_b^T`` with ``g_b`` the sum of the rows of ``g`` with block id b, and
    the number of occupied blocks (rows of ``g`` that are zero occupy none)."""
    gb = jax.ops.segment_sum(g, ids, num_segments=num_blocks)
    occupied = jnp.sum(jnp.any(gb != 0, -1))
    return gb.T @ gb, occupied


def covariance_from(r: Float[Array, "3 n"], J_delta: Float[Array, "p 3 n"],
                    valid: Bool[Array, "n"], D: Float[Array, "6 6"],
                    uv_pixels: Float[Array, "n 2"] | None = None,
                    block_px: float = BLOCK_PX) -> Float[Array, "6 6"]:
    """Covariance of the left perturbation at ``T_new_init`` from the weighted residuals ``r``
    at ``delta = log(T_new_init)``, their Jacobian ``J_delta`` in ``delta``
    (:func:`jaxloc.warp.residual_and_jacobian`) and mask: ``J = J_delta D``, with ``D`` from
    :func:`log_left_jacobian` (the identity at ``delta = 0``) and ``n_valid`` the pixels valid
    there. Without ``uv_pixels`` (the pixels' positions) the i.i.d. estimate, with them the
    block-clustered sandwich (module docstring), never below the i.i.d. one in any direction's
    variance trace. Rows of ``J_delta`` beyond the 6 of the pose (the photometric parameters)
    are marginalised out. Fewer than 7 valid pixels, or a non-finite result, give
    ``UNINFORMATIVE_VARIANCE * I``."""
    num_valid = jnp.sum(valid)
    p = J_delta.shape[0]
    D_all = jax.scipy.linalg.block_diag(D, jnp.eye(p - 6, dtype=D.dtype)) if p > 6 else D
    H = D_all.T @ normal_matrix(J_delta) @ D_all
    dof = jnp.maximum(3 * num_valid - p, 1)
    sigma2 = jnp.sum(r * r) / dof
    scale = jnp.trace(H) / p + 1e-30
    H_inv = jnp.linalg.inv(H + 1e-9 * scale * jnp.eye(p, dtype=H.dtype))
    cov = sigma2 * H_inv
    if uv_pixels is not None:
        g = jnp.einsum("kci,ci->ik", J_delta, jnp.where(valid[None], r, 0)) @ D_all   # (n, p)
        M, G = sandwich_meat(g, block_ids(uv_pixels, block_px), _MAX_BLOCKS_PER_AXIS ** 2)
        sandwich = H_inv @ M @ H_inv * (G / jnp.maximum(G - 1, 1))
        # the larger of the two: with few pixels per block the sandwich is itself noisy
        cov = jnp.where(jnp.trace(sandwich[:3, :3]) > jnp.trace(cov[:3, :3]), sandwich, cov)
    cov = cov[:6, :6]
    cov = 0.5 * (cov + cov.T)
    ok = (num_valid >= 7) & jnp.all(jnp.isfinite(cov))
    return jnp.where(ok, cov, UNINFORMATIVE_VARIANCE * jnp.eye(6, dtype=cov.dtype))


__all__ = ["log_left_jacobian", "covariance_from", "block_ids", "sandwich_meat", "BLOCK_PX",
           "UNINFORMATIVE_VARIANCE"]
