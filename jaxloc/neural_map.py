"""The trained map: :class:`NeuralMap` pytree, :func:`render_pixels`, :func:`save_map` / :func:`load_map`.

The map holds every point of the neural point cloud (dense depth points first, then the
back-projected reference keypoints): positions, scene-agnostic descriptors (of the keypoint
points, the ones matched), learned scores S (Sec. 3.2), and the precomputed per-point
quantities the radiance field needs (scene-specific neural feature from the adaptation module,
colour, confidence, normal, source-image patch with its own-surface mask). Only the dense
points (the first ``num_field_points``) carry the radiance field and sit in the neighbour grid;
keypoint points exist for matching.

Rendering (Eq. 1-2): a pixel's ray ``o + t d`` (unit d) is sampled only inside occupied cells
(:func:`jaxloc.neighbours.sample_rays`), each sample gets its K neighbour points
(:func:`jaxloc.neighbours.query_neighbours`), :class:`jaxloc.field.PointField` regresses
(sigma, colour) and :func:`jaxloc.render.composite` integrates. Each neighbour's colour is its
patch read where the ray crosses the neighbour's tangent plane (:func:`point_colours`), and
Eq. 2 averages those crossings, so colour and depth stay sharp where the learned density is
not. The depth returned is camera z (= t * z_per_t), 0 for a ray that met no point.
"""

from __future__ import annotations

import json
import os
import zipfile
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct
from jaxtyping import Array, Float

from jaxloc.configs import FieldConfig
from jaxloc.errors import JaxlocError
from jaxloc.field import PointField, idw_weights
from jaxloc.geometry import Camera, pixel_rays
from jaxloc.neighbours import HashGrid, build_grid, query_neighbours, sample_rays

MAP_FILE = "map.npz"
_MAP_VERSION = 3  # 2: per-point patches; 3: normals, patch masks, int8 keypoint descriptors


@struct.dataclass
class NeuralMap:
    """A trained neural point map. Arrays are leaves; sizes and settings are static.

    Attributes:
        xyz_world: (P, 3) float32 point positions.
        descriptors: (P, D) float32 scene-agnostic descriptors (L2-normalised rows) of the
            keypoint points, the ones matched; zero rows for the field points (their
            descriptors only feed the adaptation module, whose output is ``features``).
        scores: (P,) float32 learned matchability score S in [0, 1].
        is_keypoint: (P,) bool, True for back-projected reference keypoints.
        features: (P_f, F) float32 scene-specific neural features of the field points.
        rgb: (P_f, 3) float32 learned point colours in [0, 1].
        rgb_grad: (P_f, 3, 3) float32 learned colour gradients (per metre, world axes).
        patch: (P_f, n, n, 3) uint8 source-image patches (n = 2 patch_half + 1).
        patch_A: (P_f, 2, 3) float32 patch coordinates per metre (see :func:`point_colours`).
        patch_mask: (P_f, w) uint32 bits of the patch texels on the point's own surface.
        normal: (P_f, 3) float32 unit surface normals (the patches' tangent planes).
        confidence: (P_f,) float32 learned confidence gamma in [0, 1].
        grid: neighbour grid over the P_f field points.
        field_params: flax parameters of :class:`jaxloc.field.PointField`.
        field_config: sizes of the field (static).
        voxel_size, near, far, n_candidates: sampling settings (static).
        extractor: name of the feature extractor of ``descriptors`` (static).
    """

    xyz_world: Float[Array, "p 3"]
    descriptors: Float[Array, "p d"]
    scores: Float[Array, "p"]
    is_keypoint: jax.Array
    features: Float[Array, "pf f"]
    rgb: Float[Array, "pf 3"]
    rgb_grad: Float[Array, "pf 3 3"]
    patch: jax.Array
    patch_A: Float[Array, "pf 2 3"]
    patch_mask: jax.Array
    normal: Float[Array, "pf 3"]
    confidence: Float[Array, "pf"]
    grid: HashGrid
    field_params: dict
    field_config: FieldConfig = struct.field(pytree_node=False)
    voxel_size: float = struct.field(pytree_node=False)
    near: float = struct.field(pytree_node=False)
    far: float = struct.field(pytree_node=False)
    n_candidates: int = struct.field(pytree_node=False)
    extractor: str = struct.field(pytree_node=False, default="sift")
    patch_half: int = struct.field(pytree_node=False, default=0)

    @property
    def num_points(self) -> int:
        return int(self.xyz_world.shape[0])

    @property
    def num_field_points(self) -> int:
        return int(self.features.shape[0])

    def filtered(self, score_threshold: float) -> np.ndarray:
        """Indices of the points with S >= ``score_threshold`` (the paper's S_t filter)."""
        return np.nonzero(np.asarray(self.scores) >= score_threshold)[0]


def make_field(config: FieldConfig, voxel_size: float) -> PointField:
    """The field module for a cloud of resolution ``voxel_size``."""
    return PointField(config=config, radius=config.radius_voxels * voxel_size,
                      sigma_scale=1.0 / voxel_size)


def init_field_params(field: PointField, key) -> dict:
    """Fresh flax parameters of ``field`` (the map's points carry normals, so its inputs do)."""
    cfg = field.config
    S, K = cfg.n_samples, cfg.k
    return field.init(key, jnp.zeros((1, S, 3)), jnp.zeros((1, 3)), jnp.zeros((1, S, K, 3)),
                      jnp.zeros((1, S, K, cfg.feature_dim)), jnp.ones((1, S, K)),
                      jnp.full((1, S, K, 3), 0.5), jnp.ones((1, S, K), bool),
                      normal=jnp.zeros((1, S, K, 3)), shift=jnp.zeros((1, S, K)),
                      own=jnp.ones((1, S, K)))


def n_candidates_for(config: FieldConfig, voxel_size: float, near: float, far: float) -> int:
    """Candidate depths per ray: spacing of ``candidate_step_voxels`` voxels over [near, far]."""
    return int(np.ceil((far - near) / (config.candidate_step_voxels * voxel_size)))


_PATCH_FALLOFF = 2.0  # colour weight exp(-2 e^2), e = pixels by which x falls outside a patch
_MIN_OWN = 0.02      # colour weight floor of a texel read entirely off the point's surface
_MIN_COS = 0.1        # rays more grazing than this to a point's plane read the patch at x itself


def plane_shift(rel, normal, dirs, max_shift: float | None = None):
    """Distance along each sample's ray to each neighbour point's tangent plane.

    ``x + d s`` lies on the plane of point p (normal n) for ``s = -((x - p).n) / (d.n)``,
    clipped to ``max_shift``. Shapes: rel = x - p (r, s, k, 3); normal (r, s, k, 3); dirs
    (r, 3) unit. Returns shift (r, s, k) and ``facing`` (r, s, k) bool: the ray is more than
    ~6 deg off the plane (for a grazing ray the crossing is ill-defined; callers use x itself).
    """
    dn = jnp.sum(dirs[:, None, None, :] * normal, -1)
    facing = jnp.abs(dn) >= _MIN_COS
    dn = jnp.where(dn < 0, jnp.minimum(dn, -1e-6), jnp.maximum(dn, 1e-6))
    shift = -jnp.sum(rel * normal, -1) / dn
    if max_shift is not None:
        shift = jnp.clip(shift, -max_shift, max_shift)
    return shift, facing


def point_colours(x, p, rgb, rgb_grad, patch=None, patch_A=None, half: int = 0, shift=None,
                  dirs=None, patch_mask=None):
    """Colour of each neighbour point at the sample x, and its weight in the colour blend.

    * ``half == 0``: first-order model ``rgb + rgb_grad @ (x - p)`` (clipped), weight 1;
    * else the point's source-image patch read (bilinear) at ``(h, h) + patch_A @ (y - p)``,
      clamped to the patch, with weight ``exp(-2 e^2)`` where e is how many pixels y falls
      outside the patch (so the neighbours whose patch covers y dominate). ``y = x`` when
      ``shift`` is None; otherwise ``y = x + d shift`` is where the sample's ray (direction
      ``dirs``) crosses the point's tangent plane (:func:`plane_shift`), so a sample reads the
      texel its ray actually meets whatever its depth along the ray: the colour no longer
      depends on how sharp the learned density is. With ``patch_mask`` (bits of the texels on
      the point's own surface, :func:`jaxloc.pointcloud.extract_patches`) the texels of other
      surfaces are (bilinearly) left out of the blend, and ``own`` reports them.

    Shapes: x (r, s, 3); p, rgb (r, s, k, 3); rgb_grad (r, s, k, 3, 3); patch (r, s, k, n, n, 3)
    uint8; patch_A (r, s, k, 2, 3); shift (r, s, k); dirs (r, 3) unit; patch_mask (r, s, k, w)
    uint32. Returns colour (r, s, k, 3), weight (r, s, k), own (r, s, k) in [0, 1]: how much of
    the texel read lies on the point's own surface (1 outside the patch: no evidence; reading
    the border texel there instead measured 27.1 dB against 28.0: holes on slanted surfaces).
    """
    rel = x[:, :, None, :] - p
    if half == 0:
        c = jnp.clip(rgb + jnp.einsum("rskcx,rskx->rskc", rgb_grad, rel), 0.0, 1.0)
        ones = jnp.ones(c.shape[:-1], c.dtype)
        return c, ones, ones
    if shift is not None:
        rel = rel + shift[..., None] * dirs[:, None, None, :]
    n = 2 * half + 1
    q = jnp.einsum("rskax,rskx->rska", patch_A, rel) + half          # (u, v) in the patch
    e2 = jnp.sum(jnp.maximum(jnp.abs(q - half) - half, 0.0) ** 2, -1)
    q = jnp.clip(q, 0.0, n - 1.0)
    i0 = jnp.clip(jnp.floor(q), 0, n - 2).astype(jnp.int32)
    f = q - i0
    flat = patch.reshape(patch.shape[:3] + (n * n, 3))

    def texel(du, dv):
        j = (i0[..., 1] + dv) * n + (i0[..., 0] + du)
        return jnp.take_along_axis(flat, j[..., None, None], axis=-2)[..., 0, :].astype(
            jnp.float32)

    fu, fv = f[..., :1], f[..., 1:]
    c = ((texel(0, 0) * (1 - fu) + texel(1, 0) * fu) * (1 - fv)
         + (texel(0, 1) * (1 - fu) + texel(1, 1) * fu) * fv) / 255.0
    weight = jnp.exp(-_PATCH_FALLOFF * e2)
    own = jnp.ones_like(weight)
    if patch_mask is not None:
        def bit(du, dv):
            j = (i0[..., 1] + dv) * n + (i0[..., 0] + du)
            word = jnp.take_along_axis(patch_mask, (j // 32)[..., None], axis=-1)[..., 0]
            return ((word >> (j % 32).astype(jnp.uint32)) & 1).astype(jnp.float32)

        fu, fv = fu[..., 0], fv[..., 0]
        own = ((bit(0, 0) * (1 - fu) + bit(1, 0) * fu) * (1 - fv)
               + (bit(0, 1) * (1 - fu) + bit(1, 1) * fu) * fv)
        own = jnp.where(e2 > 0, 1.0, own)
        weight = weight * jnp.maximum(own, _MIN_OWN)
    return c, weight, own


def render_rays(field: PointField, field_params, grid: HashGrid,
                point_attrs: Callable, origins: Float[Array, "r 3"], dirs: Float[Array, "r 3"],
                near: float, far: float, n_samples: int, n_candidates: int, key=None,
                step_len: float | None = None, patch_half: int = 0):
    """Shared rendering core (training and :func:`render_pixels`).

    ``point_attrs(idx (r, s, k)) -> (features (r, s, k, F), gamma (r, s, k), rgb (r, s, k, 3),
    rgb_grad (r, s, k, 3, 3), patch, patch_A, normal, patch_mask)`` supplies per-point attributes; a point's colour
    at sample x comes from :func:`point_colours` (``patch_half`` selects the model), (precomputed in a map, from the adaptation module while
    training). ``step_len`` (default (far - near) / n_candidates, the candidate spacing) is the
    interval of the last sample and the cap on every interval, so that a sample before a jump
    over empty space does not absorb the gap. Returns (rgb (r, 3), depth_t (r,) distance along
    the unit ray, acc (r,)).
    """
    from jaxloc.render import composite

    t, svalid = sample_rays(grid, jax.lax.stop_gradient(origins), jax.lax.stop_gradient(dirs),
                            near, far, n_samples, n_candidates, key)
    t = jax.lax.stop_gradient(t)
    x = origins[:, None, :] + t[..., None] * dirs[:, None, :]
    idx, _, nvalid = query_neighbours(grid, jax.lax.stop_gradient(x))
    nvalid = nvalid & svalid[..., None]
    p = grid.xyz[idx]                                  # distances recomputed: differentiable in x
    f, gamma, c, g, patch, patch_A, normal, patch_mask = point_attrs(idx)
    rel = x[:, :, None, :] - p
    shift, facing = plane_shift(rel, normal, dirs, max_shift=field.radius)
    surf_shift = jnp.where(facing, shift, 0.0)
    c, cw, own = point_colours(x, p, c, g, patch, patch_A, patch_half, surf_shift, dirs,
                               patch_mask)
    if patch_half > 0:  # blend by the distance from each point to where its texel is read
        hit = rel + surf_shift[..., None] * dirs[:, None, None, :]
        cw = cw * idw_weights(hit, gamma, nvalid)
    sigma, rgb = field.apply(field_params, x, dirs, p, f, gamma, c, nvalid,
                             None if patch_half == 0 else cw, normal=normal, shift=shift,
                             own=own)
    if step_len is None:
        step_len = (far - near) / n_candidates
    # depth (Eq. 2) at the surface the sample's neighbours define: t + the blended plane shift
    w = idw_weights(rel, gamma, nvalid)
    t_surf = jnp.where(svalid, t + jnp.sum(w * surf_shift, -1), t)
    rgb_r, depth_t, _, acc = composite(sigma, rgb, t, svalid, last_delta=step_len,
                                       max_delta=step_len, t_depth=t_surf)
    return rgb_r, depth_t, acc


def render_pixels(nmap: NeuralMap, camera: Camera, T_world_cam: Float[Array, "4 4"],
                  uv_pixels: Float[Array, "n 2"]) -> tuple[Float[Array, "n 3"], Float[Array, "n"]]:
    """Render colour and camera-z depth at pixels (Eq. 1-2); pure, jit-able, differentiable
    w.r.t. ``T_world_cam`` (sample placement is held fixed, positions move with the pose).

    Returns rgb (N, 3) in [0, 1] (0 on blank rays) and depth_z (N,) camera z, 0 = blank.
    """
    T = jnp.asarray(T_world_cam, jnp.float32)
    o, d, z_per_t = pixel_rays(camera, T, jnp.asarray(uv_pixels, jnp.float32))
    field = make_field(nmap.field_config, nmap.voxel_size)

    def attrs(idx):
        return (nmap.features[idx], nmap.confidence[idx], nmap.rgb[idx], nmap.rgb_grad[idx],
                nmap.patch[idx], nmap.patch_A[idx], nmap.normal[idx], nmap.patch_mask[idx])

    rgb, depth_t, acc = render_rays(field, nmap.field_params, nmap.grid, attrs, o, d,
                                    nmap.near, nmap.far, nmap.field_config.n_samples,
                                    nmap.n_candidates, patch_half=nmap.patch_half)
    return rgb, depth_t * z_per_t


def render_pixels_chunked(nmap: NeuralMap, camera: Camera, T_world_cam, uv_pixels: np.ndarray,
                          chunk: int = 8192) -> tuple[np.ndarray, np.ndarray]:
    """:func:`render_pixels` over many pixels in fixed-size jitted chunks (numpy out)."""
    fn = _jitted_render()
    uv = np.asarray(uv_pixels, np.float32)
    n = len(uv)
    rgbs, depths = [], []
    for s in range(0, n, chunk):
        part = uv[s:s + chunk]
        pad = chunk - len(part) if n > chunk else 0
        if pad:
            part = np.concatenate([part, np.repeat(part[-1:], pad, 0)])
        rgb, dep = fn(nmap, camera, jnp.asarray(T_world_cam, jnp.float32), jnp.asarray(part))
        m = len(part) - pad
        rgbs.append(np.asarray(rgb)[:m])
        depths.append(np.asarray(dep)[:m])
    if not rgbs:
        return np.zeros((0, 3), np.float32), np.zeros(0, np.float32)
    return np.concatenate(rgbs), np.concatenate(depths)


_JIT_RENDER = None


def _jitted_render():
    global _JIT_RENDER
    if _JIT_RENDER is None:
        _JIT_RENDER = jax.jit(render_pixels)
    return _JIT_RENDER


# ----------------------------------------------------------------------------- persistence

def save_map(nmap: NeuralMap, run_dir: Path) -> Path:
    """Write ``run_dir/map.npz`` atomically: descriptors of the keypoint points only (the field
    points' descriptors only fed the adaptation module, whose output ``features`` is stored) as
    int8 rows with a scale, features and the other per-point floats as float16."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = {"version": _MAP_VERSION, "field_config": _config_dict(nmap.field_config),
            "voxel_size": nmap.voxel_size, "near": nmap.near, "far": nmap.far,
            "n_candidates": nmap.n_candidates, "extractor": nmap.extractor,
            "patch_half": nmap.patch_half,
            "radius": nmap.grid.radius, "cell_size": nmap.grid.cell_size, "k": nmap.grid.k}
    params = serialization.msgpack_serialize(
        jax.tree_util.tree_map(np.asarray, serialization.to_state_dict(nmap.field_params)))
    is_kp = np.asarray(nmap.is_keypoint, bool)
    arrays = dict(
        xyz_world=np.asarray(nmap.xyz_world, np.float32),
        **quantise_descriptors(np.asarray(nmap.descriptors, np.float32)[is_kp]),
        scores=np.asarray(nmap.scores, np.float16),
        is_keypoint=np.asarray(nmap.is_keypoint, bool),
        features=np.asarray(nmap.features, np.float16),
        rgb=np.asarray(nmap.rgb, np.float16),
        rgb_grad=(np.asarray(nmap.rgb_grad, np.float16) if nmap.patch_half == 0
                  else np.zeros((0, 3, 3), np.float16)),   # unused by the patch colour model
        patch=np.asarray(nmap.patch, np.uint8),
        patch_A=np.asarray(nmap.patch_A, np.float16),
        normal=np.asarray(nmap.normal, np.float16),
        patch_mask=np.asarray(nmap.patch_mask, np.uint32),
        confidence=np.asarray(nmap.confidence, np.float16),
        field_params=np.frombuffer(params, np.uint8),
        meta=np.frombuffer(json.dumps(meta).encode(), np.uint8))
    path = run_dir / MAP_FILE
    tmp = run_dir / (MAP_FILE + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **arrays)
    os.replace(tmp, path)
    return path


def quantise_descriptors(desc: np.ndarray) -> dict:
    """(P, D) float rows -> int8 ``descriptors_q`` = round(127 d / max|d|) and float16
    ``descriptors_scale`` = max|d| / 127 per row: a quarter of float32's bytes. Each component
    moves by at most max|d| / 254, so on a unit row the cosine to any unit vector moves by at
    most about sqrt(D) max|d| / 127 (after re-normalisation; tested)."""
    m = np.max(np.abs(desc), axis=1, keepdims=True)
    m = np.where(m > 0, m, 1.0)
    q = np.clip(np.rint(desc / m * 127.0), -127, 127).astype(np.int8)
    return {"descriptors_q": q, "descriptors_scale": (m[:, 0] / 127.0).astype(np.float16)}


def dequantise_descriptors(q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quantise_descriptors`, rows re-normalised to unit length (zero rows
    stay zero)."""
    d = q.astype(np.float32) * scale.astype(np.float32)[:, None]
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return (d / np.where(n > 0, n, 1.0)).astype(np.float32)


class _StaleMap(Exception):
    """A map file of another format version."""


def load_map(run_dir: Path) -> NeuralMap:
    """Read ``run_dir/map.npz`` (or a path to the file); one-line error when missing/corrupt."""
    path = Path(run_dir)
    if path.is_dir():
        path = path / MAP_FILE
    if not path.is_file():
        raise JaxlocError(f"{path}: map file not found; train one with python -m jaxloc.train "
                          "--out RUN")
    try:
        with np.load(path, allow_pickle=False) as z:
            version = json.loads(z["meta"].tobytes().decode()).get("version")
            if version != _MAP_VERSION:
                raise _StaleMap(version)
            a = {k: z[k] for k in ("xyz_world", "descriptors_q", "descriptors_scale", "scores",
                                   "is_keypoint", "features", "rgb", "rgb_grad", "patch", "patch_A",
                                   "normal", "patch_mask", "confidence", "field_params",
                                   "meta")}
        meta = json.loads(a["meta"].tobytes().decode())
        params = serialization.msgpack_restore(a["field_params"].tobytes())
        is_kp = a["is_keypoint"].astype(bool)
        desc = np.zeros((len(is_kp), a["descriptors_q"].shape[1]), np.float32)
        desc[is_kp] = dequantise_descriptors(a["descriptors_q"], a["descriptors_scale"])
    except _StaleMap as e:
        raise JaxlocError(f"{path}: map version {e.args[0]} != {_MAP_VERSION} (written by an older "
                          "jaxloc); retrain with python -m jaxloc.train") from None
    except (zipfile.BadZipFile, ValueError, KeyError, EOFError, OSError, UnicodeDecodeError,
            json.JSONDecodeError) as e:
        raise JaxlocError(f"{path}: map file is truncated or corrupt ({type(e).__name__}); "
                          "retrain with python -m jaxloc.train") from None
    except Exception as e:  # msgpack errors have their own types
        raise JaxlocError(f"{path}: map file is truncated or corrupt ({type(e).__name__}); "
                          "retrain with python -m jaxloc.train") from None
    cfg = FieldConfig(**meta["field_config"])
    xyz = a["xyz_world"].astype(np.float32)
    n_f = a["features"].shape[0]
    rgb_grad = a["rgb_grad"] if len(a["rgb_grad"]) else np.zeros((n_f, 3, 3), np.float32)
    grid = build_grid(xyz[:n_f], meta["radius"], meta["k"], cell_size=meta["cell_size"])
    return NeuralMap(
        xyz_world=jnp.asarray(xyz), descriptors=jnp.asarray(desc),
        scores=jnp.asarray(a["scores"], jnp.float32), is_keypoint=jnp.asarray(a["is_keypoint"]),
        features=jnp.asarray(a["features"], jnp.float32), rgb=jnp.asarray(a["rgb"], jnp.float32),
        rgb_grad=jnp.asarray(rgb_grad, jnp.float32),
        patch=jnp.asarray(a["patch"]), patch_A=jnp.asarray(a["patch_A"], jnp.float32),
        normal=jnp.asarray(a["normal"], jnp.float32), patch_mask=jnp.asarray(a["patch_mask"]),
        patch_half=int(meta.get("patch_half", 0)),
        confidence=jnp.asarray(a["confidence"], jnp.float32), grid=grid,
        field_params=jax.tree_util.tree_map(jnp.asarray, params), field_config=cfg,
        voxel_size=float(meta["voxel_size"]), near=float(meta["near"]), far=float(meta["far"]),
        n_candidates=int(meta["n_candidates"]), extractor=str(meta["extractor"]))


def _config_dict(cfg) -> dict:
    import dataclasses

    return dataclasses.asdict(cfg)

