"""TUM RGB-D reader: a synthetic sequence written here in TUM's layout, and the shared
``tum-fr1-rpy`` sample (TUM RGB-D benchmark, CC BY 4.0, Sturm et al., IROS 2012)."""

from __future__ import annotations

import argparse
import itertools

import cv2
import numpy as np
import pytest

from jaxloc.cli import add_scene_args, scene_from_args
from jaxloc.data import load_scene, selection_summary
from jaxloc.data.tum import (DEPTH_SCALE, MAX_DEPTH_DT, SENSORS, _undistort_maps, associate,
                             slerp)
from jaxloc.errors import JaxlocError

_POSE_TOL = 1e-9    # interpolation is float64 throughout
_CAM_TOL = 1e-4     # intrinsics are stored float32
W, H = 32, 24       # tiny images; intrinsics scale from TUM's 640x480

# Ground truth at 100 Hz over [100.00, 101.00] with a 100 ms dropout in (100.70, 100.80).
GT_STAMPS = [round(100.0 + 0.01 * k, 2) for k in range(101)
             if not 100.70 < round(100.0 + 0.01 * k, 2) < 100.80]
AXIS = np.array([1.0, 2.0, -2.0]) / 3.0
# (colour stamp, depth stamp or None). Each colour frame lies halfway between two GT samples.
FRAMES = [
    (100.105, 100.108), (100.205, 100.201), (100.305, 100.310),
    (100.405, 100.430),  # depth 25 ms away: no pair
    (100.505, 100.502), (100.605, 100.607),
    (100.755, 100.756),  # inside the ground-truth dropout
    (100.855, 100.853), (100.905, 100.909),
    (101.505, 101.501),  # after the last ground-truth sample
]
ASSOCIATED = [0, 1, 2, 4, 5, 7, 8]


def _true_pose(t: float) -> np.ndarray:
    """Rotation about a fixed axis at constant rate, translation linear in t: the pose that
    slerp + lerp between samples of it reproduces exactly."""
    a = 1.2 * (t - 100.0)
    K = np.array([[0, -AXIS[2], AXIS[1]], [AXIS[2], 0, -AXIS[0]], [-AXIS[1], AXIS[0], 0]])
    T = np.eye(4)
    T[:3, :3] = np.eye(3) + np.sin(a) * K + (1 - np.cos(a)) * K @ K
    T[:3, 3] = [0.3 * (t - 100.0), -0.2 + 0.1 * (t - 100.0), 1.5]
    return T


def _gt_line(t: float, norm: float = 1.0) -> str:
    a = 1.2 * (t - 100.0)
    q_xyzw = np.r_[np.sin(a / 2) * AXIS, np.cos(a / 2)] * norm
    p = _true_pose(t)[:3, 3]
    return f"{t:.4f} " + " ".join(f"{v:.17g}" for v in np.r_[p, q_xyzw]) + "\n"


def _write_sequence(root, frames=FRAMES, name="rgbd_dataset_freiburg3_synthetic", w=W, h=H):
    seq = root / name
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    header = "# comment\n# file: 'synthetic.bag'\n# timestamp filename\n"
    rgb_lines, depth_lines = [header], [header]
    for k, (tc, td) in enumerate(frames):
        img = np.zeros((h, w, 3), np.uint8)
        img[:] = (20 * k, 100, 200 - 10 * k)  # BGR
        assert cv2.imwrite(str(seq / f"rgb/{tc:.6f}.png"), img)
        rgb_lines.append(f"{tc:.6f} rgb/{tc:.6f}.png\n")
        assert cv2.imwrite(str(seq / f"depth/{td:.6f}.png"),
                           np.full((h, w), 5000 + 500 * k, np.uint16))
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png\n")
    (seq / "rgb.txt").write_text("".join(rgb_lines))
    (seq / "depth.txt").write_text("".join(depth_lines))
    (seq / "groundtruth.txt").write_text(
        "# ground truth trajectory\n# timestamp tx ty tz qx qy qz qw\n"
        + "".join(_gt_line(t) for t in GT_STAMPS))
    return seq


@pytest.fixture
def seq(tmp_path):
    return _write_sequence(tmp_path)


def _index(frame) -> int:
    """Which FRAMES entry a loaded frame is (by its colour timestamp)."""
    t = float(frame.name.split("/")[1][:-4])
    return [round(tc, 6) for tc, _ in FRAMES].index(round(t, 6))


# ---------------------------------------------------------------- association, poses, split

def test_association_poses_and_default_split(seq, capsys):
    scene = load_scene("tum", data_dir=seq)
    err = capsys.readouterr().err
    assert "skipped 1 colour frame(s) without depth within 20 ms, 1 outside" in err
    assert "1 in ground-truth gaps" in err
    md = scene.metadata
    assert (md["num_associated"], md["skipped_no_depth"], md["skipped_outside_groundtruth"],
            md["skipped_groundtruth_gap"]) == (7, 1, 1, 1)
    assert [_index(f) for f in scene.references] == ASSOCIATED[0::2]
    assert [_index(f) for f in scene.queries] == ASSOCIATED[1::2]
    for f in scene.references + scene.queries:
        k = _index(f)
        tc = FRAMES[k][0]
        # halfway between two samples: slerp + lerp of the closed-form trajectory
        np.testing.assert_allclose(f.T_world_cam, _true_pose(tc), atol=_POSE_TOL)
        np.testing.assert_allclose(f.depth(), (5000 + 500 * k) / DEPTH_SCALE, rtol=1e-6)
        assert f.depth().dtype == np.float32
        np.testing.assert_array_equal(np.round(f.rgb()[0, 0] * 255), [200 - 10 * k, 100, 20 * k])
        assert (f.depth() > 0).all()  # freiburg3: no distortion, nothing to undistort
    cam = scene.references[0].camera
    fr3 = SENSORS["freiburg3"]
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy],
                               [fr3.fx * W / 640, fr3.fy * H / 480,
                                (fr3.cx + 0.5) * W / 640 - 0.5, (fr3.cy + 0.5) * H / 480 - 0.5],
                               rtol=_CAM_TOL)
    assert md["intrinsics_source"] == "freiburg3 (from the folder name)"
    assert selection_summary(scene) == ("tum: 4 references, 3 queries (every other frame; "
                                        "--split, --ref-step, --query-step change this)")


def test_pose_halfway_between_samples_closed_form(seq):
    """Independent of the trajectory model: the midpoint of two samples is the normalised
    quaternion sum (slerp at 1/2) and the mean translation."""
    gt = np.loadtxt(seq / "groundtruth.txt")
    i = GT_STAMPS.index(100.1)
    q = gt[i, 4:] + gt[i + 1, 4:]
    x, y, z, w = q / np.linalg.norm(q)
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                  [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                  [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    first = load_scene("tum", data_dir=seq).references[0]
    assert first.name == "rgb/100.105000.png"
    np.testing.assert_allclose(first.T_world_cam[:3, :3], R, atol=_POSE_TOL)
    np.testing.assert_allclose(first.T_world_cam[:3, 3], (gt[i, 1:4] + gt[i + 1, 1:4]) / 2,
                               atol=_POSE_TOL)


def test_slerp_takes_the_short_arc():
    q0 = np.array([0.0, 0.0, 0.0, 1.0])
    q1 = -np.array([0.0, 0.0, np.sin(0.2), np.cos(0.2)])  # same rotation, opposite sign
    np.testing.assert_allclose(slerp(q0, q1, 0.5), [0, 0, np.sin(0.1), np.cos(0.1)], atol=1e-12)


def _associate_py(first: dict, second: dict, max_difference: float) -> list:
    """TUM's associate.py, verbatim apart from names (the O(n^2) reference)."""
    first_keys, second_keys = list(first), list(second)
    potential = sorted((abs(a - b), a, b) for a in first_keys for b in second_keys
                       if abs(a - b) < max_difference)
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    return sorted(matches)


def test_associate_matches_tum_associate_py():
    rng = np.random.default_rng(0)
    for _ in range(20):
        t_rgb = np.sort(rng.uniform(0, 1, 40))
        t_depth = rng.uniform(0, 1, 45)
        pairs = associate(t_rgb, t_depth, MAX_DEPTH_DT)
        want = _associate_py({t: 0 for t in t_rgb}, {t: 0 for t in t_depth}, MAX_DEPTH_DT)
        assert [(t_rgb[i], t_depth[j]) for i, j in pairs] == want


@pytest.mark.parametrize("split, refs, queries", [
    ("half", ASSOCIATED[:4], ASSOCIATED[4:]),
    ("alternate", ASSOCIATED[0::2], ASSOCIATED[1::2]),
])
def test_named_splits(seq, split, refs, queries):
    scene = load_scene("tum", data_dir=seq, split=split)
    assert [_index(f) for f in scene.references] == refs
    assert [_index(f) for f in scene.queries] == queries


def test_split_file_by_name_and_timestamp_then_steps(seq, tmp_path):
    split = tmp_path / "queries.txt"
    # a name as in rgb.txt, a bare file name, a timestamp, and a frame skipped for lack of depth
    split.write_text("# queries\nrgb/100.205000.png\n100.505000.png\n100.855\nrgb/100.405000.png\n")
    scene = load_scene("tum", data_dir=seq, split=str(split))
    assert [_index(f) for f in scene.queries] == [1, 4, 7]
    assert [_index(f) for f in scene.references] == [0, 2, 5, 8]
    assert scene.metadata["selection"] == "queries from queries.txt"
    # a split file relative to the sequence folder; steps apply after the split
    (seq / "q.txt").write_text("100.205\n100.505\n100.855\n")
    scene = load_scene("tum", data_dir=seq, split="q.txt", ref_step=2, query_step=3)
    assert [_index(f) for f in scene.references] == [0, 5]
    assert [_index(f) for f in scene.queries] == [1]
    assert "ref step 2, query step 3" in selection_summary(scene)


def test_split_errors(seq, tmp_path):
    with pytest.raises(JaxlocError, match=r"--split 'thirds': not 'alternate' or 'half'"):
        load_scene("tum", data_dir=seq, split="thirds")
    bad = tmp_path / "bad.txt"
    bad.write_text("100.205\nrgb/999.png\n")
    with pytest.raises(JaxlocError, match=rf"{bad}:2: 'rgb/999.png' is not a colour frame"):
        load_scene("tum", data_dir=seq, split=str(bad))
    with pytest.raises(JaxlocError, match="--split is only used by the tum dataset"):
        load_scene("7scenes", data_dir=tmp_path, split="half")


def test_cli_split_flag_and_summary(seq, capsys):
    parser = argparse.ArgumentParser()
    add_scene_args(parser)
    scene = scene_from_args(parser.parse_args(["--dataset", "tum", "--data-dir", str(seq),
                                               "--split", "half", "--query-step", "2"]))
    assert [_index(f) for f in scene.queries] == [5, 8]
    assert ("tum: 4 references, 2 queries (first half maps, second half queries, query step 2; "
            "--split, --ref-step, --query-step change this)") in capsys.readouterr().out


# ---------------------------------------------------------------- intrinsics, undistortion

@pytest.mark.parametrize("name, sensor", [("rgbd_dataset_freiburg1_xyz", "freiburg1"),
                                          ("tum-fr2-desk", "freiburg2"),
                                          ("fr3_office", "freiburg3")])
def test_sensor_from_folder_name(tmp_path, name, sensor):
    scene = load_scene("tum", data_dir=_write_sequence(tmp_path, name=name, w=64, h=48))
    cam, want = scene.references[0].camera, SENSORS[sensor]
    np.testing.assert_allclose([cam.fx, cam.fy], [want.fx / 10, want.fy / 10], rtol=_CAM_TOL)
    assert scene.metadata["distortion_k1k2p1p2k3"] == list(want.distortion)


def test_unknown_sensor_and_camera_txt(tmp_path):
    seq = _write_sequence(tmp_path, name="my_kinect_run")
    with pytest.raises(JaxlocError, match=r"cannot tell the TUM sensor .*camera\.txt with"):
        load_scene("tum", data_dir=seq)
    (seq / "camera.txt").write_text("# fx fy cx cy\n640 600 319.5 239.5\n")
    scene = load_scene("tum", data_dir=seq)
    cam = scene.references[0].camera
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy],
                               [32, 30, 15.5, 11.5], rtol=_CAM_TOL)
    assert scene.metadata["intrinsics_source"] == "camera.txt"
    (seq / "camera.txt").write_text("640 600 319.5\n")
    with pytest.raises(JaxlocError, match=r"camera.txt: expected one line 'fx fy cx cy"):
        load_scene("tum", data_dir=seq)


def test_undistortion_map_inverts_the_opencv_distortion_model():
    """Each undistorted pixel's source is the OpenCV distortion model applied to its ray."""
    fr1 = SENSORS["freiburg1"]
    key = (fr1.fx, fr1.fy, fr1.cx, fr1.cy, 640, 480, *fr1.distortion)
    map_x, map_y, valid = _undistort_maps(key)
    v, u = np.mgrid[0:480:7, 0:640:7]
    x, y = (u - fr1.cx) / fr1.fx, (v - fr1.cy) / fr1.fy
    k1, k2, p1, p2, k3 = fr1.distortion
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    np.testing.assert_allclose(map_x[v, u], fr1.fx * xd + fr1.cx, atol=1e-2)
    np.testing.assert_allclose(map_y[v, u], fr1.fy * yd + fr1.cy, atol=1e-2)
    assert valid[240, 320] and not valid[0, 0]  # the corners see outside the distorted image


def test_colour_and_depth_undistorted_consistently(tmp_path):
    """A colour ramp in u undistorts (bilinear) to the ramp at the source abscissa; a depth
    ramp (nearest) to the ramp at the rounded source pixel; outside the image depth is 0."""
    seq = _write_sequence(tmp_path, name="tum-fr1-ramp", w=64, h=48)
    u = np.arange(64, dtype=np.float64)
    for line in (seq / "rgb.txt").read_text().splitlines()[3:]:
        img = np.zeros((48, 64, 3), np.uint8)
        img[:] = np.rint(4 * u)[None, :, None]
        assert cv2.imwrite(str(seq / line.split()[1]), img)
    for line in (seq / "depth.txt").read_text().splitlines()[3:]:
        assert cv2.imwrite(str(seq / line.split()[1]),
                           np.tile((5000 + 100 * u).astype(np.uint16), (48, 1)))
    f = load_scene("tum", data_dir=seq).references[0]
    cam = f.camera
    fr1 = SENSORS["freiburg1"]
    map_x, map_y, valid = _undistort_maps((float(cam.fx), float(cam.fy), float(cam.cx),
                                           float(cam.cy), 64, 48, *fr1.distortion))
    assert 0 < (~valid).sum() and np.array_equal(f.depth() > 0, valid)
    np.testing.assert_allclose(f.rgb()[..., 0][valid], 4 * map_x[valid] / 255, atol=2e-3)
    d = f.depth()
    np.testing.assert_allclose(d[valid], (5000 + 100 * np.rint(map_x[valid])) / DEPTH_SCALE,
                               rtol=1e-6)
    assert np.all(d[~valid] == 0)


# ---------------------------------------------------------------- bad input

@pytest.mark.parametrize("missing", ["groundtruth.txt", "rgb.txt", "depth.txt"])
def test_missing_list_file_named(seq, missing):
    (seq / missing).unlink()
    with pytest.raises(JaxlocError, match=rf"{seq / missing}: not found"):
        load_scene("tum", data_dir=seq)


@pytest.mark.parametrize("file, lineno, text", [
    ("rgb.txt", 5, "100.205 rgb/a.png extra"),
    ("depth.txt", 4, "stamp depth/a.png"),
    ("groundtruth.txt", 3, "100.0 1 2 3 0 0 0"),
    ("groundtruth.txt", 4, "100.01 1 2 3 0 0 nan 1"),
])
def test_malformed_line_named_with_line_number(seq, file, lineno, text):
    lines = (seq / file).read_text().splitlines()
    lines[lineno - 1] = text
    (seq / file).write_text("\n".join(lines) + "\n")
    with pytest.raises(JaxlocError, match=rf"{seq / file}:{lineno}: malformed line"):
        load_scene("tum", data_dir=seq)


def test_quaternion_normalised_if_close_else_rejected(seq):
    lines = (seq / "groundtruth.txt").read_text().splitlines()
    i = 2 + GT_STAMPS.index(100.1)
    lines[i] = _gt_line(100.1, norm=1.01).strip()
    (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    first = load_scene("tum", data_dir=seq).references[0]
    np.testing.assert_allclose(first.T_world_cam, _true_pose(100.105), atol=_POSE_TOL)
    lines[i] = _gt_line(100.1, norm=2.0).strip()
    (seq / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(JaxlocError, match=rf"groundtruth.txt:{i + 1}: quaternion .* norm 2"):
        load_scene("tum", data_dir=seq)


def test_duplicate_groundtruth_stamp(seq):
    with open(seq / "groundtruth.txt", "a") as fh:
        fh.write(_gt_line(100.5))
    with pytest.raises(JaxlocError, match=r"groundtruth.txt:\d+: timestamp 100.5 appears twice"):
        load_scene("tum", data_dir=seq)


@pytest.mark.parametrize("sub", ["rgb", "depth"])
def test_missing_image_named(seq, sub):
    stamp = FRAMES[2][0 if sub == "rgb" else 1]
    (seq / sub / f"{stamp:.6f}.png").unlink()
    with pytest.raises(JaxlocError, match=rf"{seq / sub / f'{stamp:.6f}.png'}: image listed in "
                                          rf".*{sub}.txt not found"):
        load_scene("tum", data_dir=seq)


def test_no_frame_left(tmp_path):
    seq = _write_sequence(tmp_path, frames=[(100.405, 100.430), (101.505, 101.501)])
    with pytest.raises(JaxlocError, match="only 0 colour frame"):
        load_scene("tum", data_dir=seq)


# ---------------------------------------------------------------- shared TUM sample

@pytest.fixture
def fr1_rpy(shared_dir):
    return load_scene("tum", data_dir=shared_dir / "data" / "tum-fr1-rpy")


def test_shared_sample_loads(fr1_rpy):
    md = fr1_rpy.metadata
    assert (md["num_color_frames"], md["num_associated"]) == (116, 116)
    assert (len(fr1_rpy.references), len(fr1_rpy.queries)) == (58, 58)
    assert md["intrinsics_source"] == "freiburg1 (from the folder name)"
    for f in (fr1_rpy.references + fr1_rpy.queries)[::23]:
        R = f.T_world_cam[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0
        d = f.depth()
        valid = d[d > 0]
        assert valid.size > 0.3 * d.size
        assert 0.3 < valid.min() and valid.max() < 6.0


def _photometric_error(frame_a, T_world_a, frame_b, T_world_b) -> float:
    """Median |gray_b(project(T_b^-1 T_a unproject(depth_a))) - gray_a| over pixels of a with
    depth that land in b; each image's gray is divided by its median (exposure changes)."""
    def gray(f):
        g = cv2.cvtColor(f.rgb(), cv2.COLOR_RGB2GRAY).astype(np.float64)
        return g / np.median(g)

    cam = frame_a.camera
    fx, fy, cx, cy = (float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy))
    d = frame_a.depth()
    v, u = np.nonzero(d > 0)  # 0: no sensor depth, or outside the undistorted image
    z = d[v, u].astype(np.float64)
    xyz_a = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z, np.ones_like(z)])
    xyz_b = np.linalg.inv(T_world_b) @ T_world_a @ xyz_a
    ub, vb = fx * xyz_b[0] / xyz_b[2] + cx, fy * xyz_b[1] / xyz_b[2] + cy
    ok = (xyz_b[2] > 0.1) & (ub >= 0) & (ub < cam.width - 1) & (vb >= 0) & (vb < cam.height - 1)
    if ok.mean() < 0.2:
        return np.inf  # the two views barely overlap: as inconsistent as it gets
    ub, vb, u, v = ub[ok], vb[ok], u[ok], v[ok]
    u0, v0 = np.floor(ub).astype(int), np.floor(vb).astype(int)
    fu, fv = ub - u0, vb - v0
    gb = gray(frame_b)
    sampled = (gb[v0, u0] * (1 - fu) * (1 - fv) + gb[v0, u0 + 1] * fu * (1 - fv)
               + gb[v0 + 1, u0] * (1 - fu) * fv + gb[v0 + 1, u0 + 1] * fu * fv)
    return float(np.median(np.abs(sampled - gray(frame_a)[v, u])))


# the correct poses must beat every wrong convention by this factor
_CONSISTENCY_RATIO = 0.5


@pytest.mark.parametrize("i", [20, 50])
def test_shared_sample_geometric_consistency(fr1_rpy, i):
    """Depth of frame i, moved to the world with its pose and into frame i + 1 with that one's,
    lands on the same intensities; an identity motion, a pose ten frames away, the inverse
    (world-to-camera read as camera-to-world) or transposed rotations (a conjugated quaternion)
    do not."""
    frames = sorted(fr1_rpy.references + fr1_rpy.queries, key=lambda f: f.name)
    a, b = frames[i], frames[i + 1]
    Ta, Tb = a.T_world_cam, b.T_world_cam
    right = _photometric_error(a, Ta, b, Tb)

    def transposed(T):
        T = T.copy()
        T[:3, :3] = T[:3, :3].T
        return T

    wrong = {
        "identity motion": _photometric_error(a, Ta, b, Ta),
        "ten frames away": _photometric_error(a, Ta, b, frames[i + 10].T_world_cam),
        "inverse": _photometric_error(a, np.linalg.inv(Ta), b, np.linalg.inv(Tb)),
        "transposed rotation": _photometric_error(a, transposed(Ta), b, transposed(Tb)),
    }
    for what, e in wrong.items():
        assert right < _CONSISTENCY_RATIO * e, (what, right, e)
