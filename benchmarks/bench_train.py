"""Training-step and rendering speed of the default ("cpu") preset.

``run(quick)`` returns

* ``train_step_s``: median seconds of one jitted optimiser step (default preset sizes:
  rays per step, samples per ray, K, MLP widths), after warm-up, ``block_until_ready``;
* ``train_compile_s``: the first call (trace + compile + run) of the step;
* ``render_rays_per_s``: rays per second of :func:`jaxloc.render.render_pixels` (full field
  rendering at the preset's samples per ray), jitted, 8192 rays per call.

The scene is a synthetic box room of dense points (``quick``: a small room, fewer repeats) so the
benchmark needs no dataset on disk; point density, K and sample counts follow the preset.

Without ``quick`` it also runs the whole default training (``train_map``, cpu preset) on the
default synthetic scene (generated into the cache first if absent) and reports
``train_seconds`` (build + steps + baking + held-out rendering), ``train_psnr_holdout`` (dB),
``train_map_mb`` and ``train_seconds_to_28db`` (= train_seconds when the held-out PSNR reached
28 dB, else inf).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np


def _room_points(voxel: float, size=(4.0, 3.0, 2.5)) -> np.ndarray:
    """Points on the 6 walls of a box room, one per voxel."""
    sx, sy, sz = size
    pts = []
    for axis, extent in enumerate(size):
        others = [a for a in range(3) if a != axis]
        g0 = np.arange(0, size[others[0]], voxel)
        g1 = np.arange(0, size[others[1]], voxel)
        a, b = np.meshgrid(g0, g1)
        for wall in (0.0, extent):
            p = np.zeros((a.size, 3))
            p[:, others[0]], p[:, others[1]], p[:, axis] = a.ravel(), b.ravel(), wall
            pts.append(p)
    return (np.concatenate(pts) - np.array([sx, sy, sz]) / 2).astype(np.float32)


def _room_cloud(voxel: float, patch_half: int, size, rng) -> "PointCloud":
    """A :class:`~jaxloc.pointcloud.PointCloud` of dense points on the room's walls with random
    descriptors, colours and patches (fronto-parallel patch maps, all texels own-surface)."""
    from jaxloc.pointcloud import PointCloud

    xyz = _room_points(voxel, size)
    P, D, n_patch = len(xyz), 128, 2 * patch_half + 1
    desc = rng.normal(size=(P, D)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return PointCloud(
        xyz_world=xyz, descriptors=desc, rgb=rng.uniform(size=(P, 3)).astype(np.float32),
        patch=rng.integers(0, 255, (P, n_patch, n_patch, 3), dtype=np.uint8),
        patch_A=(rng.normal(size=(P, 2, 3)) * 100).astype(np.float32),
        patch_mask=np.full((P, -(-n_patch ** 2 // 32)), 0xFFFFFFFF, np.uint32),
        normal=np.tile(np.float32([0.0, 0.0, -1.0]), (P, 1)), source=np.zeros(P, np.int32),
        uv_source=np.zeros((P, 2), np.float32), is_keypoint=np.zeros(P, bool),
        voxel_size=voxel)


def run(quick: bool = False) -> dict[str, float]:
    from jaxloc.configs import cpu_preset
    from jaxloc.geometry import Camera
    from jaxloc.neural_map import NeuralMap
    from jaxloc.render import render_pixels
    from jaxloc.train_state import Sampling, init_state, make_train_step, ray_data

    cfg = cpu_preset()
    fc = cfg.field
    voxel = cfg.points.voxel_size
    rng = np.random.default_rng(0)
    cloud = _room_cloud(voxel, cfg.points.patch_half,
                        (2.0, 1.5, 1.5) if quick else (4.0, 3.0, 2.5), rng)
    P = cloud.num_points
    sampling = Sampling.create(cloud.xyz_world, voxel, fc, far=4.0)
    n_img, H, W = 8, 340, 600
    cam = Camera.create(300.0, 300.0, 299.5, 169.5, W, H)
    T = np.tile(np.eye(4, dtype=np.float32), (n_img, 1, 1))
    T[:, :3, 3] = rng.uniform(-0.5, 0.5, (n_img, 3))
    data = ray_data(cloud, rng.integers(0, 255, (n_img, H, W, 3), dtype=np.uint8),
                    np.ones((n_img, H, W), np.float32), [cam] * n_img, T,
                    label_idx=np.arange(1000), label=rng.uniform(size=1000))
    key = jax.random.PRNGKey(0)
    state = init_state(cloud, cfg, key)
    params, opt_state = state.params, state.opt_state
    step = make_train_step(cfg, sampling)
    grid = sampling.grid

    t0 = time.perf_counter()
    out = step(params, opt_state, data, grid, key)
    jax.block_until_ready(out)
    compile_s = time.perf_counter() - t0
    params, opt_state = out[0], out[1]
    times = []
    for i in range(3 if quick else 10):
        t0 = time.perf_counter()
        out = step(params, opt_state, data, grid, jax.random.fold_in(key, i + 1))
        jax.block_until_ready(out)
        times.append(time.perf_counter() - t0)
        params, opt_state = out[0], out[1]

    nmap = NeuralMap(
        xyz_world=jnp.asarray(cloud.xyz_world), descriptors=jnp.asarray(cloud.descriptors[:0]),
        scores=jnp.ones(P),
        is_keypoint=jnp.zeros(P, bool), features=jnp.zeros((P, fc.feature_dim)),
        rgb=jnp.full((P, 3), 0.5),
        patch=data.patch, patch_A=data.patch_A, normal=data.normal, patch_mask=data.patch_mask, patch_half=cfg.points.patch_half,
        confidence=jnp.ones(P), grid=grid, field_params=state.params["field"],
        field_config=fc, voxel_size=voxel, near=sampling.near, far=sampling.far,
        n_candidates=sampling.n_candidates)
    n_rays = 8192
    uv = jnp.asarray(np.stack([rng.uniform(0, 599, n_rays), rng.uniform(0, 339, n_rays)], -1),
                     jnp.float32)
    render = jax.jit(render_pixels)
    jax.block_until_ready(render(nmap, cam, jnp.eye(4), uv))
    rtimes = []
    for _ in range(2 if quick else 5):
        t0 = time.perf_counter()
        jax.block_until_ready(render(nmap, cam, jnp.eye(4), uv))
        rtimes.append(time.perf_counter() - t0)
    out = {"train_step_s": float(np.median(times)), "train_compile_s": float(compile_s),
           "render_rays_per_s": float(n_rays / np.median(rtimes)),
           "train_bench_points": float(P)}
    if not quick:
        out.update(_full_training())
    return out


def _full_training() -> dict[str, float]:
    import json
    import tempfile
    from pathlib import Path

    from jaxloc.configs import cpu_preset
    from jaxloc.data import load_scene
    from jaxloc.features import get_extractor
    from jaxloc.train import TRAIN_JSON, train_map

    scene = load_scene("synthetic")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train_map(scene, cpu_preset(), Path(tmp), get_extractor("sift"), progress=False)
        seconds = time.perf_counter() - t0
        report = json.loads((Path(tmp) / TRAIN_JSON).read_text())
    psnr = float(report["psnr_holdout"])
    return {"train_seconds": seconds, "train_psnr_holdout": psnr,
            "train_map_mb": report["map_bytes"] / 1e6, "train_steps_per_s": report["steps_per_s"],
            "train_seconds_to_28db": seconds if psnr >= 28.0 else float("inf")}


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
