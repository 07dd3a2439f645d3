"""The 7-Scenes reader on the real sample in ../shared/data/7scenes-sample/stairs.

The key check is geometric: depth registered to the colour camera, back-projected with frame A's
pose and projected into frame B, must agree with B's registered depth. The sample's frames within
one sequence are only 1-55 mm apart (consecutive 30 Hz frames), which cannot tell a right from a
wrong registration, so the discriminating pairs are nearby frames of *different* sequences
(0.2-0.3 m and 40-46 degrees apart), where an unregistered depth map is off by ~6 cm.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxloc.data import load_scene
from jaxloc.data.sevenscenes import COLOR_CAMERA, DEPTH_CAMERA, _camera, register_depth
from jaxloc.geometry import Camera

# Median |z_projected - z_B| over co-visible pixels, metres. Measured on this sample (pairs
# seq-01/0 -> seq-03/0 and seq-02/0 -> seq-04/0): 0.75 cm and 1.5 cm with the f = 585 -> 525
# registration; 6.3 and 6.0 cm with the raw depth used as if registered (f_depth = 525); 5.5/5.6 cm
# and 5.4/7.3 cm with a depth focal of 530 / 650 (10 % off); f = 585 gives the smallest residual
# of 525, 530, 560, 585, 610, 650 on both pairs.
_REPROJ_TOL_M = 0.025
_BROKEN_MIN_M = 0.035
_OCCLUSION_M = 0.10  # a point more than this behind B's surface is occluded in B


@pytest.fixture
def stairs(shared_dir) -> Path:
    root = shared_dir / "data" / "7scenes-sample" / "stairs"
    if not root.is_dir():
        pytest.skip(f"{root} is absent")
    return root


def _frames(root: Path):
    s = load_scene("7scenes", data_dir=root, ref_step=1, query_step=1)
    return s, {f.name: f for f in (*s.references, *s.queries)}


def _raw_depth_m(root: Path, name: str) -> np.ndarray:
    d = cv2.imread(str(root / name.replace(".color.jpg", ".depth.png")), cv2.IMREAD_UNCHANGED)
    return np.where((d == 0) | (d == 65535), 0.0, d / 1000.0)


def reprojection_residual(depth_a, T_world_a, depth_b, T_world_b, cam: Camera) -> tuple[float, int]:
    """Median |z of A's points in B - B's depth| over pixels valid in both and not occluded."""
    v, u = np.nonzero(depth_a > 0)
    z = depth_a[v, u]
    xyz_a = np.stack([(u - float(cam.cx)) / float(cam.fx) * z,
                      (v - float(cam.cy)) / float(cam.fy) * z, z], -1)
    T_b_a = np.linalg.inv(T_world_b) @ T_world_a
    xyz_b = xyz_a @ T_b_a[:3, :3].T + T_b_a[:3, 3]
    zb = xyz_b[:, 2]
    ub = np.rint(float(cam.fx) * xyz_b[:, 0] / zb + float(cam.cx)).astype(int)
    vb = np.rint(float(cam.fy) * xyz_b[:, 1] / zb + float(cam.cy)).astype(int)
    inside = (zb > 0.1) & (ub >= 0) & (ub < cam.width) & (vb >= 0) & (vb < cam.height)
    d_b = depth_b[vb[inside], ub[inside]]
    r = zb[inside] - d_b
    keep = (d_b > 0) & (r < _OCCLUSION_M)
    return float(np.median(np.abs(r[keep]))), int(keep.sum())


def test_sample_counts_poses_and_defaults(stairs):
    s, frames = _frames(stairs)
    assert len(s.references) == 6 and len(s.queries) == 6
    assert s.metadata["train_sequences"] == ["seq-02", "seq-03"]
    assert s.metadata["test_sequences"] == ["seq-01", "seq-04"]
    f = frames["seq-01/frame-000000.color.jpg"]
    raw = np.loadtxt(stairs / "seq-01" / "frame-000000.pose.txt")
    np.testing.assert_allclose(f.T_world_cam, raw, atol=2e-4)  # ~1.5e-4 non-orthonormality
    R = f.T_world_cam[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(f.T_world_cam[:3, 3], [-1.4903377, -0.49737796, -0.054694783],
                               atol=1e-7)
    assert f.rgb().shape == (480, 640, 3)
    default = load_scene("7scenes", data_dir=stairs.parent, scene="stairs")
    assert [g.name for g in default.references] == ["seq-02/frame-000000.color.jpg",
                                                    "seq-03/frame-000000.color.jpg"]
    assert len(default.queries) == 2 and default.metadata["query_step"] == 10


def test_sample_registered_depth_values(stairs):
    s, frames = _frames(stairs)
    name = "seq-02/frame-000001.color.jpg"
    d = frames[name].depth()
    raw = _raw_depth_m(stairs, name)
    assert d.shape == (480, 640) and d.dtype == np.float32
    # the principal point maps to itself; the border outside the depth camera's view is empty
    assert raw[240, 320] > 0 and d[240, 320] == np.float32(raw[240, 320])
    assert np.all(d[:, :33] == 0) and np.all(d[:, 607:] == 0)
    assert np.all(d[:25] == 0) and np.all(d[455:] == 0)
    # a zoom by 525/585 about the centre: depth pixel (u, v) -> colour (u', v')
    u, v = 500, 400
    uc, vc = int(np.rint(525 / 585 * (u - 320) + 320)), int(np.rint(525 / 585 * (v - 240) + 240))
    assert raw[v, u] > 0 and abs(d[vc, uc] - raw[v, u]) < 0.02
    # same depth values, same range (metres), nearly all valid depth kept
    assert 0.3 < np.median(d[d > 0]) < 4.0
    np.testing.assert_allclose(np.median(d[d > 0]), np.median(raw[raw > 0]), atol=0.02)
    assert 0.95 < np.count_nonzero(d) / np.count_nonzero(raw) * (585 / 525) ** 2 < 1.02  # 0.9998


@pytest.mark.parametrize("a,b", [("seq-01/frame-000000", "seq-03/frame-000000"),
                                 ("seq-02/frame-000000", "seq-04/frame-000000")])
def test_registered_depth_reprojects_between_nearby_frames(stairs, a, b):
    _, frames = _frames(stairs)
    fa, fb = frames[a + ".color.jpg"], frames[b + ".color.jpg"]
    cam = fa.camera
    good, n = reprojection_residual(fa.depth(), fa.T_world_cam, fb.depth(), fb.T_world_cam, cam)
    assert n > 20000
    assert good < _REPROJ_TOL_M, (a, b, good)
    # broken registrations fail the same check: raw depth taken as registered (f_depth = 525),
    # and a depth focal 10 % off (f = 650 and f = 530) in the registration
    raw_a, raw_b = _raw_depth_m(stairs, fa.name), _raw_depth_m(stairs, fb.name)
    broken = [reprojection_residual(raw_a, fa.T_world_cam, raw_b, fb.T_world_cam, cam)[0]]
    for f_wrong in (650.0, 530.0):
        dcam = Camera.create(f_wrong, f_wrong, 320.0, 240.0, 640, 480)
        broken.append(reprojection_residual(register_depth(raw_a, dcam, cam), fa.T_world_cam,
                                            register_depth(raw_b, dcam, cam), fb.T_world_cam,
                                            cam)[0])
    assert min(broken) > _BROKEN_MIN_M, (a, b, broken)
    assert min(broken) > 2.0 * good


def test_same_sequence_nearby_frames_agree(stairs):
    _, frames = _frames(stairs)
    for seq in ("seq-01", "seq-02", "seq-03", "seq-04"):
        fa = frames[f"{seq}/frame-000000.color.jpg"]
        fb = frames[f"{seq}/frame-000002.color.jpg"]
        r, n = reprojection_residual(fa.depth(), fa.T_world_cam, fb.depth(), fb.T_world_cam,
                                     fa.camera)
        assert n > 100000 and r < 0.02, (seq, r)


def test_registration_matches_reprojection_with_depth_camera(stairs):
    """Registering then using the colour camera == using the raw depth with the depth camera
    (identity extrinsic): the two residuals agree to within resampling noise."""
    _, frames = _frames(stairs)
    fa = frames["seq-01/frame-000000.color.jpg"]
    fb = frames["seq-03/frame-000000.color.jpg"]
    reg, _ = reprojection_residual(fa.depth(), fa.T_world_cam, fb.depth(), fb.T_world_cam,
                                   fa.camera)
    raw, _ = reprojection_residual(_raw_depth_m(stairs, fa.name), fa.T_world_cam,
                                   _raw_depth_m(stairs, fb.name), fb.T_world_cam,
                                   _camera(DEPTH_CAMERA))
    assert abs(reg - raw) < 0.002
    assert _camera(COLOR_CAMERA).fx == np.float32(525.0)
