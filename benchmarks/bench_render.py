"""Rendering speed at 24 samples per ray (jitted, run time only, median of repeats).

* ``render_rays_per_s``: the whole MLP-free point rendering of a ray: occupancy sampling
  (:func:`jaxloc.render.sample_rays`, 400 candidates -> 24 samples), the K = 8 neighbour
  query of each sample, an inverse-distance aggregation of per-point density and colour (the
  stand-in for the field MLP) and the compositing (:func:`jaxloc.render.composite`).
  Scene: the 200k-point room of ``bench_neighbours``, rays from cameras inside the room.
* ``render_composite_rays_per_s``: :func:`jaxloc.render.composite` alone on (R, 24) inputs,
  and ``render_composite_grad_rays_per_s`` its value-and-gradient w.r.t. sigma and colour.
* ``render_compile_s``: compile time of the whole rendering function, apart.
* ``render_once_s_vga``: the refinement's render-once step on a trained map as the pipeline
  runs it (:func:`jaxloc.refine.render_in_parts`: :func:`jaxloc.render.render_pixels`,
  marched by :func:`jaxloc.render.render_rays_marched`, in ``render_once_parts`` parts on
  threads) at 4096 pixels of a 640x480 camera after compilation (``render_once_compile_s``,
  the first call, apart), side by side in one run with: the same render in one part
  (``render_once_one_part_s_vga``; ``render_once_parts_speedup``, and
  ``render_once_parts_max_diff`` the largest difference, 0 when the parts are exact); the old
  path (:func:`jaxloc.render.render_pixels_reference`, ``render_once_reference_s_vga``,
  ``render_once_speedup``); the marched rendering in the two passes (half the samples, then
  the rest) it used before three (``render_once_two_pass_s_vga``, :data:`TWO_PASSES`); and
  compiled with XLA's default options (``render_once_ynn_*``: on CPU, YNNPACK fusions on;
  every other variant is compiled as the pipeline does, :func:`jaxloc.render.jit_render`):
  the last two each with its ``..._speedup`` over the one-part render, CPU time and largest
  colour and depth differences from it; and the largest colour and depth differences between
  the pipeline's and the reference (``render_once_max_rgb_diff``, ``..._depth_diff_m``).
  ``render_once_cpu_s_vga`` is the process CPU time of one render (less sensitive than the wall
  time to other load on a shared machine). ``render_once_s_vga_map_1_4`` / ``_1_2`` / ``_1_1``
  (and ``render_once_reference_s_vga_map_*``): the same on the map's field points subsampled,
  to show how the cost grows with the map. Map: the default synthetic scene's cached map
  (full mode; quick mode only when it is cached); with ``JAXLOC_BENCH_TUM_MAP=RUN`` (a map of
  ``../shared/data/tum-fr1-rpy`` trained with ``--dataset tum``), or where the e2e
  benchmark's TUM map is cached, also ``tum_render_once_*`` (the harness runs e2e first).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

import os
import time
from functools import partial
from pathlib import Path

from benchmarks.bench_neighbours import room_points
from benchmarks.common import compile_and_time
from jaxloc import neighbours as nb
from jaxloc.render import (composite, jit_render, render_pixels, render_pixels_reference,
                           sample_rays)

TWO_PASSES = (0.5, 1.0)  # render_pixels' pass_samples before the three-pass default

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


VGA = (640, 480)
RENDER_ONCE_PIXELS = 4096
MAP_FRACTIONS = ((1, 4), (1, 2), (1, 1))


def subsample_map(nmap, fraction: float, seed: int = 0):
    """The map with a random ``fraction`` of its field points (grid rebuilt alike)."""
    n_f = nmap.num_field_points
    keep = np.sort(np.random.default_rng(seed).choice(n_f, max(1, int(n_f * fraction)),
                                                     replace=False))
    per_point = {k: getattr(nmap, k)[keep] for k in ("features", "rgb", "patch", "patch_A",
                                                     "normal", "patch_mask", "confidence")}
    g = nmap.grid
    xyz = np.asarray(g.xyz)[:-1][keep]
    return nmap.replace(**per_point, grid=nb.build_grid(xyz, g.radius, g.k, cell_size=g.cell_size))


def _cpu_seconds(fn, *args, repeats: int) -> float:
    runs = []
    for _ in range(repeats):
        c0 = time.process_time()
        jax.block_until_ready(fn(*args))
        runs.append(time.process_time() - c0)
    return float(np.median(runs))


def render_once(nmap, camera, T_world_cam, repeats: int, prefix: str = "") -> dict:
    """Marched against reference render-once at 4096 pixels of ``camera`` scaled to VGA."""
    from jaxloc.refine import render_in_parts
    from jaxloc.refine.solve import render_parts

    cam = camera.scaled(*VGA)
    rng = np.random.default_rng(0)
    uv = jnp.asarray(np.column_stack([rng.uniform(16, VGA[0] - 16, RENDER_ONCE_PIXELS),
                                      rng.uniform(16, VGA[1] - 16, RENDER_ONCE_PIXELS)]),
                     jnp.float32)
    T = jnp.asarray(T_world_cam, jnp.float32)
    out = {}

    def pipeline(nmap, cam, T, uv):  # the pipeline's render-once step: parts on threads
        return render_in_parts(jax.tree_util.Partial(render_pixels, nmap), cam, T, uv)

    t0 = time.perf_counter()
    jax.block_until_ready(pipeline(nmap, cam, T, uv))
    out[f"{prefix}render_once_compile_s"] = time.perf_counter() - t0
    out[f"{prefix}render_once_parts"] = render_parts(RENDER_ONCE_PIXELS)
    fast = jit_render(render_pixels)  # one part, compiled as the pipeline compiles renders
    ref = jit_render(render_pixels_reference)
    two = jit_render(partial(render_pixels, pass_samples=TWO_PASSES))
    ynn = jax.jit(render_pixels)  # XLA's default options (on CPU: YNNPACK fusions on)
    variants = (("one_part_", fast), ("reference_", ref), ("two_pass_", two), ("ynn_", ynn))
    for name, fn in variants:
        compile_s, run_s = compile_and_time(fn, nmap, cam, T, uv, repeats=repeats)
        out[f"{prefix}render_once_{name}s_vga"] = run_s
        out[f"{prefix}render_once_{name}compile_s"] = compile_s
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(pipeline(nmap, cam, T, uv))
        runs.append(time.perf_counter() - t0)
    out[f"{prefix}render_once_s_vga"] = float(np.median(runs))
    out[f"{prefix}render_once_parts_speedup"] = (out[f"{prefix}render_once_one_part_s_vga"]
                                                 / out[f"{prefix}render_once_s_vga"])
    out[f"{prefix}render_once_cpu_s_vga"] = _cpu_seconds(pipeline, nmap, cam, T, uv,
                                                         repeats=repeats)
    out[f"{prefix}render_once_reference_cpu_s_vga"] = _cpu_seconds(ref, nmap, cam, T, uv,
                                                                   repeats=repeats)
    out[f"{prefix}render_once_speedup"] = (out[f"{prefix}render_once_reference_s_vga"]
                                           / out[f"{prefix}render_once_s_vga"])
    for name, fn in variants[2:]:  # against the same marched render in one part
        out[f"{prefix}render_once_{name}speedup"] = (out[f"{prefix}render_once_one_part_s_vga"]
                                                     / out[f"{prefix}render_once_{name}s_vga"])
        out[f"{prefix}render_once_{name}cpu_s_vga"] = _cpu_seconds(fn, nmap, cam, T, uv,
                                                                   repeats=repeats)
        (rgb_v, dep_v), (rgb_f, dep_f) = fn(nmap, cam, T, uv), fast(nmap, cam, T, uv)
        out[f"{prefix}render_once_{name}max_rgb_diff"] = float(jnp.max(jnp.abs(rgb_v - rgb_f)))
        out[f"{prefix}render_once_{name}max_depth_diff_m"] = float(jnp.max(jnp.abs(dep_v - dep_f)))
    (rgb_f, dep_f), (rgb_r, dep_r) = pipeline(nmap, cam, T, uv), ref(nmap, cam, T, uv)
    rgb_1, dep_1 = fast(nmap, cam, T, uv)
    out[f"{prefix}render_once_parts_max_diff"] = float(max(jnp.max(jnp.abs(rgb_f - rgb_1)),
                                                           jnp.max(jnp.abs(dep_f - dep_1))))
    out[f"{prefix}render_once_max_rgb_diff"] = float(jnp.max(jnp.abs(rgb_f - rgb_r)))
    out[f"{prefix}render_once_max_depth_diff_m"] = float(jnp.max(jnp.abs(dep_f - dep_r)))
    out[f"{prefix}render_once_blank_fraction"] = float(jnp.mean(dep_r < 0.01))
    return out


def render_once_growth(nmap, camera, T_world_cam, repeats: int, full: dict,
                       prefix: str = "") -> dict:
    """render_once at 1/4, 1/2 and all of the map's field points (``full``: its result on all)."""
    out = {}
    for num, den in MAP_FRACTIONS:
        part = nmap if num == den else subsample_map(nmap, num / den)
        r = full if num == den else render_once(part, camera, T_world_cam, repeats)
        tag = f"map_{num}_{den}"
        out[f"{prefix}render_once_s_vga_{tag}"] = r["render_once_s_vga"]
        out[f"{prefix}render_once_reference_s_vga_{tag}"] = r["render_once_reference_s_vga"]
        out[f"{prefix}render_once_points_{tag}"] = part.grid.num_points
    return out


def _synthetic_map(quick: bool):
    from jaxloc.data import load_scene, map_cache_dir
    from jaxloc.eval import cached_map
    from jaxloc.features import get_extractor

    scene = load_scene("synthetic")
    if quick and not (map_cache_dir("synthetic", scene.name, 0, "sift", "cpu")
                      / "train.json").is_file():
        return None, None
    nmap, _ = cached_map("synthetic", scene, get_extractor("sift"))
    return nmap, scene.queries[0]


def _cached_tum_map() -> str | None:
    """The map ``bench_e2e`` trains on the TUM recording, when it is in the map cache (the
    harness runs the e2e benchmark before this one)."""
    from benchmarks.bench_e2e import TUM_STEPS
    from jaxloc.data import map_cache_dir

    run = map_cache_dir("tum", "tum-fr1-rpy", 0, "sift", f"cpu-steps{TUM_STEPS}")
    return str(run) if (run / "train.json").is_file() else None


def run_render_once(quick: bool) -> dict:
    repeats = 3 if quick else 5
    out = {}
    nmap, query = _synthetic_map(quick)
    if nmap is not None:
        full = render_once(nmap, query.camera, query.T_world_cam, repeats)
        out.update(full)
        if not quick:
            out.update(render_once_growth(nmap, query.camera, query.T_world_cam, repeats, full))
    tum = os.environ.get("JAXLOC_BENCH_TUM_MAP") or _cached_tum_map()
    if tum:
        from jaxloc.data import load_scene
        from jaxloc.neural_map import load_map

        shared = Path(__file__).resolve().parents[1].parent / "shared"
        scene = load_scene("tum", data_dir=shared / "data" / "tum-fr1-rpy")
        tmap, q = load_map(Path(tum)), scene.queries[0]
        full = render_once(tmap, q.camera, q.T_world_cam, repeats)
        out.update({f"tum_{k}": v for k, v in full.items()})
        if not quick:
            out.update(render_once_growth(tmap, q.camera, q.T_world_cam, repeats, full,
                                          prefix="tum_"))
    return out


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
        **run_render_once(quick),
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick=True), indent=1))
