"""TUM RGB-D reader, for sequences in the layout TUM distributes.

Layout::

    <sequence>/rgb.txt, depth.txt   '#' comment lines, then "timestamp filename" per frame
    <sequence>/groundtruth.txt      '#' comment lines, then "timestamp tx ty tz qx qy qz qw":
                                    camera-to-world (OpenCV axes), motion capture at 100 Hz
    <sequence>/rgb/<stamp>.png      8-bit colour, as captured (lens distortion not removed)
    <sequence>/depth/<stamp>.png    uint16, 5000 = 1 m, 0 = no data; registered to the colour
                                    camera by the Kinect driver
    <sequence>/camera.txt           optional: "fx fy cx cy [k1 k2 p1 p2 k3]" (overrides the
                                    intrinsics chosen from the folder name)

Association. Colour and depth are captured at slightly different times; each colour frame is
paired with a depth frame by TUM's ``associate.py`` rule: among all pairs with
``|t_rgb - t_depth| <`` :data:`MAX_DEPTH_DT`, take the closest pair first, then the next closest
whose frames are both still free, and so on. Colour frames left without depth are skipped.

Poses. The ground-truth pose at a colour timestamp ``t`` is interpolated between the bracketing
samples ``t0 <= t <= t1``: with ``a = (t - t0) / (t1 - t0)``, the translation is
``(1 - a) p0 + a p1`` and the rotation ``slerp(q0, q1, a)``. A colour frame before the first or
after the last sample, or one whose bracketing samples are more than :data:`MAX_GT_GAP` apart
(motion-capture dropouts), is skipped. Quaternions within :data:`QUAT_NORM_TOL` of unit norm are
normalised; others are rejected.

Intrinsics (TUM's calibration, per sensor), chosen from the folder name (``freiburg1`` or
``fr1``, as in ``rgbd_dataset_freiburg1_rpy`` or ``tum-fr1-rpy``), or from ``camera.txt``. The
colour images are undistorted (and the depth with them, nearest-neighbour, so the two stay
registered) to a pinhole camera with the same K, which the rest of jaxloc assumes; the
undistortion map is computed once per camera. Pixels whose distorted source lies outside the
image are 0 in depth; colour there repeats the nearest border
pixel rather than drawing a black edge that feature detectors would fire on.

Split. A TUM sequence has no official mapping / query split; ``split`` chooses one over the
associated frames in time order:

* ``"alternate"`` (default): even indices are references, odd ones queries;
* ``"half"``: the first half are references, the second half queries;
* a path (as given, or relative to the sequence folder) to a text file naming the query frames,
  one per line, by colour filename (``rgb/<stamp>.png`` or ``<stamp>.png``) or timestamp; every
  other associated frame is a reference.

``ref_step`` / ``query_step`` (default 1) then keep every n-th of each.

Licence: TUM RGB-D benchmark, Creative Commons Attribution 4.0 (J. Sturm, N. Engelhard,
F. Endres, W. Burgard, D. Cremers, "A Benchmark for the Evaluation of RGB-D SLAM Systems",
IROS 2012).

One module though over 400 lines: TUM's three text formats, association, interpolation,
undistortion and split rules are one dataset layout; no other reader uses them.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from jaxloc.data._common import (check_depth_scale, check_intrinsics, check_step,
                                 first_image_size, quat_wxyz_to_rotation, read_depth_png_sized,
                                 read_text_file, resolve_scene_dir)
from jaxloc.data.types import Frame, Scene, read_image_rgb
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera

DEPTH_SCALE = 5000.0
# TUM's associate.py default: colour and depth further apart than this are not a pair.
MAX_DEPTH_DT = 0.02
# Bracketing ground-truth samples further apart than this (nominally 10 ms at 100 Hz) are a
# dropout; a colour frame inside one gets no interpolated pose.
MAX_GT_GAP = 0.05
# Quaternions off unit norm by at most this are normalised (the files store 4 decimals).
QUAT_NORM_TOL = 0.05
# A timestamp in a split file names the colour frame within this many seconds of it.
SPLIT_STAMP_TOL = 1e-4
SPLITS = ("alternate", "half")
_SPLIT_TEXT = {"alternate": "every other frame", "half": "first half maps, second half queries"}

TUM_WIDTH, TUM_HEIGHT = 640, 480


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole K plus OpenCV distortion (k1, k2, p1, p2, k3) of the 640x480 colour camera."""

    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)


SENSORS = {
    "freiburg1": Intrinsics(517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "freiburg2": Intrinsics(520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "freiburg3": Intrinsics(535.4, 539.2, 320.1, 247.6),
}
_SENSOR_RE = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)
_CAMERA_TXT_FORM = "'fx fy cx cy [k1 k2 p1 p2 k3]' for the 640x480 colour camera"


def is_tum_scene(root: Path) -> bool:
    root = Path(root)
    return (root / "rgb.txt").is_file() or (root / "groundtruth.txt").is_file()


# ---------------------------------------------------------------- text files

def _data_lines(path: Path, what: str):
    """(lineno, fields) of the non-comment, non-empty lines of a TUM text file."""
    if not path.is_file():
        raise JaxlocError(f"{path}: not found; a TUM sequence folder has rgb.txt, depth.txt and "
                          f"groundtruth.txt ({what})")
    for lineno, line in enumerate(read_text_file(path, what).splitlines(), start=1):
        s = line.strip()
        if s and not s.startswith("#"):
            yield lineno, s.split()


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """``rgb.txt`` / ``depth.txt`` -> (timestamps (N,) float64, filenames), in file order."""
    stamps, names = [], []
    for lineno, parts in _data_lines(path, "'timestamp filename' per line"):
        try:
            if len(parts) != 2:
                raise ValueError
            t = float(parts[0])
            if not np.isfinite(t):
                raise ValueError
        except ValueError:
            raise JaxlocError(f"{path}:{lineno}: malformed line {' '.join(parts)!r}; expected "
                              "'timestamp filename'") from None
        stamps.append(t)
        names.append(parts[1])
    if not names:
        raise JaxlocError(f"{path}: lists no frames; expected 'timestamp filename' per line")
    return np.array(stamps), names


def read_groundtruth(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``groundtruth.txt`` -> (timestamps (N,), positions (N, 3), unit quaternions (N, 4) xyzw),
    sorted by time; camera-to-world."""
    rows, linenos = [], []
    for lineno, parts in _data_lines(path, "'timestamp tx ty tz qx qy qz qw' per line"):
        where = f"{path}:{lineno}"
        try:
            if len(parts) != 8:
                raise ValueError
            v = np.array(parts, dtype=np.float64)
            if not np.all(np.isfinite(v)):
                raise ValueError
        except ValueError:
            raise JaxlocError(f"{where}: malformed line {' '.join(parts)!r}; expected 8 numbers "
                              "'timestamp tx ty tz qx qy qz qw'") from None
        norm = float(np.linalg.norm(v[4:]))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise JaxlocError(f"{where}: quaternion qx qy qz qw has norm {norm:.3g}, expected 1 "
                              f"(to within {QUAT_NORM_TOL}); fix the line")
        v[4:] /= norm
        rows.append(v)
        linenos.append(lineno)
    if len(rows) < 2:
        raise JaxlocError(f"{path}: has {len(rows)} pose line(s); at least 2 are needed to "
                          "interpolate poses at the image timestamps")
    gt = np.stack(rows)
    order = np.argsort(gt[:, 0], kind="stable")
    gt = gt[order]
    dup = np.flatnonzero(np.diff(gt[:, 0]) <= 0)
    if dup.size:
        raise JaxlocError(f"{path}:{linenos[order[dup[0] + 1]]}: timestamp {float(gt[dup[0], 0])!r} "
                          "appears twice; remove the duplicate line")
    return gt[:, 0], gt[:, 1:4], gt[:, 4:]


def read_camera_txt(path: Path) -> Intrinsics:
    """``camera.txt``: one line ``fx fy cx cy [k1 k2 p1 p2 k3]`` (``#`` lines ignored)."""
    lines = list(_data_lines(path, "camera.txt"))
    try:
        if len(lines) != 1 or len(lines[0][1]) not in (4, 9):
            raise ValueError
        v = [float(x) for x in lines[0][1]]
        if not (all(np.isfinite(v)) and v[0] > 0 and v[1] > 0):
            raise ValueError
    except ValueError:
        raise JaxlocError(f"{path}: expected one line {_CAMERA_TXT_FORM}") from None
    return Intrinsics(*v[:4], tuple(v[4:]) if len(v) == 9 else (0.0,) * 5)


def sensor_intrinsics(root: Path) -> tuple[Intrinsics, str]:
    """Intrinsics of the sequence in ``root`` and where they came from."""
    cam_txt = root / "camera.txt"
    if cam_txt.is_file():
        return read_camera_txt(cam_txt), "camera.txt"
    m = _SENSOR_RE.search(root.name)
    if m is None:
        raise JaxlocError(f"{root}: cannot tell the TUM sensor from the folder name (expected "
                          f"'freiburg1/2/3' or 'fr1/2/3' in it); rename the folder or write "
                          f"{cam_txt} with {_CAMERA_TXT_FORM}")
    sensor = f"freiburg{m.group(1)}"
    return SENSORS[sensor], f"{sensor} (from the folder name)"


# ---------------------------------------------------------------- association, interpolation

def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float = MAX_DEPTH_DT) -> np.ndarray:
    """TUM ``associate.py``: greedy nearest pairs by ``|t_a - t_b| < max_dt``, each used once.

    Returns (M, 2) int indices ``(i, j)`` into ``t_a`` / ``t_b``, sorted by ``i``. Ties in
    ``|dt|`` are broken by ``t_a``, then ``t_b``, as ``associate.py``'s tuple sort does.
    """
    t_a, t_b = np.asarray(t_a, np.float64), np.asarray(t_b, np.float64)
    order_b = np.argsort(t_b, kind="stable")
    sb = t_b[order_b]
    lo = np.searchsorted(sb, t_a - max_dt, side="left")
    hi = np.searchsorted(sb, t_a + max_dt, side="right")
    ia = np.repeat(np.arange(t_a.size), hi - lo)
    ib = order_b[np.concatenate([np.arange(l, h) for l, h in zip(lo, hi)] or [np.zeros(0, int)])]
    dt = np.abs(t_a[ia] - t_b[ib])
    keep = dt < max_dt
    ia, ib, dt = ia[keep], ib[keep], dt[keep]
    used_a, used_b, pairs = set(), set(), []
    for k in np.lexsort((t_b[ib], t_a[ia], dt)):
        i, j = int(ia[k]), int(ib[k])
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions along the shorter arc (``a`` in [0, 1])."""
    q0, q1 = np.asarray(q0, np.float64), np.asarray(q1, np.float64)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    theta = np.arccos(min(d, 1.0))
    if theta < 1e-8:
        q = (1.0 - a) * q0 + a * q1
    else:
        q = (np.sin((1.0 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)
    return q / np.linalg.norm(q)


def interpolate_pose(t: float, gt_t: np.ndarray, gt_p: np.ndarray, gt_q: np.ndarray,
                     max_gap: float = MAX_GT_GAP) -> tuple[Optional[np.ndarray], str]:
    """``T_world_cam`` at time ``t`` from sorted ground truth, or ``(None, reason)`` where
    ``reason`` is ``"outside"`` (before the first / after the last sample) or ``"gap"``."""
    if t < gt_t[0] or t > gt_t[-1]:
        return None, "outside"
    i1 = int(np.searchsorted(gt_t, t, side="left"))
    if gt_t[i1] == t:
        i0 = i1
        a = 0.0
    else:
        i0 = i1 - 1
        if gt_t[i1] - gt_t[i0] > max_gap:
            return None, "gap"
        a = (t - gt_t[i0]) / (gt_t[i1] - gt_t[i0])
    T = np.eye(4)
    q_xyzw = slerp(gt_q[i0], gt_q[i1], a)
    T[:3, :3] = quat_wxyz_to_rotation(q_xyzw[None, [3, 0, 1, 2]])[0]
    T[:3, 3] = (1.0 - a) * gt_p[i0] + a * gt_p[i1]
    return T, ""


# ---------------------------------------------------------------- undistortion

def _camera_key(cam: Camera, distortion: tuple) -> tuple:
    return (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), cam.width, cam.height,
            *map(float, distortion))


@functools.lru_cache(maxsize=8)
def _undistort_maps(key: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(map_x, map_y, valid) for ``cv2.remap`` from the distorted image to the pinhole one with
    the same K; ``valid`` marks pixels whose source lies inside the distorted image."""
    import cv2

    fx, fy, cx, cy, w, h, *dist = key
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    map_x, map_y = cv2.initUndistortRectifyMap(K, np.array(dist), None, K, (w, h), cv2.CV_32FC1)
    valid = (map_x >= 0) & (map_x <= w - 1) & (map_y >= 0) & (map_y <= h - 1)
    return map_x, map_y, valid


def undistort(image: np.ndarray, key: tuple, nearest: bool) -> np.ndarray:
    """``image`` taken by the distorted camera ``key`` as seen by the pinhole camera with the
    same K: bilinear with border replication (colour), or nearest with 0 outside (depth)."""
    import cv2

    if not any(key[6:]):
        return image
    map_x, map_y, valid = _undistort_maps(key)
    if nearest:
        out = cv2.remap(image, map_x, map_y, cv2.INTER_NEAREST)
        return np.where(valid, out, 0).astype(image.dtype)
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _read_rgb(path: Path, key: tuple) -> np.ndarray:
    return undistort(read_image_rgb(path), key, nearest=False)


def _read_depth(path: Path, key: tuple) -> np.ndarray:
    d = read_depth_png_sized(path, DEPTH_SCALE, key[5], key[4])
    return undistort(d, key, nearest=True)


# ---------------------------------------------------------------- split

def split_queries(split: Optional[str], root: Path, stamps: np.ndarray,
                  names: list[str]) -> tuple[np.ndarray, str]:
    """Boolean (N,) "is a query" over the associated frames (time order) and a description."""
    n = len(names)
    split = "alternate" if split is None else str(split)
    if split == "alternate":
        return np.arange(n) % 2 == 1, _SPLIT_TEXT[split]
    if split == "half":
        return np.arange(n) >= (n + 1) // 2, _SPLIT_TEXT[split]
    path = Path(split).expanduser()
    if not path.is_file() and (root / split).is_file():
        path = root / split
    if not path.is_file():
        raise JaxlocError(f"--split {split!r}: not {' or '.join(map(repr, SPLITS))} and no such "
                          f"file (a split file lists query colour frames, one name or timestamp "
                          f"per line)")
    return read_split_file(path, root, stamps, names), f"queries from {path.name}"


def read_split_file(path: Path, root: Path, stamps: np.ndarray, names: list[str]) -> np.ndarray:
    """Query mask from a file naming colour frames by filename or timestamp, one per line.

    A name or timestamp that is not in ``rgb.txt`` raises; one of a frame that was skipped (no
    depth or ground truth) selects nothing.
    """
    by_name = {}
    for k, name in enumerate(names):
        by_name[name] = k
        by_name[Path(name).name] = k
    all_stamps, all_names = read_file_list(root / "rgb.txt")
    known = set(all_names) | {Path(s).name for s in all_names}
    is_query = np.zeros(len(names), bool)
    for lineno, parts in _data_lines(path, "split file"):
        token = parts[0]
        if token in by_name:
            is_query[by_name[token]] = True
            continue
        if token in known:
            continue
        try:
            t = float(token)
        except ValueError:
            t = np.nan
        if not np.any(np.abs(all_stamps - t) < SPLIT_STAMP_TOL):
            raise JaxlocError(f"{path}:{lineno}: {token!r} is not a colour frame of "
                              f"{root / 'rgb.txt'}; list frames by filename or timestamp")
        is_query |= np.abs(stamps - t) < SPLIT_STAMP_TOL
    return is_query


# ---------------------------------------------------------------- reader

def load_tum(data_dir=None, scene: Optional[str] = None, ref_step: Optional[int] = None,
             query_step: Optional[int] = None, split: Optional[str] = None) -> Scene:
    """Read a TUM RGB-D sequence from ``--data-dir D [--scene S] [--split ...]``."""
    root = resolve_scene_dir("tum", data_dir, scene, is_tum_scene,
                             "rgb.txt, depth.txt, groundtruth.txt, rgb/ and depth/")
    ref_step = check_step("ref_step", ref_step, 1)
    query_step = check_step("query_step", query_step, 1)
    rgb_t, rgb_names = read_file_list(root / "rgb.txt")
    depth_t, depth_names = read_file_list(root / "depth.txt")
    gt_t, gt_p, gt_q = read_groundtruth(root / "groundtruth.txt")
    intr, intr_source = sensor_intrinsics(root)

    pairs = associate(rgb_t, depth_t)
    skipped = {"no_depth": len(rgb_names) - len(pairs), "outside": 0, "gap": 0}
    kept = []
    for i, j in pairs:
        T, reason = interpolate_pose(rgb_t[i], gt_t, gt_p, gt_q)
        if T is None:
            skipped[reason] += 1
        else:
            kept.append((rgb_t[i], rgb_names[i], depth_names[j], T))
    kept.sort(key=lambda k: k[0])
    if sum(skipped.values()):
        print(f"tum: {root / 'rgb.txt'}: skipped {skipped['no_depth']} colour frame(s) without "
              f"depth within {MAX_DEPTH_DT * 1000:g} ms, {skipped['outside']} outside the "
              f"ground-truth time range, {skipped['gap']} in ground-truth gaps over "
              f"{MAX_GT_GAP * 1000:g} ms", file=sys.stderr)
    if len(kept) < 2:
        raise JaxlocError(f"{root}: only {len(kept)} colour frame(s) have both depth within "
                          f"{MAX_DEPTH_DT * 1000:g} ms and a ground-truth pose; check the "
                          "timestamps in rgb.txt, depth.txt and groundtruth.txt")

    stamps = np.array([k[0] for k in kept])
    is_query, split_text = split_queries(split, root, stamps, [k[1] for k in kept])
    ref_idx = np.flatnonzero(~is_query)[::ref_step]
    query_idx = np.flatnonzero(is_query)[::query_step]

    size = first_image_size(root / k[1] for k in kept) or (TUM_WIDTH, TUM_HEIGHT)
    w, h = size
    base = Camera.create(intr.fx, intr.fy, intr.cx, intr.cy, TUM_WIDTH, TUM_HEIGHT)
    camera = base if (w, h) == (TUM_WIDTH, TUM_HEIGHT) else base.scaled(w, h)
    camera = check_intrinsics(camera, f"TUM intrinsics ({intr_source})")
    key = _camera_key(camera, intr.distortion)

    def make(k: int | np.integer) -> Frame:
        _, rgb_name, depth_name, T = kept[k]
        rgb_path, depth_path = root / rgb_name, root / depth_name
        for p, listed in ((rgb_path, "rgb.txt"), (depth_path, "depth.txt")):
            if not p.is_file():
                raise JaxlocError(f"{p}: image listed in {root / listed} not found")
        return Frame(name=rgb_name, camera=camera, T_world_cam=T,
                     load_rgb=functools.partial(_read_rgb, rgb_path, key),
                     load_depth=functools.partial(_read_depth, depth_path, key))

    refs = [make(k) for k in ref_idx]
    queries = [make(k) for k in query_idx]
    if refs:
        check_depth_scale(refs[0], "TUM depth PNGs must be uint16 with 5000 = 1 m")
    selection = split_text + "".join(f", {n} step {s}" for n, s in
                                     (("ref", ref_step), ("query", query_step)) if s != 1)
    metadata = {
        "dataset": "tum", "layout": "tum-rgbd",
        "depth_source": "kinect depth registered to colour by the driver (5000 = 1 m)",
        "has_depth": True, "intrinsics_source": intr_source,
        "distortion_k1k2p1p2k3": list(intr.distortion), "undistorted": any(intr.distortion),
        "split": "alternate" if split is None else str(split), "selection": selection,
        "ref_step": ref_step, "query_step": query_step,
        "num_color_frames": len(rgb_names), "num_associated": len(kept),
        "skipped_no_depth": skipped["no_depth"], "skipped_outside_groundtruth": skipped["outside"],
        "skipped_groundtruth_gap": skipped["gap"],
        "num_references": len(refs), "num_queries": len(queries),
        "image_size": [w, h],
        "licence": "TUM RGB-D benchmark, CC BY 4.0 (Sturm et al., IROS 2012)",
    }
    return Scene(name=root.name, root=root, references=tuple(refs), queries=tuple(queries),
                 metadata=metadata).validate()
