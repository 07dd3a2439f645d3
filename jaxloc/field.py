"""Point radiance field (Sec. 3.1, PointNeRF aggregation) as a flax module.

At a sample x with K neighbour points (p_k, f_k, gamma_k, c_k) inside the search radius r:

* per neighbour  h_k = MLP_point([f_k, PE((x - p_k) / r), PE(plane_k)]), plane_k = (signed
                 distance of x to p_k's tangent plane, distance along it) / r when the points
                 carry normals n_k (they let the density head carve sharp surfaces and edges)
* weights        w_k = gamma_k / ||x - p_k||,  normalised over the valid neighbours
* feature        h = sum_k w_k h_k
* density        sigma = softplus(Dense(h) - 1) * sigma_scale   (the code's softplus(x - 1);
  ``sigma_scale`` = 1 / voxel size puts it in per-metre units of the cloud's resolution),
                 times, with normals, the coverage max_k sigmoid(s (a0 - a_k)) o_k, a_k =
                 distance (voxels) from p_k to where the ray meets p_k's tangent plane, a0 and s
                 learned (1 voxel and 6 per voxel at start), o_k = ``own``: the share of the
                 texel read there that p_k's source image saw on p_k's surface (1 outside the
                 patch): a ray that passes beside an edge misses every footprint and stays
                 empty, so objects are not fattened by the radius
* colour         c = sigmoid(logit(sum_k w'_k c_k) + MLP_colour([h, PE(d)]))  (residual mode,
                 w'_k = w_k, or the caller's per-neighbour ``colour_weight`` when given), or
                 c = sigmoid(MLP_colour([h, PE(d)]))  (plain PointNeRF)

A sample with no valid neighbour has sigma = 0 (and colour 0), so a ray that meets no point
renders depth 0 in :func:`jaxloc.render.composite`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn
from jaxtyping import Array, Bool, Float

from jaxloc.configs import FieldConfig

_EPS_DIST = 1e-4       # m, floor of the inverse-distance weights
_COVERAGE_RADIUS = 1.0  # voxels: a ray meeting a point's plane within ~1 voxel of it is covered
_COVERAGE_SLOPE = 6.0   # 1 / voxels: coverage 0.7 at 0.87 voxel (the widest in-surface gap)
_DENSITY_BIAS = 4.0    # initial softplus(4 - 1) ~ 3 -> sigma ~ 3 / voxel: opaque after ~2 samples


def positional_encoding(x: Float[Array, "... c"], n_freqs: int) -> Float[Array, "... e"]:
    """NeRF encoding [x, sin(2^l pi x), cos(2^l pi x)]_{l < n_freqs}; e = c (1 + 2 n_freqs)."""
    if n_freqs == 0:
        return x
    scales = (2.0 ** jnp.arange(n_freqs)) * jnp.pi
    xs = (x[..., None, :] * scales[:, None]).reshape(*x.shape[:-1], -1)
    return jnp.concatenate([x, jnp.sin(xs), jnp.cos(xs)], -1)


def idw_weights(rel: Float[Array, "r s k 3"], gamma: Float[Array, "r s k"],
                valid: Bool[Array, "r s k"]) -> Float[Array, "r s k"]:
    """Normalised inverse-distance weights times confidence, ``gamma_k / ||rel_k||`` (rel_k =
    x - p_k, or any other offset from p_k) over the valid neighbours (all 0 for none)."""
    dist = jnp.sqrt(jnp.sum(rel * rel, -1) + 1e-12)
    w = jnp.where(valid, gamma / jnp.maximum(dist, _EPS_DIST), 0.0)
    wsum = jnp.sum(w, -1, keepdims=True)
    return w / jnp.where(wsum > 0, wsum, 1.0)


class PointField(nn.Module):
    """(sigma, colour) at samples from their neighbour points; see the module docstring."""

    config: FieldConfig
    radius: float
    sigma_scale: float

    @nn.compact
    def __call__(self, x: Float[Array, "r s 3"], view_dir: Float[Array, "r 3"],
                 p: Float[Array, "r s k 3"], f: Float[Array, "r s k f"],
                 gamma: Float[Array, "r s k"], c_point: Float[Array, "r s k 3"],
                 valid: Bool[Array, "r s k"], colour_weight=None,
                 normal: Float[Array, "r s k 3"] | None = None,
                 shift: Float[Array, "r s k"] | None = None,
                 own: Float[Array, "r s k"] | None = None):
        cfg = self.config
        act = nn.leaky_relu
        rel_m = x[..., None, :] - p
        rel = rel_m / self.radius
        parts = [f, positional_encoding(rel, cfg.pos_freqs)]
        if normal is not None:
            # signed distance of x to p's tangent plane; distance from p to where the ray meets
            # that plane (x + d shift, :func:`jaxloc.neural_map.plane_shift`), both / radius
            off = jnp.sum(rel * normal, -1, keepdims=True)
            hit = rel + (shift / self.radius)[..., None] * view_dir[:, None, None, :]
            along = jnp.sqrt(jnp.sum(hit * hit, -1, keepdims=True) + 1e-12)
            parts.append(positional_encoding(jnp.concatenate([off, along], -1), cfg.pos_freqs))
        h = jnp.concatenate(parts, -1)
        for _ in range(cfg.point_layers):
            h = act(nn.Dense(cfg.width)(h))
        wn = idw_weights(rel_m, gamma, valid)
        any_valid = jnp.any(valid & (gamma > 0), -1)
        agg = jnp.sum(wn[..., None] * h, -2)                       # (r, s, width)
        raw = nn.Dense(1, bias_init=nn.initializers.constant(_DENSITY_BIAS))(agg)[..., 0]
        sigma = jax.nn.softplus(raw - 1.0) * self.sigma_scale
        if normal is not None:  # coverage: no surface where the ray misses every footprint
            a0 = self.param("coverage_radius", nn.initializers.constant(_COVERAGE_RADIUS), ())
            slope = jnp.exp(self.param("coverage_log_slope",
                                       nn.initializers.constant(np.log(_COVERAGE_SLOPE)), ()))
            a_vox = along[..., 0] * self.radius * self.sigma_scale
            cover = jax.nn.sigmoid(slope * (a0 - a_vox))
            if own is not None:  # the source image saw another surface at that texel
                cover = cover * own
            sigma = sigma * jnp.max(jnp.where(valid, cover, 0.0), -1)
        sigma = jnp.where(any_valid, sigma, 0.0)
        d = jnp.broadcast_to(view_dir[:, None, :], x.shape)
        g = jnp.concatenate([agg, positional_encoding(d, cfg.dir_freqs)], -1)
        g = act(nn.Dense(cfg.width // 2)(g))
        if cfg.colour_residual:
            delta = nn.Dense(3, kernel_init=nn.initializers.zeros)(g)
            wc = wn if colour_weight is None else jnp.where(valid, colour_weight, 0.0)
            wc = wc / jnp.maximum(jnp.sum(wc, -1, keepdims=True), 1e-12)
            base = jnp.clip(jnp.sum(wc[..., None] * c_point, -2), 1e-3, 1 - 1e-3)
            rgb = jax.nn.sigmoid(jnp.log(base) - jnp.log1p(-base) + delta)
        else:
            rgb = jax.nn.sigmoid(nn.Dense(3)(g))
        rgb = jnp.where(any_valid[..., None], rgb, 0.0)
        return sigma, rgb
