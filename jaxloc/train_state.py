"""What the training loop advances: the parameters and optimiser state (:class:`TrainState`),
the device data of one scene (:class:`RayData`), the static ray-sampling set-up
(:class:`Sampling`) and the JIT-compiled step that maps one state to the next.

Loss = photometric (Eq. 6, mean squared error) + ``depth_weight`` * L1 camera-z depth on
pixels with valid depth + ``score_weight`` * BCE(score, matchability label), over
``rays_per_step`` random rays drawn uniformly over all training pixels and ``score_batch``
random labelled points. Trained jointly: the radiance field (:mod:`jaxloc.field`), the
adaptation module (:mod:`jaxloc.adapt`, whose features feed the field, "fine-tuned with the
field" as in Sec. 3.2) and the per-point confidence, and the per-point colour where the
field's colour model reads it (:func:`learns_point_colour`). With ``TrainConfig.appearance``,
also an affine colour per reference image (:mod:`jaxloc.appearance`, ``params["appearance"]``
(N, 6), identity at start, gauge-fixed when used) and its regulariser
``appearance_weight * mean(theta^2)`` in the loss.
"""

from __future__ import annotations

from functools import partial
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from jaxloc import appearance
from jaxloc.adapt import Adaptation, bce_with_logits
from jaxloc.configs import FieldConfig, TrainConfig
from jaxloc.geometry import Camera
from jaxloc.neighbours import HashGrid, build_grid
from jaxloc.field import init_field_params, make_field
from jaxloc.render import n_candidates_for, render_rays
from jaxloc.pointcloud import PointCloud

_INIT_CONFIDENCE_LOGIT = 2.0   # sigmoid(2) ~ 0.88: every point starts mostly opaque


def n_field_points(cloud: PointCloud) -> int:
    """Dense (field) points; they come first in the cloud, keypoint points after them."""
    return int((~cloud.is_keypoint).sum())


def scene_box(xyz_world: np.ndarray) -> tuple[np.ndarray, float]:
    """(centre (3,), half edge) of the cube that normalises positions to [-1, 1]."""
    lo, hi = xyz_world.min(0), xyz_world.max(0)
    return ((lo + hi) / 2).astype(np.float32), float(max((hi - lo).max() / 2, 1e-3))


def learns_point_colour(config: TrainConfig) -> bool:
    """Whether the points' colours are trained: the pointnerf field decodes them, and the patch
    field's residual sits on them when there are no patches; with patches it reads the texels
    instead, so the colours would get no gradient and are not parameters."""
    return config.field.kind == "pointnerf" or config.points.patch_half == 0


def networks(config: TrainConfig, voxel_size: float) -> tuple[Any, Adaptation]:
    """(field module, adaptation module) for a cloud of resolution ``voxel_size``."""
    fc = config.field
    return make_field(fc, voxel_size), Adaptation(feature_dim=fc.feature_dim, width=fc.adapt_width)


# ----------------------------------------------------------------------------- static set-up

@struct.dataclass
class Sampling:
    """Where rays are sampled: the neighbour grid of the field points (arrays, an argument of
    the jitted step) and the static range and candidate count along each ray."""

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    grid: HashGrid
    voxel_size: float = struct.field(pytree_node=False)
    near: float = struct.field(pytree_node=False)
    far: float = struct.field(pytree_node=False)
    n_candidates: int = struct.field(pytree_node=False)

    @property
    def step_len(self) -> float:
        return (self.far - self.near) / self.n_candidates

    @staticmethod
    def create(xyz_field: np.ndarray, voxel_size: float, fc: FieldConfig, far: float) -> "Sampling":
        grid = build_grid(xyz_field, fc.radius_voxels * voxel_size, fc.k)
        return Sampling(grid=grid, voxel_size=float(voxel_size), near=fc.near, far=float(far),
                        n_candidates=n_candidates_for(fc, voxel_size, fc.near, far))


def far_for_depths(depths: Sequence[np.ndarray], fc: FieldConfig, voxel_size: float) -> float:
    """Far plane: ``fc.far`` capped by the deepest reference depth (99.9th percentile per
    frame) times 1.8 (a ray is at most z * |d_cam| long at an image corner) plus two radii."""
    max_depth = max(float(np.percentile(d[d > 0], 99.9)) if (d > 0).any() else 0.0 for d in depths)
    return float(min(fc.far, max_depth * 1.8 + 2 * fc.radius_voxels * voxel_size))


# ----------------------------------------------------------------------------- data on device

@struct.dataclass
class RayData:
    """Training frames and per-point inputs, device arrays (an argument of the jitted step)."""

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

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
    source: jax.Array        # (P_f,) int32 source frame of each field point (index into images)


def ray_data(cloud: PointCloud, rgbs: Sequence[np.ndarray], depths: Sequence[np.ndarray],
             cameras: Sequence[Camera], T_world_cams: Sequence[np.ndarray],
             label_idx: np.ndarray, label: np.ndarray) -> RayData:
    """Device copy of the training frames (uint8 images, float32 depths), the cloud's per-point
    inputs and the score labels trained on."""
    n_dense = n_field_points(cloud)
    centre, half = scene_box(cloud.xyz_world)
    return RayData(
        images=jnp.asarray(np.stack(rgbs)), depths=jnp.asarray(np.stack(depths), jnp.float16),
        intrinsics=jnp.asarray([[c.fx, c.fy, c.cx, c.cy] for c in cameras], jnp.float32),
        T_world_cam=jnp.asarray(np.stack(T_world_cams), jnp.float32),
        descriptors=jnp.asarray(cloud.descriptors, jnp.float16),
        xyz_unit=jnp.asarray((cloud.xyz_world - centre) / half, jnp.float32),
        label_idx=jnp.asarray(label_idx, jnp.int32), label=jnp.asarray(label, jnp.float32),
        patch=jnp.asarray(cloud.patch[:n_dense]), patch_A=jnp.asarray(cloud.patch_A[:n_dense]),
        normal=jnp.asarray(cloud.normal[:n_dense]),
        patch_mask=jnp.asarray(cloud.patch_mask[:n_dense]),
        source=jnp.asarray(cloud.source[:n_dense], jnp.int32))


# ----------------------------------------------------------------------------- the state

@struct.dataclass
class TrainState:
    """Parameters and optimiser state (arrays); the host-side counters, the training log and
    the cloud size that a checkpoint must match are static.

    ``params``: ``{"field": flax params, "adapt": flax params, "points": {"confidence": (P_f,)
    logits, "colour": (P_f, 3) logits (only when :func:`learns_point_colour`)}}``, and with
    ``TrainConfig.appearance`` ``"appearance"``: (N, 6) raw per-reference-image affine
    parameters (trained at the MLPs' rate; :func:`reference_appearance` gives the gauge-fixed
    ones).
    """

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    params: dict
    opt_state: Any
    step: int = struct.field(pytree_node=False, default=0)
    bad_total: int = struct.field(pytree_node=False, default=0)
    """Non-finite steps skipped so far."""
    seconds: float = struct.field(pytree_node=False, default=0.0)
    """Wall-clock seconds spent in optimiser steps so far (over all resumed runs)."""
    num_points: int = struct.field(pytree_node=False, default=0)
    """Points of the cloud the state belongs to (a checkpoint of another cloud is refused)."""
    mse_avg: float | None = struct.field(pytree_node=False, default=None)
    """Running mean of the photometric MSE (the history's ``psnr_train``); None before a step."""
    history: tuple = struct.field(pytree_node=False, default=())
    """``(step, loss, psnr_train, seconds)`` per logged step since step 0, resumed runs included."""
    sessions: tuple = struct.field(pytree_node=False, default=())
    """``(start_step, end_step, seconds)`` per run of the training loop that did steps."""

    def to_state_dict(self) -> dict:
        """The checkpoint layout (``RUN/checkpoint.msgpack``, flax msgpack of this dict)."""
        return {"params": self.params, "opt_state": self.opt_state, "step": int(self.step),
                "bad_total": int(self.bad_total), "seconds": float(self.seconds),
                "num_points": int(self.num_points),
                "mse_avg": float("nan") if self.mse_avg is None else float(self.mse_avg),
                "history": np.asarray(self.history, np.float64).reshape(-1, 4),
                "sessions": np.asarray(self.sessions, np.float64).reshape(-1, 3)}

    @staticmethod
    def from_state_dict(d: dict) -> "TrainState":
        def rows(a, kinds):
            return tuple(tuple(k(v) for k, v in zip(kinds, r)) for r in np.asarray(a))

        mse_avg = float(d["mse_avg"])
        return TrainState(params=d["params"], opt_state=d["opt_state"], step=int(d["step"]),
                          bad_total=int(d["bad_total"]), seconds=float(d["seconds"]),
                          num_points=int(d["num_points"]),
                          mse_avg=None if np.isnan(mse_avg) else mse_avg,
                          history=rows(d["history"], (int, float, float, float)),
                          sessions=rows(d["sessions"], (int, int, float)))


def make_optimiser(cfg: TrainConfig) -> optax.GradientTransformation:
    """Adam per parameter group (MLPs, point attributes), each with a cosine decay to
    ``lr_decay`` times its rate over ``steps``."""
    def sched(lr):
        return optax.cosine_decay_schedule(lr, max(cfg.steps, 1), alpha=cfg.lr_decay)

    def labels(params):
        out = {k: jax.tree_util.tree_map(lambda _: "mlp", v) for k, v in params.items()
               if k != "points"}
        out["points"] = {k: "points" for k in params["points"]}
        return out

    return optax.multi_transform(
        {"mlp": optax.adam(sched(cfg.lr_mlp)), "points": optax.adam(sched(cfg.lr_points))},
        labels)


def reference_appearance(params: dict) -> jax.Array | None:
    """The gauge-fixed per-reference-image affine parameters (N, 6), or None without them."""
    if "appearance" not in params:
        return None
    return appearance.gauge_fixed(jnp.asarray(params["appearance"]))


def canonical_patches(params: dict, patch: np.ndarray, source: np.ndarray) -> np.ndarray:
    """Source patches (P_f, n, n, 3) uint8 mapped to canonical colour by their source images'
    inverse affine (the map renders canonical colour); unchanged without appearance."""
    theta = reference_appearance(params)
    if theta is None:
        return patch
    rgb = appearance.to_canonical(theta[np.asarray(source)][:, None, None, :],
                                  jnp.asarray(patch, jnp.float32) / 255.0)
    return np.asarray(jnp.clip(jnp.round(rgb * 255.0), 0, 255)).astype(np.uint8)


def init_state(cloud: PointCloud, config: TrainConfig, key: jax.Array,
               num_images: int | None = None) -> TrainState:
    """Fresh parameters for ``cloud`` (field and adaptation MLPs from ``key``; point colours, where
    trained, from the cloud; confidences mostly opaque; with ``config.appearance`` the
    identity affine for each of the ``num_images`` reference images, default one more than
    the cloud's last source frame) and a fresh optimiser state."""
    k_field, k_adapt = jax.random.split(key)
    n_dense = n_field_points(cloud)
    voxel = cloud.voxel_size
    field, adapt = networks(config, voxel)
    D = cloud.descriptors.shape[1]
    rgb0 = np.clip(cloud.rgb[:n_dense], 1e-3, 1 - 1e-3)
    points = {"confidence": jnp.full((n_dense,), _INIT_CONFIDENCE_LOGIT, jnp.float32)}
    if learns_point_colour(config):
        points["colour"] = jnp.asarray(np.log(rgb0) - np.log1p(-rgb0), jnp.float32)
    params = {"field": init_field_params(field, k_field),
              "adapt": adapt.init(k_adapt, jnp.zeros((1, D)), jnp.zeros((1, 3))),
              "points": points}
    if config.appearance:
        n_img = int(cloud.source.max()) + 1 if num_images is None else num_images
        params["appearance"] = appearance.identity(n_img)
    return TrainState(params=params, opt_state=make_optimiser(config).init(params),
                      num_points=cloud.num_points)


# ----------------------------------------------------------------------------- the step

def loss_fn(params, data: RayData, grid: HashGrid, key, *, field, adapt, cfg: TrainConfig,
            near: float, far: float, n_candidates: int, step_len: float, ray_sharding=None):
    """(loss, {"mse", "depth_l1", "bce"}) on the rays and labels drawn from ``key``;
    ``ray_sharding`` (:func:`jaxloc.distributed.ray_sharding`) splits the rays over devices."""
    patch_half = data.patch.shape[1] // 2
    fc = cfg.field
    k_f, k_u, k_v, k_s, k_l = jax.random.split(key, 5)
    n_img, H, W = data.images.shape[:3]
    R = cfg.rays_per_step
    fi = jax.random.randint(k_f, (R,), 0, n_img)
    ui = jax.random.randint(k_u, (R,), 0, W)
    vi = jax.random.randint(k_v, (R,), 0, H)
    if ray_sharding is not None:  # the same rays, each device rendering its block of them
        fi, ui, vi = (jax.lax.with_sharding_constraint(x, ray_sharding) for x in (fi, ui, vi))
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
        # without trained colours the patch texels are read and the colour is unused
        colour = (jax.nn.sigmoid(pts["colour"][idx]) if "colour" in pts
                  else jnp.zeros(idx.shape + (3,), jnp.float32))
        return (feat, jax.nn.sigmoid(pts["confidence"][idx]), colour,
                data.patch[idx], data.patch_A[idx], data.normal[idx], data.patch_mask[idx])

    theta = reference_appearance(params)
    to_canonical = None
    if theta is not None:  # source texel -> canonical -> the ray's image
        to_canonical = lambda c, idx: appearance.to_canonical(  # noqa: E731
            theta[data.source[idx]], c)
    rgb, depth_t, acc = render_rays(field, params["field"], grid, attrs, origins, dirs, near, far,
                                    fc.n_samples, n_candidates, k_s, step_len=step_len,
                                    patch_half=patch_half, patch_colour_fn=to_canonical)
    if theta is not None:
        rgb = appearance.apply_affine(theta[fi], rgb)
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
    if theta is not None:
        loss = loss + cfg.appearance_weight * appearance.regulariser(theta)
    return loss, {"mse": mse, "depth_l1": depth_l1, "bce": bce}


def make_loss(cfg: TrainConfig, sampling: Sampling, ray_sharding=None):
    """``loss(params, data, grid, key) -> (loss, aux)`` closed over the static set-up."""
    field, adapt = networks(cfg, sampling.voxel_size)
    return partial(loss_fn, field=field, adapt=adapt, cfg=cfg, near=sampling.near,
                   far=sampling.far, n_candidates=sampling.n_candidates,
                   step_len=sampling.step_len, ray_sharding=ray_sharding)


def make_train_step(cfg: TrainConfig, sampling: Sampling, jit: bool = True, ray_sharding=None):
    """``step(params, opt_state, data, grid, key) -> (params, opt_state, loss, aux, finite)``.

    A step whose loss or gradient is non-finite leaves params and optimiser state unchanged
    (``finite`` False). ``jit=False`` runs the same code eagerly for debugging.
    ``ray_sharding``: data parallel over its mesh, the rays split, every input and output
    replicated; the compiler all-reduces the gradients.
    """
    loss = make_loss(cfg, sampling, ray_sharding)
    optimiser = make_optimiser(cfg)

    def step(params, opt_state, data, grid, key):
        (value, aux), grads = jax.value_and_grad(loss, has_aux=True)(params, data, grid, key)
        finite = jnp.isfinite(value) & jnp.isfinite(optax.tree.norm(grads))
        grads = jax.tree_util.tree_map(lambda g: jnp.where(finite, g, 0.0), grads)
        updates, new_opt = optimiser.update(grads, opt_state, params)
        new_params = optax.apply_updates(params, updates)
        keep = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
            lambda a, b: jnp.where(finite, a, b), new, old)
        return keep(new_params, params), keep(new_opt, opt_state), value, aux, finite

    if not jit:
        return step
    if ray_sharding is None:
        return jax.jit(step)
    whole = jax.sharding.NamedSharding(ray_sharding.mesh, jax.sharding.PartitionSpec())
    return jax.jit(step, in_shardings=whole, out_shardings=whole)
