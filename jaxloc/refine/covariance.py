"""6x6 covariance of the refined pose from the Gauss-Newton normal matrix.

``Sigma = sigma^2 (J^T W J)^-1`` with ``sigma^2 = r^T W r / (3 n_valid - 6)`` (three colour
residuals per pixel), of the tangent (translation first) of a left perturbation of
``T_cam_world`` at the returned pose. With the query's photometric parameters solved for as
well, it is the pose block of the 12x12 covariance (marginal over them).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from jaxloc.geometry import se3_exp, se3_log
from jaxloc.refine.lm import normal_matrix

UNINFORMATIVE_VARIANCE = 1e6  # diagonal reported when too few pixels constrain the pose


def log_left_jacobian(T_new_init: Float[Array, "4 4"]) -> Float[Array, "6 6"]:
    """``D = d log(exp(eps) T_new_init) / d eps`` at ``eps = 0`` (6x6)."""
    zero = jnp.zeros(6, T_new_init.dtype)
    return jax.jacfwd(lambda eps: se3_log(se3_exp(eps) @ T_new_init))(zero)


def covariance_from(r: Float[Array, "3 n"], J_delta: Float[Array, "p 3 n"],
                    valid: Bool[Array, "n"], D: Float[Array, "6 6"]) -> Float[Array, "6 6"]:
    """sigma^2 (J^T W J)^-1 of the left perturbation at ``T_new_init`` from the weighted
    residuals ``r`` at ``delta = log(T_new_init)``, their Jacobian ``J_delta`` in ``delta``
    (:func:`jaxloc.warp.residual_and_jacobian`) and mask: ``J = J_delta D``, with ``D`` from
    :func:`log_left_jacobian` (the identity at ``delta = 0``) and ``n_valid`` the pixels valid
    there. Fewer than 7 valid pixels, or a non-finite result, give
    ``UNINFORMATIVE_VARIANCE * I``. Rows of ``J_delta`` beyond the 6 of the pose (the
    photometric parameters) are marginalised out."""
    num_valid = jnp.sum(valid)
    p = J_delta.shape[0]
    D_all = jax.scipy.linalg.block_diag(D, jnp.eye(p - 6, dtype=D.dtype)) if p > 6 else D
    H = D_all.T @ normal_matrix(J_delta) @ D_all
    dof = jnp.maximum(3 * num_valid - p, 1)
    sigma2 = jnp.sum(r * r) / dof
    scale = jnp.trace(H) / p + 1e-30
    cov = sigma2 * jnp.linalg.inv(H + 1e-9 * scale * jnp.eye(p, dtype=H.dtype))[:6, :6]
    cov = 0.5 * (cov + cov.T)
    ok = (num_valid >= 7) & jnp.all(jnp.isfinite(cov))
    return jnp.where(ok, cov, UNINFORMATIVE_VARIANCE * jnp.eye(6, dtype=cov.dtype))


__all__ = ["log_left_jacobian", "covariance_from", "UNINFORMATIVE_VARIANCE"]
