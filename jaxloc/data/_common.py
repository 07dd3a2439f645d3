"""Helpers shared by the dataset readers: scene-folder resolution, pose files, steps, sizes.

Private to :mod:`jaxloc.data`; every function raises a one-line :class:`JaxlocError` that names
the offending file on bad input.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional

import numpy as np

from jaxloc.errors import JaxlocError
from jaxloc.geometry import orthonormalize

# A pose whose rotation block is off orthonormal by at most this (max |R^T R - I|) is snapped to
# the nearest rotation (real datasets, e.g. 7-Scenes, store ~1e-4 errors); beyond it the file is
# rejected as grossly non-rigid.
POSE_ORTHO_TOL = 0.05
# Bottom row must be (0, 0, 0, 1) to within this.
POSE_ROW_TOL = 1e-3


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
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > POSE_ORTHO_TOL or det <= 0.0:
        raise JaxlocError(f"{where}: pose rotation is not a rotation (max |R^T R - I| = {err:.3g}, "
                          f"det = {det:.3g}; expected orthonormal with det +1 to within "
                          f"{POSE_ORTHO_TOL}); fix the pose file")
    return orthonormalize(T)


def read_pose_file(path: Path) -> np.ndarray:
    """A text file holding one 4x4 matrix (16 whitespace-separated numbers) -> rigid float64."""
    path = Path(path)
    if not path.is_file():
        raise JaxlocError(f"{path}: pose file not found")
    try:
        values = np.array(path.read_text().split(), dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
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
    for lineno, line in enumerate(path.read_text().splitlines(), start=1):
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
            return int(im.size[0]), int(im.size[1])
    except Exception:  # PIL raises several types for corrupt files
        raise JaxlocError(f"{path}: cannot read image header (corrupt or not an image)") from None


def require_file(path: Path, what: str) -> Path:
    if not Path(path).is_file():
        raise JaxlocError(f"{path}: {what} not found")
    return Path(path)


def read_depth_png_sized(path: Path, scale: float, height: int, width: int) -> np.ndarray:
    """:func:`read_depth_png` that also checks the size, naming the depth file when it is off."""
    from jaxloc.data.types import read_depth_png

    d = read_depth_png(path, scale)
    if d.shape != (height, width):
        raise JaxlocError(f"{path}: depth map is {d.shape[1]}x{d.shape[0]}, expected "
                          f"{width}x{height} (the colour image's size)")
    return d
