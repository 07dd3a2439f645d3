"""Benchmark of the rendering-based refinement: LM vs the paper's Adam vs iNeRF-style photometric.

All solvers refine the same queries from the same initial poses, in one run, so the ratios are
meaningful on a shared machine. By default the map is an analytic textured box
(:mod:`jaxloc.textured_planes`), whose render_fn costs about as much as a bilinear texture lookup:
for a neural map, each render is far costlier, and the photometric baseline (250 renders plus
their backward passes per query, against one render for LM) slows down by much more than LM.

``run(quick, render_fn=None, queries=None)``: pass a real ``render_fn`` (e.g.
``jax.tree_util.Partial(render_pixels, nmap)``) and ``queries = (query_rgbs (B,H,W,3), camera,
T_world_cam_gt (B,4,4), T_world_cam_init (B,4,4))`` to measure on a real map.

Usage: ``python -m benchmarks.bench_refine [--quick]`` prints the JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxloc import textured_planes
from jaxloc.geometry import Camera, pose_error, se3_exp
from jaxloc.refine import RefineConfig, refine_batch, refine_pose


def _perturb(T_world_cam, t_m, r_deg, rng):
    v = rng.normal(size=3)
    w = rng.normal(size=3)
    xi = np.r_[v / np.linalg.norm(v) * t_m, w / np.linalg.norm(w) * np.radians(r_deg)]
    return np.asarray(T_world_cam @ np.asarray(se3_exp(jnp.asarray(xi, jnp.float32)), np.float64))


def analytic_queries(num_queries: int, seed: int = 0, t_range=(0.03, 0.10), r_range=(1.0, 3.0)):
    """Textured-box scene, its render_fn, and queries with PnP-like initial errors."""
    rng = np.random.default_rng(seed)
    camera = Camera.create(300, 300, 299.5, 169.5, 600, 340)
    scene = textured_planes.textured_box()
    T_gt, T_init, images = [], [], []
    for _ in range(num_queries):
        T = _perturb(np.eye(4), rng.uniform(0.0, 0.4), rng.uniform(0.0, 8.0), rng)
        T_gt.append(T)
        T_init.append(_perturb(T, rng.uniform(*t_range), rng.uniform(*r_range), rng))
        images.append(textured_planes.render_image(scene, camera, T)[0])
    queries = (np.stack(images), camera, np.stack(T_gt), np.stack(T_init))
    return textured_planes.render_fn(scene), queries


def _time_per_query(render_fn, queries, config, repeats):
    """(compile s, median run s per query, results of the last repeat)."""
    images, camera, _, T_init = queries
    t0 = time.perf_counter()
    jax.block_until_ready(refine_pose(render_fn, images[0], camera, T_init[0], config))
    compile_s = time.perf_counter() - t0
    times, results = [], []
    for _ in range(repeats):
        results = []
        for b in range(len(images)):
            key = jax.random.PRNGKey(b)
            t0 = time.perf_counter()
            res = jax.block_until_ready(refine_pose(render_fn, images[b], camera, T_init[b],
                                                    config, key))
            times.append(time.perf_counter() - t0)
            results.append(res)
    return compile_s, float(np.median(times)), results


def _errors(queries, results):
    _, _, T_gt, _ = queries
    T = np.stack([np.asarray(r.T_world_cam, np.float64) for r in results])
    t, r = pose_error(jnp.asarray(T_gt), jnp.asarray(T))
    return float(np.median(np.asarray(t))), float(np.median(np.asarray(r)))


def run(quick: bool = True, render_fn=None, queries=None) -> dict[str, float]:
    num_queries = 4 if quick else 12
    repeats = 1 if quick else 3
    if queries is None:
        render_fn_default, queries = analytic_queries(num_queries)
        render_fn = render_fn if render_fn is not None else render_fn_default
    elif render_fn is None:
        raise ValueError("bench_refine.run: pass the render_fn of the map the queries come from")
    _, _, T_gt, T_init = queries
    t0, r0 = pose_error(jnp.asarray(T_gt), jnp.asarray(T_init))
    out = {"refine_init_t_m": float(np.median(np.asarray(t0))),
           "refine_init_r_deg": float(np.median(np.asarray(r0)))}

    base = RefineConfig(num_pixels=8192)
    variants = {
        "lm": base,
        "jaxopt_lm": dataclasses.replace(base, solver="jaxopt_lm"),
        "adam": dataclasses.replace(base, solver="adam"),
        "photometric": dataclasses.replace(base, solver="photometric"),
    }
    if not quick:
        variants.update({
            "lm_huber": dataclasses.replace(base, robust_loss="huber"),
            "lm_pyramid": dataclasses.replace(base, pyramid_sigmas=(4.0, 2.0)),
            "lm_gradient_sampling": dataclasses.replace(base, sampling="gradient"),
            "lm_rerender2": dataclasses.replace(base, rerenders=2),
            "lm_no_depth_mask": dataclasses.replace(base, depth_mask=False),
        })
    for name, config in variants.items():
        compile_s, run_s, results = _time_per_query(render_fn, queries, config, repeats)
        t_m, r_deg = _errors(queries, results)
        out[f"refine_{name}_s"] = run_s
        out[f"refine_{name}_compile_s"] = compile_s
        out[f"refine_{name}_t_m"] = t_m
        out[f"refine_{name}_r_deg"] = r_deg
        out[f"refine_{name}_refined_frac"] = float(np.mean([int(r.status) == 0 for r in results]))

    # batched throughput of LM (one compiled call for all queries)
    images, camera, _, _ = queries
    jax.block_until_ready(refine_batch(render_fn, images, camera, T_init, base))
    t_start = time.perf_counter()
    jax.block_until_ready(refine_batch(render_fn, images, camera, T_init, base))
    out["refine_lm_batch_s_per_query"] = (time.perf_counter() - t_start) / len(images)

    out["lm_vs_adam_speedup"] = out["refine_adam_s"] / out["refine_lm_s"]
    out["lm_vs_photometric_speedup"] = out["refine_photometric_s"] / out["refine_lm_s"]
    out["lm_t_reduction"] = out["refine_init_t_m"] / max(out["refine_lm_t_m"], 1e-12)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    print(json.dumps(run(args.quick), indent=1))


if __name__ == "__main__":
    main()
