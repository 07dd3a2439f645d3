"""Microsoft 7-Scenes reader, with depth registered to the colour camera.

Layout (as distributed)::

    <scene>/TrainSplit.txt, TestSplit.txt     lines "sequence1", "sequence2", ...
    <scene>/seq-XX/frame-%06d.color.png       colour 640x480 (``.color.jpg`` accepted too)
    <scene>/seq-XX/frame-%06d.depth.png       uint16 millimetres; 0 and 65535 are invalid
    <scene>/seq-XX/frame-%06d.pose.txt        4x4 camera-to-world

References are the frames of the TrainSplit sequences, queries those of the TestSplit sequences;
within each sequence every ``ref_step``-th / ``query_step``-th frame is kept (defaults 10 and 10:
1000-frame sequences of 30 Hz video are highly redundant; 10 keeps ~400-700 maps frames and
~200-500 queries per scene, cf. PNeRFLoc's ``testskip``). Pass ``--ref-step 1 --query-step 1``
for the full sets.

Depth registration. The Kinect depth is *not* registered to colour: the depth camera has
f = 585, c = (320, 240), the colour camera f = 525, c = (320, 240). Each valid depth pixel is
back-projected with the depth camera, moved into the colour camera with an identity extrinsic
(the assumption of the standard DSAC* / PixLoc preprocessing, which ignores the few-cm baseline
between the two sensors), projected with the colour camera, and splatted to the nearest colour
pixel; where several land on one pixel the nearest depth wins (z-buffer). Colour pixels that no
depth pixel reaches (a ~30 px border, since the depth camera's field of view is narrower) are 0.

Poses: checked to be finite 4x4 rigid transforms; the ~1e-4 non-orthonormality of the
distributed rotations is removed with :func:`jaxloc.geometry.orthonormalize`, grossly non-rigid
matrices are rejected.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path
from typing import Optional

import numpy as np

from jaxloc.data._common import (check_depth_scale, check_intrinsics, check_step,
                                 first_image_size, read_pose_file, read_text_file,
                                 resolve_scene_dir)
from jaxloc.data.types import Frame, Scene, read_depth_png_raw, read_image_rgb
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera

COLOR_CAMERA = dict(fx=525.0, fy=525.0, cx=320.0, cy=240.0, width=640, height=480)
DEPTH_CAMERA = dict(fx=585.0, fy=585.0, cx=320.0, cy=240.0, width=640, height=480)
DEPTH_SCALE_MM = 1000.0
DEPTH_INVALID = (0, 65535)
DEFAULT_REF_STEP = 10
DEFAULT_QUERY_STEP = 10

_COLOR_RE = re.compile(r"^frame-(\d+)\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


def is_7scenes_scene(root: Path) -> bool:
    root = Path(root)
    return (root / "TrainSplit.txt").is_file() or (root / "TestSplit.txt").is_file()


def _camera(d: dict) -> Camera:
    return Camera.create(d["fx"], d["fy"], d["cx"], d["cy"], d["width"], d["height"])


def register_depth(depth_m: np.ndarray, depth_camera: Camera, color_camera: Camera) -> np.ndarray:
    """Depth map of the depth camera -> depth map (camera z, metres) of the colour camera.

    Args:
        depth_m: (Hd, Wd) float depth of the depth camera, metres, 0 = invalid.
        depth_camera, color_camera: intrinsics; the extrinsic between them is the identity.
    Returns:
        (Hc, Wc) float32 depth registered to the colour image, 0 where no depth pixel lands.

    With ``x_d = K_d^-1 (u, v, 1) z`` and ``x_c = x_d`` (identity extrinsic), the colour pixel is
    ``K_c x_c / z``, independent of z; it is rounded to the nearest pixel and the smallest valid
    z per pixel is kept (z-buffer). The pixel mapping is computed once per camera pair.
    """
    depth_m = np.asarray(depth_m)
    key = _camera_key(depth_camera) + _camera_key(color_camera)
    if depth_m.shape != (depth_camera.height, depth_camera.width):
        raise JaxlocError(f"depth map is {depth_m.shape}, expected "
                          f"{(depth_camera.height, depth_camera.width)} (the depth camera's size)")
    src, starts, targets = _pixel_mapping(key)
    z = depth_m.reshape(-1)[src].astype(np.float64)
    z[~(z > 0)] = np.inf
    out = np.zeros(color_camera.height * color_camera.width)
    if src.size:
        zmin = np.minimum.reduceat(z, starts)
        out[targets] = np.where(np.isfinite(zmin), zmin, 0.0)
    return out.reshape(color_camera.height, color_camera.width).astype(np.float32)


def _camera_key(cam: Camera) -> tuple:
    return (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), cam.width, cam.height)


@functools.lru_cache(maxsize=8)
def _pixel_mapping(key: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Depth pixels that land inside the colour image, grouped by target colour pixel.

    Returns (source flat indices sorted by target, start of each target's group, target flat
    index of each group), for ``np.minimum.reduceat``.
    """
    dfx, dfy, dcx, dcy, dw, dh, cfx, cfy, ccx, ccy, cw, ch = key
    v, u = np.mgrid[0:dh, 0:dw]
    uc = np.rint(cfx * (u.ravel() - dcx) / dfx + ccx).astype(np.int64)
    vc = np.rint(cfy * (v.ravel() - dcy) / dfy + ccy).astype(np.int64)
    inside = np.nonzero((uc >= 0) & (uc < cw) & (vc >= 0) & (vc < ch))[0]
    flat = vc[inside] * cw + uc[inside]
    order = np.argsort(flat, kind="stable")
    src, flat = inside[order], flat[order]
    starts = np.flatnonzero(np.r_[True, flat[1:] != flat[:-1]]) if flat.size else flat
    return src, starts, flat[starts] if flat.size else flat


def read_7scenes_depth(path: Path, depth_camera: Camera, color_camera: Camera) -> np.ndarray:
    """Read a 7-Scenes ``.depth.png`` (uint16 mm) and register it to the colour camera."""
    path = Path(path)
    d = read_depth_png_raw(path)
    if d.shape != (depth_camera.height, depth_camera.width):
        raise JaxlocError(f"{path}: depth map is {d.shape}, expected "
                          f"{(depth_camera.height, depth_camera.width)}")
    valid = (d != DEPTH_INVALID[0]) & (d != DEPTH_INVALID[1])
    depth_m = np.where(valid, d.astype(np.float64) / DEPTH_SCALE_MM, 0.0)
    return register_depth(depth_m, depth_camera, color_camera)


def read_split(path: Path) -> list[str]:
    """``TrainSplit.txt`` / ``TestSplit.txt`` -> sequence folder names (``seq-01``, ...)."""
    if not path.is_file():
        raise JaxlocError(f"{path}: split file not found (expected lines 'sequence1', ...)")
    seqs = []
    for lineno, line in enumerate(read_text_file(path, "split file").splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        m = re.fullmatch(r"sequence\s*(\d+)", s, re.IGNORECASE)
        if not m:
            raise JaxlocError(f"{path}:{lineno}: expected 'sequenceN', got {s!r}")
        seqs.append(f"seq-{int(m.group(1)):02d}")
    if not seqs:
        raise JaxlocError(f"{path}: lists no sequences")
    return seqs


def _sequence_frames(root: Path, seq: str, step: int, color_cam_base: Camera,
                     depth_cam: Camera, cache: dict) -> tuple[list[Frame], int]:
    folder = root / seq
    if not folder.is_dir():
        raise JaxlocError(f"{folder}: sequence folder not found (listed in the split file)")
    by_index: dict[int, Path] = {}
    for p in sorted(folder.iterdir(), key=lambda p: p.suffix.lower() != ".png"):  # .png first
        if (m := _COLOR_RE.match(p.name)):
            by_index.setdefault(int(m.group(1)), p)
    indexed = sorted(by_index.items())
    if not indexed:
        raise JaxlocError(f"{folder}: no frame-%06d.color.png (or .color.jpg) images found")
    n_pose = sum(1 for p in folder.iterdir() if p.name.endswith(".pose.txt"))
    if n_pose != len(indexed):
        raise JaxlocError(f"{folder}: {len(indexed)} colour images but {n_pose} .pose.txt files; "
                          "expected one pose per frame")
    if "camera" not in cache:
        size = first_image_size(p for _, p in indexed)
        cam, where = color_cam_base, "7-Scenes' colour intrinsics"
        if size is not None and size != (cam.width, cam.height):
            cam = cam.scaled(*size)
            where += f" (scaled to the {size[0]}x{size[1]} images of {folder})"
        cache["camera"] = check_intrinsics(cam, where)
    camera = cache["camera"]
    frames = []
    for i, img in indexed[::step]:
        stem = folder / f"frame-{i:06d}"
        pose = read_pose_file(Path(f"{stem}.pose.txt"))
        dpath = Path(f"{stem}.depth.png")
        if not dpath.is_file():
            raise JaxlocError(f"{dpath}: depth file not found")
        frames.append(Frame(
            name=img.relative_to(root).as_posix(), camera=camera, T_world_cam=pose,
            load_rgb=functools.partial(read_image_rgb, img),
            load_depth=functools.partial(read_7scenes_depth, dpath, depth_cam, camera)))
    return frames, len(indexed)


def load_7scenes(data_dir=None, scene: Optional[str] = None, ref_step: Optional[int] = None,
                 query_step: Optional[int] = None) -> Scene:
    """Read a 7-Scenes scene from ``--data-dir D [--scene S]`` (D may be the scene folder)."""
    root = resolve_scene_dir("7scenes", data_dir, scene, is_7scenes_scene,
                             "TrainSplit.txt / TestSplit.txt and seq-XX/ folders")
    ref_step = check_step("ref_step", ref_step, DEFAULT_REF_STEP)
    query_step = check_step("query_step", query_step, DEFAULT_QUERY_STEP)
    train = read_split(root / "TrainSplit.txt")
    test = read_split(root / "TestSplit.txt")
    depth_cam = _camera(DEPTH_CAMERA)
    cache: dict = {}
    refs, queries, n_ref, n_query = [], [], 0, 0
    for seq in train:
        f, n = _sequence_frames(root, seq, ref_step, _camera(COLOR_CAMERA), depth_cam, cache)
        refs += f
        n_ref += n
    for seq in test:
        f, n = _sequence_frames(root, seq, query_step, _camera(COLOR_CAMERA), depth_cam, cache)
        queries += f
        n_query += n
    check_depth_scale(refs[0], "7-Scenes depth PNGs must be uint16 millimetres")
    cam = cache["camera"]
    metadata = {
        "dataset": "7scenes", "layout": "microsoft",
        "depth_source": "kinect depth registered to colour (depth f=585 -> colour f=525, "
                        "identity extrinsic, z-buffered nearest-pixel splat)",
        "has_depth": True, "ref_step": ref_step, "query_step": query_step,
        "train_sequences": train, "test_sequences": test,
        "num_references": len(refs), "num_queries": len(queries),
        "num_reference_frames_total": n_ref, "num_query_frames_total": n_query,
        "image_size": [cam.width, cam.height],
    }
    return Scene(name=root.name, root=root, references=tuple(refs), queries=tuple(queries),
                 metadata=metadata).validate()
