"""The ground-truth clock offset estimator recovers an offset injected into a synthetic
recording of the exactly rendered corner, and keeps 0 for a camera that does not move."""

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

from _rgbd_fixtures import CAMERA, pose, render  # noqa: E402
from jaxloc.geometry import rotation_to_quaternion  # noqa: E402
from time_offset import estimate_time_offset, pose_at  # noqa: E402

_RECOVER_S = 0.003


def _trajectory(t, rate):
    """T_world_cam at time t: panning about y and tilting about x, drifting along x."""
    return pose([0.05 * rate * t, 0.0, 0.0, 0.3 * rate * np.sin(2 * t), 0.6 * rate * t, 0.0])


def _groundtruth(rate):
    t = np.arange(0.0, 1.3, 0.01)
    T = np.stack([_trajectory(s, rate) for s in t])
    q_wxyz = np.asarray(rotation_to_quaternion(T[:, :3, :3]), np.float64)
    return t, T[:, :3, 3], q_wxyz[:, [1, 2, 3, 0]]


def _pairs(rate, dt_true):
    stamps = np.arange(0.1, 1.05, 0.1)
    frames = [render(_trajectory(s + dt_true, rate)) for s in stamps]  # the true pose at t + dt
    return [(frames[k], frames[k + 1], stamps[k], stamps[k + 1]) for k in range(len(stamps) - 1)]


def test_pose_at_interpolates_the_samples():
    gt = _groundtruth(1.0)
    assert np.allclose(pose_at(gt, 0.5), _trajectory(0.5, 1.0), atol=1e-5)
    assert pose_at(gt, 5.0) is None


@pytest.mark.parametrize("dt_true", [0.02, -0.013])
def test_recovers_injected_offset(dt_true):
    gt = _groundtruth(1.0)
    dt, scores = estimate_time_offset(_pairs(1.0, dt_true), gt, CAMERA)
    assert abs(dt - dt_true) < _RECOVER_S, (dt, scores)
    assert scores[0.0] < max(scores.values()) - 1.0


def test_still_camera_keeps_zero():
    gt = _groundtruth(0.0)
    dt, scores = estimate_time_offset(_pairs(0.0, 0.02), gt, CAMERA)
    assert dt == 0.0
