"""Train a neural point map: ``python -m jaxloc.train --dataset D --out RUN [--preset cpu|paper]``.

Pipeline (resumable, all stages cached in RUN/):

1. Split the references: every ``holdout_every``-th frame is held out. Held-out frames feed
   neither the training rays nor the point cloud, so ``psnr_holdout`` is a novel-view score.
2. Build the neural point cloud (:mod:`jaxloc.pointcloud`) and the cross-view matchability
   labels of the score (:func:`jaxloc.adapt.matchability_labels`) -> ``RUN/points.npz``.
3. Optimise jointly, with one JIT-compiled optax step on random rays drawn over all training
   pixels: the radiance field (:mod:`jaxloc.field`), the adaptation module (:mod:`jaxloc.adapt`,
   whose features feed the field, "fine-tuned with the field" as in Sec. 3.2), per-point colour
   and confidence. Loss = photometric (Eq. 6, mean squared error) + ``depth_weight`` * L1
   camera-z depth on pixels with valid depth + ``score_weight`` * BCE(score, label).
   Non-finite steps are skipped (parameters unchanged) and counted; too many in a row abort.
   A checkpoint is written atomically every ``checkpoint_every`` steps -> ``RUN/checkpoint.msgpack``.
4. Bake the map (per-point neural features, colours, confidences, scores for all points) ->
   ``RUN/map.npz``; render the held-out frames -> ``RUN/train.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from functools import partial
from pathlib import Path
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization, struct

from jaxloc.adapt import Adaptation, bce_with_logits, matchability_labels, roc_auc
from jaxloc.configs import TrainConfig, get_preset
from jaxloc.errors import JaxlocError
from jaxloc.neighbours import HashGrid, build_grid
from jaxloc.field import init_field_params, make_field
from jaxloc.neural_map import NeuralMap, save_map
from jaxloc.render import n_candidates_for, render_pixels_chunked, render_rays
from jaxloc.pointcloud import PointCloud, build_point_cloud

POINTS_FILE = "points.npz"
CHECKPOINT_FILE = "checkpoint.msgpack"
TRAIN_JSON = "train.json"
_LABEL_HOLDOUT_MOD = 5       # labelled points with index % 5 == 0 are held out for the score AUC


# ----------------------------------------------------------------------------- data on device

@struct.dataclass
class RayData:
    """Training frames and per-point inputs, device arrays (an argument of the jitted step)."""

    images: jax.Array        # (N, H, W, 3) uint8
    depths: jax.Array        # (N, H, W) float16 camera z, 0 = invalid
    intrinsics: jax.Array    # (N, 4) fx, fy, cx, cy
    T_world_cam: jax.Array   # (N, 4, 4) float32
    descriptors: jax.Array   # (P, D) float16, all points
    xyz_unit: jax.Array      # (P, 3) float32 positions normalised to [-1, 1] (scene box)
    label_idx: jax.Array     # (L,) int32 training labels of the score
    label: jax.Array         # (L,) float32
    patch: jax.Array         # (P_f, n, n, 3) uint8 source patches of the field points
    patch_A: jax.Array       # (P_f, 2, 3) float32
    normal: jax.Array        # (P_f, 3) float32 unit normals
    patch_mask: jax.Array    # (P_f, w) uint32 own-surface texel bits


def split_references(n: int, holdout_every: int) -> tuple[list[int], list[int]]:
    """(training, held-out) reference indices: frame i is held out when
    ``i % holdout_every == holdout_every // 2``; a scene too short for that but with >= 3
    frames holds out its middle frame; with 2 frames nothing is held out (psnr_holdout = nan)."""
    if holdout_every <= 1:
        return list(range(n)), []
    held = [i for i in range(n) if i % holdout_every == holdout_every // 2]
    if not held and n >= 3:
        held = [n // 2]
    if len(held) >= n:
        held = held[:-1]
    train = [i for i in range(n) if i not in set(held)]
    return train, held


def _load_frames(frames, what: str, need_depth: bool):
    from tqdm import tqdm

    rgbs, depths = [], []
    for f in tqdm(frames, desc=f"reading {what}", leave=False, disable=None):
        rgbs.append(np.clip(np.rint(f.rgb() * 255), 0, 255).astype(np.uint8))
        if need_depth:
            d = np.asarray(f.depth(), np.float32)
            depths.append(np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32))
    return rgbs, depths


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


# ----------------------------------------------------------------------------- the step

def _loss_fn(params, data: RayData, grid: HashGrid, key, *, field, adapt, cfg: TrainConfig,
             near: float, far: float, n_candidates: int, step_len: float):
    patch_half = data.patch.shape[1] // 2
    fc = cfg.field
    k_f, k_u, k_v, k_s, k_l = jax.random.split(key, 5)
    n_img, H, W = data.images.shape[:3]
    R = cfg.rays_per_step
    fi = jax.random.randint(k_f, (R,), 0, n_img)
    ui = jax.random.randint(k_u, (R,), 0, W)
    vi = jax.random.randint(k_v, (R,), 0, H)
    rgb_gt = data.images[fi, vi, ui].astype(jnp.float32) / 255.0
    depth_gt = data.depths[fi, vi, ui].astype(jnp.float32)
    fx, fy, cx, cy = (data.intrinsics[fi, i] for i in range(4))
    d_cam = jnp.stack([(ui - cx) / fx, (vi - cy) / fy, jnp.ones_like(fx)], -1)
    norm = jnp.linalg.norm(d_cam, axis=-1)
    T = data.T_world_cam[fi]
    dirs = jnp.einsum("rij,rj->ri", T[:, :3, :3], d_cam / norm[:, None])
    origins = T[:, :3, 3]
    pts = params["points"]

    def attrs(idx):
        feat, _ = adapt.apply(params["adapt"], data.descriptors[idx].astype(jnp.float32),
                              data.xyz_unit[idx])
        return (feat, jax.nn.sigmoid(pts["confidence"][idx]), jax.nn.sigmoid(pts["colour"][idx]),
                data.patch[idx], data.patch_A[idx], data.normal[idx], data.patch_mask[idx])

    rgb, depth_t, acc = render_rays(field, params["field"], grid, attrs, origins, dirs, near, far,
                                    fc.n_samples, n_candidates, k_s, step_len=step_len,
                                    patch_half=patch_half)
    mse = jnp.mean((rgb - rgb_gt) ** 2)
    dvalid = depth_gt > 0
    depth_l1 = jnp.sum(jnp.where(dvalid, jnp.abs(depth_t / norm - depth_gt), 0.0)) / jnp.maximum(
        jnp.sum(dvalid), 1)
    li = jax.random.randint(k_l, (cfg.score_batch,), 0, data.label_idx.shape[0])
    pidx = data.label_idx[li]
    _, logit = adapt.apply(params["adapt"], data.descriptors[pidx].astype(jnp.float32),
                           data.xyz_unit[pidx])
    bce = bce_with_logits(logit, data.label[li])
    loss = mse + cfg.depth_weight * depth_l1 + cfg.score_weight * bce
    return loss, {"mse": mse, "depth_l1": depth_l1, "bce": bce}


def make_train_step(cfg: TrainConfig, field, adapt, optimiser, near: float, far: float,
                    n_candidates: int, step_len: float, jit: bool = True):
    """``step(params, opt_state, data, grid, key) -> (params, opt_state, loss, aux, finite)``.

    A step whose loss or gradient is non-finite leaves params and optimiser state unchanged
    (``finite`` False). ``jit=False`` runs the same code eagerly for debugging.
    """
    loss_fn = partial(_loss_fn, field=field, adapt=adapt, cfg=cfg, near=near, far=far,
                      n_candidates=n_candidates, step_len=step_len)

    def step(params, opt_state, data, grid, key):
        (loss, aux), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, data, grid, key)
        finite = jnp.isfinite(loss) & jnp.isfinite(optax.tree.norm(grads))
        grads = jax.tree_util.tree_map(lambda g: jnp.where(finite, g, 0.0), grads)
        updates, new_opt = optimiser.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        keep = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda a, b: jnp.where(finite, a, b), new, old)
        return keep(new_params, params), keep(new_opt, opt_state), loss, aux, finite

    return jax.jit(step) if jit else step


def make_optimiser(cfg: TrainConfig):
    def sched(lr):
        return optax.cosine_decay_schedule(lr, max(cfg.steps, 1), alpha=cfg.lr_decay)

    def labels(params):
        out = {k: jax.tree_util.tree_map(lambda _: "mlp", v) for k, v in params.items()
               if k != "points"}
        out["points"] = {k: "grads" if k == "colour_grad" else "points" for k in params["points"]}
        return out

    return optax.multi_transform(
        {"mlp": optax.adam(sched(cfg.lr_mlp)), "points": optax.adam(sched(cfg.lr_points)),
         "grads": optax.adam(sched(cfg.lr_points * cfg.lr_grad_factor))}, labels)


# ----------------------------------------------------------------------------- train_map

def _scene_box(xyz: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = xyz.min(0), xyz.max(0)
    return ((lo + hi) / 2).astype(np.float32), float(max((hi - lo).max() / 2, 1e-3))


def train_map(scene, config: TrainConfig, out_dir: Path, extractor, *, progress: bool = True,
              jit: bool = True, max_steps: int | None = None) -> NeuralMap:
    """Build, train and save the map of ``scene`` into ``out_dir``; resumes from RUN/ caches.

    ``max_steps`` stops early after that many steps in total (for tests of resumption); the
    map and train.json are then still written.
    """
    from tqdm import tqdm

    t_start = time.perf_counter()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scene.validate()
    refs = scene.references
    if not all(f.has_depth for f in refs):
        raise JaxlocError(f"{scene.root}: some reference frames have no depth; the map needs "
                          "depth for every reference (pass --depth-dir for Cambridge)")
    tr_idx, ho_idx = split_references(len(refs), config.holdout_every)
    train_frames = [refs[i] for i in tr_idx]
    sizes = {(f.camera.height, f.camera.width) for f in refs}
    if len(sizes) != 1:
        raise JaxlocError(f"{scene.root}: reference images have different sizes {sorted(sizes)}; "
                          "resize them to one size")
    rgbs, depths = _load_frames(train_frames, "training references", True)
    cams = [f.camera for f in train_frames]
    poses = [np.asarray(f.T_world_cam, np.float64) for f in train_frames]

    # --- point cloud + score labels (cached)
    pc_path = out_dir / POINTS_FILE
    t_build = time.perf_counter()
    if pc_path.is_file():
        cloud = PointCloud.load(pc_path)
        with np.load(pc_path) as z:
            n_dense = int(z["n_dense"]) if "n_dense" in z else int((~cloud.is_keypoint).sum())
            lab_idx, lab = z["label_idx"], z["label"]
    else:
        kps = None
        if config.points.keypoints_per_frame > 0:
            kps = [extractor.detect(r.astype(np.float32) / 255.0, config.points.keypoints_per_frame)
                   for r in tqdm(rgbs, desc="detecting keypoints", leave=False, disable=None)]
        cloud = build_point_cloud(rgbs, depths, cams, poses, extractor, config.points,
                                  keypoints=kps)
        n_dense = int((~cloud.is_keypoint).sum())
        rng = np.random.default_rng(config.seed)
        n_lab = min(config.label_points, cloud.num_points)
        cand = np.sort(rng.choice(cloud.num_points, n_lab, replace=False))
        if kps is None:  # no keypoints to match against: every point is "unmatchable"
            lab_idx, lab = cand, np.zeros(len(cand), np.float32)
        else:
            lab_idx, lab = matchability_labels(cloud.xyz_world, cloud.descriptors, cloud.source,
                                               kps, depths, cams, poses, cand,
                                               n_views=config.label_views,
                                               label_px=config.label_px, seed=config.seed)
        tmp = pc_path.with_name("points.tmp.npz")
        np.savez(tmp, **{f.name: np.asarray(getattr(cloud, f.name))
                         for f in dataclasses.fields(cloud)},
                 n_dense=n_dense, label_idx=lab_idx, label=lab)
        os.replace(tmp, pc_path)
    seconds_build = time.perf_counter() - t_build
    if n_dense == 0:
        raise JaxlocError(f"{scene.root}: the point cloud has no dense depth points; check depth")
    if len(lab_idx) == 0:
        lab_idx, lab = np.zeros(1, np.int64), np.zeros(1, np.float32)

    # --- grid, sampling range
    fc = config.field
    voxel = cloud.voxel_size
    radius = fc.radius_voxels * voxel
    grid = build_grid(cloud.xyz_world[:n_dense], radius, fc.k)
    max_depth = max(float(np.percentile(d[d > 0], 99.9)) if (d > 0).any() else 0.0 for d in depths)
    near = fc.near
    far = float(min(fc.far, max_depth * 1.8 + 2 * radius))   # ray length <= z * |d_cam| (corner)
    n_cand = n_candidates_for(fc, voxel, near, far)
    step_len = (far - near) / n_cand
    field = make_field(fc, voxel)
    adapt = Adaptation(feature_dim=fc.feature_dim, width=fc.adapt_width)
    centre, half = _scene_box(cloud.xyz_world)

    label_hold = (lab_idx % _LABEL_HOLDOUT_MOD) == 0
    if label_hold.all():
        label_hold[:] = False
    data = RayData(
        images=jnp.asarray(np.stack(rgbs)), depths=jnp.asarray(np.stack(depths), jnp.float16),
        intrinsics=jnp.asarray([[c.fx, c.fy, c.cx, c.cy] for c in cams], jnp.float32),
        T_world_cam=jnp.asarray(np.stack(poses), jnp.float32),
        descriptors=jnp.asarray(cloud.descriptors, jnp.float16),
        xyz_unit=jnp.asarray((cloud.xyz_world - centre) / half, jnp.float32),
        label_idx=jnp.asarray(lab_idx[~label_hold], jnp.int32),
        label=jnp.asarray(lab[~label_hold], jnp.float32),
        patch=jnp.asarray(cloud.patch[:n_dense]), patch_A=jnp.asarray(cloud.patch_A[:n_dense]),
        normal=jnp.asarray(cloud.normal[:n_dense]),
        patch_mask=jnp.asarray(cloud.patch_mask[:n_dense]))

    # --- parameters
    key = jax.random.PRNGKey(config.seed)
    k_field, k_adapt = jax.random.split(key)
    D = cloud.descriptors.shape[1]
    f_params = init_field_params(field, k_field)
    a_params = adapt.init(k_adapt, jnp.zeros((1, D)), jnp.zeros((1, 3)))
    rgb0 = np.clip(cloud.rgb[:n_dense], 1e-3, 1 - 1e-3)
    params = {"field": f_params, "adapt": a_params,
              "points": {"colour": jnp.asarray(np.log(rgb0) - np.log1p(-rgb0), jnp.float32),
                         "confidence": jnp.full((n_dense,), 2.0, jnp.float32)}}
    optimiser = make_optimiser(config)
    opt_state = optimiser.init(params)
    state = {"params": params, "opt_state": opt_state, "step": 0, "bad_total": 0,
             "seconds": 0.0, "num_points": int(cloud.num_points)}
    ck_path = out_dir / CHECKPOINT_FILE
    if ck_path.is_file():
        state = _restore_checkpoint(ck_path, state)
    params, opt_state = state["params"], state["opt_state"]
    start_step, bad_total = int(state["step"]), int(state["bad_total"])

    step_fn = make_train_step(config, field, adapt, optimiser, near, far, n_cand, step_len, jit=jit)
    end_step = config.steps if max_steps is None else min(config.steps, max_steps)
    bad_run = 0
    t_loop = time.perf_counter()
    compile_s = None
    history = []
    bar = tqdm(range(start_step, end_step), initial=start_step, total=config.steps,
               desc="training", disable=not progress or None, leave=True)
    mse_avg = None
    for step in bar:
        ts = time.perf_counter()
        new = step_fn(params, opt_state, data, grid, jax.random.fold_in(key, step))
        finite = bool(new[4])
        if compile_s is None:
            jax.block_until_ready(new[2])
            compile_s = time.perf_counter() - ts
        params, opt_state = new[0], new[1]
        if not finite:
            bad_total += 1
            bad_run += 1
            if bad_run >= config.max_bad_steps:
                raise JaxlocError(f"train: {bad_run} consecutive steps had a non-finite loss or "
                                  f"gradient (at step {step}); lower the learning rates or check "
                                  "the input depth/images for NaN")
            continue
        bad_run = 0
        mse = float(new[3]["mse"])
        mse_avg = mse if mse_avg is None else 0.9 * mse_avg + 0.1 * mse
        if step % 10 == 0:
            bar.set_postfix(loss=f"{float(new[2]):.4f}", psnr=f"{-10 * math.log10(max(mse_avg, 1e-10)):.2f}")
        if step % 50 == 0 or step == end_step - 1:
            history.append({"step": step + 1, "psnr_train": -10 * math.log10(max(mse_avg, 1e-10)),
                            "seconds": state["seconds"] + time.perf_counter() - t_loop})
        if (step + 1) % config.checkpoint_every == 0 and step + 1 < end_step:
            _save_checkpoint(ck_path, params, opt_state, step + 1, bad_total,
                             state["seconds"] + time.perf_counter() - t_loop, cloud.num_points)
    bar.close()
    seconds_steps = state["seconds"] + time.perf_counter() - t_loop
    done_steps = max(end_step, start_step)
    _save_checkpoint(ck_path, params, opt_state, done_steps, bad_total, seconds_steps,
                     cloud.num_points)

    # --- bake the map
    nmap = bake_map(params, adapt, cloud, n_dense, centre, half, grid, config, voxel, near, far,
                    n_cand, getattr(extractor, "name", "unknown"))
    map_path = save_map(nmap, out_dir)

    # --- evaluation on held-out references and held-out score labels
    psnr_ho, depth_err = float("nan"), float("nan")
    if ho_idx:
        psnr_ho, depth_err = holdout_metrics(nmap, [refs[i] for i in ho_idx],
                                             config.holdout_pixels, config.seed)
    auc = float("nan")
    if label_hold.any():
        s = np.asarray(nmap.scores)[lab_idx[label_hold]]
        auc = roc_auc(s, lab[label_hold] >= 0.5)
    report = {
        "preset": config.name, "steps": int(done_steps), "num_points": int(cloud.num_points),
        "num_field_points": int(n_dense), "num_keypoint_points": int(cloud.num_points - n_dense),
        "voxel_size": voxel, "psnr_holdout": psnr_ho, "depth_abs_err_holdout_median": depth_err,
        "holdout_frames": [refs[i].name for i in ho_idx], "holdout_feeds_points": False,
        "seconds": time.perf_counter() - t_start, "seconds_build": seconds_build,
        "seconds_steps": seconds_steps, "compile_s": compile_s,
        "steps_per_s": (done_steps - start_step) / max(time.perf_counter() - t_loop, 1e-9),
        "nonfinite_steps": bad_total, "map_bytes": map_path.stat().st_size,
        "score_auc_holdout": auc, "score_labels": int(len(lab_idx)),
        "score_label_positive_rate": float(np.mean(lab >= 0.5)),
        "score_mean": float(np.mean(np.asarray(nmap.scores))),
        "score_keep_rate_0.7": float(np.mean(np.asarray(nmap.scores) >= 0.7)),
        "history": history, "extractor": getattr(extractor, "name", "unknown"),
        "config": dataclasses.asdict(config),
    }
    _atomic_write(out_dir / TRAIN_JSON, json.dumps(report, indent=1, default=float).encode())
    return nmap


def bake_map(params, adapt, cloud: PointCloud, n_dense: int, centre, half, grid, config,
             voxel, near, far, n_cand, extractor_name: str, chunk: int = 65536) -> NeuralMap:
    """Run the adaptation module over all points -> features (field points) and scores (all)."""
    fn = jax.jit(lambda p, d, x: adapt.apply(p, d, x))
    feats, logits = [], []
    xyz_unit = (cloud.xyz_world - centre) / half
    for s in range(0, cloud.num_points, chunk):
        d = jnp.asarray(cloud.descriptors[s:s + chunk].astype(np.float16), jnp.float32)
        f, lg = fn(params["adapt"], d, jnp.asarray(xyz_unit[s:s + chunk], jnp.float32))
        feats.append(np.asarray(f))
        logits.append(np.asarray(lg))
    feats, logits = np.concatenate(feats), np.concatenate(logits)
    pts = params["points"]
    return NeuralMap(
        xyz_world=jnp.asarray(cloud.xyz_world),
        descriptors=jnp.asarray(np.where(cloud.is_keypoint[:, None], cloud.descriptors, 0.0)),
        scores=jax.nn.sigmoid(jnp.asarray(logits)), is_keypoint=jnp.asarray(cloud.is_keypoint),
        features=jnp.asarray(feats[:n_dense]), rgb=jax.nn.sigmoid(pts["colour"]),
        patch=jnp.asarray(cloud.patch[:n_dense]), patch_A=jnp.asarray(cloud.patch_A[:n_dense]),
        normal=jnp.asarray(cloud.normal[:n_dense]),
        patch_mask=jnp.asarray(cloud.patch_mask[:n_dense]), patch_half=int(cloud.patch.shape[1] // 2),
        confidence=jax.nn.sigmoid(pts["confidence"]), grid=grid,
        field_params=params["field"], field_config=config.field, voxel_size=float(voxel),
        near=float(near), far=float(far), n_candidates=int(n_cand), extractor=extractor_name)


def holdout_metrics(nmap: NeuralMap, frames, n_pixels: int, seed: int = 0) -> tuple[float, float]:
    """(PSNR in dB over ``n_pixels`` random pixels of each frame, median |depth error| in m)."""
    rng = np.random.default_rng(seed + 1)
    se, n, derr = 0.0, 0, []
    for f in frames:
        rgb = f.rgb()
        H, W = rgb.shape[:2]
        m = min(n_pixels, H * W)
        flat = rng.choice(H * W, m, replace=False)
        uv = np.stack([flat % W, flat // W], -1).astype(np.float32)
        pred, dep = render_pixels_chunked(nmap, f.camera, np.asarray(f.T_world_cam, np.float32), uv)
        gt = rgb.reshape(-1, 3)[flat]
        se += float(np.sum((pred - gt) ** 2))
        n += gt.size
        if f.has_depth:
            dg = f.depth().reshape(-1)[flat]
            ok = dg > 0
            derr.append(np.abs(dep[ok] - dg[ok]))
    mse = se / max(n, 1)
    psnr = -10 * math.log10(max(mse, 1e-12))
    return psnr, float(np.median(np.concatenate(derr))) if derr else float("nan")


# ----------------------------------------------------------------------------- checkpoints

def _save_checkpoint(path: Path, params, opt_state, step, bad_total, seconds, num_points):
    state = {"params": params, "opt_state": opt_state, "step": int(step),
             "bad_total": int(bad_total), "seconds": float(seconds), "num_points": int(num_points)}
    _atomic_write(path, serialization.to_bytes(jax.device_get(state)))


def _restore_checkpoint(path: Path, template: dict) -> dict:
    try:
        state = serialization.from_bytes(template, path.read_bytes())
    except Exception as e:  # truncated / corrupt / from a different configuration
        raise JaxlocError(f"{path}: checkpoint is truncated, corrupt or from another "
                          f"configuration ({type(e).__name__}); delete it to restart training"
                          ) from None
    if int(state["num_points"]) != int(template["num_points"]):
        raise JaxlocError(f"{path}: checkpoint is for a cloud of {state['num_points']} points, "
                          f"not {template['num_points']}; delete it to restart training")
    return state


# ----------------------------------------------------------------------------- CLI

def _parser() -> argparse.ArgumentParser:
    from jaxloc.cli import add_scene_args

    p = argparse.ArgumentParser(prog="python -m jaxloc.train", description=__doc__.split("\n")[0])
    add_scene_args(p)
    p.add_argument("--out", required=True, help="run folder (map, checkpoints, train.json)")
    p.add_argument("--preset", default="cpu", help="training preset: cpu (default) or paper")
    p.add_argument("--features", default="sift", help="feature extractor: sift (default) or r2d2")
    p.add_argument("--weights", default=None, help="extractor weights (r2d2)")
    p.add_argument("--steps", type=int, default=None, help="override the preset's step count")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from jaxloc.cli import scene_from_args
    from jaxloc.features import get_extractor

    args = _parser().parse_args(argv)
    config = get_preset(args.preset)
    if args.steps is not None:
        config = dataclasses.replace(config, steps=args.steps)
    extractor = get_extractor(args.features, args.weights)
    scene = scene_from_args(args)
    train_map(scene, config, Path(args.out), extractor)
    report = json.loads((Path(args.out) / TRAIN_JSON).read_text())
    print(f"map: {args.out}/map.npz  points {report['num_points']}  steps {report['steps']}  "
          f"psnr_holdout {report['psnr_holdout']:.2f} dB  {report['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    from jaxloc.cli import main_guard

    raise SystemExit(main_guard(main)())
