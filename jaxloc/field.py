"""Point radiance field (Sec. 3.1, PointNeRF aggregation) as a flax module.

At a sample x with K neighbour points (p_k, f_k, gamma_k, c_k) inside the search radius r:

* per neighbour  h_k = MLP_point([f_k, PE((x - p_k) / r), PE(plane_k)]), plane_k = (signed
                 distance of x to p_k's tangent plane, distance along it) / r when the points
                 carry normals n_k (they let the density head carve sharp surfaces and edges)
* weights        w_k = gamma_k / ||x - p_k||,  normalised over the valid neighbours
                 (:func:`idw_weights`; the caller computes them once, Eq. 2's depth blend
                 uses the same weights)
* feature        h = sum_k w_k h_k
* density        sigma = softplus(Dense(h) - 1) * sigma_scale   (the code's softplus(x - 1);
  ``sigma_scale`` = 1 / voxel size puts it in per-metre units of the cloud's resolution),
                 times, with normals, the coverage max_k sigmoid(s (a0 - a_k)) o_k, a_k =
                 distance (voxels) from p_k to where the ray meets p_k's tangent plane, a0 and s
                 learned (1 voxel and 6 per voxel at start), o_k = ``own``: the share of the
                 texel read there that p_k's source image saw on p_k's surface (1 outside the
                 patch): a ray that passes beside an edge misses every footprint and stays
                 empty, so objects are not fattened by the radius
* colour         ``kind == "patch"``: c = sigmoid(logit(sum_k w'_k c_k) + MLP_colour([h, PE(d)]))
                 (a residual on the copied colours, w'_k = w_k, or the caller's per-neighbour
                 ``colour_weight`` when given);
                 ``kind == "pointnerf"``: c = sigmoid(MLP_colour([h, PE(d)])) with c_k (the
                 point's learned colour, as PointNeRF's point colour feature) appended to f_k in
                 MLP_point's input, so every colour is decoded by the MLPs

A sample with no valid neighbour has sigma = 0 (and colour 0), so a ray that meets no point
renders depth 0 in :func:`jaxloc.render.composite`.

Each neighbour's colour c_k comes from the point's own colour model (:func:`point_colours`):
its source-image patch read where the sample's ray crosses the point's tangent plane
(:func:`plane_shift`), or, for a map without patches, the point's constant colour.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import flax.linen as nn
from jaxtyping import Array, ArrayLike, Bool, Float, UInt8, UInt32

from jaxloc.configs import FieldConfig

_EPS_DIST = 1e-4       # m, floor of the inverse-distance weights
_COVERAGE_RADIUS = 1.0  # voxels: a ray meeting a point's plane within ~1 voxel of it is covered
_COVERAGE_SLOPE = 6.0   # 1 / voxels: coverage 0.7 at 0.87 voxel (the widest in-surface gap)
_DENSITY_BIAS = 4.0    # initial softplus(4 - 1) ~ 3 -> sigma ~ 3 / voxel: opaque after ~2 samples
_PATCH_FALLOFF = 2.0   # colour weight exp(-2 e^2), e = pixels by which a read falls outside a patch
_MIN_OWN = 0.02        # colour weight floor of a texel read entirely off the point's surface
_RESIDUAL_INIT_STD = 1e-3  # the colour residual starts close to 0: the copied colours
_MIN_COS = 0.1         # rays more grazing than this to a point's plane read the patch at x itself


def sin_cos_pi(y: Float[ArrayLike, "..."]) -> tuple[Float[Array, "..."], Float[Array, "..."]]:
    """``(sin(pi y), cos(pi y))`` by fused polynomials: ``y = n + r`` with n the nearest
    integer, ``r`` in [-1/2, 1/2], ``sin(pi y) = (-1)^n sin(pi r)`` (and cos alike) with the
    Taylor series of ``sin`` to ``z^11`` and of ``cos`` to ``z^12`` at ``z = pi r`` (their
    first left-out terms stay below 1e-7 on [-pi/2, pi/2]). XLA on CPU evaluates ``jnp.sin``
    element by element; this is a few multiply-adds that it vectorises, and as exact for
    ``y`` of moderate size (``pi y`` is never rounded as one product)."""
    n = jnp.round(y)
    z = (y - n) * np.float32(np.pi)
    z2 = z * z
    s = z * (1 + z2 * (-1 / 6 + z2 * (1 / 120 + z2 * (-1 / 5040 + z2 * (
        1 / 362880 + z2 * (-1 / 39916800))))))
    c = 1 + z2 * (-1 / 2 + z2 * (1 / 24 + z2 * (-1 / 720 + z2 * (1 / 40320 + z2 * (
        -1 / 3628800 + z2 * (1 / 479001600))))))
    sign = 1 - 2 * (n - 2 * jnp.floor(n * 0.5))          # (-1)^n
    return s * sign, c * sign


def positional_encoding(x: Float[ArrayLike, "... c"], n_freqs: int) -> Float[ArrayLike, "... e"]:
    """NeRF encoding [x, sin(2^l pi x), cos(2^l pi x)]_{l < n_freqs} (frequency-major within
    the sines and the cosines); e = c (1 + 2 n_freqs). By :func:`sin_cos_pi`."""
    if n_freqs == 0:
        return x
    scales = 2.0 ** np.arange(n_freqs, dtype=np.float32)  # exact: pi is applied after reduction
    ys = (x[..., None, :] * scales[:, None]).reshape(*x.shape[:-1], -1)
    s, c = sin_cos_pi(ys)
    return jnp.concatenate([x, s, c], -1)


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
                 weights: Float[Array, "r s k"], c_point: Float[Array, "r s k 3"],
                 valid: Bool[Array, "r s k"],
                 colour_weight: Float[Array, "r s k"] | None = None,
                 normal: Float[Array, "r s k 3"] | None = None,
                 shift: Float[Array, "r s k"] | None = None,
                 own: Float[Array, "r s k"] | None = None
                 ) -> tuple[Float[Array, "r s"], Float[Array, "r s 3"]]:
        """(sigma (r, s) per metre, colour (r, s, 3)) at the samples x; ``weights`` are the
        neighbours' :func:`idw_weights` (0 for invalid ones), ``shift`` their
        :func:`plane_shift`, ``own`` the own-surface share of :func:`point_colours`."""
        cfg = self.config
        act = nn.leaky_relu
        rel = (x[..., None, :] - p) / self.radius
        parts = [f, positional_encoding(rel, cfg.pos_freqs)]
        if cfg.kind == "pointnerf":
            parts.append(c_point - 0.5)
        if normal is not None:
            # signed distance of x to p's tangent plane; distance from p to where the ray meets
            # that plane (x + d shift, :func:`plane_shift`), both / radius
            off = jnp.sum(rel * normal, -1, keepdims=True)
            hit = rel + (shift / self.radius)[..., None] * view_dir[:, None, None, :]
            along = jnp.sqrt(jnp.sum(hit * hit, -1, keepdims=True) + 1e-12)
            parts.append(positional_encoding(jnp.concatenate([off, along], -1), cfg.pos_freqs))
        h = jnp.concatenate(parts, -1)
        for _ in range(cfg.point_layers):
            h = act(nn.Dense(cfg.width)(h))
        wn = weights
        any_valid = jnp.any(weights > 0, -1)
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
        if cfg.kind == "patch":
            # small, not zero: a zero kernel would leave the layer before it without gradient
            delta = nn.Dense(3, kernel_init=nn.initializers.normal(_RESIDUAL_INIT_STD))(g)
            wc = wn if colour_weight is None else jnp.where(valid, colour_weight, 0.0)
            wc = wc / jnp.maximum(jnp.sum(wc, -1, keepdims=True), 1e-12)
            base = jnp.clip(jnp.sum(wc[..., None] * c_point, -2), 1e-3, 1 - 1e-3)
            rgb = jax.nn.sigmoid(jnp.log(base) - jnp.log1p(-base) + delta)
        else:
            rgb = jax.nn.sigmoid(nn.Dense(3)(g))
        rgb = jnp.where(any_valid[..., None], rgb, 0.0)
        return sigma, rgb


def make_field(config: FieldConfig, voxel_size: float) -> PointField:
    """The field module for a cloud of resolution ``voxel_size``."""
    return PointField(config=config, radius=config.radius_voxels * voxel_size,
                      sigma_scale=1.0 / voxel_size)


def init_field_params(field: PointField, key: jax.Array) -> dict:
    """Fresh flax parameters of ``field`` (the map's points carry normals, so its inputs do)."""
    cfg = field.config
    S, K = cfg.n_samples, cfg.k
    return field.init(key, jnp.zeros((1, S, 3)), jnp.zeros((1, 3)), jnp.zeros((1, S, K, 3)),
                      jnp.zeros((1, S, K, cfg.feature_dim)), jnp.full((1, S, K), 1.0 / K),
                      jnp.full((1, S, K, 3), 0.5), jnp.ones((1, S, K), bool),
                      normal=jnp.zeros((1, S, K, 3)), shift=jnp.zeros((1, S, K)),
                      own=jnp.ones((1, S, K)))


# ----------------------------------------------------------------------------- point colours

def plane_shift(rel: Float[Array, "r s k 3"], normal: Float[Array, "r s k 3"],
                dirs: Float[Array, "r 3"], max_shift: float | None = None
                ) -> tuple[Float[Array, "r s k"], Bool[Array, "r s k"]]:
    """Distance along each sample's ray to each neighbour point's tangent plane.

    ``x + d s`` lies on the plane of point p (normal n) for ``s = -((x - p).n) / (d.n)``,
    clipped to ``max_shift``; ``rel = x - p``, ``dirs`` unit. Returns the shift and ``facing``:
    the ray is more than ~6 deg off the plane (for a grazing ray the crossing is ill-defined;
    callers read at x itself).
    """
    dn = jnp.sum(dirs[:, None, None, :] * normal, -1)
    facing = jnp.abs(dn) >= _MIN_COS
    dn = jnp.where(dn < 0, jnp.minimum(dn, -1e-6), jnp.maximum(dn, 1e-6))
    shift = -jnp.sum(rel * normal, -1) / dn
    if max_shift is not None:
        shift = jnp.clip(shift, -max_shift, max_shift)
    return shift, facing


def point_colours(offset: Float[Array, "r s k 3"], patch: UInt8[Array, "r s k n n 3"],
                  patch_A: Float[Array, "r s k 2 3"],
                  patch_mask: UInt32[Array, "r s k w"] | None = None
                  ) -> tuple[Float[Array, "r s k 3"], Float[Array, "r s k"],
                             Float[Array, "r s k"]]:
    """Each neighbour point's patch colour at ``p + offset``, and its weight in the colour blend.

    The point's source-image patch (n = 2h + 1 texels a side, texel ``[row v, col u]``) is read
    (bilinear) at ``(u, v) = (h, h) + patch_A @ offset``, clamped to the patch, with weight
    ``exp(-2 (e^2 - min_k e_k^2))`` where e is how many pixels the read falls outside the
    patch and the minimum is over the sample's K neighbours (so the neighbours whose patch
    covers it dominate, and a read that no patch covers takes the nearest patches' colour
    instead of none: ``exp(-2 e^2)`` alone underflows to 0 for every neighbour beyond ~7
    pixels, and the blend then rendered black). The caller passes as ``offset`` where the
    sample's ray crosses the point's tangent plane (``x + d shift - p``, :func:`plane_shift`),
    so a sample reads the texel its ray actually meets whatever its depth along the ray: the
    colour does not depend on how sharp the learned density is.

    ``patch_mask`` holds the bits of the texels on the point's own surface (bit ``v n + u`` in
    word ``(v n + u) // 32``, :func:`jaxloc.pointcloud.extract_patches`): the texels of other
    surfaces are (bilinearly) left out of the blend, down to a weight floor, and ``own``
    reports the share of the read on the point's own surface. Outside the patch ``own`` is 1
    (no evidence): reading the border texel's bits there instead leaves holes on slanted
    surfaces.

    Returns colour in [0, 1], weight, own in [0, 1].
    """
    n = patch.shape[-2]
    half = n // 2
    q = jnp.einsum("rskax,rskx->rska", patch_A, offset) + half          # (u, v) in the patch
    e2 = jnp.sum(jnp.maximum(jnp.abs(q - half) - half, 0.0) ** 2, -1)
    q = jnp.clip(q, 0.0, n - 1.0)
    i0 = jnp.clip(jnp.floor(q), 0, n - 2).astype(jnp.int32)
    fu, fv = (q - i0)[..., 0], (q - i0)[..., 1]
    flat = patch.reshape(patch.shape[:3] + (n * n, 3))

    def bilinear(read, fu, fv):  # read(texel index) blended over the 4 texels around q
        def at(du, dv):
            return read((i0[..., 1] + dv) * n + (i0[..., 0] + du))
        return ((at(0, 0) * (1 - fu) + at(1, 0) * fu) * (1 - fv)
                + (at(0, 1) * (1 - fu) + at(1, 1) * fu) * fv)

    def texel(j):
        return jnp.take_along_axis(flat, j[..., None, None], axis=-2)[..., 0, :].astype(
            jnp.float32)

    c = bilinear(texel, fu[..., None], fv[..., None]) / 255.0
    # relative to the neighbour whose patch the read falls nearest: the blend is normalised
    # over the neighbours, so this common factor changes nothing where some patch covers the
    # read, and where none does (real depth: a point's patch covers less than the gap to the
    # next point) the nearest patches still colour it instead of every weight underflowing
    weight = jnp.exp(-_PATCH_FALLOFF * (e2 - jnp.min(e2, -1, keepdims=True)))
    own = jnp.ones_like(weight)
    if patch_mask is not None:
        def bit(j):
            word = jnp.take_along_axis(patch_mask, (j // 32)[..., None], axis=-1)[..., 0]
            return ((word >> (j % 32).astype(jnp.uint32)) & 1).astype(jnp.float32)

        own = jnp.where(e2 > 0, 1.0, bilinear(bit, fu, fv))
        weight = weight * jnp.maximum(own, _MIN_OWN)
    return c, weight, own
