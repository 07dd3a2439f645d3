"""Train a neural point map: ``python -m jaxloc.train --dataset D --out RUN [--preset cpu|paper]``.

Stages (:func:`train_map` calls them in order; resumable, every stage's output cached in RUN/;
a cache is reused only when it records the same references, extractor and settings, see
:mod:`jaxloc.provenance`):

1. :func:`load_references`: every ``holdout_every``-th reference is held out. Held-out frames
   feed neither the training rays nor the point cloud, so ``psnr_holdout`` is a novel-view score.
2. :func:`build_cloud`: the neural point cloud (:mod:`jaxloc.pointcloud`) and the cross-view
   matchability labels of the score (:func:`jaxloc.adapt.matchability_labels`) ->
   ``RUN/points.npz``.
3. :func:`jaxloc.train_state.init_state`, then :func:`fit`: one JIT-compiled optax step
   (:func:`jaxloc.train_state.make_train_step`, the loss is described there) per iteration.
   Non-finite steps are skipped (parameters unchanged) and counted; too many in a row abort.
   A checkpoint is written atomically every ``checkpoint_every`` steps or ``checkpoint_seconds``
   seconds, whichever comes first -> ``RUN/checkpoint.msgpack``; it holds the training log
   too, so a rerun resumes from it, repeats the uninterrupted run exactly and its train.json
   has the whole history.
4. :func:`bake`: per-point neural features, colours, confidences and scores -> ``RUN/map.npz``.
5. :func:`evaluate`: the held-out frames rendered and the held-out score labels ranked ->
   ``RUN/train.json``.

Several processes (hosts; ``--coordinator``, ``--num-processes``, ``--process-id`` or the
``JAX_*`` variables, :func:`jaxloc.distributed.initialize`) train one map together: every
process reads the same scene and builds the same cloud and initial state (deterministic; checked
across the processes, :func:`jaxloc.distributed.assert_same`), the mesh holds every process's
devices and each step's rays are split over all of them (:func:`fit`), so the loss curve is the
one-process run's on as many devices. Only process 0 reads and writes ``RUN/``: the map,
checkpoints and train.json; the other processes keep their caches in a temporary folder deleted
at the end, and on resume get process 0's checkpoint through a JAX broadcast
(:func:`jaxloc.distributed.broadcast_bytes`), so the run folder need not be shared. Baking and
the held-out evaluation run in every process (local, no collectives, the same result).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tempfile
import time
from functools import partial
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from jaxloc.adapt import distinctiveness_labels, matchability_labels, roc_auc
from jaxloc.retrieval import index_from_map, save_index
from jaxloc.configs import FIELD_KINDS, SCORE_LABELS, TrainConfig, get_preset, with_field
from jaxloc.errors import JaxlocError
from jaxloc.io import atomic_savez, atomic_write_bytes, atomic_write_text, prepare_out_dir
from jaxloc.neural_map import NeuralMap, save_map
from jaxloc.render import render_pixels_chunked
from jaxloc.pointcloud import PointCloud, build_point_cloud
from jaxloc.provenance import accept_cache, extractor_identity
from jaxloc.train_state import (RayData, Sampling, TrainState, canonical_patches,
                                far_for_depths, init_state, make_train_step, n_field_points,
                                networks, ray_data, scene_box)

POINTS_FILE = "points.npz"
CHECKPOINT_FILE = "checkpoint.msgpack"
TRAIN_JSON = "train.json"
_LABEL_HOLDOUT_MOD = 5       # labelled points with index % 5 == 0 are held out for the score AUC
_LOG_EVERY = 50              # steps between train.json history records
_CLOUD_FIELDS = ("holdout_every", "seed", "label_points", "label_views", "label_px")
_LABEL_COLOCATED_VOXELS = 1.0  # "distinctive" labels: a re-detection lies within 1 voxel ...
_LABEL_FOREIGN_VOXELS = 5.0    # ... and points beyond 5 voxels are the rest of the map
"""The TrainConfig fields (with ``points``) that ``points.npz`` depends on."""
_NOT_IN_CHECKPOINT = ("name", "steps", "checkpoint_every", "checkpoint_seconds", "holdout_pixels",
                      "max_bad_steps")
"""The TrainConfig fields a checkpoint does not depend on (a run may be extended by steps)."""
_CLI_FIELDS = ("steps", "rays_per_step", "lr_mlp", "lr_points", "holdout_every",
               "checkpoint_every", "checkpoint_seconds", "appearance", "refine_ref_poses")


# ----------------------------------------------------------------------------- 1. references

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


@dataclasses.dataclass(frozen=True)
class References:
    """The training references in memory and the held-out reference frames (not loaded)."""

    rgbs: list[np.ndarray]          # (H, W, 3) uint8 per training frame
    depths: list[np.ndarray]        # (H, W) float32 camera z, 0 = invalid
    cameras: list
    T_world_cams: list[np.ndarray]  # (4, 4) float64
    holdout: list                   # held-out :class:`~jaxloc.data.types.Frame` s
    identity: dict                  # the scene's reference identity (jaxloc.provenance)


def load_references(scene, config: TrainConfig) -> References:
    """Check the scene's references (depth on each, one image size), split and read them."""
    from tqdm import tqdm

    scene.validate()
    refs = scene.references
    if not all(f.has_depth for f in refs):
        raise JaxlocError(f"{scene.root}: some reference frames have no depth; the map needs "
                          "depth for every reference (pass --depth-dir for Cambridge)")
    tr_idx, ho_idx = split_references(len(refs), config.holdout_every)
    sizes = {(f.camera.height, f.camera.width) for f in refs}
    if len(sizes) != 1:
        raise JaxlocError(f"{scene.root}: reference images have different sizes {sorted(sizes)}; "
                          "resize them to one size")
    train = [refs[i] for i in tr_idx]
    rgbs, depths = [], []
    for f in tqdm(train, desc="reading training references", leave=False, disable=None):
        rgbs.append(np.clip(np.rint(f.rgb() * 255), 0, 255).astype(np.uint8))
        d = np.asarray(f.depth(), np.float32)
        depths.append(np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32))
    return References(rgbs=rgbs, depths=depths, cameras=[f.camera for f in train],
                      T_world_cams=[np.asarray(f.T_world_cam, np.float64) for f in train],
                      holdout=[refs[i] for i in ho_idx], identity=scene.reference_identity())


# ----------------------------------------------------------------------------- 2. point cloud

@dataclasses.dataclass(frozen=True)
class ScoreLabels:
    """Cross-view matchability labels: point indices into the cloud and success fractions."""

    idx: np.ndarray     # (L,) int64
    value: np.ndarray   # (L,) float32 in [0, 1]

    def holdout_mask(self) -> np.ndarray:
        """(L,) bool, the labels held out of training for the score AUC (none if that is all)."""
        held = (self.idx % _LABEL_HOLDOUT_MOD) == 0
        return held if not held.all() else np.zeros_like(held)


def cloud_provenance(identity: dict, extractor, config: TrainConfig) -> dict:
    """What ``points.npz`` depends on: the references, the extractor and the cloud settings."""
    return {"scene": identity, "features": extractor_identity(extractor),
            "config": {"points": dataclasses.asdict(config.points),
                       **{k: getattr(config, k) for k in _CLOUD_FIELDS},
                       **_score_label_record(config), **_ref_pose_record(config)}}


def _ref_pose_record(config: TrainConfig) -> dict:
    """``refine_ref_poses`` where it is on, so caches written before it existed still match."""
    return {"refine_ref_poses": True} if config.refine_ref_poses else {}


def _score_label_record(config: TrainConfig) -> dict:
    """The score label kind where it is not the default, so caches written before the
    setting existed still match."""
    return {} if config.score_label == "matchability" else {"score_label": config.score_label}


def checkpoint_provenance(identity: dict, extractor, config: TrainConfig) -> dict:
    """What ``checkpoint.msgpack`` depends on: the cloud's inputs and the training settings."""
    return {"scene": identity, "features": extractor_identity(extractor),
            "config": {**{k: v for k, v in dataclasses.asdict(config).items()
                          if k not in _NOT_IN_CHECKPOINT
                          and k not in ("score_label", "refine_ref_poses")},
                       **_score_label_record(config), **_ref_pose_record(config)}}


def _json_bytes(obj) -> np.ndarray:
    return np.frombuffer(json.dumps(obj).encode(), np.uint8)


def save_cloud_cache(path: Path, cloud: PointCloud, labels: ScoreLabels, provenance: dict) -> None:
    """``RUN/points.npz``: the cloud's fields, ``n_dense``, ``label_idx``, ``label`` and the
    :func:`cloud_provenance` it was built from (JSON bytes)."""
    atomic_savez(path, **{f.name: np.asarray(getattr(cloud, f.name))
                          for f in dataclasses.fields(cloud)},
                 n_dense=n_field_points(cloud), label_idx=labels.idx, label=labels.value,
                 provenance=_json_bytes(provenance))


def load_cloud_cache(path: Path, provenance: dict, *,
                     rebuild: bool = False) -> tuple[PointCloud, ScoreLabels] | None:
    """The cached cloud and labels, if the cache records ``provenance`` (the same references,
    extractor and cloud settings). Otherwise, or with no record (an older jaxloc's cache),
    a one-line error names what differs (the user's ``--out``: a cloud of another scene must
    never be trained on silently), or with ``rebuild`` (a disposable cache) the file is
    deleted, a line printed, and None returned."""
    try:
        with np.load(path) as z:
            recorded = json.loads(z["provenance"].tobytes()) if "provenance" in z.files else None
    except Exception as e:  # truncated / corrupt cache
        raise JaxlocError(f"{path}: cannot read point cloud cache ({type(e).__name__}); "
                          "delete it to rebuild") from None
    if not accept_cache(path, "point cloud cache", recorded, provenance, rebuild):
        return None
    cloud = PointCloud.load(path)
    try:
        with np.load(path) as z:
            labels = ScoreLabels(idx=z["label_idx"], value=z["label"])
    except KeyError:
        raise JaxlocError(f"{path}: point cloud cache has no score labels; delete it to "
                          "rebuild") from None
    return cloud, labels


def build_cloud(refs: References, config: TrainConfig, out_dir: Path, extractor, *,
                rebuild_stale: bool = False) -> tuple[PointCloud, ScoreLabels]:
    """The point cloud of the training references and its score labels (``config.seed``
    picks the labelled points), read from ``out_dir/points.npz`` when it is there and was
    built from the same references, extractor and settings (else see :func:`load_cloud_cache`:
    an error, or with ``rebuild_stale`` a rebuild)."""
    from tqdm import tqdm

    path = Path(out_dir) / POINTS_FILE
    provenance = cloud_provenance(refs.identity, extractor, config)
    cached = None
    if path.is_file():
        cached = load_cloud_cache(path, provenance, rebuild=rebuild_stale)
    if cached is not None:
        cloud, labels = cached
    else:
        kps = None
        if config.points.keypoints_per_frame > 0:
            kps = [extractor.detect(r.astype(np.float32) / 255.0, config.points.keypoints_per_frame)
                   for r in tqdm(refs.rgbs, desc="detecting keypoints", leave=False, disable=None)]
        cloud = build_point_cloud(refs.rgbs, refs.depths, refs.cameras, refs.T_world_cams,
                                  extractor, config.points, keypoints=kps)
        rng = np.random.default_rng(config.seed)
        if config.score_label not in SCORE_LABELS:
            raise JaxlocError(f"configs: unknown score_label {config.score_label!r}; choose "
                              f"one of {SCORE_LABELS}")
        kp_idx = np.flatnonzero(cloud.is_keypoint)
        distinctive = config.score_label == "distinctive" and len(kp_idx) > 0
        pool = kp_idx if distinctive else np.arange(cloud.num_points)
        n_lab = min(config.label_points, len(pool))
        cand = np.sort(rng.choice(pool, n_lab, replace=False))
        if distinctive:
            labels = ScoreLabels(cand, distinctiveness_labels(
                cloud.xyz_world, cloud.descriptors, cloud.source, kp_idx, cand,
                _LABEL_COLOCATED_VOXELS * cloud.voxel_size,
                _LABEL_FOREIGN_VOXELS * cloud.voxel_size))
        elif kps is None:  # no keypoints to match against: every point is "unmatchable"
            labels = ScoreLabels(cand, np.zeros(len(cand), np.float32))
        else:
            labels = ScoreLabels(*matchability_labels(
                cloud.xyz_world, cloud.descriptors, cloud.source, kps, refs.depths, refs.cameras,
                refs.T_world_cams, cand, n_views=config.label_views, label_px=config.label_px,
                seed=config.seed))
        save_cloud_cache(path, cloud, labels, provenance)
    if n_field_points(cloud) == 0:
        raise JaxlocError(f"{path}: the point cloud has no dense depth points; check depth")
    if len(labels.idx) == 0:
        labels = ScoreLabels(np.zeros(1, np.int64), np.zeros(1, np.float32))
    return cloud, labels


def sampling_for(cloud: PointCloud, refs: References, config: TrainConfig) -> Sampling:
    """Neighbour grid of the field points and the ray range that the training depths need."""
    voxel = cloud.voxel_size
    return Sampling.create(cloud.xyz_world[:n_field_points(cloud)], voxel, config.field,
                           far_for_depths(refs.depths, config.field, voxel))


# ----------------------------------------------------------------------------- 3. fit

_LOG_KEYS = ("mse_avg", "history", "sessions")


def save_checkpoint(path: Path, state: TrainState, *, provenance: dict) -> None:
    """``RUN/checkpoint.msgpack``: flax msgpack of :meth:`TrainState.to_state_dict` plus
    ``"provenance"``, the JSON of :func:`checkpoint_provenance`."""
    from flax import serialization

    d = {**jax.device_get(state.to_state_dict()), "provenance": json.dumps(provenance)}
    atomic_write_bytes(path, serialization.to_bytes(d))


def load_checkpoint(path: Path, template: TrainState, provenance: dict | None = None, *,
                    rebuild: bool = False, raw_bytes: bytes | None = None) -> TrainState | None:
    """The state saved in ``path``; ``template`` gives the tree structure and the cloud size.

    With ``provenance`` the checkpoint must record the same (:func:`checkpoint_provenance`):
    else, or with no record (an older jaxloc's checkpoint), a one-line error (a user's --out),
    or with ``rebuild`` the file is deleted and None returned (training restarts).
    ``provenance=None`` reads it unchecked (for inspecting a run's own checkpoint).
    ``raw_bytes``: the file's content, read elsewhere (another process's checkpoint).
    """
    from flax import serialization

    tmpl = template.to_state_dict()
    try:
        raw = serialization.msgpack_restore(path.read_bytes() if raw_bytes is None
                                            else raw_bytes)
        recorded = raw.pop("provenance", None) if isinstance(raw, dict) else None
        recorded = json.loads(recorded) if recorded is not None else None
    except Exception as e:  # truncated / corrupt
        raise JaxlocError(f"{path}: checkpoint is truncated or corrupt ({type(e).__name__}); "
                          "delete it to restart training") from None
    if provenance is not None and not accept_cache(path, "checkpoint", recorded, provenance,
                                                   rebuild):
        return None
    try:
        # a checkpoint written before the log was kept in it resumes with the log it lacks
        raw = {**{k: tmpl[k] for k in _LOG_KEYS}, **raw}
        d = serialization.from_state_dict(tmpl, raw)
    except Exception as e:  # from a different configuration
        raise JaxlocError(f"{path}: checkpoint is truncated, corrupt or from another "
                          f"configuration ({type(e).__name__}); delete it to restart training"
                          ) from None
    if int(d["num_points"]) != template.num_points:
        raise JaxlocError(f"{path}: checkpoint is for a cloud of {d['num_points']} points, "
                          f"not {template.num_points}; delete it to restart training")
    return TrainState.from_state_dict(d)


def resume_state(path: Path, state: TrainState, provenance: dict, *,
                 rebuild: bool = False) -> TrainState:
    """The state of checkpoint ``path`` (:func:`load_checkpoint`), else ``state``. Several
    processes: process 0 reads and checks its own ``path`` and broadcasts the file's bytes, or
    its one-line error, to the others (a collective: every process calls it)."""
    from jaxloc import distributed

    if jax.process_count() == 1:
        resumed = load_checkpoint(path, state, provenance, rebuild=rebuild) if path.is_file() \
            else None
        return state if resumed is None else resumed
    blob = b""
    if jax.process_index() == 0:
        try:
            if path.is_file() and load_checkpoint(path, state, provenance,
                                                  rebuild=rebuild) is not None:
                blob = b"S" + path.read_bytes()
        except JaxlocError as e:
            blob = b"E" + str(e).encode()
    blob = distributed.broadcast_bytes(blob)
    if blob[:1] == b"E":
        raise JaxlocError(blob[1:].decode())
    return state if not blob else load_checkpoint(path, state, raw_bytes=blob[1:])


@dataclasses.dataclass(frozen=True)
class FitLog:
    """What :func:`fit` measured in this call (train.json's timings; the history is in the
    state)."""

    compile_s: float | None    # the first step of this call (trace + compile + run)
    loop_s: float              # wall-clock of this call's loop
    start_step: int


def fit(state: TrainState, data: RayData, sampling: Sampling, config: TrainConfig, key,
        *, end_step: int | None = None,
        checkpoint_fn: Callable[[TrainState], None] | None = None, progress: bool = True,
        jit: bool = True, clock: Callable[[], float] = time.perf_counter, mesh=None
        ) -> tuple[TrainState, FitLog]:
    """Run steps ``state.step .. end_step`` (default ``config.steps``); step i draws its rays
    from ``fold_in(key, i)`` and the optimiser, running mean and log come from the state, so a
    resumed run repeats an uninterrupted one. ``checkpoint_fn`` gets the state after every
    ``checkpoint_every``-th step, after the first step that ends ``checkpoint_seconds`` after
    the last checkpoint (``clock``, seconds) and at the end.

    ``mesh`` (:func:`jaxloc.distributed.local_mesh`, or :func:`~jaxloc.distributed.global_mesh`
    over several processes, each calling ``fit`` with the same arguments): data parallel, each
    step's rays split over its devices, the parameters, optimiser state and frames replicated;
    the same rays as on one device, so the same loss curve up to the order of the float sums.
    The returned state's arrays then live on the mesh (fully replicated)."""
    from tqdm import tqdm

    end_step = config.steps if end_step is None else end_step
    params, opt_state, mse_avg = state.params, state.opt_state, state.mse_avg
    grid = sampling.grid
    if mesh is None or mesh.devices.size == 1:
        step_fn = make_train_step(config, sampling, jit=jit)
    else:
        from jaxloc import distributed

        if config.rays_per_step % mesh.devices.size:
            raise JaxlocError(f"train: rays_per_step {config.rays_per_step} is not a multiple of "
                              f"{mesh.devices.size} devices; change --rays-per-step or --devices")
        step_fn = make_train_step(config, sampling, jit=True,
                                  ray_sharding=distributed.ray_sharding(mesh))
        params, opt_state, data, grid = jax.device_put((params, opt_state, data, grid),
                                                       distributed.replicated(mesh))
    start_step, bad_total = state.step, state.bad_total
    bad_run, compile_s, history = 0, None, list(state.history)
    t_loop = t_checkpoint = clock()

    def elapsed() -> float:
        return state.seconds + clock() - t_loop

    def snapshot(step: int) -> TrainState:
        """The state after ``step``; a call that did steps adds its session to the record."""
        if step == start_step:
            return state
        session = (start_step, step, clock() - t_loop)
        return state.replace(params=params, opt_state=opt_state, step=step, bad_total=bad_total,
                             seconds=state.seconds + session[2], mse_avg=mse_avg,
                             history=tuple(history), sessions=state.sessions + (session,))

    bar = tqdm(range(start_step, end_step), initial=start_step, total=config.steps,
               desc="training", disable=not progress or None, leave=True)
    for step in bar:
        ts = clock()
        new = step_fn(params, opt_state, data, grid, jax.random.fold_in(key, step))
        finite = bool(new[4])
        if compile_s is None:
            jax.block_until_ready(new[2])
            compile_s = clock() - ts
        params, opt_state = new[0], new[1]
        if finite:
            bad_run = 0
            mse = float(new[3]["mse"])
            mse_avg = mse if mse_avg is None else 0.9 * mse_avg + 0.1 * mse
            psnr = -10 * math.log10(max(mse_avg, 1e-10))
            if step % 10 == 0:
                bar.set_postfix(loss=f"{float(new[2]):.4f}", psnr=f"{psnr:.2f}")
            if step % _LOG_EVERY == 0 or step == end_step - 1:
                history.append((step + 1, float(new[2]), psnr, elapsed()))
        else:
            bad_total += 1
            bad_run += 1
            if bad_run >= config.max_bad_steps:
                raise JaxlocError(f"train: {bad_run} consecutive steps had a non-finite loss or "
                                  f"gradient (at step {step}); lower the learning rates or check "
                                  "the input depth/images for NaN")
        done = step + 1
        if checkpoint_fn and done < end_step and (
                done % config.checkpoint_every == 0
                or clock() - t_checkpoint >= config.checkpoint_seconds):
            checkpoint_fn(snapshot(done))
            t_checkpoint = clock()
    bar.close()
    state = snapshot(max(end_step, start_step))
    if checkpoint_fn:
        checkpoint_fn(state)
    return state, FitLog(compile_s=compile_s, loop_s=clock() - t_loop, start_step=start_step)


# ----------------------------------------------------------------------------- 4. bake

def bake(state: TrainState, cloud: PointCloud, sampling: Sampling, config: TrainConfig,
         extractor_name: str, chunk: int = 65536) -> NeuralMap:
    """The map: the adaptation module run over all points -> features (field points) and
    scores (all points), with the trained point attributes and field parameters."""
    params = state.params
    _, adapt = networks(config, sampling.voxel_size)
    n_dense = n_field_points(cloud)
    fn = jax.jit(lambda p, d, x: adapt.apply(p, d, x))
    feats, logits = [], []
    centre, half = scene_box(cloud.xyz_world)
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
        descriptors=jnp.asarray(cloud.descriptors[cloud.is_keypoint]),
        scores=jax.nn.sigmoid(jnp.asarray(logits)), is_keypoint=jnp.asarray(cloud.is_keypoint),
        features=jnp.asarray(feats[:n_dense]),
        rgb=jax.nn.sigmoid(pts["colour"]) if "colour" in pts else jnp.asarray(cloud.rgb[:n_dense]),
        patch=jnp.asarray(canonical_patches(params, cloud.patch[:n_dense],
                                            cloud.source[:n_dense])),
        patch_A=jnp.asarray(cloud.patch_A[:n_dense]), normal=jnp.asarray(cloud.normal[:n_dense]),
        patch_mask=jnp.asarray(cloud.patch_mask[:n_dense]), patch_half=int(cloud.patch.shape[1] // 2),
        confidence=jax.nn.sigmoid(pts["confidence"]), grid=sampling.grid,
        field_params=params["field"], field_config=config.field,
        voxel_size=float(sampling.voxel_size), near=float(sampling.near),
        far=float(sampling.far), n_candidates=int(sampling.n_candidates),
        extractor=extractor_name)


# ----------------------------------------------------------------------------- 5. evaluate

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


def evaluate(nmap: NeuralMap, holdout_frames, labels: ScoreLabels,
             config: TrainConfig) -> dict[str, float]:
    """Held-out PSNR and median depth error (nan without held-out frames) and the score's
    ROC AUC on the held-out labels (nan without them)."""
    psnr, depth_err = float("nan"), float("nan")
    if holdout_frames:
        psnr, depth_err = holdout_metrics(nmap, holdout_frames, config.holdout_pixels, config.seed)
    held = labels.holdout_mask()
    auc = float("nan")
    if held.any():
        auc = roc_auc(np.asarray(nmap.scores)[labels.idx[held]], labels.value[held] >= 0.5)
    return {"psnr_holdout": psnr, "depth_abs_err_holdout_median": depth_err,
            "score_auc_holdout": auc}


# ----------------------------------------------------------------------------- train_map

def train_map(scene, config: TrainConfig, out_dir: Path, extractor, *, progress: bool = True,
              jit: bool = True, max_steps: int | None = None,
              rebuild_stale: bool = False, mesh=None) -> NeuralMap:
    """Build, train and save the map of ``scene`` into ``out_dir``; resumes from RUN/ caches.

    The caches (``points.npz``, ``checkpoint.msgpack``) are reused only when they record the
    same references (by content), extractor and settings; otherwise a one-line error names the
    file, or with ``rebuild_stale`` (a disposable cache folder) they are rebuilt. The map
    records the references and extractor it was trained with (``NeuralMap.provenance``).

    ``max_steps`` stops early after that many steps in total (for tests of resumption); the
    map and train.json are then still written. ``mesh``: data-parallel steps (:func:`fit`).

    Several processes (``jax.distributed``): each calls this with the same arguments and
    ``mesh`` :func:`jaxloc.distributed.global_mesh`; only process 0 touches ``out_dir`` (the
    module docstring says how the others get its checkpoint).
    """
    if jax.process_index() > 0:  # its caches in a scratch folder; nothing in the run folder
        with tempfile.TemporaryDirectory(prefix="jaxloc-train-") as scratch:
            return _train_map(scene, config, Path(out_dir), extractor, progress=False,
                              jit=jit, max_steps=max_steps, rebuild_stale=rebuild_stale,
                              mesh=mesh, cache_dir=Path(scratch))
    return _train_map(scene, config, prepare_out_dir(Path(out_dir)), extractor,
                      progress=progress, jit=jit, max_steps=max_steps,
                      rebuild_stale=rebuild_stale, mesh=mesh, cache_dir=Path(out_dir))


def _train_map(scene, config: TrainConfig, out_dir: Path, extractor, *, progress: bool,
               jit: bool, max_steps: int | None, rebuild_stale: bool, mesh,
               cache_dir: Path) -> NeuralMap:
    """:func:`train_map` with this process's cache folder (``out_dir`` on process 0)."""
    from jaxloc import distributed

    t_start = time.perf_counter()
    lead = jax.process_index() == 0
    extractor_name = getattr(extractor, "name", "unknown")
    refs = load_references(scene, config)
    held_aligned, pose_summary = None, None
    if config.refine_ref_poses:
        from jaxloc import ref_poses

        T_train, T_held, pose_summary = ref_poses.aligned_poses(
            refs, *split_references(len(scene.references), config.holdout_every), cache_dir,
            rebuild=rebuild_stale)
        refs = dataclasses.replace(refs, T_world_cams=T_train)
        held_aligned = [dataclasses.replace(f, T_world_cam=T) for f, T in zip(refs.holdout, T_held)]
    t_build = time.perf_counter()
    cloud, labels = build_cloud(refs, config, cache_dir, extractor, rebuild_stale=rebuild_stale)
    seconds_build = time.perf_counter() - t_build
    sampling = sampling_for(cloud, refs, config)
    train_labels = ~labels.holdout_mask()
    data = ray_data(cloud, refs.rgbs, refs.depths, refs.cameras, refs.T_world_cams,
                    labels.idx[train_labels], labels.value[train_labels])

    key = jax.random.PRNGKey(config.seed)
    state = init_state(cloud, config, key, num_images=len(refs.rgbs))
    ck_path = out_dir / CHECKPOINT_FILE
    ck_provenance = checkpoint_provenance(refs.identity, extractor, config)
    state = resume_state(ck_path, state, ck_provenance, rebuild=rebuild_stale)
    distributed.assert_same(
        "the point cloud, score labels or training state",
        [*(np.asarray(getattr(cloud, f.name)) for f in dataclasses.fields(cloud)), labels.idx,
         labels.value, _json_bytes(refs.identity),
         *map(np.asarray, jax.tree_util.tree_leaves(state.to_state_dict()))],
        f"give every process the same scene files and jaxloc, and delete {out_dir / POINTS_FILE} "
        "on process 0 so that every process builds the cloud afresh")
    end_step = config.steps if max_steps is None else min(config.steps, max_steps)
    state, log = fit(state, data, sampling, config, key, end_step=end_step,
                     checkpoint_fn=partial(save_checkpoint, ck_path, provenance=ck_provenance)
                     if lead else None, progress=progress, jit=jit, mesh=mesh)
    if jax.process_count() > 1:  # off the global mesh: the rest runs in each process alone
        state = state.replace(params=jax.device_get(state.params),
                              opt_state=jax.device_get(state.opt_state))

    nmap = bake(state, cloud, sampling, config, extractor_name).replace(provenance=json.dumps(
        {"scene": refs.identity, "features": extractor_identity(extractor)}))
    metrics = evaluate(nmap, refs.holdout, labels, config)
    if held_aligned:
        metrics["psnr_holdout_aligned"] = holdout_metrics(nmap, held_aligned,
                                                          config.holdout_pixels, config.seed)[0]
    if not lead:
        return nmap
    map_path = save_map(nmap, out_dir)
    save_index(index_from_map(nmap, cloud.source, seed=config.seed), out_dir)
    n_dense = n_field_points(cloud)
    scores = np.asarray(nmap.scores)
    report = {
        "preset": config.name, "field": config.field.kind, "steps": int(state.step), "num_points": int(cloud.num_points),
        "num_field_points": int(n_dense), "num_keypoint_points": int(cloud.num_points - n_dense),
        "voxel_size": cloud.voxel_size, "psnr_holdout": metrics["psnr_holdout"],
        "depth_abs_err_holdout_median": metrics["depth_abs_err_holdout_median"],
        "holdout_frames": [f.name for f in refs.holdout], "holdout_feeds_points": False,
        "seconds": time.perf_counter() - t_start, "seconds_build": seconds_build,
        "seconds_steps": state.seconds, "compile_s": log.compile_s,
        "steps_per_s": (state.step - log.start_step) / max(log.loop_s, 1e-9),
        "nonfinite_steps": state.bad_total, "map_bytes": map_path.stat().st_size,
        "score_auc_holdout": metrics["score_auc_holdout"], "score_labels": int(len(labels.idx)),
        "score_label_positive_rate": float(np.mean(labels.value >= 0.5)),
        "score_mean": float(np.mean(scores)),
        "score_keep_rate_0.7": float(np.mean(scores >= 0.7)),
        "history": [{"step": s, "loss": loss, "psnr_train": psnr, "seconds": sec}
                    for s, loss, psnr, sec in state.history],
        "sessions": [{"start_step": a, "end_step": b, "seconds_steps": sec}
                     for a, b, sec in state.sessions],
        "resumed_from_steps": [a for a, _, _ in state.sessions if a > 0],
        "extractor": extractor_name,
        "config": dataclasses.asdict(config),
    }
    if pose_summary is not None:
        report["psnr_holdout_aligned"] = metrics.get("psnr_holdout_aligned", float("nan"))
        report["ref_pose_alignment"] = pose_summary
    # not atomic_write_json: the held-out metrics are NaN where a scene has none to score
    atomic_write_text(out_dir / TRAIN_JSON, json.dumps(report, indent=1, default=float))
    return nmap


# ----------------------------------------------------------------------------- CLI

def _parser() -> argparse.ArgumentParser:
    from jaxloc.cli import add_scene_args, nonneg_int
    from jaxloc.config_cli import add_config_args

    p = argparse.ArgumentParser(prog="python -m jaxloc.train", description=__doc__.split("\n")[0])
    add_scene_args(p)
    p.add_argument("--out", required=True, help="run folder (map, checkpoints, train.json)")
    p.add_argument("--preset", default="cpu", help="training preset: cpu (default) or paper")
    p.add_argument("--field", choices=FIELD_KINDS, default=None,
                   help="radiance field: patch (residual on copied source texels) or pointnerf "
                        "(colour decoded from learned point features; no patches); default: "
                        "the preset's")
    p.add_argument("--features", default="sift", help="feature extractor: sift (default) or r2d2")
    p.add_argument("--weights", default=None, help="extractor weights (r2d2)")
    add_config_args(p, TrainConfig, _CLI_FIELDS, types={"steps": nonneg_int},
                    title="training overrides (default: the preset's value)")
    from jaxloc import distributed

    distributed.add_args(p, "rays of each step")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    import contextlib

    from jaxloc.cli import scene_from_args
    from jaxloc.config_cli import config_from_args
    from jaxloc.features import get_extractor
    from jaxloc.io import out_dir_lock, prepare_out_dir

    from jaxloc import distributed

    args = _parser().parse_args(argv)
    config = get_preset(args.preset)
    if args.field is not None:
        config = with_field(config, args.field)
    config = config_from_args(config, args, _CLI_FIELDS)
    distributed.initialize_from_args(args)
    mesh = distributed.global_mesh(args.devices)
    lead = jax.process_index() == 0
    with (out_dir_lock(prepare_out_dir(Path(args.out)), "python -m jaxloc.train") if lead
          else contextlib.nullcontext()):
        extractor = get_extractor(args.features, args.weights)
        scene = scene_from_args(args)
        train_map(scene, config, Path(args.out), extractor, mesh=mesh)
    if not lead:
        print(f"process {jax.process_index()}: trained with process 0, which wrote {args.out}")
        return 0
    report = json.loads((Path(args.out) / TRAIN_JSON).read_text())
    print(f"map: {args.out}/map.npz  field {report['field']}  points {report['num_points']}  "
          f"steps {report['steps']}  "
          f"psnr_holdout {report['psnr_holdout']:.2f} dB  {report['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    from jaxloc.cli import main_guard

    raise SystemExit(main_guard(main)())
