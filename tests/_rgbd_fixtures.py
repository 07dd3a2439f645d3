"""An exactly rendered RGB-D room corner (three textured planes) for alignment tests.

The world has the planes z = 3, x = 1.2 and y = 0.9 (camera at the origin looking +z sees the
corner); each is textured by smooth sinusoids of its two in-plane coordinates, so colour and
depth at any pose are closed forms (ray-plane intersection), with no renderer involved.
"""

from __future__ import annotations

import numpy as np

from jaxloc.geometry import Camera, se3_exp

W, H = 96, 72
CAMERA = Camera.create(80.0, 80.0, (W - 1) / 2, (H - 1) / 2, W, H)
_PLANES = ((2, 3.0), (0, 1.2), (1, 0.9))  # (axis, offset): the plane x[axis] = offset


def _texture(a: np.ndarray, b: np.ndarray, axis: int) -> np.ndarray:
    f = 1.0 + 0.7 * axis
    c = [0.5 + 0.2 * np.sin(f * 7 * a + 1.3 * k + axis) * np.cos(f * 5 * b - 0.7 * k)
         + 0.1 * np.sin(3 * a + 11 * b + k) for k in range(3)]
    return np.clip(np.stack(c, -1), 0.0, 1.0)


def render(T_world_cam: np.ndarray, gain: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(rgb (H, W, 3) float32, depth (H, W) float32) of the corner seen from ``T_world_cam``."""
    T = np.asarray(T_world_cam, np.float64)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    d_cam = np.stack([(u - CAMERA.cx) / CAMERA.fx, (v - CAMERA.cy) / CAMERA.fy, np.ones_like(u)], -1)
    d_world = d_cam @ T[:3, :3].T
    o = T[:3, 3]
    best_t = np.full((H, W), np.inf)
    rgb = np.zeros((H, W, 3))
    for axis, off in _PLANES:
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (off - o[axis]) / d_world[..., axis]
        hit = (t > 0) & (t < best_t)
        x = o + t[..., None] * d_world
        others = [k for k in range(3) if k != axis]
        tex = _texture(x[..., others[0]], x[..., others[1]], axis)
        rgb = np.where(hit[..., None], tex, rgb)
        best_t = np.where(hit, t, best_t)
    depth = np.where(np.isfinite(best_t), best_t, 0.0)  # d_cam has z = 1: t is camera z
    return np.clip(rgb * gain, 0, 1).astype(np.float32), depth.astype(np.float32)


def pose(xi) -> np.ndarray:
    """``T_world_cam`` from a tangent (v, w)."""
    return np.asarray(se3_exp(np.asarray(xi, np.float32)), np.float64)
