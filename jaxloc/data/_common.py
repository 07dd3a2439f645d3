"""Helpers shared by the dataset readers: scene folders, text and pose files, steps, image sizes,
and the plausibility checks of intrinsics and depth scale.

Private to :mod:`jaxloc.data`; every function raises a one-line :class:`JaxlocError` that names
the offending file on bad input.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Iterable, Optional

import numpy as np

from jaxloc.data.types import read_depth_png, read_file_bytes
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, orthonormalize

# A pose whose rotation block is off orthonormal by at most this (max |R^T R - I|) is snapped to
# the nearest rotation (real datasets, e.g. 7-Scenes, store ~1e-4 errors); beyond it the file is
# rejected as grossly non-rigid.
POSE_ORTHO_TOL = 0.05
# Bottom row must be (0, 0, 0, 1) to within this.
POSE_ROW_TOL = 1e-3
# A camera whose horizontal or vertical field of view lies outside this range (degrees) has a
# focal length in the wrong unit or for another image size.
FOV_RANGE_DEG = (10.0, 170.0)
# The median valid depth of the first reference must lie in this range (metres); outside it the
# depth scale is wrong (millimetres read as metres, or the reverse).
DEPTH_MEDIAN_RANGE_M = (0.05, 1000.0)
_TYPICAL_DEPTH_M = 2.0  # to say by which power of ten an implausible depth is off


def read_text_file(path: Path, what: str) -> str:
    """The UTF-8 text of ``path`` (a leading BOM dropped); a missing, unreadable or binary
    file is a one-line error naming it."""
    data = read_file_bytes(path, what, allow_empty=True)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise JaxlocError(f"{path}: {what} is not UTF-8 text (byte 0x{data[e.start]:02x} at "
                          f"offset {e.start}); is it a binary file?") from None


def check_intrinsics(camera: Camera, where: str) -> Camera:
    """Check that ``camera`` is plausible for its image; return it, or raise naming ``where``.

    The image size must be positive, the focal lengths finite and positive with a horizontal
    and vertical field of view within :data:`FOV_RANGE_DEG`, and the principal point inside
    the image (pixel centres at integers, so the image spans [-0.5, W - 0.5]).
    """
    w, h = int(camera.width), int(camera.height)
    fx, fy, cx, cy = (float(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy))
    if w < 1 or h < 1:
        raise JaxlocError(f"{where}: image size {w}x{h} is not positive; fix W and H")
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy)):
        raise JaxlocError(f"{where}: intrinsics are not finite (fx {fx:g}, fy {fy:g}, cx {cx:g}, "
                          f"cy {cy:g}); fix them")
    if fx <= 0 or fy <= 0:
        raise JaxlocError(f"{where}: focal lengths must be positive (fx {fx:g}, fy {fy:g})")
    if not (-0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5):
        raise JaxlocError(f"{where}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside "
                          f"the {w}x{h} image; expected about ({(w - 1) / 2:g}, {(h - 1) / 2:g}): "
                          "fix cx, cy")
    lo, hi = FOV_RANGE_DEG
    for name, size, f in (("fx", w, fx), ("fy", h, fy)):
        fov = math.degrees(2.0 * math.atan(size / (2.0 * f)))
        if not lo <= fov <= hi:
            raise JaxlocError(f"{where}: {name} = {f:g} px gives a {fov:.3g} deg field of view "
                              f"across {size} px, outside {lo:g}-{hi:g} deg; give the focal "
                              "length in pixels of this image size")
    return camera


def check_depth_scale(frame, fix: str) -> None:
    """Check the depth scale on ``frame`` (the first reference): its median valid depth must
    lie in :data:`DEPTH_MEDIAN_RANGE_M`, else a one-line error says by how much it is off and
    ``fix``. A frame without valid depth is not judged."""
    depth = frame.depth()
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        return
    median = float(np.median(valid))
    lo, hi = DEPTH_MEDIAN_RANGE_M
    if lo <= median <= hi:
        return
    # the loaders are partials of (path, ...): name the depth file when there is one
    source = next(iter(getattr(frame.load_depth, "args", ())), None) or frame.name
    factor = 10.0 ** abs(round(math.log10(median / _TYPICAL_DEPTH_M)))
    if median > hi:
        raise JaxlocError(f"{source}: depth looks {factor:g}x too large (median valid depth "
                          f"{median:.4g} m): is it in millimetres? {fix}")
    raise JaxlocError(f"{source}: depth looks {factor:g}x too small (median valid depth "
                      f"{median:.3g} m): {fix}")


def first_image_size(paths: Iterable[Path]) -> Optional[tuple[int, int]]:
    """(width, height) of the first image in ``paths`` whose header reads, ``None`` if none
    does: one unreadable frame must not decide (or stop) a whole sequence's camera."""
    for p in paths:
        try:
            return image_size(p)
        except JaxlocError:
            continue
    return None


def quat_wxyz_to_rotation(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (w, x, y, z) -> (N, 3, 3) rotations (numpy float64)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def validate_pose(T: np.ndarray, where: str) -> np.ndarray:
    """Check a camera-to-world matrix read from ``where``; return it as a float64 rigid (4, 4).

    Slightly non-orthonormal rotations (within :data:`POSE_ORTHO_TOL`) are orthonormalised;
    non-finite, wrongly shaped, reflecting or grossly non-rigid matrices raise.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise JaxlocError(f"{where}: pose has shape {T.shape}, expected a 4x4 matrix (16 numbers)")
    if not np.all(np.isfinite(T)):
        raise JaxlocError(f"{where}: pose contains non-finite values (inf/nan); "
                          "remove the frame or fix its pose")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=POSE_ROW_TOL):
        raise JaxlocError(f"{where}: pose bottom row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    R = T[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries: err = inf, rejected
        err = float(np.abs(R.T @ R - np.eye(3)).max())
        det = float(np.linalg.det(R))
    if not err <= POSE_ORTHO_TOL or not det > 0.0:
        raise JaxlocError(f"{where}: pose rotation is not a rotation (max |R^T R - I| = {err:.3g}, "
                          f"det = {det:.3g}; expected orthonormal with det +1 to within "
                          f"{POSE_ORTHO_TOL}); fix the pose file")
    return orthonormalize(T)


def read_pose_file(path: Path) -> np.ndarray:
    """A text file holding one 4x4 matrix (16 whitespace-separated numbers) -> rigid float64."""
    path = Path(path)
    text = read_text_file(path, "pose file")
    try:
        values = np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise JaxlocError(f"{path}: pose file is not numeric; expected 16 numbers (a 4x4 "
                          "camera-to-world matrix)") from None
    if values.size != 16:
        raise JaxlocError(f"{path}: pose file has {values.size} numbers, expected 16 "
                          "(a 4x4 camera-to-world matrix)")
    return validate_pose(values.reshape(4, 4), str(path))


def read_traj_file(path: Path) -> list[np.ndarray]:
    """NICE-SLAM ``traj.txt``: one row-major 4x4 camera-to-world per non-empty line."""
    path = Path(path)
    if not path.is_file():
        raise JaxlocError(f"{path}: trajectory file not found (expected one row-major 4x4 "
                          "camera-to-world matrix per line)")
    poses = []
    for lineno, line in enumerate(read_text_file(path, "trajectory file").splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        where = f"{path}:{lineno}"
        try:
            values = np.array(line.split(), dtype=np.float64)
        except ValueError:
            raise JaxlocError(f"{where}: malformed pose line; expected 16 numbers "
                              "(row-major 4x4 camera-to-world)") from None
        if values.size != 16:
            raise JaxlocError(f"{where}: pose line has {values.size} numbers, expected 16 "
                              "(row-major 4x4 camera-to-world)")
        poses.append(validate_pose(values.reshape(4, 4), where))
    return poses


def check_step(name: str, value: Optional[int], default: int) -> int:
    """Resolve a subsampling step (``None`` -> ``default``); must be a positive integer."""
    if value is None:
        return default
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise JaxlocError(f"--{name.replace('_', '-')} {value!r}: expected a positive integer")
    return int(value)


def resolve_scene_dir(dataset: str, data_dir, scene: Optional[str],
                      is_scene: Callable[[Path], bool], what: str) -> Path:
    """The scene folder from ``--data-dir D [--scene S]``.

    ``D/S`` when ``S`` is given (or ``D`` itself when ``D`` is a scene folder named ``S``);
    ``D`` when it is itself a scene folder (``is_scene(D)``); otherwise an error that lists the
    scene folders found in ``D``. ``what`` describes a scene folder for the messages.
    """
    if data_dir is None:
        raise JaxlocError(f"--data-dir is required for dataset {dataset!r} (the dataset root or "
                          "a scene folder)")
    root = Path(data_dir).expanduser()
    if not root.is_dir():
        raise JaxlocError(f"{root}: data folder not found; point --data-dir at the dataset "
                          "root or a scene folder")
    if scene is not None:
        cand = root / scene
        if cand.is_dir():
            if not is_scene(cand):
                raise JaxlocError(f"{cand}: not a {dataset} scene folder; expected {what}")
            return cand
        if is_scene(root) and root.name == Path(scene).name:
            return root
        raise JaxlocError(f"{cand}: scene folder not found; scenes in {root}: "
                          f"{', '.join(list_scenes(root, is_scene)) or 'none'}")
    if is_scene(root):
        return root
    found = list_scenes(root, is_scene)
    if found:
        raise JaxlocError(f"{root}: is a {dataset} dataset root, not a scene folder; pass "
                          f"--scene with one of: {', '.join(found)}")
    raise JaxlocError(f"{root}: not a {dataset} scene folder or dataset root; expected {what}")


def list_scenes(root: Path, is_scene: Callable[[Path], bool]) -> list[str]:
    return sorted(p.name for p in root.iterdir() if p.is_dir() and is_scene(p))


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image, reading only its header."""
    from PIL import Image

    path = Path(path)
    if not path.is_file():
        raise JaxlocError(f"{path}: image file not found")
    try:
        with Image.open(path) as im:
            w, h = int(im.size[0]), int(im.size[1])
    except Exception:  # PIL raises several types for corrupt files
        raise JaxlocError(f"{path}: cannot read image header (empty, corrupt or not an "
                          "image)") from None
    if w < 1 or h < 1:
        raise JaxlocError(f"{path}: image header gives a size of {w}x{h}")
    return w, h


def require_file(path: Path, what: str) -> Path:
    if not Path(path).is_file():
        raise JaxlocError(f"{path}: {what} not found")
    return Path(path)


def read_depth_png_sized(path: Path, scale: float, height: int, width: int) -> np.ndarray:
    """:func:`read_depth_png` that also checks the size, naming the depth file when it is off."""
    d = read_depth_png(path, scale)
    if d.shape != (height, width):
        raise JaxlocError(f"{path}: depth map is {d.shape[1]}x{d.shape[0]}, expected "
                          f"{width}x{height} (the colour image's size)")
    return d
