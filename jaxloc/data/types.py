"""The data types every reader returns: :class:`Frame` and :class:`Scene`.

Images are read lazily: a :class:`Frame` holds paths and a loader, and ``frame.rgb()`` /
``frame.depth()`` read (and validate) the file on each call, so a scene of thousands of frames
never sits in memory at once.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Optional

import numpy as np

from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, is_rigid


@dataclasses.dataclass(frozen=True)
class Frame:
    """One posed image.

    Attributes:
        name: identifier, relative to the scene root (e.g. ``results/frame000010.jpg``);
            used as the key in ``poses.txt`` and per-query results.
        camera: pinhole intrinsics of the colour image.
        T_world_cam: (4, 4) float64 camera-to-world pose (OpenCV axes).
        load_rgb: returns (H, W, 3) float32 RGB in [0, 1].
        load_depth: returns (H, W) float32 depth in metres registered to the colour image,
            0 where invalid; ``None`` when the dataset has no depth.
        load_mask: returns (H, W) bool, True where pixels are usable; ``None`` = all usable.
    """

    name: str
    camera: Camera
    T_world_cam: np.ndarray
    load_rgb: Callable[[], np.ndarray]
    load_depth: Optional[Callable[[], np.ndarray]] = None
    load_mask: Optional[Callable[[], np.ndarray]] = None

    def __post_init__(self):
        if not is_rigid(self.T_world_cam):
            raise JaxlocError(f"{self.name}: pose is not a finite rigid 4x4 transform "
                              f"(got {np.asarray(self.T_world_cam).tolist()}); fix the pose file")

    @property
    def has_depth(self) -> bool:
        return self.load_depth is not None

    def rgb(self) -> np.ndarray:
        img = self.load_rgb()
        want = (self.camera.height, self.camera.width, 3)
        if img.shape != want:
            raise JaxlocError(f"{self.name}: colour image is {img.shape}, expected {want}")
        return img

    def depth(self) -> np.ndarray:
        if self.load_depth is None:
            raise JaxlocError(f"{self.name}: this scene has no depth; pass --depth-dir or use a "
                              "dataset with depth")
        d = self.load_depth()
        want = (self.camera.height, self.camera.width)
        if d.shape != want:
            raise JaxlocError(f"{self.name}: depth map is {d.shape}, expected {want} "
                              "(the colour image's size)")
        return d

    def mask(self) -> Optional[np.ndarray]:
        return None if self.load_mask is None else self.load_mask()


@dataclasses.dataclass(frozen=True)
class Scene:
    """A localisation scene: reference frames to build the map, query frames to localise.

    Attributes:
        name: scene name (folder name).
        root: the scene folder.
        references: frames with depth (for the map) and ground-truth poses.
        queries: frames to localise; their ``T_world_cam`` is the ground truth.
        metadata: free-form facts (dataset, depth source, subsampling, ...), JSON-serialisable.
    """

    name: str
    root: Path
    references: tuple[Frame, ...]
    queries: tuple[Frame, ...]
    metadata: dict = dataclasses.field(default_factory=dict)

    def validate(self) -> "Scene":
        if len(self.references) < 2:
            raise JaxlocError(f"{self.root}: scene has {len(self.references)} reference frame(s); "
                              "at least 2 are needed to build a map")
        return self


def read_image_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1]; one-line error for a missing or unreadable file."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise JaxlocError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise JaxlocError(f"{path}: cannot decode image (corrupt or not an image)")
    return (img[:, :, ::-1].astype(np.float32) / 255.0)


def read_depth_png(path: Path, scale: float) -> np.ndarray:
    """uint16 depth PNG -> (H, W) float32 metres (value / scale), 0 where invalid."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise JaxlocError(f"{path}: depth file not found")
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if d is None or d.ndim != 2:
        raise JaxlocError(f"{path}: cannot decode depth (expected a single-channel 16-bit PNG)")
    return d.astype(np.float32) / np.float32(scale)
