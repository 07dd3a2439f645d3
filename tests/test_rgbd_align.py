"""Direct RGB-D alignment on an exactly rendered corner: a known injected pose error is
recovered; the reprojection PSNR peaks at the true relative pose."""

import numpy as np
import pytest

from _rgbd_fixtures import CAMERA, pose, render
from jaxloc.geometry import pose_error
from jaxloc.rgbd_align import AlignConfig, align_pair, relative_pose, reprojection_psnr

T_WORLD_A = pose([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
T_WORLD_B = pose([0.06, -0.03, 0.05, 0.02, -0.04, 0.03])
# the injected error: 1.5 cm and about 1 deg on the start of the relative pose
ERROR = pose([0.01, -0.008, 0.008, 0.012, -0.008, 0.01])
_RECOVER_M, _RECOVER_DEG = 1e-3, 0.05
# every pixel of the small test image, no blur: the closed-form corner has no noise to average
_CONFIG = AlignConfig(pixel_step=1, blur_sigmas=(0.0,), max_steps=100)


@pytest.fixture(scope="module")
def frames():
    return render(T_WORLD_A), render(T_WORLD_B)


@pytest.mark.parametrize("gain", [1.0, 1.3])
def test_align_pair_recovers_injected_error(frames, gain):
    (rgb_a, d_a), (rgb_b, d_b) = frames
    rgb_b = np.clip(rgb_b * gain, 0, 1)  # another exposure: the gain is estimated with the pose
    T_true = relative_pose(T_WORLD_A, T_WORLD_B)
    T0 = ERROR @ T_true
    err0 = pose_error(T_true, T0)
    out = align_pair(rgb_a, d_a, rgb_b, d_b, CAMERA, T0, _CONFIG)
    assert out.ok
    err_t, err_r = (float(x) for x in pose_error(T_true, out.T_b_a))
    assert float(err0[0]) > 10 * _RECOVER_M
    assert err_t < _RECOVER_M and err_r < _RECOVER_DEG, (err_t, err_r)


def test_reprojection_psnr_peaks_at_true_pose(frames):
    (rgb_a, d_a), (rgb_b, _) = frames
    T_true = relative_pose(T_WORLD_A, T_WORLD_B)
    at_true = reprojection_psnr(rgb_a, d_a, rgb_b, CAMERA, T_true, step=2)
    at_wrong = reprojection_psnr(rgb_a, d_a, rgb_b, CAMERA, ERROR @ T_true, step=2)
    assert at_true > 35 and at_wrong < at_true - 10, (at_true, at_wrong)
    # a gain change costs PSNR unless fitted
    darker = rgb_b * 0.7
    assert reprojection_psnr(rgb_a, d_a, darker, CAMERA, T_true, step=2) < at_true - 10
    assert reprojection_psnr(rgb_a, d_a, darker, CAMERA, T_true, step=2,
                             fit_exposure=True) > at_true - 3


def test_no_overlap_is_not_aligned(frames):
    (rgb_a, d_a), (rgb_b, d_b) = frames
    far = pose([5.0, 0, 0, 0, 0, 0])  # every point lands outside b
    out = align_pair(rgb_a, d_a, rgb_b, d_b, CAMERA, far)
    assert not out.ok and np.array_equal(out.T_b_a, far)
    assert reprojection_psnr(rgb_a, d_a, rgb_b, CAMERA, far) is None
