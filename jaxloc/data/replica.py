"""Replica reader: the NICE-SLAM/iMAP sequence layout and PNeRFLoc's own export.

Layout ``nice-slam`` (detected by ``results/`` + ``traj.txt``)::

    <scene>/results/frame%06d.jpg      colour (``.png`` accepted too)
    <scene>/results/depth%06d.png      uint16 depth, metres x png_depth_scale (6553.5)
    <scene>/traj.txt                   one row-major 4x4 camera-to-world per line, line i = frame i
    <scene>/cam_params.txt             optional intrinsics (see below)
    <scene>/query/results/..., <scene>/query/traj.txt   queries, same layout (optional;
                                       query/cam_params.txt, if present, applies to them)

Every frame of ``results/`` is a reference (every ``ref_step``-th, default 1); every
``query_step``-th frame of ``query/`` (default 1) is a query. Without ``query/`` the scene has no
queries (enough for training a map).

Layout ``pnerfloc-export`` (detected by ``exported/color`` + ``exported/pose``; the scene folder
may also be the ``exported`` folder itself)::

    exported/color/N.jpg, exported/depth/N.png (uint16, metres x 6553.5, PNeRFLoc's
    ``depth_scale`` for Replica), exported/pose/N.txt (4x4 camera-to-world),
    exported/intrinsic/intrinsic_color.txt (4x4 or 3x3 K at the colour image size)

Ids < 2000 are references (every ``ref_step``-th of the sorted ids, default 10, as PNeRFLoc's
``skip=10``), ids >= 2000 queries (every ``query_step``-th, default 1).

Intrinsics. Default: Replica's 1200x680, fx = fy = 600, c = (599.5, 339.5). A ``cam_params.txt``
in the scene folder overrides them; its format is one ``key value`` pair per line, where the
separator may be whitespace, ``:`` or ``=``; keys are case-insensitive; ``#`` starts a comment;
unknown keys are ignored. Keys: ``H`` (or ``height``), ``W`` (``width``), ``fx``, ``fy``, ``cx``,
``cy`` (all six required when the file exists) and optionally ``png_depth_scale`` (or
``depth_scale``). If the images on disk have another size than ``W`` x ``H``, the camera is
scaled to the image size with :meth:`Camera.scaled`.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path
from typing import Optional

import numpy as np

from jaxloc.data._common import (check_depth_scale, check_intrinsics, check_step,
                                 first_image_size, read_depth_png_sized, read_pose_file,
                                 read_text_file, read_traj_file, require_file, resolve_scene_dir)
from jaxloc.data.types import Frame, Scene, read_image_rgb
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera

REPLICA_CAMERA = dict(width=1200, height=680, fx=600.0, fy=600.0, cx=599.5, cy=339.5)
PNG_DEPTH_SCALE = 6553.5
EXPORT_QUERY_START = 2000  # PNeRFLoc's train_end: ids below are references, ids from it queries
DEFAULT_STEPS = {"nice-slam": (1, 1), "pnerfloc-export": (10, 1)}

_KEY_ALIASES = {"h": "H", "height": "H", "w": "W", "width": "W", "fx": "fx", "fy": "fy",
                "cx": "cx", "cy": "cy", "png_depth_scale": "png_depth_scale",
                "depth_scale": "png_depth_scale"}
_FRAME_RE = re.compile(r"^frame(\d+)\.(jpg|jpeg|png)$", re.IGNORECASE)


def _export_dir(root: Path) -> Optional[Path]:
    for cand in (root / "exported", root):
        if (cand / "color").is_dir() and (cand / "pose").is_dir():
            return cand
    return None


def detect_layout(root: Path) -> Optional[str]:
    """``"nice-slam"``, ``"pnerfloc-export"`` or ``None`` for a folder that is neither."""
    root = Path(root)
    if (root / "results").is_dir() and (root / "traj.txt").is_file():
        return "nice-slam"
    if _export_dir(root) is not None:
        return "pnerfloc-export"
    return None


def is_replica_scene(root: Path) -> bool:
    return detect_layout(root) is not None


def read_cam_params(path: Path) -> dict:
    """Parse ``cam_params.txt`` (format in the module docstring) -> dict with H, W, fx, fy, cx,
    cy and, when present, png_depth_scale."""
    out: dict = {}
    for lineno, raw in enumerate(read_text_file(path, "cam_params.txt").splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = re.split(r"\s*[:=]\s*|\s+", line, maxsplit=1)
        if len(parts) != 2 or not parts[1].strip():
            raise JaxlocError(f"{path}:{lineno}: expected 'key value' (or 'key: value'), "
                              f"got {raw.strip()!r}")
        key = _KEY_ALIASES.get(parts[0].strip().lower())
        if key is None:
            continue
        value = parts[1].split()[0]
        m = re.fullmatch(r"[A-Za-z_][\w.]*\((.*)\)", value)  # e.g. np.float64(300.0)
        try:
            out[key] = float(m.group(1) if m else value)
        except ValueError:
            raise JaxlocError(f"{path}:{lineno}: value of {parts[0]!r} is not a number: "
                              f"{parts[1]!r}") from None
    missing = [k for k in ("H", "W", "fx", "fy", "cx", "cy") if k not in out]
    if missing:
        raise JaxlocError(f"{path}: missing {', '.join(missing)}; expected lines 'H 680', "
                          "'W 1200', 'fx 600', 'fy 600', 'cx 599.5', 'cy 339.5' "
                          "[, 'png_depth_scale 6553.5']")
    bad = [k for k, v in out.items() if not np.isfinite(v)]
    if bad:
        raise JaxlocError(f"{path}: {', '.join(bad)} not finite; fix the value(s)")
    if not (out["H"] >= 1 and out["W"] >= 1 and out["H"] == int(out["H"])
            and out["W"] == int(out["W"])):
        raise JaxlocError(f"{path}: H and W must be positive whole numbers (got H {out['H']:g}, "
                          f"W {out['W']:g})")
    if out["fx"] <= 0 or out["fy"] <= 0:
        raise JaxlocError(f"{path}: fx and fy must be positive (got {out['fx']:g}, "
                          f"{out['fy']:g})")
    if out.get("png_depth_scale", 1.0) <= 0:
        raise JaxlocError(f"{path}: png_depth_scale must be positive")
    return out


def _camera_for(base: Camera, images: list[Path], where: str) -> Camera:
    """``base`` scaled to the size of the first readable image of ``images`` (``base`` itself
    when none reads: each frame then fails on its own), checked for plausibility."""
    size = first_image_size(images)
    if size is not None and size != (base.width, base.height):
        base = base.scaled(*size)
        where = f"{where} (scaled to the {size[0]}x{size[1]} images)"
    return check_intrinsics(base, where)


def _nice_slam_frames(folder: Path, root: Path, camera_base: Camera, intr_where: str,
                      depth_scale: float, step: int,
                      with_depth: bool) -> tuple[list[Frame], int]:
    """Frames of one ``results/`` + ``traj.txt`` pair, subsampled; also the total count."""
    results = folder / "results"
    if not results.is_dir():
        raise JaxlocError(f"{results}: folder not found (expected results/frame%06d.jpg)")
    by_index: dict[int, Path] = {}
    for p in sorted(results.iterdir(), key=lambda p: p.suffix.lower() == ".png"):  # .jpg first
        m = _FRAME_RE.match(p.name)
        if m:
            by_index.setdefault(int(m.group(1)), p)
    indexed = sorted(by_index.items())
    if not indexed:
        raise JaxlocError(f"{results}: no frame%06d.jpg images found")
    poses = read_traj_file(folder / "traj.txt")
    if len(poses) != len(indexed):
        raise JaxlocError(f"{folder / 'traj.txt'}: has {len(poses)} poses but {results} has "
                          f"{len(indexed)} frame images; expected one pose line per frame")
    ids = [i for i, _ in indexed]
    if ids != list(range(len(ids))):
        raise JaxlocError(f"{results}: frame numbers are not 0..{len(ids) - 1} (first gap after "
                          f"frame {next(a for a, b in zip(ids, range(len(ids))) if a != b)}); "
                          "traj.txt line i must be frame i")
    camera = _camera_for(camera_base, [p for _, p in indexed], intr_where)
    frames = []
    for i, img in indexed[::step]:
        load_depth = None
        if with_depth:
            dpath = require_file(results / f"depth{i:06d}.png", "depth image")
            load_depth = functools.partial(read_depth_png_sized, dpath, depth_scale,
                                           camera.height, camera.width)
        frames.append(Frame(name=img.relative_to(root).as_posix(), camera=camera,
                            T_world_cam=poses[i], load_rgb=functools.partial(read_image_rgb, img),
                            load_depth=load_depth))
    return frames, len(indexed)


def _read_intrinsic_matrix(path: Path) -> np.ndarray:
    text = read_text_file(path, "intrinsics file (4x4 or 3x3 K)")
    try:
        K = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise JaxlocError(f"{path}: not numeric; expected a 4x4 or 3x3 intrinsic matrix") from None
    if K.size not in (9, 16):
        raise JaxlocError(f"{path}: has {K.size} numbers, expected 16 (4x4) or 9 (3x3 K)")
    n = 4 if K.size == 16 else 3
    K = K.reshape(n, n)[:3, :3]
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise JaxlocError(f"{path}: intrinsic matrix has non-positive or non-finite focal lengths")
    return K


def _export_frames(exp: Path, root: Path, cam_params: Optional[dict], depth_scale: float,
                   ref_step: int, query_step: int):
    color = exp / "color"
    ids = sorted(int(p.stem) for p in color.iterdir()
                 if p.stem.isdigit() and p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not ids:
        raise JaxlocError(f"{color}: no N.jpg colour images found")
    by_id = {int(p.stem): p for p in color.iterdir()
             if p.stem.isdigit() and p.suffix.lower() in (".jpg", ".jpeg", ".png")}
    ref_ids = [i for i in ids if i < EXPORT_QUERY_START][::ref_step]
    query_ids = [i for i in ids if i >= EXPORT_QUERY_START][::query_step]
    if cam_params is not None:
        base = Camera.create(cam_params["fx"], cam_params["fy"], cam_params["cx"],
                             cam_params["cy"], int(cam_params["W"]), int(cam_params["H"]))
        camera = _camera_for(base, [by_id[i] for i in ids], str(root / "cam_params.txt"))
        intr_source = "cam_params.txt"
    else:
        k_path = exp / "intrinsic" / "intrinsic_color.txt"
        K = _read_intrinsic_matrix(k_path)
        size = first_image_size(by_id[i] for i in ids)
        if size is None:
            raise JaxlocError(f"{color}: no colour image is readable (empty, corrupt or not "
                              "images)")
        camera = check_intrinsics(Camera.create(K[0, 0], K[1, 1], K[0, 2], K[1, 2], *size),
                                  f"{k_path} (at the {size[0]}x{size[1]} images)")
        intr_source = "intrinsic/intrinsic_color.txt"

    def make(i: int, with_depth: bool) -> Frame:
        pose = read_pose_file(exp / "pose" / f"{i}.txt")
        load_depth = None
        if with_depth:
            dpath = require_file(exp / "depth" / f"{i}.png", "depth image")
            load_depth = functools.partial(read_depth_png_sized, dpath, depth_scale,
                                           camera.height, camera.width)
        return Frame(name=by_id[i].relative_to(root).as_posix(), camera=camera, T_world_cam=pose,
                     load_rgb=functools.partial(read_image_rgb, by_id[i]), load_depth=load_depth)

    refs = [make(i, True) for i in ref_ids]
    queries = [make(i, (exp / "depth" / f"{i}.png").is_file()) for i in query_ids]
    counts = (sum(i < EXPORT_QUERY_START for i in ids), sum(i >= EXPORT_QUERY_START for i in ids))
    return refs, queries, counts, intr_source


def load_replica(data_dir=None, scene: Optional[str] = None, ref_step: Optional[int] = None,
                 query_step: Optional[int] = None, dataset: str = "replica") -> Scene:
    """Read a Replica scene (either layout, detected) from ``--data-dir D [--scene S]``."""
    root = resolve_scene_dir(dataset, data_dir, scene, is_replica_scene,
                             "results/ + traj.txt (NICE-SLAM) or exported/color + exported/pose")
    layout = detect_layout(root)
    ref_default, query_default = DEFAULT_STEPS[layout]
    ref_step = check_step("ref_step", ref_step, ref_default)
    query_step = check_step("query_step", query_step, query_default)

    cam_path = root / "cam_params.txt"
    cam_params = read_cam_params(cam_path) if cam_path.is_file() else None
    depth_scale = (cam_params or {}).get("png_depth_scale", PNG_DEPTH_SCALE)

    if layout == "nice-slam":
        src = cam_params or REPLICA_CAMERA
        base = Camera.create(src["fx"], src["fy"], src["cx"], src["cy"],
                             int(src.get("W", src.get("width"))),
                             int(src.get("H", src.get("height"))))
        where = str(cam_path) if cam_params else "Replica's default intrinsics (no cam_params.txt)"
        refs, n_ref_total = _nice_slam_frames(root, root, base, where, depth_scale, ref_step,
                                              True)
        qdir = root / "query"
        if qdir.is_dir():
            with_qdepth = (qdir / "results" / "depth000000.png").is_file()
            qbase, qscale, qwhere = base, depth_scale, where
            if (qdir / "cam_params.txt").is_file():  # queries may have their own intrinsics
                qwhere = str(qdir / "cam_params.txt")
                qp = read_cam_params(qdir / "cam_params.txt")
                qbase = Camera.create(qp["fx"], qp["fy"], qp["cx"], qp["cy"], int(qp["W"]),
                                      int(qp["H"]))
                qscale = qp.get("png_depth_scale", depth_scale)
            queries, n_query_total = _nice_slam_frames(qdir, root, qbase, qwhere, qscale,
                                                       query_step, with_qdepth)
        else:
            queries, n_query_total = [], 0
        intr_source = "cam_params.txt" if cam_params else "replica-default"
    else:
        refs, queries, (n_ref_total, n_query_total), intr_source = _export_frames(
            _export_dir(root), root, cam_params, depth_scale, ref_step, query_step)

    if refs:
        check_depth_scale(refs[0], f"the depth PNGs are read as uint16 / {depth_scale:g} "
                                   "metres: set png_depth_scale in cam_params.txt")
    cam = refs[0].camera if refs else None
    metadata = {
        "dataset": dataset, "layout": layout, "depth_source": f"depth png (uint16 / {depth_scale})",
        "png_depth_scale": depth_scale, "intrinsics_source": intr_source,
        "ref_step": ref_step, "query_step": query_step,
        "num_references": len(refs), "num_queries": len(queries),
        "num_reference_frames_total": n_ref_total, "num_query_frames_total": n_query_total,
        "has_depth": True,
        "image_size": [cam.width, cam.height] if cam is not None else None,
    }
    return Scene(name=root.name if root.name != "exported" else root.parent.name, root=root,
                 references=tuple(refs), queries=tuple(queries), metadata=metadata).validate()
