"""Rendering of the neural map along rays: sampling, the field, compositing (Eq. 1-2).

A pixel's ray ``o + t d`` (unit d) is sampled only inside occupied grid cells
(:func:`sample_rays`; :func:`march_rays` finds the same samples by skipping the empty space
that :func:`jaxloc.neighbours.empty_cells` bounds), each sample gets its K neighbour points
(:func:`jaxloc.neighbours.query_neighbours`), :class:`jaxloc.field.PointField` regresses
(sigma, colour) and :func:`composite` integrates (:func:`render_rays`). Each neighbour's colour
is its patch read where the ray crosses the neighbour's tangent plane
(:func:`jaxloc.field.point_colours`), and Eq. 2 averages those crossings, so colour and depth
stay sharp where the learned density is not. :func:`render_pixels` renders a
:class:`jaxloc.neural_map.NeuralMap` at pixels; its depth is camera z (= t * z_per_t), 0 for a
ray that met no point. It shades only the samples that can still contribute
(:func:`render_rays_marched`), so its cost follows the rays, not the size of the map.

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
from jaxloc.neighbours import HashGrid, cell_occupied, empty_cells, query_neighbours
from jaxloc.neural_map import NeuralMap

_MAX_DENSITY = 1e30  # densities are clipped here so that sigma * delta stays finite
_MAX_OPTICAL_DEPTH = 1e4  # sigma * delta is clipped here: exp(-1e4) == 0 in float32 anyway
_CPU_NO_YNN = {"xla_cpu_experimental_ynn_fusion_type": ""}


def compiler_options() -> dict | None:
    """XLA options for a jitted render on this process's default backend: on CPU, XLA's
    YNNPACK fusions off. The field's work is many small gather-heavy fusions, which those
    fusions hand to a thread pool that costs more than it saves there (the outputs agree to
    float32 rounding; ``benchmarks/bench_render.py`` times both, ``render_once_ynn_*``).
    None (the backend's defaults) elsewhere."""
    return dict(_CPU_NO_YNN) if jax.default_backend() == "cpu" else None


def jit_render(fn: Callable, **jit_kwargs) -> Callable:
    """``jax.jit(fn, **jit_kwargs)`` with the render's :func:`compiler_options`: how the
    pipeline's render-once step (:func:`jaxloc.refine.solve.render_reference`) and the
    benchmark of it compile a function that renders. Call it once the backend is chosen
    (the options depend on it)."""
    return jax.jit(fn, compiler_options=compiler_options(), **jit_kwargs)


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


def march_steps_for(n_samples: int) -> int:
    """Iteration budget of :func:`march_rays`: one per sample plus the skips over empty space
    (a ray grazing a surface skips little per step, hence the margin)."""
    return 4 * n_samples + 32


@partial(jax.jit, static_argnames=("n_samples", "n_candidates", "max_steps"))
def march_rays(grid: HashGrid, origins: Float[Array, "r 3"], dirs: Float[Array, "r 3"],
               near: Float[ArrayLike, ""], far: Float[ArrayLike, ""], n_samples: int,
               n_candidates: int, max_steps: int
               ) -> tuple[Float[Array, "r s"], Bool[Array, "r s"], Bool[Array, "r"]]:
    """The samples of :func:`sample_rays` (without jitter) found by skipping empty space.

    The same candidates ``t_j = near + (j + 1/2) step`` are visited in order, but from a
    candidate whose cell is ``D`` cells (Chebyshev) from the nearest occupied one
    (:func:`jaxloc.neighbours.empty_cells`) the next ``floor((D - 1) s / step)`` candidates
    (s the cell size) are skipped: they move at most ``(D - 1) s`` along every axis, so their
    cells are empty. An occupied candidate is kept and the march moves to the next one. Each
    step costs one gather per ray, so a ray costs about its samples plus a few skips, whatever
    the size of the map, instead of ``n_candidates`` occupancy lookups. Rays still marching
    after ``max_steps`` steps (grazing ones) keep the samples found so far.

    Returns t (R, S) (``far`` in invalid slots), valid (R, S) (valid first in each row), as
    :func:`sample_rays` returns them, and finished (R,): False where ``max_steps`` cut a ray.
    Needs the grid's dense box (``grid.dense_dims``).
    """
    n_rays = origins.shape[0]
    step = (far - near) / n_candidates
    skip_per_cell = np.float32(grid.cell_size) / step
    slot = jnp.arange(n_samples, dtype=jnp.int32)

    def body(carry):
        i, j, count, t = carry
        tj = near + (j.astype(jnp.float32) + np.float32(0.5)) * step
        d_empty = empty_cells(grid, origins + tj[:, None] * dirs)
        active = (j < n_candidates) & (count < n_samples)
        hit = active & (d_empty == 0)
        t = jnp.where(hit[:, None] & (slot == count[:, None]), tj[:, None], t)
        # a margin against float32 rounding of the cell coordinates
        free = jnp.maximum(d_empty.astype(jnp.float32) - np.float32(1.001), 0.0)
        advance = 1 + jnp.floor(free * skip_per_cell).astype(jnp.int32)
        j = jnp.where(active, jnp.minimum(j + advance, n_candidates), j)
        return i + 1, j, count + hit, t

    def cond(carry):
        i, j, count, _ = carry
        return (i < max_steps) & jnp.any((j < n_candidates) & (count < n_samples))

    zeros = jnp.zeros(n_rays, jnp.int32)
    t0 = jnp.full((n_rays, n_samples), far, jnp.float32)
    _, j, count, t = jax.lax.while_loop(cond, body, (jnp.asarray(0), zeros, zeros, t0))
    valid = slot[None, :] < count[:, None]
    return t, valid, (j >= n_candidates) | (count >= n_samples)


# ----------------------------------------------------------------------------- the field on rays

def _shade(field: PointField, field_params: dict, grid: HashGrid, point_attrs: Callable,
           origins: Float[Array, "r 3"], dirs: Float[Array, "r 3"], t: Float[Array, "r s"],
           svalid: Bool[Array, "r s"], patch_half: int, patch_colour_fn: Callable | None = None
           ) -> tuple[Float[Array, "r s"], Float[Array, "r s 3"], Float[Array, "r s"]]:
    """The field at the samples ``t`` of rays: (sigma, colour, the distance ``t_surf`` along
    the ray to the surface its neighbours' planes define, Eq. 2's depth). See render_rays
    (also for ``patch_colour_fn``)."""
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
    t_surf = jnp.where(svalid, t + jnp.sum(w * surf_shift, -1), t)
    return sigma, rgb_s, t_surf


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
    planes define) and acc (:func:`composite`). :func:`render_rays_marched` renders the same
    (without jitter) at a fraction of the cost.
    """
    t, svalid = sample_rays(grid, jax.lax.stop_gradient(origins), jax.lax.stop_gradient(dirs),
                            near, far, n_samples, n_candidates, key)
    sigma, rgb_s, t_surf = _shade(field, field_params, grid, point_attrs, origins, dirs, t,
                                  svalid, patch_half, patch_colour_fn)
    if step_len is None:
        step_len = (far - near) / n_candidates
    rgb_r, depth_t, _, acc = composite(sigma, rgb_s, t, svalid, last_delta=step_len,
                                       max_delta=step_len, t_depth=t_surf)
    return rgb_r, depth_t, acc


PASS_SAMPLES = (0.25, 0.5, 1.0)  # render_rays_marched: shares of the samples shaded by its passes
LEFT_OUT_TRANSMITTANCE = 1e-4  # ... a ray more opaque than this after a pass is done
PASS_CHUNKS = 16  # ... a later pass shades the rays that need it this share (1/16) at a time


def pass_bounds(n_samples: int, pass_samples: tuple[float, ...] = PASS_SAMPLES
                ) -> tuple[int, ...]:
    """Sample index at which each pass of :func:`render_rays_marched` ends: increasing, at
    least 1, the last ``n_samples``."""
    ends = {min(n_samples, max(1, int(round(f * n_samples)))) for f in pass_samples}
    return tuple(sorted(ends | {n_samples}))


def render_rays_marched(field: PointField, field_params: dict, grid: HashGrid,
                        point_attrs: Callable, origins: Float[Array, "r 3"],
                        dirs: Float[Array, "r 3"], near: float, far: float, n_samples: int,
                        n_candidates: int, patch_half: int = 0,
                        pass_samples: tuple[float, ...] = PASS_SAMPLES,
                        left_out_transmittance: float = LEFT_OUT_TRANSMITTANCE
                        ) -> tuple[Float[Array, "r 3"], Float[Array, "r"], Float[Array, "r"],
                                   Bool[Array, "r"]]:
    """:func:`render_rays` (no jitter, default ``step_len``) at a cost that does not grow with
    the map: the samples come from :func:`march_rays`, and the field shades only those that
    can still contribute.

    Passes (:func:`pass_bounds` of ``pass_samples``): the first shades samples ``[0, e_1)``
    of every ray; pass ``i`` shades samples ``[e_{i-1}, e_i)`` of the rays that pass
    ``i - 1`` shaded, that have a sample at ``e_{i-1}`` and whose transmittance after the
    samples shaded so far exceeds ``left_out_transmittance`` (static, default
    :data:`LEFT_OUT_TRANSMITTANCE`); then all of it is composited as
    :func:`render_rays` does. A later pass takes those rays most transparent first,
    ``1 / PASS_CHUNKS`` of the rays at a time (static shapes, one compiled body, a loop that
    stops at the first chunk with no ray left), so its cost follows the rays that need it.
    A ray left out loses only the weight of its later samples, at most its transmittance
    after the pass that left it out (the intervals of the samples kept do not change: every
    interval is capped at the candidate spacing, which also separates consecutive samples):
    colour within that of :func:`render_rays`, depth within that times ``far``.

    Returns rgb, depth_t, acc as :func:`render_rays`, and the rays the march finished
    (:func:`march_rays`; with the dense box of the grid, which this needs).
    """
    n_rays = origins.shape[0]
    step = (far - near) / n_candidates
    t, svalid, finished = march_rays(grid, jax.lax.stop_gradient(origins),
                                     jax.lax.stop_gradient(dirs), near, far, n_samples,
                                     n_candidates, march_steps_for(n_samples))

    def shade(o, d, t, valid):
        return _shade(field, field_params, grid, point_attrs, o, d, t, valid, patch_half)

    ends = pass_bounds(n_samples, pass_samples)
    e1 = ends[0]
    first = shade(origins, dirs, t[:, :e1], svalid[:, :e1])
    pad = ((0, 0), (0, n_samples - e1))
    sigma, rgb_s, t_surf = (jnp.pad(first[0], pad), jnp.pad(first[1], pad + ((0, 0),)),
                            jnp.pad(first[2], pad))
    shaded = jnp.ones(n_rays, bool)       # the rays whose samples [0, e) are all shaded
    chunk = -(-n_rays // PASS_CHUNKS)
    n_chunks = -(-n_rays // chunk)
    for e0, e in zip(ends[:-1], ends[1:]):
        # transmittance after the samples shaded so far (their intervals are the full ray's)
        sig0 = jax.lax.stop_gradient(jnp.where(svalid[:, :e0], sigma[:, :e0], 0.0))
        delta0 = sample_deltas(t[:, :e0], svalid[:, :e0], step, step)
        trans0 = jnp.exp(-jnp.sum(jnp.minimum(sig0 * delta0, _MAX_OPTICAL_DEPTH), -1))
        need = shaded & svalid[:, e0] & (trans0 > left_out_transmittance)
        order = jnp.argsort(jnp.where(need, -trans0, 1.0))       # needing rays first
        order = jnp.pad(order, (0, n_chunks * chunk - n_rays), constant_values=order[-1])
        need_sorted = need[order]

        def cond(carry, need_sorted=need_sorted):
            c = carry[0]
            return (c < n_chunks) & need_sorted[jnp.minimum(c * chunk, n_chunks * chunk - 1)]

        def body(carry, e0=e0, e=e, order=order, need=need):
            c, sigma, rgb_s, t_surf = carry
            sel = jax.lax.dynamic_slice(order, (c * chunk,), (chunk,))
            ok = need[sel]
            later = shade(origins[sel], dirs[sel], t[sel, e0:e], svalid[sel, e0:e] & ok[:, None])
            # rows that do not need the pass (or repeat one in the padding) keep their values
            out = tuple(a.at[sel, e0:e].set(jnp.where(ok.reshape((-1,) + (1,) * (b.ndim - 1)),
                                                      b, a[sel, e0:e]))
                        for a, b in zip((sigma, rgb_s, t_surf), later))
            return (c + 1,) + out

        _, sigma, rgb_s, t_surf = jax.lax.while_loop(
            cond, body, (jnp.asarray(0), sigma, rgb_s, t_surf))
        svalid = svalid & ((jnp.arange(n_samples) < e0)[None, :] | need[:, None])
        shaded = need
    rgb_r, depth_t, _, acc = composite(sigma, rgb_s, t, svalid, last_delta=step,
                                       max_delta=step, t_depth=t_surf)
    return rgb_r, depth_t, acc, finished


def render_pixels(nmap: NeuralMap, camera: Camera, T_world_cam: Float[Array, "4 4"],
                  uv_pixels: Float[Array, "n 2"], pass_samples: tuple[float, ...] = PASS_SAMPLES
                  ) -> tuple[Float[Array, "n 3"], Float[Array, "n"]]:
    """Render colour and camera-z depth at pixels (Eq. 1-2); pure, jit-able, differentiable
    w.r.t. ``T_world_cam`` (sample placement is held fixed, positions move with the pose).

    By :func:`render_rays_marched` where the grid has its dense box, else (and in
    :func:`render_pixels_reference`) by :func:`render_rays`; ``pass_samples`` (static) as
    there, rays left out of a later pass from :data:`LEFT_OUT_TRANSMITTANCE`.

    Returns rgb (N, 3) in [0, 1] (0 on blank rays) and depth_z (N,) camera z, 0 = blank.
    """
    return _render_pixels(nmap, camera, T_world_cam, uv_pixels,
                          marched=nmap.grid.dense_dims is not None, pass_samples=pass_samples)


def render_pixels_reference(nmap: NeuralMap, camera: Camera, T_world_cam: Float[Array, "4 4"],
                            uv_pixels: Float[Array, "n 2"]
                            ) -> tuple[Float[Array, "n 3"], Float[Array, "n"]]:
    """:func:`render_pixels` by :func:`render_rays` (every occupancy candidate, every sample
    shaded): the reference of the marched rendering.

    No stage of the pipeline calls it: it is the slow reference implementation the marched
    renderer is tested against (``tests/test_render.py``) and timed beside
    (``benchmarks/bench_render.py``), kept in the package next to the code it checks."""
    return _render_pixels(nmap, camera, T_world_cam, uv_pixels, marched=False)


def _render_pixels(nmap: NeuralMap, camera: Camera, T_world_cam: Float[Array, "4 4"],
                   uv_pixels: Float[Array, "n 2"], marched: bool,
                   pass_samples: tuple[float, ...] = PASS_SAMPLES
                   ) -> tuple[Float[Array, "n 3"], Float[Array, "n"]]:
    T = jnp.asarray(T_world_cam, jnp.float32)
    o, d, z_per_t = pixel_rays(camera, T, jnp.asarray(uv_pixels, jnp.float32))

    def attrs(idx):
        return (nmap.features[idx], nmap.confidence[idx], nmap.rgb[idx], nmap.patch[idx],
                nmap.patch_A[idx], nmap.normal[idx], nmap.patch_mask[idx])

    args = (make_field(nmap.field_config, nmap.voxel_size), nmap.field_params, nmap.grid, attrs,
            o, d, nmap.near, nmap.far, nmap.field_config.n_samples, nmap.n_candidates)
    if marched:
        rgb, depth_t, _, _ = render_rays_marched(
            *args, patch_half=nmap.patch_half, pass_samples=pass_samples)
    else:
        rgb, depth_t, _ = render_rays(*args, patch_half=nmap.patch_half)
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
