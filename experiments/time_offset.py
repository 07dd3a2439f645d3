"""The time offset between a recording's ground-truth clock and its camera clock: a diagnosis
tool of :mod:`tum_pose_alignment` (next to it here, outside the package), tested by
``tests/test_time_offset.py``.

Motion capture and camera run on separate clocks; ground truth interpolated at the colour
timestamps ``t`` is wrong by the camera's angular velocity times the clock offset. With the
offset ``dt`` the pose of the frame stamped ``t`` is the ground truth at ``t + dt``.

Estimation (:func:`estimate_time_offset`): consecutive reference frames (time order) are
reprojected into each other with their sensor depth and the ground truth at ``t + dt``, and
``dt`` is the grid value that maximises the median reprojection PSNR
(:func:`jaxloc.rgbd_align.reprojection_psnr`) over those pairs. One scalar fitted to every pair
of the recording: the photometric agreement of many pairs peaks where the poses are
consistent, wherever the camera moves; a still camera leaves it flat, and the search then
keeps ``dt = 0`` (the peak must beat zero by ``min_gain_db``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from jaxloc.geometry import Camera

DT_GRID_S = tuple(np.round(np.arange(-0.05, 0.0501, 0.005), 4))
"""The offsets (s) :func:`estimate_time_offset` tries by default: +-50 ms in 5 ms steps."""


def frame_stamp(name: str) -> float:
    """Timestamp of a TUM colour frame from its file name (``rgb/<stamp>.png``)."""
    return float(Path(name).stem)


def read_scene_groundtruth(root: Path):
    """(t, positions, quaternions xyzw) of ``root/groundtruth.txt``."""
    from jaxloc.data.tum import read_groundtruth

    return read_groundtruth(Path(root) / "groundtruth.txt")


def pose_at(groundtruth, t: float) -> Optional[np.ndarray]:
    """Interpolated ``T_world_cam`` at time ``t``, or None outside / in a gap."""
    from jaxloc.data.tum import interpolate_pose

    return interpolate_pose(t, *groundtruth)[0]


def neighbour_pairs(T_world_cams) -> list[tuple[int, int]]:
    """Consecutive index pairs ``(i, i + 1)`` of frames listed in time order."""
    return [(i, i + 1) for i in range(len(T_world_cams) - 1)]


def pairs_median_psnr(pairs, groundtruth, dt: float, camera: Camera) -> float:
    """Median reprojection PSNR over ``pairs`` of ``((rgb_a, depth_a), (rgb_b, depth_b), t_a,
    t_b)`` with the ground truth at ``t + dt``; -inf when no pair has poses."""
    from jaxloc.rgbd_align import relative_pose, reprojection_psnr

    got = []
    for (rgb_a, depth_a), (rgb_b, _), t_a, t_b in pairs:
        T_a, T_b = pose_at(groundtruth, t_a + dt), pose_at(groundtruth, t_b + dt)
        if T_a is None or T_b is None:
            continue
        v = reprojection_psnr(rgb_a, depth_a, rgb_b, camera, relative_pose(T_a, T_b))
        if v is not None:
            got.append(v)
    return float(np.median(got)) if got else -np.inf


def estimate_time_offset(pairs, groundtruth, camera: Camera, grid=DT_GRID_S,
                         min_gain_db: float = 0.1) -> tuple[float, dict]:
    """``(dt, {dt: median PSNR})``: the grid offset with the best median PSNR over ``pairs``
    (as :func:`pairs_median_psnr`), refined by a parabola through it and its grid
    neighbours; 0 unless it beats ``dt = 0`` by ``min_gain_db``."""
    scores = {float(dt): pairs_median_psnr(pairs, groundtruth, float(dt), camera) for dt in grid}
    keys = sorted(scores)
    k = max(range(len(keys)), key=lambda i: scores[keys[i]])
    best = keys[k]
    if 0 < k < len(keys) - 1:
        y0, y1, y2 = scores[keys[k - 1]], scores[keys[k]], scores[keys[k + 1]]
        denom = y0 - 2 * y1 + y2
        if np.isfinite(denom) and denom < 0:
            best = keys[k] + 0.5 * (y0 - y2) / denom * (keys[k + 1] - keys[k])
    zero = pairs_median_psnr(pairs, groundtruth, 0.0, camera)
    if not scores[keys[k]] > zero + min_gain_db:
        return 0.0, scores
    return float(best), scores
