"""Rendering of the neural map along rays: sampling, the field, compositing (Eq. 1-2).

A pixel's ray ``o + t d`` (unit d) is sampled only inside occupied grid cells
(:func:`sample_rays`), each sample gets its K neighbour points
(:func:`jaxloc.neighbours.query_neighbours`), :class:`jaxloc.field.PointField` regresses
(sigma, colour) and :func:`composite` integrates (:func:`render_rays`). Each neighbour's colour
is its patch read where the ray crosses the neighbour's tangent plane
(:func:`jaxloc.field.point_colours`), and Eq. 2 averages those crossings, so colour and depth
stay sharp where the learned density is not. :func:`render_pixels` renders a
:class:`jaxloc.neural_map.NeuralMap` at pixels; its depth is camera z (= t * z_per_t), 0 for a
ray that met no point.

Compositing, for one ray with samples at distances ``t_1 < ... < t_S`` (only the valid ones
count), densities ``sigma_k >= 0`` and colours ``c_k``:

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

from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

from jaxloc.configs import FieldConfig
from jaxloc.field import PointField, idw_weights, make_field, plane_shift, point_colours
from jaxloc.geometry import Camera, pixel_rays
from jaxloc.neighbours import HashGrid, cell_occupied, query_neighbours
from jaxloc.neural_map import NeuralMap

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
    valid ``t`` of each row increase, as :func:`sample_rays` returns them.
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


# ----------------------------------------------------------------------------- ray sampling

def n_candidates_for(config: FieldConfig, voxel_size: float, near: float, far: float) -> int:
    """Candidate depths per ray: spacing of ``candidate_step_voxels`` voxels over [near, far]."""
    return int(np.ceil((far - near) / (config.candidate_step_voxels * voxel_size)))


@partial(jax.jit, static_argnames=("n_samples", "n_candidates"))
def sample_rays(grid: HashGrid, origins: Float[Array, "r 3"], dirs: Float[Array, "r 3"],
                near: Float[ArrayLike, ""], far: Float[ArrayLike, ""], n_samples: int, n_candidates: int,
                key: jax.Array | None = None
                ) -> tuple[Float[Array, "r s"], Bool[Array, "r s"]]:
    """Ray samples placed only inside occupied grid cells (PNeRFLoc / PointNeRF policy).

    Policy: ``n_candidates`` candidate distances ``t_j = near + (j + u_j) (far - near) /
    n_candidates``, ``j = 0 .. n_candidates - 1``, with ``u_j = 1/2`` (deterministic) or
    ``u_j ~ U[0, 1)`` per ray and candidate when ``key`` is given (stratified jitter). A
    candidate is kept when its position ``o + t_j d`` falls in a grid cell that contains at
    least one point (:func:`jaxloc.neighbours.cell_occupied`); the first ``n_samples`` kept
    candidates in order along the ray are returned, so ``t`` increases along each row.

    Args:
        grid: from :func:`jaxloc.neighbours.build_grid`.
        origins: (R, 3) ray origins (world). dirs: (R, 3) unit directions (world).
        near, far: distance range along the ray (``t`` is the distance for unit ``dirs``).
        n_samples: ``S`` samples per ray returned (static).
        n_candidates: candidate positions per ray (static), e.g. 128-400.
        key: optional PRNG key for the stratified jitter.

    Returns:
        t: (R, S) float32 sample distances; ``far`` in invalid slots.
        valid: (R, S) bool; valid samples come first in each row.
    """
    n_rays = origins.shape[0]
    step = (far - near) / n_candidates
    if key is None:
        u = jnp.full((n_rays, n_candidates), 0.5, jnp.float32)
    else:
        u = jax.random.uniform(key, (n_rays, n_candidates), jnp.float32)
    t_cand = near + (jnp.arange(n_candidates, dtype=jnp.float32) + u) * step  # (R, N)
    occ = cell_occupied(grid, origins[:, None, :] + t_cand[..., None] * dirs[:, None, :])
    rank = jnp.cumsum(occ, -1) - 1
    slot = jnp.where(occ & (rank < n_samples), rank, n_samples)
    t = jnp.full((n_rays, n_samples + 1), far, jnp.float32)
    t = t.at[jnp.arange(n_rays)[:, None], slot].set(t_cand)[:, :n_samples]
    count = jnp.minimum(jnp.sum(occ, -1), n_samples)
    valid = jnp.arange(n_samples)[None, :] < count[:, None]
    return t, valid


# ----------------------------------------------------------------------------- the field on rays

def render_rays(field: PointField, field_params: dict, grid: HashGrid, point_attrs: Callable,
                origins: Float[Array, "r 3"], dirs: Float[Array, "r 3"], near: float, far: float,
                n_samples: int, n_candidates: int, key: jax.Array | None = None,
                step_len: float | None = None, patch_half: int = 0,
                patch_colour_fn: Callable | None = None
                ) -> tuple[Float[Array, "r 3"], Float[Array, "r"], Float[Array, "r"]]:
    """Colour, depth and opacity along rays: the rendering core of training and the map.

    ``point_attrs(idx (r, s, k))`` returns the neighbours' attributes ``(features (r, s, k, F),
    confidence gamma (r, s, k), rgb (r, s, k, 3), patch (r, s, k, n, n, 3) uint8, patch_A
    (r, s, k, 2, 3), normal (r, s, k, 3), patch_mask (r, s, k, w) uint32)`` (precomputed in a
    map, from the adaptation module while training). With ``patch_half > 0`` a neighbour's
    colour is its patch read where the ray crosses its tangent plane
    (:func:`jaxloc.field.point_colours`), blended by the inverse distance from the point to
    that crossing; with ``patch_half == 0`` it is the point's ``rgb``. Sample placement
    (:func:`sample_rays`, the neighbour sets) is held fixed under differentiation; positions
    move with ``origins`` and ``dirs``. ``step_len`` (default (far - near) / n_candidates, the
    candidate spacing) is the interval of the last sample and the cap on every interval, so
    that a sample before a jump over empty space does not absorb the gap.
    ``patch_colour_fn(colour (r, s, k, 3), idx)``, when given, maps each neighbour's patch
    colour before the blend (training: its source image's colour to canonical).

    Returns rgb, depth_t (distance along the unit ray, Eq. 2 at the surface the neighbours'
    planes define) and acc (:func:`composite`).
    """
    t, svalid = sample_rays(grid, jax.lax.stop_gradient(origins), jax.lax.stop_gradient(dirs),
                            near, far, n_samples, n_candidates, key)
    t = jax.lax.stop_gradient(t)
    x = origins[:, None, :] + t[..., None] * dirs[:, None, :]
    idx, _, nvalid = query_neighbours(grid, jax.lax.stop_gradient(x))
    nvalid = nvalid & svalid[..., None]
    p = grid.xyz[idx]                                  # distances recomputed: differentiable in x
    f, gamma, rgb, patch, patch_A, normal, patch_mask = point_attrs(idx)
    rel = x[:, :, None, :] - p
    w = idw_weights(rel, gamma, nvalid)
    shift, facing = plane_shift(rel, normal, dirs, max_shift=field.radius)
    surf_shift = jnp.where(facing, shift, 0.0)
    if patch_half > 0:  # blend by the distance from each point to where its texel is read
        hit = rel + surf_shift[..., None] * dirs[:, None, None, :]
        c, cw, own = point_colours(hit, patch, patch_A, patch_mask)
        if patch_colour_fn is not None:
            c = patch_colour_fn(c, idx)
        cw = cw * idw_weights(hit, gamma, nvalid)
    else:
        c, cw, own = jnp.clip(rgb, 0.0, 1.0), None, jnp.ones_like(w)
    sigma, rgb_s = field.apply(field_params, x, dirs, p, f, w, c, nvalid, cw, normal=normal,
                               shift=shift, own=own)
    if step_len is None:
        step_len = (far - near) / n_candidates
    # depth (Eq. 2) at the surface the sample's neighbours define: t + the blended plane shift
    t_surf = jnp.where(svalid, t + jnp.sum(w * surf_shift, -1), t)
    rgb_r, depth_t, _, acc = composite(sigma, rgb_s, t, svalid, last_delta=step_len,
                                       max_delta=step_len, t_depth=t_surf)
    return rgb_r, depth_t, acc


def render_pixels(nmap: NeuralMap, camera: Camera, T_world_cam: Float[Array, "4 4"],
                  uv_pixels: Float[Array, "n 2"]) -> tuple[Float[Array, "n 3"], Float[Array, "n"]]:
    """Render colour and camera-z depth at pixels (Eq. 1-2); pure, jit-able, differentiable
    w.r.t. ``T_world_cam`` (sample placement is held fixed, positions move with the pose).

    Returns rgb (N, 3) in [0, 1] (0 on blank rays) and depth_z (N,) camera z, 0 = blank.
    """
    T = jnp.asarray(T_world_cam, jnp.float32)
    o, d, z_per_t = pixel_rays(camera, T, jnp.asarray(uv_pixels, jnp.float32))

    def attrs(idx):
        return (nmap.features[idx], nmap.confidence[idx], nmap.rgb[idx], nmap.patch[idx],
                nmap.patch_A[idx], nmap.normal[idx], nmap.patch_mask[idx])

    rgb, depth_t, _ = render_rays(make_field(nmap.field_config, nmap.voxel_size),
                                  nmap.field_params, nmap.grid, attrs, o, d, nmap.near, nmap.far,
                                  nmap.field_config.n_samples, nmap.n_candidates,
                                  patch_half=nmap.patch_half)
    return rgb, depth_t * z_per_t


_render_pixels_jit = jax.jit(render_pixels)


def render_pixels_chunked(nmap: NeuralMap, camera: Camera, T_world_cam: np.ndarray,
                          uv_pixels: np.ndarray, chunk: int = 8192
                          ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render_pixels` over many pixels in fixed-size jitted chunks (numpy out)."""
    uv = np.asarray(uv_pixels, np.float32)
    n = len(uv)
    rgbs, depths = [], []
    for s in range(0, n, chunk):
        part = uv[s:s + chunk]
        pad = chunk - len(part) if n > chunk else 0
        if pad:
            part = np.concatenate([part, np.repeat(part[-1:], pad, 0)])
        rgb, dep = _render_pixels_jit(nmap, camera, jnp.asarray(T_world_cam, jnp.float32),
                                      jnp.asarray(part))
        m = len(part) - pad
        rgbs.append(np.asarray(rgb)[:m])
        depths.append(np.asarray(dep)[:m])
    if not rgbs:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    return np.concatenate(rgbs), np.concatenate(depths)
