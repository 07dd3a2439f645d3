"""Rendering speed at 24 samples per ray (jitted, run time only, median of repeats).

* ``render_rays_per_s``: the whole MLP-free point rendering of a ray: occupancy sampling
  (:func:`jaxloc.render.sample_rays`, 400 candidates -> 24 samples), the K = 8 neighbour
  query of each sample, an inverse-distance aggregation of per-point density and colour (the
  stand-in for the field MLP) and the compositing (:func:`jaxloc.render.composite`).
  Scene: the 200k-point room of ``bench_neighbours``, rays from cameras inside the room.
* ``render_composite_rays_per_s``: :func:`jaxloc.render.composite` alone on (R, 24) inputs,
  and ``render_composite_grad_rays_per_s`` its value-and-gradient w.r.t. sigma and colour.
* ``render_compile_s``: compile time of the whole rendering function, apart.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench_neighbours import room_points
from benchmarks.common import compile_and_time
from jaxloc import neighbours as nb
from jaxloc.render import composite, sample_rays

N_SAMPLES = 24
N_CANDIDATES = 400
NEAR, FAR = 0.1, 6.0


def make_render(grid: nb.HashGrid):
    step = (FAR - NEAR) / N_CANDIDATES

    @jax.jit
    def render(grid, point_sigma, point_rgb, origins, dirs):
        t, valid = sample_rays(grid, origins, dirs, NEAR, FAR, N_SAMPLES, N_CANDIDATES)
        x = origins[:, None] + t[..., None] * dirs[:, None]
        idx, dist, nvalid = nb.query_neighbours(grid, x)               # (R, S, K)
        w = jnp.where(nvalid & valid[..., None], 1.0 / (dist + 1e-3), 0.0)
        wsum = jnp.sum(w, -1, keepdims=True)
        w = w / jnp.where(wsum > 0, wsum, 1.0)
        sigma = jnp.sum(w * point_sigma[idx], -1)
        rgb = jnp.sum(w[..., None] * point_rgb[idx], -2)
        has = valid & jnp.any(nvalid, -1)
        return composite(sigma, rgb, t, has, last_delta=step, max_delta=step)[:2]

    return render


def run(quick: bool = False) -> dict:
    n_rays = 4096 if quick else 16384
    repeats = 3 if quick else 5
    rng = np.random.default_rng(0)

    # compositing alone
    t = jnp.asarray(np.sort(rng.uniform(NEAR, FAR, (n_rays, N_SAMPLES)), 1), jnp.float32)
    valid = jnp.asarray(rng.uniform(size=(n_rays, N_SAMPLES)) < 0.8)
    sigma = jnp.asarray(rng.exponential(10.0, (n_rays, N_SAMPLES)), jnp.float32)
    rgb = jnp.asarray(rng.uniform(size=(n_rays, N_SAMPLES, 3)), jnp.float32)
    comp = jax.jit(lambda s, c, t, v: composite(s, c, t, v))
    comp_compile_s, comp_s = compile_and_time(comp, sigma, rgb, t, valid, repeats=repeats)

    def loss(s, c, t, v):
        out_rgb, depth, _, _ = composite(s, c, t, v)
        return jnp.sum(out_rgb) + jnp.sum(depth)

    grad = jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))
    _, grad_s = compile_and_time(grad, sigma, rgb, t, valid, repeats=repeats)

    # the whole MLP-free rendering
    xyz, h = room_points(200_000)
    grid = nb.build_grid(xyz, 3 * h, k=8)
    point_sigma = jnp.asarray(rng.uniform(50, 200, len(xyz) + 1), jnp.float32)
    point_rgb = jnp.asarray(rng.uniform(size=(len(xyz) + 1, 3)), jnp.float32)
    origins = jnp.asarray(rng.uniform([1, 1, 0.8], [3, 2, 1.7], (n_rays, 3)), jnp.float32)
    d = rng.normal(size=(n_rays, 3))
    dirs = jnp.asarray(d / np.linalg.norm(d, axis=1, keepdims=True), jnp.float32)
    render = make_render(grid)
    render_compile_s, render_s = compile_and_time(render, grid, point_sigma, point_rgb,
                                                  origins, dirs, repeats=repeats)
    _, depth = render(grid, point_sigma, point_rgb, origins, dirs)
    return {
        "render_rays_per_s": n_rays / render_s,
        "render_compile_s": render_compile_s,
        "render_composite_rays_per_s": n_rays / comp_s,
        "render_composite_compile_s": comp_compile_s,
        "render_composite_grad_rays_per_s": n_rays / grad_s,
        "render_blank_ray_fraction": float(np.mean(np.asarray(depth) == 0)),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick=True), indent=1))
