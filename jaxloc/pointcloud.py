"""The neural point cloud (Sec. 3.1): back-projected reference depth plus reference keypoints.

Host-side numpy, run once per map. The cloud is the union of

* **dense points**: every ``pixel_stride``-th depth pixel of every reference frame, back-projected
  (``x_world = T_world_cam @ z K^-1 [u, v, 1]``) and voxel-downsampled (one point per occupied
  voxel, the one closest to the voxel centre); their descriptor is
  ``extractor.describe`` at the point's pixel in its source frame (the paper's f_i = F_k[p_i]);
* **keypoint points**: the ``extractor.detect`` keypoints of each reference frame with valid depth,
  back-projected, with their detected descriptors (what query keypoints match best).

``is_keypoint`` flags the second kind. Every point keeps its source frame and pixel.
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from jaxloc.configs import PointCloudConfig
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera


@dataclasses.dataclass(frozen=True)
class PointCloud:
    """P points; all arrays numpy.

    Attributes:
        xyz_world: (P, 3) float32 positions.
        descriptors: (P, D) float32 scene-agnostic descriptors, L2-normalised rows.
        rgb: (P, 3) float32 colour in [0, 1] at the source pixel.
        patch: (P, 2h+1, 2h+1, 3) uint8 source-image pixels around ``uv_source`` (h =
            ``patch_half``; all zero for keypoint points).
        patch_A: (P, 2, 3) float32 d(u, v)/d x_world of the source camera at the point, so
            that a sample x reads the patch at ``(h, h) + patch_A @ (x - p)`` (a point-local
            affine texture map; :func:`extract_patches`, read by
            :func:`jaxloc.field.point_colours`).
        patch_mask: (P, ceil(n^2 / 32)) uint32 bits: which texels of the patch lie on the
            point's own surface (:func:`extract_patches`); the field neither colours from nor
            covers with the others, so edges stay where the source image saw them.
        normal: (P, 3) float32 unit surface normal at the point (world, facing its source
            camera), plane fit of the same-surface depth pixels around it (:func:`fit_normals`);
            the field reads a point's patch where the ray crosses the point's tangent plane.
        source: (P,) int32 index of the source frame (in the frame list the cloud was built from).
        uv_source: (P, 2) float32 pixel of the point in its source frame.
        is_keypoint: (P,) bool, True for back-projected detected keypoints.
        voxel_size: the voxel edge (m) actually used (may exceed the configured one).
    """

    xyz_world: np.ndarray
    descriptors: np.ndarray
    rgb: np.ndarray
    patch: np.ndarray
    patch_A: np.ndarray
    patch_mask: np.ndarray
    normal: np.ndarray
    source: np.ndarray
    uv_source: np.ndarray
    is_keypoint: np.ndarray
    voxel_size: float

    @property
    def num_points(self) -> int:
        return int(self.xyz_world.shape[0])

    def save(self, path) -> None:
        np.savez(path, **{f.name: np.asarray(getattr(self, f.name))
                          for f in dataclasses.fields(self)})

    @staticmethod
    def load(path) -> "PointCloud":
        """Read a cloud written by :meth:`save` (arrays it no longer has, such as the colour
        gradients of older caches, are ignored)."""
        try:
            with np.load(path) as z:
                kw = {f.name: z[f.name] for f in dataclasses.fields(PointCloud)}
        except Exception as e:  # truncated / corrupt cache
            raise JaxlocError(f"{path}: cannot read point cloud cache ({type(e).__name__}); "
                              "delete it to rebuild") from None
        kw["voxel_size"] = float(kw["voxel_size"])
        return PointCloud(**kw)


def depth_edges(depth: np.ndarray, rel_tol: float, radius: int = 1) -> np.ndarray:
    """(H, W) bool: the valid pixels within ``radius`` pixels (a square window) of a depth
    discontinuity, i.e. with a neighbour whose depth differs by more than ``rel_tol`` times
    their own, or a neighbour without depth (0 or non-finite).

    A depth sensor interpolates across a discontinuity: the pixels there ("flying pixels")
    lie between the two surfaces, in free space, and a structured-light sensor's edge is also
    shifted by a few pixels against the colour image, so a point back-projected there carries
    the colour of the other surface. Invalid pixels are never flagged (they are dropped
    anyway); ``radius`` 0 flags nothing.
    """
    z = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float64)
    H, W = z.shape
    pad = np.pad(z, radius, mode="edge")
    edge = np.zeros((H, W), bool)
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            if du or dv:
                zn = pad[radius + dv:radius + dv + H, radius + du:radius + du + W]
                edge |= (zn <= 0) | (np.abs(zn - z) > rel_tol * z)
    return edge & (z > 0)


def backproject(camera: Camera, T_world_cam: np.ndarray, depth: np.ndarray, stride: int = 1,
                max_depth: float = np.inf, edge_rel: float = 0.0, edge_px: int = 1
                ) -> tuple[np.ndarray, np.ndarray]:
    """Back-project every ``stride``-th valid depth pixel, without those on depth edges
    (:func:`depth_edges` with ``edge_rel``, ``edge_px``; ``edge_rel`` 0 keeps them).

    Args:
        depth: (H, W) camera z in metres, 0 (or <= 0, non-finite, > max_depth) = invalid.
    Returns:
        xyz_world (M, 3) float32, uv_pixels (M, 2) float32 of the valid pixels.
    """
    H, W = depth.shape
    v, u = np.mgrid[0:H:stride, 0:W:stride]
    z = depth[v, u]
    ok = np.isfinite(z) & (z > 0) & (z <= max_depth)
    if edge_rel > 0 and edge_px > 0:
        ok &= ~depth_edges(depth, edge_rel, edge_px)[v, u]
    u, v, z = u[ok].astype(np.float32), v[ok].astype(np.float32), z[ok].astype(np.float32)
    return _unproject_world(camera, T_world_cam, np.stack([u, v], -1), z), np.stack([u, v], -1)


def uncovered(camera: Camera, T_world_cam: np.ndarray, uv: np.ndarray, z: np.ndarray,
              xyz_world: np.ndarray, rel_tol: float, cell_px: int = 8) -> np.ndarray:
    """(M,) bool: which of a frame's depth pixels (``uv`` (M, 2), camera z ``z`` (M,)) no
    earlier point ``xyz_world`` (N, 3) already covers: a point covers a pixel when it projects
    into the same ``cell_px`` cell or one of its 8 neighbours, at a depth within ``rel_tol z``.

    Real recordings' reference poses disagree by centimetres: the same surface back-projected
    from two frames lands in two layers of voxels, which the field renders as ghosts and
    blur. Keeping only the pixels no earlier frame covers takes each surface from one frame."""
    if len(xyz_world) == 0 or len(uv) == 0:
        return np.ones(len(uv), bool)
    T_cw = np.linalg.inv(np.asarray(T_world_cam, np.float64))
    pc = xyz_world.astype(np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
    zc = pc[:, 2]
    front = zc > 1e-3
    pc, zc = pc[front], zc[front]
    W, H = int(camera.width), int(camera.height)
    cu = np.floor((float(camera.fx) * pc[:, 0] / zc + float(camera.cx)) / cell_px).astype(np.int64)
    cv = np.floor((float(camera.fy) * pc[:, 1] / zc + float(camera.cy)) / cell_px).astype(np.int64)
    gw, gh = -(-W // cell_px), -(-H // cell_px)
    inside = (cu >= 0) & (cu < gw) & (cv >= 0) & (cv < gh)
    covered = np.zeros(len(uv), bool)
    pu = (uv[:, 0] // cell_px).astype(np.int64)
    pv = (uv[:, 1] // cell_px).astype(np.int64)
    # per cell the depth range of the earlier points (min and max: a pixel is covered when
    # some earlier point in the 3x3 cells lies within the tolerance of its depth)
    lo = np.full((gh + 2, gw + 2), np.inf)
    hi = np.full((gh + 2, gw + 2), -np.inf)
    np.minimum.at(lo, (cv[inside] + 1, cu[inside] + 1), zc[inside])
    np.maximum.at(hi, (cv[inside] + 1, cu[inside] + 1), zc[inside])
    tol = rel_tol * z
    for dv in (-1, 0, 1):
        for du in (-1, 0, 1):
            a, b = lo[pv + 1 + dv, pu + 1 + du], hi[pv + 1 + dv, pu + 1 + du]
            covered |= (a <= z + tol) & (b >= z - tol)
    return ~covered


def _unproject_world(camera: Camera, T_world_cam, uv, z) -> np.ndarray:
    x = (uv[:, 0] - float(camera.cx)) / float(camera.fx) * z
    y = (uv[:, 1] - float(camera.cy)) / float(camera.fy) * z
    xyz_cam = np.stack([x, y, z], -1).astype(np.float64)
    T = np.asarray(T_world_cam, np.float64)
    return (xyz_cam @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def voxel_downsample(xyz: np.ndarray, voxel_size: float) -> np.ndarray:
    """Indices (sorted) of one point per occupied voxel: the point closest to the voxel centre.

    Voxels are the cells ``floor(xyz / voxel_size)``.
    """
    if xyz.shape[0] == 0:
        return np.zeros(0, np.int64)
    qa = np.floor(xyz / voxel_size).astype(np.int64)
    d2 = np.sum((xyz - (qa + 0.5) * voxel_size) ** 2, -1)
    q = qa - qa.min(0)
    dims = q.max(0) + 1
    key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
    order = np.lexsort((d2, key))
    first = np.ones(order.size, bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    return np.sort(order[first])


_DOWNSAMPLE_CHUNK = 4_000_000  # rows per step of voxel_downsample_chunked


def voxel_downsample_chunked(xyz: np.ndarray, voxel_size: float,
                             chunk: int = _DOWNSAMPLE_CHUNK) -> np.ndarray:
    """:func:`voxel_downsample` (the same indices, bit for bit) holding int64 work arrays of
    ``chunk`` rows instead of all rows, for the hundreds of millions of back-projected pixels
    of a building-sized map.

    Two passes over row chunks: the bounds of the voxel coordinates (for the same key packing),
    then each chunk's own winner per voxel (closest to the voxel centre, lowest row on ties);
    the winners of all chunks are reduced by the same rule. The closest point of a voxel is the
    closest among the chunks' winners, and a chunk's winner on a tie is its lowest row, so the
    result equals the one-pass sort.
    """
    n = xyz.shape[0]
    if n <= chunk:
        return voxel_downsample(xyz, voxel_size)
    starts = range(0, n, chunk)
    lo = np.min([np.floor(xyz[s:s + chunk] / voxel_size).min(0) for s in starts], 0)
    hi = np.max([np.floor(xyz[s:s + chunk] / voxel_size).max(0) for s in starts], 0)
    lo = lo.astype(np.int64)
    dims = hi.astype(np.int64) - lo + 1
    keys, d2s, rows = [], [], []
    for s in starts:
        part = xyz[s:s + chunk]
        qa = np.floor(part / voxel_size).astype(np.int64)
        d2 = np.sum((part - (qa + 0.5) * voxel_size) ** 2, -1)
        q = qa - lo
        key = (q[:, 0] * dims[1] + q[:, 1]) * dims[2] + q[:, 2]
        win = _first_per_key(key, d2)
        keys.append(key[win])
        d2s.append(d2[win])
        rows.append(win + s)
    key, d2, row = (np.concatenate(a) for a in (keys, d2s, rows))
    return np.sort(row[_first_per_key(key, d2)])   # rows ascend: ties keep the lowest row


def _first_per_key(key: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Positions of the smallest ``d2`` of each distinct ``key`` (lowest position on ties)."""
    order = np.lexsort((d2, key))
    first = np.ones(order.size, bool)
    first[1:] = key[order[1:]] != key[order[:-1]]
    return order[first]


def sample_bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(H, W, C) image at (M, 2) sub-pixel positions (clamped at the border) -> (M, C)."""
    H, W = img.shape[:2]
    u = np.clip(uv[:, 0], 0, W - 1)
    v = np.clip(uv[:, 1], 0, H - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), W - 2 if W > 1 else 0)
    v0 = np.minimum(np.floor(v).astype(np.int64), H - 2 if H > 1 else 0)
    du, dv = (u - u0)[:, None], (v - v0)[:, None]
    u1, v1 = np.minimum(u0 + 1, W - 1), np.minimum(v0 + 1, H - 1)
    im = img.reshape(H, W, -1)
    out = (im[v0, u0] * (1 - du) * (1 - dv) + im[v0, u1] * du * (1 - dv)
           + im[v1, u0] * (1 - du) * dv + im[v1, u1] * du * dv)
    return out.astype(np.float32)


def keypoint_depth(depth: np.ndarray, uv: np.ndarray, rel_tol: float = 0.05) -> np.ndarray:
    """Depth z at keypoints (nearest pixel); 0 where invalid or on a depth edge (the 4
    neighbouring pixels disagree by more than ``rel_tol``)."""
    H, W = depth.shape
    ui = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, W - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, H - 1)
    z = depth[vi, ui].astype(np.float32)
    for du, dv in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        zn = depth[np.clip(vi + dv, 0, H - 1), np.clip(ui + du, 0, W - 1)]
        z = np.where(np.abs(zn - z) > rel_tol * np.maximum(z, 1e-6), 0.0, z)
    return np.where(np.isfinite(z) & (z > 0), z, 0.0).astype(np.float32)


_NEIGHBOURHOOD_HALF = 2  # normals are fitted on a (2 * 2 + 1)^2 pixel grid around the point
_SAME_SURFACE = 0.05     # pixels whose depth differs by > 5 % are another surface


def _surface_neighbourhood(depth: np.ndarray, camera: Camera, uv: np.ndarray, voxel_size: float
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 5x5 pixel grid around each pixel (spacing ~ a quarter voxel's footprint) and which
    of its pixels lie on the same surface (valid depth within 5 %).

    Returns (ui, vi) (M,) centre pixels, ok (M, 25) bool and the grid pixels' camera-frame
    back-projections xj (M, 25, 3).
    """
    H, W = depth.shape
    fx, fy, cx, cy = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
    ui = np.clip(np.round(uv[:, 0]).astype(np.int64), 0, W - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(np.int64), 0, H - 1)
    zi = depth[vi, ui].astype(np.float64)
    zi = np.where(zi > 0, zi, 1.0)
    step = np.clip(np.round(0.25 * voxel_size * fx / zi), 1, 8).astype(np.int64)
    offs = np.arange(-_NEIGHBOURHOOD_HALF, _NEIGHBOURHOOD_HALF + 1)
    du, dv = [a.ravel() for a in np.meshgrid(offs, offs)]
    uj = np.clip(ui[:, None] + du[None] * step[:, None], 0, W - 1)
    vj = np.clip(vi[:, None] + dv[None] * step[:, None], 0, H - 1)
    zj = depth[vj, uj].astype(np.float64)
    ok = (zj > 0) & (np.abs(zj - zi[:, None]) <= _SAME_SURFACE * zi[:, None])
    xj = np.stack([(uj - cx) / fx * zj, (vj - cy) / fy * zj, zj], -1)
    return ui, vi, ok, xj


def fit_normals(depth: np.ndarray, camera: Camera, T_world_cam: np.ndarray, uv: np.ndarray,
                voxel_size: float) -> np.ndarray:
    """(M, 3) unit world normals at the pixels ``uv``: smallest principal axis of the
    back-projected same-surface pixels of the 5x5 grid (spacing ~ a quarter voxel's footprint)
    around each pixel, oriented towards the camera; the reversed viewing ray where fewer than 3
    such pixels exist (depth edges)."""
    ui, vi, ok, xj = _surface_neighbourhood(depth, camera, uv, voxel_size)
    fx, fy, cx, cy = (float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy))
    w = ok.astype(np.float64)
    mean = np.einsum("mj,mja->ma", w, xj) / np.maximum(w.sum(1), 1.0)[:, None]
    rel = xj - mean[:, None]
    cov = np.einsum("mj,mja,mjb->mab", w, rel, rel)
    n_cam = np.linalg.eigh(cov)[1][:, :, 0]                                # smallest eigenvalue
    ray = np.stack([(ui - cx) / fx, (vi - cy) / fy, np.ones(len(ui))], -1)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    n_cam = np.where(np.sum(n_cam * ray, -1, keepdims=True) > 0, -n_cam, n_cam)
    n_cam = np.where((w.sum(1) < 3)[:, None], -ray, n_cam)
    R = np.asarray(T_world_cam, np.float64)[:3, :3]
    n = n_cam @ R.T
    return (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)


def extract_patches(rgb: np.ndarray, camera: Camera, T_world_cam: np.ndarray, uv: np.ndarray,
                    xyz_world: np.ndarray, half: int, depth: np.ndarray | None = None,
                    normal: np.ndarray | None = None, span: float = 0.0
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(M, 2h+1, 2h+1, 3) uint8 texels around ``uv`` (bilinear, clamped at the border), the
    (M, 2, 3) Jacobian d(patch texel)/d x_world of the pinhole projection at ``xyz_world``
    (d(u, v)/d x_world divided by the texel spacing), and the
    (M, ceil(n^2 / 32)) uint32 bit mask of the texels on the point's own surface (bit
    ``row * n + col``: the depth at the texel's nearest pixel is valid and within 5 % of the
    point's tangent plane there (world ``normal``; of the point's own depth without one); all
    set when ``depth`` is None) -- where a patch crosses an object's edge, the texels beyond it
    belong to another surface.

    Texels are one pixel apart, or, where the patch would span less than ``span`` metres
    (fronto-parallel, at the point's depth z), ``span f / (2h z)`` pixels apart (f the mean
    focal length): a near point's patch then still covers the surface up to the next point
    (``span`` = the voxel size), instead of leaving gaps that no patch colours."""
    T_cw = np.linalg.inv(np.asarray(T_world_cam, np.float64))
    pc = xyz_world.astype(np.float64) @ T_cw[:3, :3].T + T_cw[:3, 3]
    z = np.maximum(pc[:, 2], 1e-6)
    fx, fy = float(camera.fx), float(camera.fy)
    texel = np.ones(len(uv))
    if span > 0 and half > 0:
        texel = np.maximum(1.0, span * 0.5 * (fx + fy) / (2 * half * z))
    offs = np.arange(-half, half + 1, dtype=np.float32)
    dv, du = np.meshgrid(offs, offs, indexing="ij")
    q = uv[:, None, None, :] + (texel[:, None, None, None] * np.stack([du, dv], -1)[None]
                                ).astype(np.float32)                    # (M, n, n, 2)
    n = 2 * half + 1
    cols = sample_bilinear(rgb, q.reshape(-1, 2)).reshape(len(uv), n, n, 3)
    patch = np.clip(np.rint(cols * 255), 0, 255).astype(np.uint8)
    J = np.zeros((len(uv), 2, 3))
    J[:, 0, 0], J[:, 0, 2] = fx / z, -fx * pc[:, 0] / z**2
    J[:, 1, 1], J[:, 1, 2] = fy / z, -fy * pc[:, 1] / z**2
    same = np.ones((len(uv), n * n), bool)
    if depth is not None:
        H, W = depth.shape
        qi = np.rint(q.reshape(len(uv), n * n, 2)).astype(np.int64)
        zt = depth[np.clip(qi[..., 1], 0, H - 1), np.clip(qi[..., 0], 0, W - 1)]
        inside = (qi[..., 0] >= 0) & (qi[..., 0] < W) & (qi[..., 1] >= 0) & (qi[..., 1] < H)
        z_ref = np.broadcast_to(z[:, None], zt.shape)
        if normal is not None:  # depth of the tangent plane along each texel's ray
            n_cam = normal.astype(np.float64) @ T_cw[:3, :3].T
            ray = np.stack([(qi[..., 0] - float(camera.cx)) / fx,
                            (qi[..., 1] - float(camera.cy)) / fy, np.ones(zt.shape)], -1)
            den = np.einsum("mc,mjc->mj", n_cam, ray)
            z_pl = np.sum(n_cam * pc, -1)[:, None] / np.where(np.abs(den) > 1e-6, den, 1e-6)
            z_ref = np.where((z_pl > 0) & (z_pl < 2 * z[:, None]), z_pl, z_ref)
        same = inside & (zt > 0) & (np.abs(zt - z_ref) <= _SAME_SURFACE * z[:, None])
    return patch, (J @ T_cw[:3, :3] / texel[:, None, None]).astype(np.float32), pack_bits(same)


def pack_bits(bits: np.ndarray) -> np.ndarray:
    """(M, B) bool -> (M, ceil(B / 32)) uint32, bit j of row m in word j // 32, bit j % 32."""
    m, b = bits.shape
    n_words = max(1, -(-b // 32))
    padded = np.zeros((m, n_words * 32), np.uint64)
    padded[:, :b] = bits
    weights = (np.uint64(1) << np.arange(32, dtype=np.uint64))
    words = (padded.reshape(m, n_words, 32) * weights).sum(-1)
    return words.astype(np.uint32)


def build_point_cloud(rgbs: Sequence[np.ndarray], depths: Sequence[np.ndarray],
                      cameras: Sequence[Camera], T_world_cams: Sequence[np.ndarray],
                      extractor, config: PointCloudConfig, keypoints=None,
                      progress=None) -> PointCloud:
    """Build the cloud from in-memory reference frames.

    Args:
        rgbs: per frame (H, W, 3) float32 in [0, 1] (or uint8).
        depths: per frame (H, W) float32 camera z (m), 0 = invalid.
        keypoints: optional per-frame :class:`~jaxloc.features.Keypoints` already detected
            (``config.keypoints_per_frame`` of them); detected here when None.
    """
    n = len(rgbs)
    dense_xyz, dense_uv, dense_src = [], [], []
    kept_voxels = np.zeros((0, 3), np.float32)  # one earlier point per voxel (coverage test)
    for k in range(n):
        xyz, uv = backproject(cameras[k], T_world_cams[k], depths[k], config.pixel_stride,
                              config.max_depth, config.depth_edge_rel, config.depth_edge_px)
        if config.cover_rel_tol > 0:
            zk = depths[k][uv[:, 1].astype(np.int64), uv[:, 0].astype(np.int64)]
            new = uncovered(cameras[k], T_world_cams[k], uv, zk, kept_voxels,
                            config.cover_rel_tol)
            xyz, uv = xyz[new], uv[new]
            if len(xyz):
                both = np.concatenate([kept_voxels, xyz])
                kept_voxels = both[voxel_downsample(both, float(config.voxel_size))]
        dense_xyz.append(xyz)
        dense_uv.append(uv)
        dense_src.append(np.full(len(xyz), k, np.int32))
    xyz = np.concatenate(dense_xyz) if n else np.zeros((0, 3), np.float32)
    if xyz.shape[0] == 0:
        raise JaxlocError(f"pointcloud: no valid depth in {n} reference frame(s) (all depth is 0, "
                          "non-finite or beyond max_depth); check the depth files / depth scale")
    uv = np.concatenate(dense_uv)
    src = np.concatenate(dense_src)
    voxel = float(config.voxel_size)
    keep = voxel_downsample_chunked(xyz, voxel)
    while keep.size > config.max_dense_points:
        voxel *= 1.25
        keep = voxel_downsample_chunked(xyz, voxel)
    xyz, uv, src = xyz[keep], uv[keep], src[keep]

    rgb = np.zeros((len(xyz), 3), np.float32)
    h = int(config.patch_half)
    patch = np.zeros((len(xyz), 2 * h + 1, 2 * h + 1, 3), np.uint8)
    patch_A = np.zeros((len(xyz), 2, 3), np.float32)
    normal = np.zeros((len(xyz), 3), np.float32)
    patch_mask = np.zeros((len(xyz), max(1, -(-(2 * h + 1) ** 2 // 32))), np.uint32)
    parts_desc = [None] * n
    kp_xyz, kp_desc, kp_rgb, kp_uv, kp_src = [], [], [], [], []
    for k in range(n):
        img = _as_float(rgbs[k])
        sel = np.nonzero(src == k)[0]
        if sel.size:
            parts_desc[k] = (sel, np.asarray(extractor.describe(img, uv[sel]), np.float32))
            rgb[sel] = sample_bilinear(img, uv[sel])
            normal[sel] = fit_normals(depths[k], cameras[k], T_world_cams[k], uv[sel], voxel)
            patch[sel], patch_A[sel], patch_mask[sel] = extract_patches(
                img, cameras[k], T_world_cams[k], uv[sel], xyz[sel], h, depths[k], normal[sel],
                span=config.patch_span_voxels * voxel)
        if config.keypoints_per_frame > 0:
            kps = keypoints[k] if keypoints is not None else extractor.detect(
                img, config.keypoints_per_frame)
            if len(kps.uv):
                z = keypoint_depth(depths[k], kps.uv)
                ok = (z > 0) & (z <= config.max_depth)
                if ok.any():
                    kp_xyz.append(_unproject_world(cameras[k], T_world_cams[k], kps.uv[ok], z[ok]))
                    kp_desc.append(np.asarray(kps.descriptors[ok], np.float32))
                    kp_rgb.append(sample_bilinear(img, kps.uv[ok]))
                    kp_uv.append(kps.uv[ok].astype(np.float32))
                    kp_src.append(np.full(int(ok.sum()), k, np.int32))
        if progress is not None:
            progress(k + 1, n)
    dim = next((d.shape[1] for p in parts_desc if p is not None for d in [p[1]]), None)
    if dim is None:
        dim = int(getattr(extractor, "dim"))
    desc = np.zeros((len(xyz), dim), np.float32)
    for p in parts_desc:
        if p is not None:
            desc[p[0]] = p[1]
    is_kp = np.zeros(len(xyz), bool)
    if kp_xyz:
        xyz = np.concatenate([xyz] + kp_xyz)
        desc = np.concatenate([desc] + kp_desc)
        rgb = np.concatenate([rgb] + kp_rgb)
        n_kp = len(xyz) - len(patch)
        patch = np.concatenate([patch, np.zeros((n_kp,) + patch.shape[1:], np.uint8)])
        patch_A = np.concatenate([patch_A, np.zeros((n_kp, 2, 3), np.float32)])
        normal = np.concatenate([normal, np.zeros((n_kp, 3), np.float32)])
        patch_mask = np.concatenate([patch_mask, np.zeros((n_kp,) + patch_mask.shape[1:],
                                                          np.uint32)])
        uv = np.concatenate([uv] + kp_uv)
        src = np.concatenate([src] + kp_src)
        is_kp = np.concatenate([is_kp, np.ones(len(xyz) - len(is_kp), bool)])
    return PointCloud(xyz_world=xyz.astype(np.float32), descriptors=desc,
                      rgb=np.clip(rgb, 0, 1).astype(np.float32), patch=patch, patch_A=patch_A,
                      patch_mask=patch_mask, normal=normal, source=src.astype(np.int32),
                      uv_source=uv.astype(np.float32), is_keypoint=is_kp, voxel_size=voxel)


def _as_float(img: np.ndarray) -> np.ndarray:
    return img.astype(np.float32) / 255.0 if img.dtype == np.uint8 else img.astype(np.float32)
