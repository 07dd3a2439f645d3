"""OpenCV SIFT with RootSIFT normalisation: the default extractor (it needs no weights).

* ``detect``: difference-of-Gaussian keypoints (OpenCV ``SIFT.detect``), the strongest
  ``max_keypoints`` by response; their descriptors are ``describe`` at the keypoint pixels, so query
  descriptors (detect) and map descriptors (describe) are computed the same way.
* ``describe(rgb, uv)``: a SIFT descriptor at each given pixel with a fixed support
  (``cv2.KeyPoint`` size :attr:`SiftConfig.size` = 12 px, i.e. a 4x4-cell window of about 72 px),
  rotated to the dominant gradient orientation at that pixel (OpenCV's 36-bin orientation
  histogram at sigma = size / 2, computed here because OpenCV only orients its own detections),
  sampled on an OpenCV pyramid octave (:attr:`SiftConfig.descriptor_octave`), then RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, square root; the rows then have unit
  L2 norm.

Why oriented: a camera rolls, and an upright descriptor stops matching past a small roll,
while the oriented one is defined at any pixel at the cost of a few matches at zero roll
(``tests/test_features_sift.py::test_oriented_beats_upright_under_roll`` checks it; the
measured sweep is in the README). Set ``SiftConfig(upright=True)`` for strictly upright
cameras.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from jaxloc.errors import JaxlocError
from jaxloc.features.base import Keypoints, check_rgb, check_uv


@dataclasses.dataclass(frozen=True)
class SiftConfig:
    """SIFT settings."""

    size: float = 12.0
    """cv2.KeyPoint size (diameter, pixels) used by ``describe``; the descriptor window is ~6x this."""
    upright: bool = False
    """True: angle 0 for every descriptor; False: dominant gradient orientation at each pixel."""
    contrast_threshold: float = 0.04
    """OpenCV SIFT contrastThreshold for ``detect``."""
    edge_threshold: float = 10.0
    """OpenCV SIFT edgeThreshold for ``detect``."""
    n_octave_layers: int = 3
    """OpenCV SIFT nOctaveLayers for ``detect``."""
    first_octave: int = -1
    """Octave ``detect`` starts at: -1 = OpenCV's own (the image doubled before the first
    octave, which holds most of the detection cost), 0 = detect on the image halved
    (``cv2.pyrDown``), which OpenCV doubles back to the input's size: the pyramid starts at
    the input's resolution, as VLFeat's ``first_octave=0``, for about a quarter of the
    detection work, without the finest-scale keypoints. Descriptors are the same either way
    (``describe`` at a fixed size on the full image)."""
    descriptor_octave: int | None = None
    """OpenCV pyramid octave ``o`` whose first layer (the input blurred to 1.6 * 2^o pixels,
    subsampled by 2^o) the descriptor samples; its window covers the same image area at any
    octave, with 4^o fewer samples than at the input's resolution. None: the finest octave
    where the scale sigma = size / 2 is still >= 2 of its pixels (1 at size 12). 2 at size 12
    (the octave whose blur is nearest the scale, where OpenCV would describe its own keypoint
    of that size): a quarter of the sampling work for a blurrier descriptor that finds
    slightly fewer PnP inliers (the benchmark times it: ``sift_ours_descriptor_octave2``)."""
    num_threads: int | None = None
    """``cv2.setNumThreads`` for OpenCV's SIFT, set once by the extractor (None = leave
    OpenCV's setting; its pyramid is parallel, so with fewer cores than OpenCV assumes a
    lower count avoids oversubscription)."""


def to_gray_uint8(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) float RGB in [0, 1] -> (H, W) uint8 luminance (OpenCV RGB2GRAY weights)."""
    import cv2

    u8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(u8), cv2.COLOR_RGB2GRAY)


_ORIENTATION_CHUNK = 64
"""Keypoints per histogram pass in :func:`dominant_orientations` (bounds its buffers)."""


@functools.lru_cache(maxsize=8)
def _window_weight(r: int, sigma: float) -> np.ndarray:
    """(2r+1, 2r+1) float32 Gaussian weights (sigma_w = 1.5 sigma) of the orientation window,
    row-major offsets (read-only, cached)."""
    off = np.arange(-r, r + 1)
    oy, ox = np.meshgrid(off, off, indexing="ij")
    weight = np.exp(-(ox ** 2 + oy ** 2) / (2.0 * (1.5 * sigma) ** 2)).astype(np.float32)
    weight.flags.writeable = False
    return weight


def dominant_orientations(gray: np.ndarray, uv_pixels: np.ndarray, sigma: float) -> np.ndarray:
    """Dominant gradient orientation at each pixel, as OpenCV's SIFT computes it for a keypoint.

    A 36-bin histogram of gradient orientations in a (2r+1)^2 window, r = round(4.5 sigma), on the
    image blurred by ``sigma``, weighted by magnitude * exp(-|d|^2 / (2 (1.5 sigma)^2)), smoothed
    with [1 4 6 4 1] / 16, peak refined by a parabola.

    Args:
        gray: (H, W) image (any numeric dtype).
        uv_pixels: (M, 2) pixels (u = column, v = row).
        sigma: the scale (pixels); OpenCV uses KeyPoint.size / 2.
    Returns:
        (M,) float32 angles in degrees in [0, 360), in cv2.KeyPoint.angle convention.
    """
    import cv2

    img = cv2.GaussianBlur(gray.astype(np.float32, copy=False), (0, 0), sigma)
    h, w = img.shape
    n_bins = 36
    r = int(round(4.5 * sigma))
    n = 2 * r + 1
    # padded by r with magnitude 0 (the one-pixel border too: OpenCV skips it), so the window of
    # pixel (v, u) is the n x n block at (v, u) of the padded image; gradients only on the
    # interior, written in place
    weight = _window_weight(r, float(sigma))
    dx = img[1:-1, 2:] - img[1:-1, :-2]
    dy = img[:-2, 1:-1] - img[2:, 1:-1]  # up is positive, as in OpenCV's calcOrientationHist
    mag = np.zeros((h + 2 * r, w + 2 * r), np.float32)
    bins = np.zeros((h + 2 * r, w + 2 * r), np.uint8)
    inner = (slice(r + 1, r + h - 1), slice(r + 1, r + w - 1))
    np.hypot(dx, dy, out=mag[inner])
    angle = np.arctan2(dy, dx)
    angle *= n_bins / (2 * np.pi)
    np.rint(angle, out=angle)
    np.remainder(angle, n_bins, out=angle)  # integral values: exact, in [0, n_bins)
    bins[inner] = angle
    m = uv_pixels.shape[0]
    u = np.clip(np.rint(uv_pixels[:, 0]).astype(np.int64), 0, w - 1)
    v = np.clip(np.rint(uv_pixels[:, 1]).astype(np.int64), 0, h - 1)
    # the windows as block copies from strided views (no index arrays), in chunks of keypoints:
    # one (M, n, n) gather at once is megabytes of fresh pages per call, whose page faults cost
    # more than the gather; the per-keypoint sums are in the same (row-major) order either way
    mag_blocks = np.lib.stride_tricks.sliding_window_view(mag, (n, n))
    bin_blocks = np.lib.stride_tricks.sliding_window_view(bins, (n, n))
    chunk = _ORIENTATION_CHUNK
    flat = np.empty((min(m, chunk), n, n), np.int64)  # int64: bincount's index type
    bin_base = (np.arange(flat.shape[0], dtype=np.int64) * n_bins)[:, None, None]
    hist = np.empty((m, n_bins), np.float64)
    for s in range(0, m, chunk):
        c = min(chunk, m - s)
        vals = mag_blocks[v[s:s + c], u[s:s + c]]
        vals *= weight
        np.add(bin_blocks[v[s:s + c], u[s:s + c]], bin_base[:c], out=flat[:c])
        hist[s:s + c] = np.bincount(flat[:c].ravel(), weights=vals.ravel(),
                                    minlength=c * n_bins).reshape(c, n_bins)
    hist = ((np.roll(hist, 2, 1) + np.roll(hist, -2, 1)) / 16.0
            + (np.roll(hist, 1, 1) + np.roll(hist, -1, 1)) * (4.0 / 16.0) + hist * (6.0 / 16.0))
    k = hist.argmax(1)
    rows = np.arange(m)
    left, centre, right = hist[rows, (k - 1) % n_bins], hist[rows, k], hist[rows, (k + 1) % n_bins]
    den = left - 2.0 * centre + right
    ok = np.abs(den) > 1e-12
    offset = np.where(ok, 0.5 * (left - right) / np.where(ok, den, 1.0), 0.0)
    peak = np.mod(k + offset, n_bins)
    return np.mod(360.0 - peak * (360.0 / n_bins), 360.0).astype(np.float32)


def _orientation_octave(size: float) -> int:
    """The finest pyramid octave (image / 2^o) where the scale sigma = size / 2 is still >= 2
    of its pixels: the orientation's octave, and the default descriptor octave."""
    return max(0, int(np.floor(np.log2(size / 4.0))))


def root_sift(desc: np.ndarray, eps: float = 1e-12) -> np.ndarray:
    """RootSIFT: L1-normalise, element-wise sqrt, then L2-normalise (already ~unit)."""
    d = np.maximum(desc.astype(np.float32), 0.0)
    d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), eps))
    return (d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), eps)).astype(np.float32)


class SiftExtractor:
    """SIFT keypoints + fixed-size oriented RootSIFT descriptors (see the module docstring)."""

    name = "sift"
    dim = 128

    def __init__(self, config: SiftConfig = SiftConfig()):
        import cv2

        if config.first_octave not in (-1, 0):
            raise JaxlocError(f"sift: first_octave must be -1 or 0, got {config.first_octave}; "
                              "use -1 (OpenCV's) or 0 (faster)")
        if config.descriptor_octave is not None and not 0 <= config.descriptor_octave <= 4:
            raise JaxlocError(f"sift: descriptor_octave must be in [0, 4] or None, got "
                              f"{config.descriptor_octave}; use None (the octave of the "
                              "descriptor's scale)")
        if config.num_threads is not None:
            cv2.setNumThreads(int(config.num_threads))
        self.config = config
        self.descriptor_octave = (_orientation_octave(config.size)
                                  if config.descriptor_octave is None
                                  else int(config.descriptor_octave))
        """The pyramid octave the descriptors sample (:attr:`SiftConfig.descriptor_octave`)."""
        default = SiftConfig()
        self.descriptor_id = (None if (config.size, config.upright, self.descriptor_octave)
                              == (default.size, default.upright, _orientation_octave(default.size))
                              else f"rootsift size={config.size:g} "
                              f"{'upright' if config.upright else 'oriented'} "
                              f"octave={self.descriptor_octave}")
        """How descriptors are computed where they are not the default ones (None): recorded in
        a map's provenance (:func:`jaxloc.provenance.extractor_identity`), so a map of other
        descriptors is stale while maps of the default descriptors stay valid."""
        self._sift = cv2.SIFT_create(0, config.n_octave_layers, config.contrast_threshold,
                                     config.edge_threshold)

    def detect(self, rgb: np.ndarray, max_keypoints: int) -> Keypoints:
        """(H, W, 3) RGB in [0, 1] -> the ``max_keypoints`` strongest DoG keypoints (by response).

        Keypoints OpenCV duplicates for secondary orientations are merged (one per position).
        """
        rgb = check_rgb(rgb, "sift.detect")
        import cv2

        gray = to_gray_uint8(rgb)
        halved = self.config.first_octave == 0
        kps = self._sift.detect(cv2.pyrDown(gray) if halved else gray, None)
        if not kps or max_keypoints <= 0:
            return Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, self.dim), np.float32),
                             np.zeros((0,), np.float32))
        # pyrDown's output pixel i is centred on input pixel 2 i
        uv = cv2.KeyPoint_convert(kps).astype(np.float32, copy=False) * (2.0 if halved else 1.0)
        resp = np.array([k.response for k in kps], np.float32)
        order = np.argsort(-resp, kind="stable")
        uv, resp = uv[order], resp[order]
        # one per position at 1/16 px: the first (strongest) of each; a 1-D key (the rows in
        # lexicographic order) instead of np.unique(axis=0), which sorts structured rows
        q = np.round(uv * 16).astype(np.int64)
        q -= q.min(0)
        _, first = np.unique(q[:, 0] * (q[:, 1].max() + 1) + q[:, 1], return_index=True)
        keep = np.sort(first)[:max_keypoints]
        uv, resp = uv[keep], resp[keep]
        return Keypoints(uv, self._describe_gray(gray, uv), resp)

    def describe(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(H, W, 3) RGB, (M, 2) pixels -> (M, 128) RootSIFT at those pixels.

        Pixels outside the image are clamped to its border before description. A perfectly flat
        patch (no gradient) gets an all-zero row.
        """
        rgb = check_rgb(rgb, "sift.describe")
        uv = check_uv(uv, "sift.describe")
        return self._describe_gray(to_gray_uint8(rgb), uv)

    def _describe_gray(self, gray: np.ndarray, uv: np.ndarray) -> np.ndarray:
        import cv2

        if uv.shape[0] == 0:
            return np.zeros((0, self.dim), np.float32)
        h, w = gray.shape
        uv = np.stack([np.clip(uv[:, 0], 0, w - 1), np.clip(uv[:, 1], 0, h - 1)], 1)
        size = float(self.config.size)
        octave = _orientation_octave(size)
        desc_octave = self.descriptor_octave
        if self.config.upright:
            angles = np.zeros(uv.shape[0], np.float32)
        else:
            small = gray
            for _ in range(octave):
                small = cv2.pyrDown(small)  # output pixel i is centred on input pixel 2 i
            sigma = size / 2.0 / 2 ** octave
            angles = dominant_orientations(small, uv / 2 ** octave, sigma)
        # KeyPoint.octave = the pyramid octave compute samples (layer 0): it builds the pyramid
        # up to that octave only
        kps = [cv2.KeyPoint(float(u), float(v), size, float(a), 0.0, desc_octave)
               for (u, v), a in zip(uv.tolist(), angles.tolist())]
        out_kps, desc = self._sift.compute(gray, kps)
        if desc is None or len(out_kps) != len(kps):
            raise RuntimeError(f"OpenCV SIFT returned {0 if desc is None else len(out_kps)} "
                               f"descriptors for {len(kps)} keypoints")
        return root_sift(desc)
