"""Dataset readers on tiny scenes written here in each dataset's distributed layout."""

from __future__ import annotations

import json
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxloc.data import DATASETS, load_scene
from jaxloc.data._synthetic_cache import GENERATOR_VERSION
from jaxloc.data.cambridge import DEFAULT_FOCAL_PER_WIDTH
from jaxloc.data.sevenscenes import (COLOR_CAMERA, DEPTH_CAMERA, _camera, register_depth)
from jaxloc.errors import JaxlocError
from jaxloc.geometry import quaternion_to_rotation

from _scene_files import (CAMB_HEADER, colour, pose, write_7scenes, write_cambridge, write_depth,
                          write_export, write_nice_slam, write_rgb)

_POSE_TOL = 1e-9   # poses pass through text and orthonormalisation: float64 round trip
_CAM_TOL = 1e-4    # intrinsics are stored float32
_JPEG_TOL = 3 / 255  # a constant-colour JPEG decodes to within a few levels


@pytest.fixture
def replica_root(tmp_path) -> Path:
    scene = tmp_path / "replica" / "room0"
    write_nice_slam(scene, 5)
    write_nice_slam(scene / "query", 3, offset=100)
    (tmp_path / "replica" / "office0").mkdir()  # not a scene: no results/
    return tmp_path / "replica"


# ---------------------------------------------------------------- replica (NICE-SLAM layout)

def test_replica_nice_slam_poses_intrinsics_depth(replica_root):
    s = load_scene("replica", data_dir=replica_root, scene="room0")
    assert s.name == "room0" and s.metadata["layout"] == "nice-slam"
    assert len(s.references) == 5 and len(s.queries) == 3
    assert s.metadata["num_references"] == 5 and s.metadata["num_queries"] == 3
    assert [f.name for f in s.references] == [f"results/frame{i:06d}.jpg" for i in range(5)]
    assert s.queries[1].name == "query/results/frame000001.jpg"
    for i, f in enumerate(s.references):
        np.testing.assert_allclose(f.T_world_cam, pose(i), atol=_POSE_TOL)
    np.testing.assert_allclose(s.queries[2].T_world_cam, pose(102), atol=_POSE_TOL)
    # 1200x680, f = 600, c = (599.5, 339.5) scaled to 120x68 (pixel-centre convention)
    cam = s.references[0].camera
    assert (cam.width, cam.height) == (120, 68)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [60.0, 60.0, 59.5, 33.5],
                               atol=_CAM_TOL)
    # depth: uint16 / 6553.5 -> metres
    d = s.references[3].depth()
    assert d.shape == (68, 120) and d.dtype == np.float32
    np.testing.assert_allclose(d, (13107 + 3) / 6553.5, rtol=1e-6)
    assert np.isclose(d[0, 0], 2.0 + 3 / 6553.5)
    rgb = s.references[2].rgb()
    assert rgb.shape == (68, 120, 3)
    np.testing.assert_allclose(rgb.mean((0, 1)), np.array(colour(2)) / 255, atol=_JPEG_TOL)
    assert s.queries[0].has_depth
    assert json.loads(json.dumps(s.metadata))["dataset"] == "replica"


def test_replica_scene_folder_autodetect_and_root_errors(replica_root):
    direct = load_scene("replica", data_dir=replica_root / "room0")
    via_root = load_scene("replica", data_dir=replica_root, scene="room0")
    assert [f.name for f in direct.references] == [f.name for f in via_root.references]
    # the scene folder given as --data-dir and the same name as --scene
    assert len(load_scene("replica", data_dir=replica_root / "room0", scene="room0").queries) == 3
    with pytest.raises(JaxlocError, match=r"--scene with one of: room0"):
        load_scene("replica", data_dir=replica_root)
    with pytest.raises(JaxlocError, match=r"kitchen: scene folder not found"):
        load_scene("replica", data_dir=replica_root, scene="kitchen")
    with pytest.raises(JaxlocError, match=r"office0: not a replica scene folder"):
        load_scene("replica", data_dir=replica_root, scene="office0")
    with pytest.raises(JaxlocError, match=r"nowhere: data folder not found"):
        load_scene("replica", data_dir=replica_root / "nowhere")


def test_replica_subsampling(replica_root):
    s = load_scene("replica", data_dir=replica_root / "room0", ref_step=2, query_step=2)
    assert [f.name for f in s.references] == [f"results/frame{i:06d}.jpg" for i in (0, 2, 4)]
    assert [f.name for f in s.queries] == [f"query/results/frame{i:06d}.jpg" for i in (0, 2)]
    np.testing.assert_allclose(s.references[2].T_world_cam, pose(4), atol=_POSE_TOL)
    assert s.metadata["ref_step"] == 2 and s.metadata["num_reference_frames_total"] == 5
    with pytest.raises(JaxlocError, match="--ref-step 0"):
        load_scene("replica", data_dir=replica_root / "room0", ref_step=0)


@pytest.mark.parametrize("sep", [" ", ": ", " = "])
def test_replica_cam_params_override(replica_root, sep):
    scene = replica_root / "room0"
    (scene / "cam_params.txt").write_text(
        "# intrinsics of the 240x136 originals\n"
        + "".join(f"{k}{sep}{v}\n" for k, v in [("H", 136), ("W", 240), ("fx", 100.0),
                                                 ("fy", 110.0), ("cx", 119.5), ("cy", 67.5),
                                                 ("png_depth_scale", 1000.0), ("near", 0.1)]))
    s = load_scene("replica", data_dir=scene)
    cam = s.references[0].camera  # images on disk are 120x68: half of 240x136
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [50.0, 55.0, 59.5, 33.5],
                               atol=_CAM_TOL)
    np.testing.assert_allclose(s.references[0].depth(), 13.107, rtol=1e-6)
    assert s.metadata["intrinsics_source"] == "cam_params.txt"
    assert s.metadata["png_depth_scale"] == 1000.0
    np.testing.assert_allclose(float(s.queries[0].camera.fx), 50.0, atol=_CAM_TOL)
    (scene / "query" / "cam_params.txt").write_text("H 68\nW 120\nfx 70\nfy 71\ncx 59\ncy 33\n")
    q = load_scene("replica", data_dir=scene).queries[0]
    np.testing.assert_allclose([q.camera.fx, q.camera.fy, q.camera.cx, q.camera.cy],
                               [70, 71, 59, 33], atol=_CAM_TOL)
    np.testing.assert_allclose(q.depth(), 13.107, rtol=1e-6)  # the scene-level depth scale


def test_replica_cam_params_missing_key(replica_root):
    (replica_root / "room0" / "cam_params.txt").write_text("H 680\nW 1200\nfx 600\n")
    with pytest.raises(JaxlocError, match=r"cam_params.txt: missing fy, cx, cy"):
        load_scene("replica", data_dir=replica_root / "room0")


def test_replica_without_query_folder(tmp_path):
    write_nice_slam(tmp_path / "s", 3)
    s = load_scene("replica", data_dir=tmp_path / "s")
    assert len(s.references) == 3 and s.queries == ()


# ---------------------------------------------------------------- replica (PNeRFLoc export)


def test_replica_pnerfloc_export_detected(tmp_path):
    write_export(tmp_path / "office2" / "exported", range(25), range(2000, 2004))
    s = load_scene("replica", data_dir=tmp_path, scene="office2")
    assert s.metadata["layout"] == "pnerfloc-export" and s.name == "office2"
    # every 10th id < 2000 by default, all ids >= 2000
    assert [f.name for f in s.references] == [f"exported/color/{i}.jpg" for i in (0, 10, 20)]
    assert [f.name for f in s.queries] == [f"exported/color/{i}.jpg" for i in range(2000, 2004)]
    np.testing.assert_allclose(s.references[1].T_world_cam, pose(10), atol=1e-8)
    np.testing.assert_allclose(s.queries[3].T_world_cam, pose(2003 % 50), atol=1e-8)
    cam = s.references[0].camera
    assert (cam.width, cam.height) == (60, 34)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [30, 31, 29.5, 16.5],
                               atol=_CAM_TOL)
    np.testing.assert_allclose(s.references[1].depth(), (6553 + 10 % 3) / 6553.5, rtol=1e-6)
    assert s.metadata["ref_step"] == 10 and s.metadata["num_reference_frames_total"] == 25
    s1 = load_scene("replica", data_dir=tmp_path / "office2" / "exported", ref_step=1,
                    query_step=3)
    assert len(s1.references) == 25 and [f.name for f in s1.queries] == ["color/2000.jpg",
                                                                         "color/2003.jpg"]


def test_replica_export_missing_intrinsics(tmp_path):
    exp = tmp_path / "s" / "exported"
    write_export(exp, range(3), [2000])
    (exp / "intrinsic" / "intrinsic_color.txt").unlink()
    with pytest.raises(JaxlocError, match=r"intrinsic_color.txt: intrinsics file .* not found"):
        load_scene("replica", data_dir=tmp_path / "s", ref_step=1)


# ---------------------------------------------------------------- bad input

def test_malformed_pose_line_names_file_and_line(replica_root):
    traj = replica_root / "room0" / "traj.txt"
    lines = traj.read_text().splitlines()
    lines[2] = lines[2] + " oops"
    traj.write_text("\n".join(lines) + "\n")
    with pytest.raises(JaxlocError, match=r"traj.txt:3: malformed pose line"):
        load_scene("replica", data_dir=replica_root / "room0")


def test_short_pose_line(replica_root):
    traj = replica_root / "room0" / "query" / "traj.txt"
    lines = traj.read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:12])
    traj.write_text("\n".join(lines) + "\n")
    with pytest.raises(JaxlocError, match=r"query/traj.txt:2: pose line has 12 numbers, expected"):
        load_scene("replica", data_dir=replica_root / "room0")


def test_non_rigid_pose_rejected_slightly_off_pose_orthonormalised(replica_root):
    traj = replica_root / "room0" / "traj.txt"
    poses = [np.array(l.split(), float).reshape(4, 4) for l in traj.read_text().splitlines()]
    poses[1][:3, :3] *= 1.0 + 2e-4  # real-data noise: snapped to a rotation
    traj.write_text("".join(" ".join(f"{v:.17g}" for v in p.ravel()) + "\n" for p in poses))
    s = load_scene("replica", data_dir=replica_root / "room0")
    R = s.references[1].T_world_cam[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R, pose(1)[:3, :3], atol=1e-9)
    poses[1][:3, :3] *= 2.0  # grossly non-rigid
    traj.write_text("".join(" ".join(f"{v:.17g}" for v in p.ravel()) + "\n" for p in poses))
    with pytest.raises(JaxlocError, match=r"traj.txt:2: pose rotation is not a rotation"):
        load_scene("replica", data_dir=replica_root / "room0")
    poses[1] = pose(1)
    poses[1][0, 3] = np.inf
    traj.write_text("".join(" ".join(f"{v:.17g}" for v in p.ravel()) + "\n" for p in poses))
    with pytest.raises(JaxlocError, match=r"traj.txt:2: pose contains non-finite"):
        load_scene("replica", data_dir=replica_root / "room0")


def test_pose_count_mismatch(replica_root):
    traj = replica_root / "room0" / "traj.txt"
    traj.write_text("\n".join(traj.read_text().splitlines()[:4]) + "\n")
    with pytest.raises(JaxlocError, match=r"traj.txt: has 4 poses but .* has 5 frame images"):
        load_scene("replica", data_dir=replica_root / "room0")


def test_missing_depth_and_bad_images(replica_root):
    scene = replica_root / "room0"
    (scene / "results" / "frame000001.jpg").write_bytes(b"not a jpeg")
    write_depth(scene / "results" / "depth000002.png", np.ones((10, 10)))
    s = load_scene("replica", data_dir=scene)
    with pytest.raises(JaxlocError, match=r"frame000001.jpg: cannot decode image"):
        s.references[1].rgb()
    with pytest.raises(JaxlocError, match=r"depth000002.png: depth map is 10x10, expected 120x68"):
        s.references[2].depth()
    write_rgb(scene / "results" / "frame000003.jpg", 60, 34, (0, 0, 0))
    with pytest.raises(JaxlocError,
                       match=r"results/frame000003.jpg: colour image is \(34, 60, 3\)"):
        s.references[3].rgb()
    (scene / "results" / "depth000004.png").unlink()
    with pytest.raises(JaxlocError, match=r"depth000004.png: depth image not found"):
        load_scene("replica", data_dir=scene)


def test_registry_errors(replica_root):
    assert set(DATASETS) == {"replica", "7scenes", "cambridge", "tum", "synthetic"}
    with pytest.raises(JaxlocError, match="unknown dataset 'scannet'"):
        load_scene("scannet", data_dir=replica_root)
    with pytest.raises(JaxlocError, match="--depth-dir is only used by the cambridge"):
        load_scene("replica", data_dir=replica_root / "room0", depth_dir=replica_root)
    with pytest.raises(JaxlocError, match="--data-dir is required"):
        load_scene("7scenes")


# ---------------------------------------------------------------- 7-Scenes

def test_register_depth_closed_form():
    dcam, ccam = _camera(DEPTH_CAMERA), _camera(COLOR_CAMERA)
    d = np.zeros((480, 640))
    d[300, 400] = 2.0                # -> colour pixel (525/585 * 80 + 320, 525/585 * 60 + 240)
    d[100, 100], d[100, 101] = 1.5, 3.0  # both land on colour pixel (rint(122.56), rint(114.36))
    d[200, 100], d[200, 101] = 3.0, 1.5  # both land on (123, 204): either order
    out = register_depth(d, dcam, ccam)
    assert out[294, 392] == np.float32(2.0)
    assert out[114, 123] == np.float32(1.5)   # z-buffer: the nearer depth wins
    assert out[204, 123] == np.float32(1.5)
    assert np.count_nonzero(out) == 3
    # a fronto-parallel plane: registered depth is the plane's z on the zoomed-in footprint
    plane = register_depth(np.full((480, 640), 1.25), dcam, ccam)
    # u_c = rint(525/585 (u - 320) + 320) spans 33..606 for u in 0..639, v_c 25..454; the
    # depth pixels are smaller than the colour pixels, so the footprint has no holes
    footprint = np.zeros((480, 640), bool)
    footprint[25:455, 33:607] = True
    assert np.all(plane[footprint] == np.float32(1.25))
    assert np.all(plane[~footprint] == 0)


def test_register_depth_matches_brute_force():
    """The grouped z-buffer equals a per-pixel loop on a random depth map with holes."""
    from jaxloc.geometry import Camera

    rng = np.random.default_rng(0)
    dcam = Camera.create(58.5, 57.0, 20.25, 14.75, 40, 30)
    ccam = Camera.create(52.5, 50.0, 17.5, 13.125, 36, 27)
    d = rng.uniform(0.5, 4.0, (30, 40))
    d[rng.random((30, 40)) < 0.3] = 0.0
    ref = np.full((27, 36), np.inf)
    for v in range(30):
        for u in range(40):
            if d[v, u] > 0:
                uc = int(np.rint(52.5 * (u - 20.25) / 58.5 + 17.5))
                vc = int(np.rint(50.0 * (v - 14.75) / 57.0 + 13.125))
                if 0 <= uc < 36 and 0 <= vc < 27:
                    ref[vc, uc] = min(ref[vc, uc], d[v, u])
    ref[np.isinf(ref)] = 0
    np.testing.assert_array_equal(register_depth(d, dcam, ccam), ref.astype(np.float32))


@pytest.mark.parametrize("ext", ["png", "jpg"])
def test_7scenes_reader(tmp_path, ext):
    write_7scenes(tmp_path / "7scenes" / "chess", ext=ext)
    s = load_scene("7scenes", data_dir=tmp_path / "7scenes", scene="chess", ref_step=1,
                   query_step=2)
    assert len(s.references) == 8 and len(s.queries) == 2
    assert s.references[5].name == f"seq-02/frame-000001.color.{ext}"
    assert [f.name for f in s.queries] == [f"seq-03/frame-{i:06d}.color.{ext}" for i in (0, 2)]
    np.testing.assert_allclose(s.references[5].T_world_cam, pose(21), atol=_POSE_TOL)
    np.testing.assert_allclose(s.queries[1].T_world_cam, pose(32), atol=_POSE_TOL)
    cam = s.references[0].camera
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [525, 525, 320, 240])
    d = s.references[0].depth()
    assert d.shape == (480, 640)
    # valid depth only in the lower-left quadrant of the depth image; u_c = 525/585 (u-320)+320
    assert np.all(d[:, 320:] == 0) and np.all(d[:240] == 0)
    assert np.all(d[240:455, 33:320] == np.float32(1.5))
    assert np.count_nonzero(d) == (455 - 240) * (320 - 33)
    assert s.metadata["has_depth"] and s.metadata["train_sequences"] == ["seq-01", "seq-02"]
    assert json.loads(json.dumps(s.metadata))["layout"] == "microsoft"
    # defaults: every 10th frame per sequence -> frame 0 of each
    s10 = load_scene("7scenes", data_dir=tmp_path / "7scenes" / "chess")
    assert [f.name for f in s10.references] == [f"seq-0{k}/frame-000000.color.{ext}"
                                                for k in (1, 2)]
    assert s10.metadata["ref_step"] == 10 and s10.metadata["query_step"] == 10


def test_7scenes_bad_pose_and_missing_files(tmp_path):
    root = tmp_path / "chess"
    write_7scenes(root, n=2)
    T = pose(0)
    T[:3, :3] *= 1.5
    np.savetxt(root / "seq-02" / "frame-000001.pose.txt", T)
    with pytest.raises(JaxlocError, match=r"seq-02/frame-000001.pose.txt: pose rotation is not"):
        load_scene("7scenes", data_dir=root, ref_step=1)
    (root / "seq-02" / "frame-000001.pose.txt").write_text("1 0 0\n0 1 0\n")
    with pytest.raises(JaxlocError, match=r"frame-000001.pose.txt: pose file has 6 numbers"):
        load_scene("7scenes", data_dir=root, ref_step=1)
    (root / "seq-02" / "frame-000001.pose.txt").unlink()
    with pytest.raises(JaxlocError, match=r"seq-02: 2 colour images but 1 .pose.txt"):
        load_scene("7scenes", data_dir=root, ref_step=1)
    np.savetxt(root / "seq-02" / "frame-000001.pose.txt", pose(0))
    (root / "TestSplit.txt").write_text("sequence9\n")
    with pytest.raises(JaxlocError, match=r"seq-09: sequence folder not found"):
        load_scene("7scenes", data_dir=root)
    (root / "TestSplit.txt").write_text("seq 1\n")
    with pytest.raises(JaxlocError, match=r"TestSplit.txt:1: expected 'sequenceN'"):
        load_scene("7scenes", data_dir=root)


def test_7scenes_wrong_size_depth(tmp_path):
    root = tmp_path / "chess"
    write_7scenes(root, n=1)
    write_depth(root / "seq-01" / "frame-000000.depth.png", np.ones((240, 320)))
    # the first reference's depth is read at load time (its scale is checked there)
    with pytest.raises(JaxlocError, match=r"seq-01/frame-000000.depth.png: depth map is"):
        load_scene("7scenes", data_dir=root)


# ---------------------------------------------------------------- Cambridge


def test_cambridge_poses_and_nvm_intrinsics(tmp_path):
    expected = write_cambridge(tmp_path / "KingsCollege")
    s = load_scene("cambridge", data_dir=tmp_path, scene="KingsCollege")
    assert len(s.references) == 3 and len(s.queries) == 2
    for f in (*s.references, *s.queries):
        np.testing.assert_allclose(f.T_world_cam, expected[f.name], atol=1e-9)
    # closed form: a world point in front of camera 1 projects through R_cam_world (x - c)
    q_wxyz = np.array([float(v) for v in (tmp_path / "KingsCollege" / "dataset_train.txt")
                       .read_text().splitlines()[4].split()[4:]])
    c = np.array([float(v) for v in (tmp_path / "KingsCollege" / "dataset_train.txt")
                  .read_text().splitlines()[4].split()[1:4]])
    x_world = c + np.array([0.3, -0.2, 4.0])
    T_cam_world = np.linalg.inv(s.references[1].T_world_cam)
    np.testing.assert_allclose(T_cam_world[:3, :3] @ x_world + T_cam_world[:3, 3],
                               np.asarray(quaternion_to_rotation(q_wxyz)) @ (x_world - c),
                               atol=1e-5)
    # NVM focal 1610 px at 1920 wide -> 1610 * 96 / 1920 = 80.5; principal point at the centre
    cam = s.references[1].camera
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [80.5, 80.5, 47.5, 26.5],
                               atol=_CAM_TOL)
    # test images are not in this NVM: median focal 1610 -> 80.5
    np.testing.assert_allclose(float(s.queries[0].camera.fx), 80.5, atol=_CAM_TOL)
    assert s.metadata["intrinsics_counts"] == {"nvm": 3, "nvm-median": 2, "default": 0}
    assert not s.metadata["has_depth"] and s.references[0].load_depth is None
    assert json.loads(json.dumps(s.metadata))["intrinsics_source"] == "reconstruction.nvm"
    with pytest.raises(JaxlocError, match="no depth"):
        s.references[0].depth()
    s2 = load_scene("cambridge", data_dir=tmp_path / "KingsCollege", ref_step=2)
    assert [f.name for f in s2.references] == ["seq1/frame00000.png", "seq1/frame00002.png"]


def test_cambridge_default_focal_and_depth_dir(tmp_path):
    root = tmp_path / "ShopFacade"
    write_cambridge(root, nvm=False)
    ddir = tmp_path / "depth"
    (ddir / "seq1").mkdir(parents=True)
    np.save(ddir / "seq1" / "frame00000.npy", np.full((54, 96), 7.25, np.float32))
    write_depth(ddir / "seq1" / "frame00001.png", np.full((54, 96), 2500))
    write_depth(ddir / "seq1" / "frame00002.png", np.full((54, 96), 0))
    s = load_scene("cambridge", data_dir=root, depth_dir=ddir)
    np.testing.assert_allclose(float(s.references[0].camera.fx), DEFAULT_FOCAL_PER_WIDTH * 96,
                               atol=_CAM_TOL)
    np.testing.assert_allclose(DEFAULT_FOCAL_PER_WIDTH * 852, 744.375)
    np.testing.assert_allclose(s.references[0].depth(), 7.25)
    np.testing.assert_allclose(s.references[1].depth(), 2.5)
    assert s.metadata["has_depth"] and s.queries[0].load_depth is None
    assert json.dumps(s.metadata)
    (ddir / "seq1" / "frame00002.png").unlink()
    with pytest.raises(JaxlocError, match=r"frame00002.png: depth for reference"):
        load_scene("cambridge", data_dir=root, depth_dir=ddir)


def test_cambridge_malformed_line(tmp_path):
    root = tmp_path / "OldHospital"
    write_cambridge(root)
    txt = root / "dataset_test.txt"
    txt.write_text(txt.read_text() + "seq2/frame00099.png 1 2 3 1 0\n")
    with pytest.raises(JaxlocError, match=r"dataset_test.txt:6: malformed pose line"):
        load_scene("cambridge", data_dir=root)
    txt.write_text(CAMB_HEADER + "seq2/frame00010.png 1 2 3 2 0 0 0\n")
    with pytest.raises(JaxlocError, match=r"dataset_test.txt:4: .*quaternion of norm 2"):
        load_scene("cambridge", data_dir=root)
    txt.write_text(CAMB_HEADER + "seq2/frame00077.png 1 2 3 1 0 0 0\n")
    with pytest.raises(JaxlocError, match=r"seq2/frame00077.png: image listed in the split"):
        load_scene("cambridge", data_dir=root)


# ---------------------------------------------------------------- synthetic cache

def _fake_generator(monkeypatch, fail=False):
    calls = []

    def generate(out_dir, seed=0, **_):
        calls.append(seed)
        out_dir = Path(out_dir)
        write_nice_slam(out_dir, 4, w=60, h=34)
        write_nice_slam(out_dir / "query", 2, w=60, h=34, offset=50)
        (out_dir / "cam_params.txt").write_text(
            "H 340\nW 600\nfx 300\nfy 300\ncx 299.5\ncy 169.5\npng_depth_scale 6553.5\n")
        (out_dir / "scene.json").write_text(json.dumps({"generator_version": GENERATOR_VERSION}))
        if fail:
            raise KeyboardInterrupt  # killed half-way
        return out_dir

    mod = types.ModuleType("jaxloc.data.synthetic")
    mod.generate = generate
    monkeypatch.setitem(sys.modules, "jaxloc.data.synthetic", mod)
    import jaxloc.data
    monkeypatch.setattr(jaxloc.data, "synthetic", mod, raising=False)
    return calls


def test_synthetic_generated_once_into_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXLOC_CACHE", str(tmp_path / "cache"))
    calls = _fake_generator(monkeypatch)
    s = load_scene("synthetic", seed=3)
    assert calls == [3] and s.root == tmp_path / "cache" / "synthetic-seed3"
    assert len(s.references) == 4 and len(s.queries) == 2
    np.testing.assert_allclose(float(s.references[0].camera.fx), 30.0, atol=_CAM_TOL)
    assert s.metadata["dataset"] == "synthetic" and s.metadata["seed"] == 3
    load_scene("synthetic", seed=3)
    assert calls == [3]  # cached
    assert sorted(p.name for p in (tmp_path / "cache").iterdir()) == ["synthetic-seed3"]
    # an explicit folder is read with the replica reader
    s2 = load_scene("synthetic", data_dir=s.root, ref_step=2)
    assert len(s2.references) == 2 and s2.metadata["seed"] is None


def test_synthetic_killed_generation_leaves_no_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("JAXLOC_CACHE", str(tmp_path / "cache"))
    _fake_generator(monkeypatch, fail=True)
    with pytest.raises(KeyboardInterrupt):
        load_scene("synthetic", seed=0)
    assert list((tmp_path / "cache").iterdir()) == []


def test_synthetic_generator_output_is_read(tmp_path):
    """The real generator at a tiny size, read back through the registry."""
    from jaxloc.data.synthetic import generate

    out = generate(tmp_path / "syn", seed=1, width=32, height=24, num_references=4,
                   num_queries=2, workers=1, progress=False)
    s = load_scene("synthetic", data_dir=out)
    assert len(s.references) == 4 and len(s.queries) == 2
    cam = s.references[0].camera
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [16.0, 16.0, 15.5, 11.5])
    d = s.references[0].depth()
    assert d.shape == (24, 32) and np.all(np.isfinite(d)) and d.max() > 0.1
    assert s.queries[0].rgb().shape == (24, 32, 3)


def test_cam_params_value_forms(tmp_path):
    from jaxloc.data.replica import read_cam_params

    p = tmp_path / "cam_params.txt"
    p.write_text("H: 10\nwidth=20\nfx np.float64(12.5)\nFY 13 # comment\ncx:9.5\ncy 4.5\n"
                 "depth_scale: 1000\n")
    assert read_cam_params(p) == {"H": 10, "W": 20, "fx": 12.5, "fy": 13, "cx": 9.5, "cy": 4.5,
                                  "png_depth_scale": 1000}
    p.write_text("H 10\nW 20\nfx twelve\nfy 1\ncx 1\ncy 1\n")
    with pytest.raises(JaxlocError, match=r"cam_params.txt:3: value of 'fx' is not a number"):
        read_cam_params(p)


def test_7scenes_png_and_jpg_of_one_frame_counted_once(tmp_path):
    root = tmp_path / "chess"
    write_7scenes(root, n=2, ext="jpg")
    write_rgb(root / "seq-01" / "frame-000001.color.png", 640, 480, (1, 2, 3))
    s = load_scene("7scenes", data_dir=root, ref_step=1)
    assert [f.name for f in s.references[:2]] == ["seq-01/frame-000000.color.jpg",
                                                  "seq-01/frame-000001.color.png"]
    assert len(s.references) == 4
