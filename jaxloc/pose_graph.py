"""A pose graph: camera poses from priors on each and measured relative poses between pairs.

Unknowns: ``T_world_i = se3_exp(xi_i) @ T_world_i0`` for the N nodes (left perturbation in the
world frame, tangent translation first, :mod:`jaxloc.geometry`). Terms, each whitened by its
per-component standard deviations ``sigma`` (6,) and summed as squares:

* unary (a prior on a node): ``log(T_target^-1 T_world_i) / sigma``;
* edge ``(i, j)`` with the measured ``T_j_i``: ``log(T_j_i_meas^-1 T_world_j^-1 T_world_i) / sigma``.

Minimised by optimistix's Levenberg-Marquardt from ``xi = 0``. Tight edges and loose priors
keep the measured relative poses and take only the low-frequency part (and the gauge) from the
priors.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float, Int

from jaxloc.geometry import invert_pose, se3_exp, se3_log


def residuals(xi: Float[Array, "n 6"], args) -> tuple[Float[Array, "u 6"], Float[Array, "e 6"]]:
    """Whitened unary and edge residuals at the perturbation ``xi``."""
    T0, u_idx, u_T_inv, u_sigma, e_ij, e_T_inv, e_sigma = args
    T = se3_exp(xi) @ T0
    r_u = se3_log(u_T_inv @ T[u_idx]) / u_sigma
    T_j_i = invert_pose(T[e_ij[:, 1]]) @ T[e_ij[:, 0]]
    r_e = se3_log(e_T_inv @ T_j_i) / e_sigma
    return r_u, r_e


@jax.jit
def _solve(args):
    solver = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8)
    xi0 = jnp.zeros((args[0].shape[0], 6), args[0].dtype)
    sol = optx.least_squares(residuals, solver, xi0, args=args, max_steps=100, throw=False)
    return sol.value, sol.result == optx.RESULTS.successful


def solve_pose_graph(T_world_init: Float[np.ndarray, "n 4 4"], unary_idx: Int[np.ndarray, "u"],
                     unary_T_world: Float[np.ndarray, "u 4 4"], unary_sigma: Float[np.ndarray, "u 6"],
                     edge_ij: Int[np.ndarray, "e 2"], edge_T_j_i: Float[np.ndarray, "e 4 4"],
                     edge_sigma: Float[np.ndarray, "e 6"]) -> tuple[np.ndarray, bool]:
    """(poses (n, 4, 4), converged) minimising the whitened terms above from ``T_world_init``.

    Every node needs a unary term or a path of edges to one (else its gauge is free).
    """
    f = jnp.float32
    args = (jnp.asarray(T_world_init, f), jnp.asarray(unary_idx, jnp.int32),
            jnp.asarray(np.linalg.inv(np.asarray(unary_T_world, np.float64)), f),
            jnp.asarray(unary_sigma, f), jnp.asarray(np.reshape(edge_ij, (-1, 2)), jnp.int32),
            jnp.asarray(np.linalg.inv(np.reshape(edge_T_j_i, (-1, 4, 4)).astype(np.float64)), f),
            jnp.asarray(np.reshape(edge_sigma, (-1, 6)), f))
    xi, ok = _solve(args)
    dT = np.asarray(se3_exp(xi), np.float64)  # composed in float64: the poses keep their digits
    return dT @ np.asarray(T_world_init, np.float64), bool(ok)
