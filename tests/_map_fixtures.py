"""Tiny in-memory scenes and a stand-in feature extractor for the map tests (private).

The scene is a textured plane ``z = PLANE_Z`` (world) seen by cameras at z = 0 looking along +z
(identity rotation, OpenCV axes), so depth is PLANE_Z - camera z everywhere and the colour at a
pixel is a closed-form function of the world point.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jaxloc.data.types import Frame, Scene
from jaxloc.features.base import Keypoints
from jaxloc.geometry import Camera

PLANE_Z = 2.0
W, H, F = 48, 36, 40.0


def texture(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth colour pattern on the plane, (..., 3) in [0.1, 0.9]."""
    r = 0.5 + 0.4 * np.sin(3.0 * x + 1.0) * np.cos(2.0 * y)
    g = 0.5 + 0.4 * np.sin(2.0 * y + 0.5 * x)
    b = 0.5 + 0.4 * np.cos(4.0 * x - 3.0 * y)
    return np.stack([r, g, b], -1).astype(np.float32)


def camera() -> Camera:
    return Camera.create(F, F, (W - 1) / 2, (H - 1) / 2, W, H)


def render_plane(T_world_cam: np.ndarray, cam: Camera):
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d = np.stack([(u - float(cam.cx)) / float(cam.fx), (v - float(cam.cy)) / float(cam.fy),
                  np.ones_like(u)], -1) @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    t = (PLANE_Z - o[2]) / d[..., 2]
    p = o + t[..., None] * d
    depth_z = t * 1.0  # rotation is identity in these scenes: camera z == t * d_cam_z, d_cam_z = 1
    return texture(p[..., 0], p[..., 1]), depth_z.astype(np.float32)


def plane_frame(i: int, x: float, y: float, depth_ok: bool = True) -> Frame:
    T = np.eye(4)
    T[:3, 3] = [x, y, 0.0]
    cam = camera()
    rgb, depth = render_plane(T, cam)
    return Frame(name=f"f{i:03d}", camera=cam, T_world_cam=T, load_rgb=lambda: rgb,
                 load_depth=(lambda: depth) if depth_ok else (lambda: np.zeros_like(depth)))


def plane_scene(n: int = 6, depth_ok: bool = True, spacing: float = 0.08) -> Scene:
    refs = tuple(plane_frame(i, spacing * (i % 3), spacing * (i // 3), depth_ok) for i in range(n))
    return Scene(name="plane", root=Path("/nonexistent/plane"), references=refs,
                 queries=(plane_frame(99, 0.05, 0.03),))


class PatchExtractor:
    """Stand-in for jaxloc.features: descriptor = normalised 5x5 grey patch (minus its mean);
    keypoints = the strongest local gradient-energy maxima."""

    name = "patch"
    dim = 25

    def describe(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        g = rgb.mean(-1)
        gp = np.pad(g, 2, mode="edge")
        ui = np.clip(np.round(uv[:, 0]).astype(int), 0, g.shape[1] - 1)
        vi = np.clip(np.round(uv[:, 1]).astype(int), 0, g.shape[0] - 1)
        offs = np.arange(-2, 3)
        patch = gp[vi[:, None, None] + 2 + offs[:, None], ui[:, None, None] + 2 + offs[None, :]]
        patch = patch.reshape(len(uv), -1)
        patch = patch - patch.mean(1, keepdims=True)
        return (patch / np.maximum(np.linalg.norm(patch, axis=1, keepdims=True), 1e-9)).astype(
            np.float32)

    def detect(self, rgb: np.ndarray, max_keypoints: int) -> Keypoints:
        g = rgb.mean(-1)
        gy, gx = np.gradient(g)
        e = gx * gx + gy * gy
        e[:3], e[-3:], e[:, :3], e[:, -3:] = 0, 0, 0, 0
        flat = np.argsort(-e.ravel())[:max_keypoints]
        uv = np.stack([flat % g.shape[1], flat // g.shape[1]], -1).astype(np.float32)
        return Keypoints(uv=uv, descriptors=self.describe(rgb, uv),
                         scores=e.ravel()[flat].astype(np.float32))


def with_keypoints(nmap, is_keypoint: np.ndarray, seed: int = 0):
    """``nmap`` with the points ``is_keypoint`` marked as keypoint points, each given a random
    unit 4-d descriptor."""
    import jax.numpy as jnp

    desc = np.random.default_rng(seed).normal(size=(int(is_keypoint.sum()), 4)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    return nmap.replace(is_keypoint=jnp.asarray(is_keypoint), descriptors=jnp.asarray(desc))


def plane_map(voxel: float = 0.01, half: float = 0.3, seed: int = 0):
    """An untrained NeuralMap of a square plane patch |x|, |y| <= half at z = PLANE_Z (no
    patches: each point has the texture's colour at its position)."""
    import jax
    import jax.numpy as jnp

    from jaxloc.configs import FieldConfig
    from jaxloc.field import init_field_params, make_field
    from jaxloc.neighbours import build_grid
    from jaxloc.neural_map import NeuralMap
    from jaxloc.render import n_candidates_for

    g = np.arange(-half, half + 1e-9, voxel)
    x, y = np.meshgrid(g, g)
    xyz = np.stack([x.ravel(), y.ravel(), np.full(x.size, PLANE_Z)], -1).astype(np.float32)
    cfg = FieldConfig(width=16, feature_dim=8, near=0.5, far=4.0)
    field = make_field(cfg, voxel)
    params = init_field_params(field, jax.random.PRNGKey(seed))
    P = len(xyz)
    rng = np.random.default_rng(seed)
    rng.normal(size=(P, 4))   # the draw of the former per-point descriptors: same other arrays
    radius = cfg.radius_voxels * voxel
    return NeuralMap(
        xyz_world=jnp.asarray(xyz), descriptors=jnp.zeros((0, 4), jnp.float32),  # no keypoints
        scores=jnp.asarray(rng.uniform(size=P), jnp.float32), is_keypoint=jnp.zeros(P, bool),
        features=jnp.asarray(rng.normal(size=(P, cfg.feature_dim)) * 0.1, jnp.float32),
        rgb=jnp.asarray(texture(xyz[:, 0], xyz[:, 1])),
        patch=jnp.zeros((P, 1, 1, 3), jnp.uint8), patch_A=jnp.zeros((P, 2, 3)),
        normal=jnp.asarray(np.tile([0.0, 0.0, -1.0], (P, 1)), jnp.float32),
        patch_mask=jnp.ones((P, 1), jnp.uint32),
        confidence=jnp.ones(P, jnp.float32),
        grid=build_grid(xyz, radius, cfg.k), field_params=params, field_config=cfg,
        voxel_size=voxel, near=cfg.near, far=cfg.far,
        n_candidates=n_candidates_for(cfg, voxel, cfg.near, cfg.far), extractor="patch")


def heldout_losses(config, sampling, cloud, labels, frames, params, n_draws: int = 4) -> dict:
    """Mean ``loss`` and its terms (``mse``, ``depth_l1``, ``bce``) of ``params`` over
    ``n_draws`` fixed draws of 2048 rays from ``frames`` (the held-out references): the same
    rays for every ``params``, so two states compare directly."""
    import dataclasses

    import jax

    from jaxloc.train_state import make_loss, ray_data

    held = ray_data(cloud, [np.rint(f.rgb() * 255).astype(np.uint8) for f in frames],
                    [f.depth() for f in frames], [f.camera for f in frames],
                    [np.asarray(f.T_world_cam) for f in frames], labels.idx, labels.value)
    loss = jax.jit(make_loss(dataclasses.replace(config, rays_per_step=2048), sampling))
    runs = [loss(params, held, sampling.grid, jax.random.PRNGKey(100 + i))
            for i in range(n_draws)]
    return {k: float(np.mean([aux[k] for _, aux in runs])) for k in ("mse", "depth_l1", "bce")
            } | {"loss": float(np.mean([v for v, _ in runs]))}


def assert_heldout_loss_ratios(config, sampling, cloud, labels, frames, initial_params,
                               trained_params, max_ratio: dict) -> None:
    """Each held-out loss term of ``trained_params`` is below ``max_ratio[term]`` times that of
    ``initial_params`` on the same rays (:func:`heldout_losses`); a no-op optimiser gives 1."""
    before, after = (heldout_losses(config, sampling, cloud, labels, frames, p)
                     for p in (initial_params, trained_params))
    for k, ratio in max_ratio.items():
        assert after[k] < ratio * before[k], (k, before[k], after[k])
