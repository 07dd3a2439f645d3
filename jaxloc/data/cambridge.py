"""Cambridge Landmarks reader.

Layout (as distributed)::

    <scene>/dataset_train.txt, dataset_test.txt   3 header lines, then
        "seqN/frameNNNNN.png X Y Z W P Q R"  -- camera centre in world (X, Y, Z) and the
        world-to-camera rotation as a quaternion (W, P, Q, R) = (w, x, y, z)
    <scene>/seqN/frameNNNNN.png                   the images
    <scene>/reconstruction.nvm                    optional: per-image focal lengths

so ``T_world_cam = [R_cam_world^T | c]``. References are the train list (every ``ref_step``-th,
default 1), queries the test list (every ``query_step``-th, default 1).

Intrinsics. From ``reconstruction.nvm`` when present (``NVM_V3`` header, the number of cameras,
then one line per camera ``name focal qw qx qy qz cx cy cz radial 0``), matched by image path
without extension (the NVM lists the ``.jpg`` originals, the split files ``.png``). NVM focals
refer to the 1920x1080 originals (:data:`NVM_IMAGE_WIDTH`) and are scaled to the width of the
images on disk; an image missing from the NVM gets the median NVM focal. Without an NVM the focal
is :data:`DEFAULT_FOCAL_PER_WIDTH` x width (0.8737, i.e. 744.375 px at 852x480, the value
DSAC* uses for Cambridge; the NVM focals are ~1670 px at 1920 wide, the same ratio). The principal
point is the image centre ((W - 1) / 2, (H - 1) / 2) in pixel-centre coordinates; no distortion.
``scene.metadata["intrinsics_source"]`` says which applied.

Depth. Cambridge ships none. With ``--depth-dir DD`` the depth of ``seqN/frameNNNNN.png`` is read
from ``DD/seqN/frameNNNNN.npy`` (float metres, 0 = invalid) or else ``DD/seqN/frameNNNNN.png``
(uint16 millimetres, 0 = invalid), at the colour image's size. Every reference must have one;
queries may. Without ``--depth-dir`` frames have ``load_depth=None`` and
``scene.metadata["has_depth"] = False``.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import numpy as np

from jaxloc.data._common import (check_depth_scale, check_intrinsics, check_step,
                                 first_image_size, quat_wxyz_to_rotation, read_depth_png_sized,
                                 read_text_file, resolve_scene_dir, validate_pose)
from jaxloc.data.types import Frame, Scene, read_image_rgb
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera

NVM_IMAGE_WIDTH = 1920  # the reconstruction was made from the 1920x1080 originals
DEFAULT_FOCAL_PER_WIDTH = 744.375 / 852.0
HEADER_LINES = 3
DEPTH_SCALE_MM = 1000.0


def is_cambridge_scene(root: Path) -> bool:
    root = Path(root)
    return (root / "dataset_train.txt").is_file() or (root / "dataset_test.txt").is_file()


def read_split(path: Path) -> list[tuple[str, np.ndarray]]:
    """``dataset_{train,test}.txt`` -> [(image path, T_world_cam (4, 4))]."""
    if not path.is_file():
        raise JaxlocError(f"{path}: split file not found (expected {HEADER_LINES} header lines "
                          "then 'seq/frameNNNNN.png X Y Z W P Q R')")
    names, values, wheres = [], [], []
    for lineno, line in enumerate(read_text_file(path, "split file").splitlines(), start=1):
        if lineno <= HEADER_LINES or not line.strip():
            continue
        parts = line.split()
        where = f"{path}:{lineno}"
        try:
            if len(parts) != 8:
                raise ValueError
            v = np.array(parts[1:], dtype=np.float64)
        except ValueError:
            raise JaxlocError(f"{where}: malformed pose line {line.strip()!r}; expected "
                              "'seq/frameNNNNN.png X Y Z W P Q R'") from None
        norm = float(np.linalg.norm(v[3:]))
        if not np.all(np.isfinite(v)) or abs(norm - 1.0) > 0.05:
            raise JaxlocError(f"{where}: pose has non-finite values or a quaternion of norm "
                              f"{norm:.3g}; expected a unit quaternion W P Q R")
        names.append(parts[0])
        values.append(v)
        wheres.append(where)
    if not names:
        return []
    v = np.stack(values)
    R_cam_world = quat_wxyz_to_rotation(v[:, 3:] / np.linalg.norm(v[:, 3:], axis=1, keepdims=True))
    T = np.tile(np.eye(4), (len(names), 1, 1))
    T[:, :3, :3] = np.swapaxes(R_cam_world, 1, 2)
    T[:, :3, 3] = v[:, :3]
    return [(n, validate_pose(t, w)) for n, t, w in zip(names, T, wheres)]


def read_nvm_focals(path: Path) -> dict[str, float]:
    """Per-image focal lengths of an NVM_V3 file, keyed by image path without extension."""
    try:  # image names may be in any encoding; only the numbers matter
        text = Path(path).read_bytes().decode("utf-8", errors="replace")
    except OSError as e:
        raise JaxlocError(f"{path}: cannot read the NVM file: {e.strerror or e}") from None
    lines = [ln.strip() for ln in text.splitlines()]
    if not lines or not lines[0].startswith("NVM_V3"):
        raise JaxlocError(f"{path}: not an NVM file (expected the header 'NVM_V3')")
    i = 1
    while i < len(lines) and not lines[i]:
        i += 1
    try:
        n = int(lines[i].split()[0])
    except (IndexError, ValueError):
        raise JaxlocError(f"{path}:{i + 1}: expected the number of cameras") from None
    focals = {}
    for k in range(i + 1, i + 1 + n):
        parts = lines[k].split() if k < len(lines) else []
        try:
            name, focal = parts[0], float(parts[1])
            if len(parts) < 10 or not focal > 0:
                raise ValueError
        except (IndexError, ValueError):
            raise JaxlocError(f"{path}:{k + 1}: malformed camera line; expected "
                              "'name focal qw qx qy qz cx cy cz radial 0'") from None
        focals[str(Path(name.replace("\\", "/")).with_suffix("").as_posix())] = focal
    return focals


def _depth_loader(depth_dir: Optional[Path], rel: str, required: bool, width: int, height: int):
    if depth_dir is None:
        return None
    npy = (depth_dir / rel).with_suffix(".npy")
    png = (depth_dir / rel).with_suffix(".png")
    if npy.is_file():
        return functools.partial(_read_npy_depth, npy, height, width)
    if png.is_file():
        return functools.partial(read_depth_png_sized, png, DEPTH_SCALE_MM, height, width)
    if required:
        raise JaxlocError(f"{png}: depth for reference {rel} not found (expected {npy.name} in "
                          f"metres or {png.name} uint16 millimetres under --depth-dir)")
    return None


def _read_npy_depth(path: Path, height: int, width: int) -> np.ndarray:
    try:
        d = np.load(path, allow_pickle=False)
    except Exception:  # numpy raises several types for corrupt files
        raise JaxlocError(f"{path}: cannot read depth .npy") from None
    if not (np.issubdtype(d.dtype, np.integer) or np.issubdtype(d.dtype, np.floating)):
        raise JaxlocError(f"{path}: depth array has dtype {d.dtype}; expected float metres")
    if d.shape != (height, width):
        raise JaxlocError(f"{path}: depth array has shape {d.shape}, expected "
                          f"{(height, width)} (the colour image's size), metres")
    d = d.astype(np.float32)
    return np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)


def load_cambridge(data_dir=None, scene: Optional[str] = None, ref_step: Optional[int] = None,
                   query_step: Optional[int] = None, depth_dir=None) -> Scene:
    """Read a Cambridge Landmarks scene from ``--data-dir D [--scene S] [--depth-dir DD]``."""
    root = resolve_scene_dir("cambridge", data_dir, scene, is_cambridge_scene,
                             "dataset_train.txt / dataset_test.txt")
    ref_step = check_step("ref_step", ref_step, 1)
    query_step = check_step("query_step", query_step, 1)
    if depth_dir is not None:
        depth_dir = Path(depth_dir).expanduser()
        if not depth_dir.is_dir():
            raise JaxlocError(f"{depth_dir}: --depth-dir folder not found")
    train = read_split(root / "dataset_train.txt")
    test = read_split(root / "dataset_test.txt")
    if not train:
        raise JaxlocError(f"{root / 'dataset_train.txt'}: lists no images")
    nvm = root / "reconstruction.nvm"
    focals = read_nvm_focals(nvm) if nvm.is_file() else {}
    median_focal = float(np.median(list(focals.values()))) if focals else None
    used = {"nvm": 0, "nvm-median": 0, "default": 0}
    size = first_image_size(root / rel for rel, _ in train + test)
    if size is None:
        raise JaxlocError(f"{root}: none of the images listed in the split files is readable")
    w, h = size

    def make(rel: str, T: np.ndarray, is_reference: bool) -> Frame:
        img = root / rel
        if not img.is_file():
            raise JaxlocError(f"{img}: image listed in the split file not found")
        key = Path(rel).with_suffix("").as_posix()
        if key in focals:
            f, used_key = focals[key] * w / NVM_IMAGE_WIDTH, "nvm"
        elif median_focal is not None:
            f, used_key = median_focal * w / NVM_IMAGE_WIDTH, "nvm-median"
        else:
            f, used_key = DEFAULT_FOCAL_PER_WIDTH * w, "default"
        used[used_key] += 1
        cam = check_intrinsics(Camera.create(f, f, (w - 1) / 2.0, (h - 1) / 2.0, w, h),
                               f"{rel}: the {used_key} focal length at {w}x{h}")
        return Frame(name=rel, camera=cam, T_world_cam=T,
                     load_rgb=functools.partial(read_image_rgb, img),
                     load_depth=_depth_loader(depth_dir, rel, is_reference, w, h))

    refs = [make(rel, T, True) for rel, T in train[::ref_step]]
    queries = [make(rel, T, False) for rel, T in test[::query_step]]
    if depth_dir is not None:
        check_depth_scale(refs[0], "--depth-dir .npy depth must be metres, .png uint16 "
                                   "millimetres")
    metadata = {
        "dataset": "cambridge", "layout": "cambridge-landmarks",
        "has_depth": depth_dir is not None,
        "depth_source": f"--depth-dir {depth_dir}" if depth_dir is not None else "none",
        "intrinsics_source": ("reconstruction.nvm" if focals else
                              f"default focal {DEFAULT_FOCAL_PER_WIDTH:.4f} x width"),
        "intrinsics_counts": used, "nvm_image_width": NVM_IMAGE_WIDTH,
        "ref_step": ref_step, "query_step": query_step,
        "num_references": len(refs), "num_queries": len(queries),
        "num_reference_frames_total": len(train), "num_query_frames_total": len(test),
        "image_size": [w, h],
    }
    return Scene(name=root.name, root=root, references=tuple(refs), queries=tuple(queries),
                 metadata=metadata).validate()
