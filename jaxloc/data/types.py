"""The data types every reader returns: :class:`Frame` and :class:`Scene`.

Images are read lazily: a :class:`Frame` holds paths and a loader, and ``frame.rgb()`` /
``frame.depth()`` read (and validate) the file on each call, so a scene of thousands of frames
never sits in memory at once.
"""

from __future__ import annotations

import dataclasses
import json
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
    """

    name: str
    camera: Camera
    T_world_cam: np.ndarray
    load_rgb: Callable[[], np.ndarray]
    load_depth: Optional[Callable[[], np.ndarray]] = None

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

    def reference_identity(self) -> dict:
        """The references' identity by content (:func:`jaxloc.provenance.reference_identity`:
        file digests, poses, intrinsics), computed once per Scene; a copy is returned."""
        cached = self.__dict__.get("_reference_identity")
        if cached is None:
            from jaxloc.provenance import reference_identity

            cached = reference_identity(self)
            object.__setattr__(self, "_reference_identity", cached)  # frozen: cache only
        return json.loads(json.dumps(cached))


_JPEG_SOI, _JPEG_SOS, _JPEG_EOI = b"\xff\xd8", b"\xff\xda", b"\xff\xd9"
_PNG_SIGNATURE, _PNG_IEND = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"


def read_file_bytes(path: Path, what: str, allow_empty: bool = False) -> bytes:
    """The bytes of ``path``; one-line errors for a missing, unreadable or (unless
    ``allow_empty``) empty file."""
    path = Path(path)
    if not path.is_file():
        raise JaxlocError(f"{path}: {what} not found")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise JaxlocError(f"{path}: cannot read {what}: {e.strerror or e}") from None
    if not data and not allow_empty:
        raise JaxlocError(f"{path}: {what} is empty (0 bytes); re-export or remove it")
    return data


def _check_complete(path: Path, data: bytes, what: str) -> None:
    """Reject a JPEG or PNG that stops early (a cut-off copy or download).

    Decoders fill a truncated image with grey and only print a warning, so truncation is
    detected from the file structure: a JPEG's last start-of-scan marker must be followed by
    the end-of-image marker, and a PNG must contain its ``IEND`` chunk (bytes after either
    are ignored, as decoders do). Marker bytes cannot occur inside JPEG entropy-coded data
    (0xFF is stuffed there), so a marker seen after the last scan is a real one.
    """
    if data.startswith(_JPEG_SOI):
        sos = data.rfind(_JPEG_SOS)
        if sos < 0 or data.find(_JPEG_EOI, sos + 2) < 0:
            raise JaxlocError(f"{path}: {what} is truncated (JPEG has no end-of-image marker "
                              "after its last scan); re-copy or re-export it")
    elif data.startswith(_PNG_SIGNATURE) and data.rfind(_PNG_IEND) < 0:
        raise JaxlocError(f"{path}: {what} is truncated (PNG has no IEND chunk); re-copy or "
                          "re-export it")


def _decode(path: Path, data: bytes, flags: int, what: str) -> np.ndarray:
    import cv2

    _check_complete(path, data, what)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if img is None or img.size == 0:
        raise JaxlocError(f"{path}: cannot decode {what} (corrupt or not an image)")
    return img


def read_image_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1]; one-line error for a missing, empty, truncated or
    undecodable file."""
    import cv2

    path = Path(path)
    img = _decode(path, read_file_bytes(path, "image file"), cv2.IMREAD_COLOR, "image")
    return (img[:, :, ::-1].astype(np.float32) / 255.0)


def read_depth_png_raw(path: Path) -> np.ndarray:
    """A single-channel 16-bit depth PNG as its (H, W) uint16 values; an 8-bit, colour,
    truncated or undecodable file is a one-line error naming it."""
    import cv2

    path = Path(path)
    d = _decode(path, read_file_bytes(path, "depth file"), cv2.IMREAD_UNCHANGED, "depth")
    if d.ndim != 2:
        raise JaxlocError(f"{path}: depth image has {d.shape[2]} channels; expected a "
                          "single-channel 16-bit PNG")
    if d.dtype != np.uint16:
        bits = 8 * d.dtype.itemsize
        raise JaxlocError(f"{path}: depth image is {bits}-bit ({d.dtype}); expected a 16-bit "
                          "(uint16) PNG: re-export the depth as 16-bit")
    return d


def read_depth_png(path: Path, scale: float) -> np.ndarray:
    """uint16 depth PNG -> (H, W) float32 metres (value / scale), 0 where invalid."""
    return read_depth_png_raw(path).astype(np.float32) / np.float32(scale)
