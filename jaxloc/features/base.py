"""The feature interface every extractor implements: :class:`Keypoints` and :class:`Extractor`.

An extractor does two things on an (H, W, 3) float32 RGB image in [0, 1]:

* ``detect(rgb, max_keypoints)`` -> :class:`Keypoints`: its own keypoints (pixels, u = column,
  v = row, pixel centres at integers), L2-normalised descriptors and scores (higher = better);
* ``describe(rgb, uv)`` -> (M, D) L2-normalised descriptors at arbitrary given pixels (a dense
  descriptor lookup; used for map points, whose pixel positions come from elsewhere).

Descriptor rows have unit L2 norm, except where the image gives no signal at all (e.g. SIFT on a
perfectly flat patch), where the row is all zeros: cosine similarity 0 with everything, so such
points never match.

``describe(rgb, detect(rgb, n).uv)`` equals ``detect(rgb, n).descriptors`` (to float rounding) for
every extractor here, so map descriptors built with ``describe`` match query descriptors from
``detect``.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol, runtime_checkable

import numpy as np

from jaxloc.errors import JaxlocError


@dataclasses.dataclass(frozen=True)
class Keypoints:
    """Detected keypoints of one image.

    Attributes:
        uv: (N, 2) float32 pixels (u = column, v = row).
        descriptors: (N, D) float32, L2-normalised rows.
        scores: (N,) float32, higher = better (sorted descending by the extractors here).
    """

    uv: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray

    def __post_init__(self):
        n = self.uv.shape[0]
        if (self.uv.ndim != 2 or self.uv.shape[1] != 2 or self.descriptors.ndim != 2
                or self.descriptors.shape[0] != n or self.scores.shape != (n,)):
            raise ValueError(f"inconsistent keypoint shapes: uv {self.uv.shape}, "
                             f"descriptors {self.descriptors.shape}, scores {self.scores.shape}")

    def __len__(self) -> int:
        return int(self.uv.shape[0])


@runtime_checkable
class Extractor(Protocol):
    """A scene-agnostic local feature: ``name``, descriptor dimension ``dim``, detect/describe."""

    name: str
    dim: int

    def detect(self, rgb: np.ndarray, max_keypoints: int) -> Keypoints:
        """(H, W, 3) float32 RGB in [0, 1] -> at most ``max_keypoints`` strongest keypoints."""
        ...

    def describe(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(H, W, 3) RGB and (M, 2) pixels -> (M, D) float32 L2-normalised descriptors."""
        ...


def check_rgb(rgb: np.ndarray, who: str) -> np.ndarray:
    """Validate an (H, W, 3) RGB image in [0, 1]; returns it as float32."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.shape[0] < 8 or rgb.shape[1] < 8:
        raise JaxlocError(f"{who}: image has shape {rgb.shape}, expected (H, W, 3) with H, W >= 8; "
                          "pass an RGB image")
    if rgb.dtype == np.uint8:
        raise JaxlocError(f"{who}: image is uint8; pass float32 RGB in [0, 1] (divide by 255)")
    return rgb.astype(np.float32, copy=False)


def check_uv(uv: np.ndarray, who: str) -> np.ndarray:
    """Validate (M, 2) finite pixel coordinates; returns them as float32."""
    uv = np.asarray(uv, dtype=np.float32)
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise JaxlocError(f"{who}: pixel array has shape {uv.shape}, expected (M, 2) (u, v)")
    if not np.all(np.isfinite(uv)):
        raise JaxlocError(f"{who}: pixel coordinates contain NaN/inf; drop those points first")
    return uv


def l2_normalise(x: np.ndarray, axis: int = -1, eps: float = 1e-12) -> np.ndarray:
    """Rows scaled to unit L2 norm (zero rows stay zero)."""
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return (x / np.maximum(n, eps)).astype(np.float32)
