"""Volume rendering of colour (paper Eq. 1) and depth (Eq. 2) along rays: free functions.

For one ray with samples at distances ``t_1 < ... < t_S`` (only the valid ones count),
densities ``sigma_k >= 0`` and colours ``c_k``:

    delta_k  = t_{k+1} - t_k                      (next valid sample; see ``last_delta``)
    alpha_k  = 1 - exp(-sigma_k delta_k)
    T_k      = exp(-sum_{k' < k} sigma_k' delta_k')   (transmittance)
    w_k      = T_k alpha_k                         (weights, sum_k w_k = 1 - T_{S+1} <= 1)
    C        = sum_k w_k c_k                       (Eq. 1)
    D        = sum_k w_k t_k                       (Eq. 2)
    acc      = sum_k w_k

No background is added (the caller may add ``(1 - acc) * background``) and ``D`` is not
normalised by ``acc``: a ray with no valid sample (no neural point nearby) renders colour 0,
depth 0 and acc 0, which is what the refinement's blank-depth mask (depth < 0.01) looks for.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

_MAX_DENSITY = 1e30  # densities are clipped here so that sigma * delta stays finite
_MAX_OPTICAL_DEPTH = 1e4  # sigma * delta is clipped here: exp(-1e4) == 0 in float32 anyway


def sample_deltas(t: Float[Array, "r s"], valid: Bool[Array, "r s"],
                  last_delta: float | None = None, max_delta: float | None = None
                  ) -> Float[Array, "r s"]:
    """Interval ``delta_k`` of each valid sample (0 for invalid ones).

    ``delta_k = t_{k'} - t_k`` where ``k'`` is the next valid sample of the ray (Eq. 1). The
    last valid sample of a ray gets ``last_delta`` when given, otherwise the interval before
    it (``t_k - t_{k''}``, ``k''`` the previous valid sample: the local sample spacing); a ray
    with a single valid sample then falls back to ``max_delta``, or, when that is None too,
    to the mean of those last intervals over the batch (0 if no ray has two samples). With
    ``max_delta`` every interval is clipped to at most ``max_delta`` (useful when samples skip
    empty space, so that the sample before a gap does not absorb the whole gap). Assumes the
    valid ``t`` of each row increase, as :func:`jaxloc.neighbours.sample_rays` returns them.
    Cost: two cumulative min/max scans and two gathers per row (no sort).

    Args:
        t: (R, S) sample distances. valid: (R, S) bool.
    Returns:
        (R, S) float32 intervals, >= 0, 0 where not valid.
    """
    t = jnp.where(valid, t, 0.0).astype(jnp.float32)
    n_s = t.shape[-1]
    ax = t.ndim - 1
    col = jnp.arange(n_s, dtype=jnp.int32)
    # index of the next valid sample strictly after k (n_s if none), of the previous (-1)
    nxt = jax.lax.cummin(jnp.where(valid, col, n_s), axis=ax, reverse=True)
    nxt = jnp.concatenate([nxt[..., 1:], jnp.full_like(nxt[..., :1], n_s)], -1)
    prv = jax.lax.cummax(jnp.where(valid, col, -1), axis=ax)
    prv = jnp.concatenate([jnp.full_like(prv[..., :1], -1), prv[..., :-1]], -1)
    has_next, has_prev = valid & (nxt < n_s), valid & (prv >= 0)
    fwd = jnp.take_along_axis(t, jnp.minimum(nxt, n_s - 1), -1) - t
    back = t - jnp.take_along_axis(t, jnp.maximum(prv, 0), -1)
    if max_delta is not None:
        fwd, back = jnp.minimum(fwd, max_delta), jnp.minimum(back, max_delta)
    is_last = valid & ~has_next
    if last_delta is not None:
        last = jnp.full_like(t, np.float32(last_delta))
    else:
        if max_delta is not None:
            fallback = jnp.float32(max_delta)
        else:
            with_prev = is_last & has_prev
            fallback = jnp.sum(jnp.where(with_prev, back, 0.0)) / jnp.maximum(
                jnp.sum(with_prev), 1)
        last = jnp.where(has_prev, back, fallback)
    delta = jnp.where(has_next, fwd, jnp.where(is_last, last, 0.0))
    return jnp.maximum(delta, 0.0)


def composite_weights(sigma: Float[Array, "r s"], delta: Float[Array, "r s"]
                      ) -> Float[Array, "r s"]:
    """Weights ``w_k = T_k alpha_k`` of Eq. 1 from densities and intervals (both >= 0)."""
    tau = jnp.minimum(sigma * delta, _MAX_OPTICAL_DEPTH)            # optical depth per sample
    alpha = -jnp.expm1(-tau)
    trans = jnp.exp(-(jnp.cumsum(tau, -1) - tau))                   # exclusive cumulative sum
    return trans * alpha


def composite(sigma: Float[Array, "r s"], rgb: Float[Array, "r s 3"], t: Float[Array, "r s"],
              valid: Bool[Array, "r s"], *, last_delta: float | None = None,
              max_delta: float | None = None, t_depth: Float[Array, "r s"] | None = None
              ) -> tuple[Float[Array, "r 3"], Float[Array, "r"], Float[Array, "r s"],
                         Float[Array, "r"]]:
    """Alpha-composite colour (Eq. 1) and depth (Eq. 2) along each ray.

    Args:
        sigma: (R, S) densities >= 0 (1/m); anything (even NaN) where not valid.
        rgb: (R, S, 3) sample colours; anything where not valid.
        t: (R, S) sample distances along the ray, increasing over the valid samples.
        valid: (R, S) bool; invalid samples contribute nothing (weight 0, zero gradient).
        last_delta, max_delta: interval policy, see :func:`sample_deltas`.
        t_depth: (R, S) distances that Eq. 2 averages instead of ``t`` (e.g. each sample's
            estimate of where its ray meets the surface); the intervals still come from ``t``.

    Returns:
        rgb: (R, 3) composited colour ``sum_k w_k c_k`` (no background).
        depth_t: (R,) ``sum_k w_k t_k``, the expected distance along the ray (Eq. 2); 0 for a
            ray with no valid sample.
        weights: (R, S) ``w_k``, 0 where not valid.
        acc: (R,) ``sum_k w_k`` in [0, 1].
    """
    sigma = jnp.where(valid, sigma, 0.0).astype(jnp.float32)
    sigma = jnp.clip(sigma, 0.0, _MAX_DENSITY)
    rgb = jnp.where(valid[..., None], rgb, 0.0).astype(jnp.float32)
    t = jnp.where(valid, t, 0.0).astype(jnp.float32)
    delta = sample_deltas(t, valid, last_delta, max_delta)
    weights = composite_weights(sigma, delta)
    out_rgb = jnp.einsum("rs,rsc->rc", weights, rgb)
    if t_depth is not None:
        t = jnp.where(valid, t_depth, 0.0).astype(jnp.float32)
    depth_t = jnp.sum(weights * t, -1)
    acc = jnp.sum(weights, -1)
    return out_rgb, depth_t, weights, acc
