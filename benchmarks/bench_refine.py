"""Benchmark of the rendering-based refinement: LM vs the paper's Adam vs iNeRF-style photometric.

All solvers refine the same queries from the same initial poses, in one run, so the ratios are
meaningful on a shared machine. The map is rendered once per query at the initial pose
(``refine_render_s``, the pipeline's "render" stage); the warping solvers (LM, jaxopt LM, Adam)
are then timed on that same rendering (``refine_<solver>_s``, the pipeline's "refine" stage),
so ``lm_vs_adam_speedup`` compares the optimisers alone. The photometric baseline renders at
every step, so ``lm_vs_photometric_speedup`` = photometric / (render + LM), whole query against
whole query.

Two scenes:

* the analytic textured box (:mod:`jaxloc.textured_planes`, both modes: main keys), from starts
  3-10 cm / 1-3 deg off (the paper's PnP error, harder than jaxloc's own PnP). Its render_fn
  costs about a bilinear texture lookup, which flatters the photometric baseline;
* full mode only, the default synthetic scene with its trained map (``scene_*`` keys; the map
  is trained into the cache on first use, as the main job does), from the PnP poses of the
  real pipeline (SIFT, matching, PnP-RANSAC) on its first queries: what the issue's targets
  name. The photometric baseline, far slower there (it renders at every step), runs on 2
  of them.

* full mode only, real frames: the TUM RGB-D recording ``../shared/data/tum-fr1-rpy``
  (freiburg1 rpy; Sturm et al., IROS 2012, CC BY 4.0) with its map (``--real-map RUN``, else
  the cached one, trained on first use), from its ground-truth query poses perturbed 3-5 cm /
  1-3 deg (the box protocol's perturbation, :func:`_perturb`): LM alone (``real_refine_*``
  keys), skipped when the recording is absent.

``run(quick, render_fn=None, queries=None)``: pass a real ``render_fn`` (e.g.
``jax.tree_util.Partial(render_pixels, nmap)``) and ``queries = (query_rgbs (B,H,W,3), camera,
T_world_cam_gt (B,4,4), T_world_cam_init (B,4,4))`` to measure on another map.

Usage: ``python -m benchmarks.bench_refine [--quick]`` prints the JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxloc import textured_planes
from jaxloc.geometry import Camera, pose_error, se3_exp
from jaxloc.refine import (STATUS_REFINED, RefineConfig, refine_batch, refine_pose,
                           render_reference)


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


def _time_variants(render_fn, queries, variants, repeats):
    """{name: (compile s, median render s, solve s per query, results)} for ``variants``
    {name: (config, number of queries or None for all)}, timed side by side.

    Each repeat times every variant on every query in turn (query by query, variant by
    variant), so a load that comes and goes on a shared machine falls on all variants alike and
    their ratios stay fair (timed one variant after the other, the scene's LM-vs-Adam ratio
    read 9.0-14.6x across runs). The solve time is the median over the queries of each query's
    fastest repeat: a transient load only ever adds time. The warping solvers get the rendering
    precomputed, once per query and pixel draw, shared by the variants that draw the same
    pixels; the photometric one renders itself and runs once per query (100x slower, so its
    noise does not matter and its repeats would take minutes)."""
    images, camera, _, T_init = queries
    counts = {name: len(images) if n is None else min(n, len(images))
              for name, (_, n) in variants.items()}

    def draw(config):  # what the rendering at the initial pose depends on
        return config.num_pixels, config.margin_px, config.sampling

    def render(config, b):
        return render_reference(render_fn, images[b], camera, T_init[b], config,
                                jax.random.PRNGKey(b))

    def solve(config, b, rendered):
        return refine_pose(render_fn, images[b], camera, T_init[b], config,
                           jax.random.PRNGKey(b), rendered=rendered)

    renderings, render_times, compile_s = {}, {}, {}
    for name, (config, _) in variants.items():
        photometric = config.solver == "photometric"
        if not photometric and draw(config) not in renderings:
            times, out = [], []
            for b in range(len(images)):
                t0 = time.perf_counter()
                out.append(jax.block_until_ready(render(config, b)))
                times.append(time.perf_counter() - t0)
            renderings[draw(config)], render_times[draw(config)] = out, times[1:] or times
        t0 = time.perf_counter()
        jax.block_until_ready(solve(config, 0, None if photometric else renderings[draw(config)][0]))
        compile_s[name] = time.perf_counter() - t0
    times = {name: np.full((repeats, counts[name]), np.inf) for name in variants}
    results = {name: [None] * counts[name] for name in variants}
    for i in range(repeats):
        for b in range(len(images)):
            for name, (config, _) in variants.items():
                photometric = config.solver == "photometric"
                if b >= counts[name] or (photometric and i > 0):
                    continue
                rendered = None if photometric else renderings[draw(config)][b]
                t0 = time.perf_counter()
                results[name][b] = jax.block_until_ready(solve(config, b, rendered))
                times[name][i, b] = time.perf_counter() - t0
    out = {}
    for name, (config, _) in variants.items():
        t = times[name] if config.solver != "photometric" else times[name][:1]
        rt = render_times.get(draw(config))
        out[name] = (compile_s[name], float(np.median(rt)) if rt else float("nan"),
                     float(np.median(t.min(0))), results[name])
    return out


def _errors(queries, results):
    _, _, T_gt, _ = queries
    T = np.stack([np.asarray(r.T_world_cam, np.float64) for r in results])
    t, r = pose_error(jnp.asarray(T_gt), jnp.asarray(T))
    return float(np.median(np.asarray(t))), float(np.median(np.asarray(r)))


SCENE_QUERIES = 16  # full mode: the scene's median over 8 moved by 0.1 mm with the pixel draw


def scene_queries(num_queries: int):
    """The default synthetic scene's map render_fn and its first queries with PnP starts."""
    from jaxloc.data import load_scene
    from jaxloc.eval import EvalConfig, Localiser, cached_map
    from jaxloc.features import get_extractor
    from jaxloc.render import render_pixels

    scene = load_scene("synthetic")
    extractor = get_extractor("sift")
    nmap, _ = cached_map("synthetic", scene, extractor)
    loc = Localiser(nmap, extractor, EvalConfig(refine=False))
    images, T_gt, T_init = [], [], []
    for frame in scene.queries:
        if len(images) == num_queries:
            break
        _, T_pnp, _, _ = loc.localise(frame)
        if T_pnp is None:
            continue
        images.append(frame.rgb())
        T_gt.append(np.asarray(frame.T_world_cam, np.float64))
        T_init.append(T_pnp)
    camera = scene.queries[0].camera
    queries = (np.stack(images), camera, np.stack(T_gt), np.stack(T_init))
    return jax.tree_util.Partial(render_pixels, nmap), queries


TUM_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum-fr1-rpy"
REAL_QUERIES = 12


def real_queries(num_queries: int, map_dir=None, seed: int = 0, t_range=(0.03, 0.05),
                 r_range=(1.0, 3.0)):
    """The TUM recording's map render_fn and its first queries, each from its ground-truth
    pose perturbed by ``t_range`` m / ``r_range`` deg; None without the recording."""
    from jaxloc import neural_map
    from jaxloc.data import load_scene
    from jaxloc.eval import cached_map, check_map_fits
    from jaxloc.features import get_extractor
    from jaxloc.render import render_pixels

    if not TUM_DIR.is_dir():
        return None
    scene = load_scene("tum", data_dir=TUM_DIR)
    extractor = get_extractor("sift")
    if map_dir is not None:
        nmap = neural_map.load_map(Path(map_dir))
        check_map_fits(nmap, scene, extractor, f"map {map_dir}")
    else:
        nmap, _ = cached_map("tum", scene, extractor)
    rng = np.random.default_rng(seed)
    frames = list(scene.queries)[:num_queries]
    T_gt = np.stack([np.asarray(f.T_world_cam, np.float64) for f in frames])
    T_init = np.stack([_perturb(T, rng.uniform(*t_range), rng.uniform(*r_range), rng)
                       for T in T_gt])
    queries = (np.stack([f.rgb() for f in frames]), frames[0].camera, T_gt, T_init)
    return jax.tree_util.Partial(render_pixels, nmap), queries


def measure_real(map_dir=None, num_queries: int = REAL_QUERIES, repeats: int = 1,
                 config: RefineConfig | None = None) -> dict:
    """``real_refine_*``: LM on real frames from perturbed ground truth (module docstring),
    with ``config`` (default: the default one at 8192 pixels)."""
    got = real_queries(num_queries, map_dir)
    if got is None:
        return {}
    render_fn, queries = got
    _, _, T_gt, T_init = queries
    t0, r0 = pose_error(jnp.asarray(T_gt), jnp.asarray(T_init))
    (compile_s, render_s, run_s, results), = _time_variants(
        render_fn, queries, {"lm": (config or RefineConfig(num_pixels=8192), None)}, repeats).values()
    t_m, r_deg = _errors(queries, results)
    out = {"real_refine_init_t_m": float(np.median(np.asarray(t0))),
           "real_refine_init_r_deg": float(np.median(np.asarray(r0))),
           "real_refine_lm_t_m": t_m, "real_refine_lm_r_deg": r_deg,
           "real_refine_lm_s": run_s, "real_refine_lm_compile_s": compile_s,
           "real_refine_render_s": render_s,
           "real_refine_lm_refined_frac": float(np.mean([int(r.status) == STATUS_REFINED
                                                        for r in results]))}
    out["real_lm_t_reduction"] = out["real_refine_init_t_m"] / max(t_m, 1e-12)
    out["real_lm_r_reduction"] = out["real_refine_init_r_deg"] / max(r_deg, 1e-12)
    return out


def _measure(render_fn, queries, variants, repeats, prefix) -> dict[str, float]:
    _, _, T_gt, T_init = queries
    t0, r0 = pose_error(jnp.asarray(T_gt), jnp.asarray(T_init))
    out = {f"{prefix}init_t_m": float(np.median(np.asarray(t0))),
           f"{prefix}init_r_deg": float(np.median(np.asarray(r0)))}
    timed = _time_variants(render_fn, queries, variants, repeats)
    for name, (compile_s, render_s, run_s, results) in timed.items():
        q = tuple(a[:len(results)] if isinstance(a, np.ndarray) else a for a in queries)
        t_m, r_deg = _errors(q, results)
        out[f"{prefix}{name}_s"] = run_s
        out[f"{prefix}{name}_compile_s"] = compile_s
        out[f"{prefix}{name}_t_m"] = t_m
        out[f"{prefix}{name}_r_deg"] = r_deg
        out[f"{prefix}{name}_refined_frac"] = float(np.mean([int(r.status) == STATUS_REFINED
                                                             for r in results]))
        if name == "lm":
            out[f"{prefix}render_s"] = render_s
            out[f"{prefix}lm_steps"] = float(np.median([int(r.num_steps) for r in results]))
    lm = out[f"{prefix}lm_s"]
    speed = prefix.replace("refine_", "")
    out[f"{speed}lm_vs_adam_speedup"] = out[f"{prefix}adam_s"] / lm
    out[f"{speed}lm_vs_photometric_speedup"] = (out[f"{prefix}photometric_s"]
                                               / (out[f"{prefix}render_s"] + lm))
    out[f"{speed}lm_t_reduction"] = out[f"{prefix}init_t_m"] / max(out[f"{prefix}lm_t_m"], 1e-12)
    return out


def run(quick: bool = True, render_fn=None, queries=None, real_map=None) -> dict[str, float]:
    num_queries = 4 if quick else 12
    repeats = 3
    if queries is None:
        render_fn_default, queries = analytic_queries(num_queries)
        render_fn = render_fn if render_fn is not None else render_fn_default
    elif render_fn is None:
        raise ValueError("bench_refine.run: pass the render_fn of the map the queries come from")

    base = RefineConfig(num_pixels=8192)
    variants = {
        "lm": (base, None),
        "jaxopt_lm": (dataclasses.replace(base, solver="jaxopt_lm"), None),
        "adam": (dataclasses.replace(base, solver="adam"), None),
        "photometric": (dataclasses.replace(base, solver="photometric"), None),
    }
    if not quick:
        variants.update({
            "lm_huber": (dataclasses.replace(base, robust_loss="huber"), None),
            "lm_pyramid": (dataclasses.replace(base, pyramid_sigmas=(4.0, 2.0)), None),
            "lm_gradient_sampling": (dataclasses.replace(base, sampling="gradient"), None),
            "lm_rerender2": (dataclasses.replace(base, rerenders=2), None),
            "lm_no_depth_mask": (dataclasses.replace(base, depth_mask=False), None),
        })
    out = _measure(render_fn, queries, variants, repeats, "refine_")

    # batched throughput of LM (one compiled call for all queries, render included)
    images, camera, _, T_init = queries
    jax.block_until_ready(refine_batch(render_fn, images, camera, T_init, base))
    t_start = time.perf_counter()
    jax.block_until_ready(refine_batch(render_fn, images, camera, T_init, base))
    out["refine_lm_batch_s_per_query"] = (time.perf_counter() - t_start) / len(images)

    if not quick:
        scene_fn, scene_q = scene_queries(SCENE_QUERIES)
        scene_variants = {
            "lm": (base, None),
            "jaxopt_lm": (dataclasses.replace(base, solver="jaxopt_lm"), None),
            "adam": (dataclasses.replace(base, solver="adam"), None),
            "photometric": (dataclasses.replace(base, solver="photometric"), 2),
        }
        out.update(_measure(scene_fn, scene_q, scene_variants, repeats, "scene_refine_"))
        out.update(measure_real(real_map, repeats=repeats))
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--real-map", default=None,
                        help="map trained on the TUM recording (default: the cached one)")
    parser.add_argument("--real-only", action="store_true",
                        help="only the real-frame entry (real_refine_*)")
    parser.add_argument("--real-queries", type=int, default=REAL_QUERIES)
    args = parser.parse_args()
    if args.real_only:
        print(json.dumps(measure_real(args.real_map, args.real_queries), indent=1))
        return
    print(json.dumps(run(args.quick, real_map=args.real_map), indent=1))


if __name__ == "__main__":
    main()
