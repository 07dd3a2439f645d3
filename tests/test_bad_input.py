"""Bad input never passes silently (#20): each case writes a small bad dataset or flag set and
names the outcome: exit code 2, one ``error:`` line naming the offending file, no traceback (or,
for argparse flags, its usage error naming the flag). CLIs run in-process through ``main(argv)``
wrapped by :func:`jaxloc.cli.main_guard`.

Plus hypothesis fuzzing: the pose, intrinsics and image readers raise nothing but
:class:`JaxlocError` on arbitrary input.
"""

from __future__ import annotations

import argparse
import os
import socket
import tempfile
import types
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jaxloc import cli
from jaxloc.data import load_scene
from jaxloc.data._common import (check_intrinsics, image_size, read_pose_file, read_traj_file,
                                 validate_pose)
from jaxloc.data.replica import read_cam_params
from jaxloc.data.types import read_depth_png, read_image_rgb
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera

from _scene_files import (CAMB_HEADER, write_7scenes, write_cambridge, write_export,
                          write_nice_slam, write_rgb)

CAM_PARAMS = "H 68\nW 120\nfx 60\nfy 60\ncx 59.5\ncy 33.5\npng_depth_scale 6553.5\n"
BINARY = bytes(range(128, 256)) * 4  # not UTF-8 anywhere


def _read_scene(argv) -> int:
    """A stand-in CLI that loads a scene with the shared scene flags and reads every frame."""
    p = argparse.ArgumentParser(prog="read-scene")
    cli.add_scene_args(p, default_dataset="replica")
    scene = cli.scene_from_args(p.parse_args(argv))
    for f in scene.references:
        f.rgb()
        f.depth()
    for f in scene.queries:
        f.rgb()
    return 0


def _train(argv):
    from jaxloc import train

    return cli.main_guard(train.main)(argv)


def _eval(argv):
    from jaxloc import eval as eval_cli

    return eval_cli.main(argv)


def _synthetic(argv):
    from jaxloc.data import synthetic

    return cli.main_guard(synthetic.main)(argv)


def _r2d2(argv):
    from jaxloc.features import r2d2

    return r2d2.main(argv)


READ = cli.main_guard(_read_scene)


# ---------------------------------------------------------------- dataset builders

def _replica(tmp: Path, n: int = 4, queries: int = 2) -> Path:
    scene = tmp / "room0"
    write_nice_slam(scene, n)
    if queries:
        write_nice_slam(scene / "query", queries, offset=100)
    (scene / "cam_params.txt").write_text(CAM_PARAMS)
    return scene


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * keep)])


def _cam_params(scene: Path, **override) -> None:
    vals = dict(H=68, W=120, fx=60, fy=60, cx=59.5, cy=33.5, png_depth_scale=6553.5)
    vals.update(override)
    (scene / "cam_params.txt").write_text("".join(f"{k} {v}\n" for k, v in vals.items()))


def _png_frames(scene: Path) -> None:
    """Re-encode the colour frames of ``scene/results`` as PNG."""
    for jpg in sorted((scene / "results").glob("frame*.jpg")):
        cv2.imwrite(str(jpg.with_suffix(".png")), cv2.imread(str(jpg)))
        jpg.unlink()


def case_truncated_jpeg(tmp):
    s = _replica(tmp)
    _truncate(s / "results" / "frame000002.jpg")
    return READ, ["--data-dir", str(s)], "results/frame000002.jpg", "truncated"


def case_truncated_jpeg_missing_eoi_only(tmp):
    s = _replica(tmp)
    p = s / "results" / "frame000001.jpg"
    p.write_bytes(p.read_bytes()[:-2])
    return READ, ["--data-dir", str(s)], "frame000001.jpg", "no end-of-image marker"


def case_truncated_png(tmp):
    s = _replica(tmp)
    _png_frames(s)
    _truncate(s / "results" / "frame000003.png", 0.8)
    return READ, ["--data-dir", str(s)], "results/frame000003.png", "PNG has no IEND"


def case_empty_reference_image(tmp):
    s = _replica(tmp)
    (s / "results" / "frame000002.jpg").write_bytes(b"")
    return READ, ["--data-dir", str(s)], "frame000002.jpg", "empty (0 bytes)"


def case_garbage_reference_image(tmp):
    s = _replica(tmp)
    (s / "results" / "frame000001.jpg").write_bytes(b"\xff\xd8 this is no jpeg \xff\xda\xff\xd9")
    return READ, ["--data-dir", str(s)], "frame000001.jpg", "cannot decode image"


def case_8bit_depth_first_reference(tmp):
    s = _replica(tmp)
    cv2.imwrite(str(s / "results" / "depth000000.png"), np.full((68, 120), 200, np.uint8))
    return READ, ["--data-dir", str(s)], "depth000000.png", "is 8-bit"


def case_8bit_depth_later_reference(tmp):
    s = _replica(tmp)
    cv2.imwrite(str(s / "results" / "depth000003.png"), np.full((68, 120), 200, np.uint8))
    return READ, ["--data-dir", str(s)], "depth000003.png", "expected a 16-bit"


def case_colour_depth_png(tmp):
    s = _replica(tmp)
    cv2.imwrite(str(s / "results" / "depth000002.png"), np.full((68, 120, 3), 9, np.uint16))
    return READ, ["--data-dir", str(s)], "depth000002.png", "3 channels"


def case_truncated_depth_png(tmp):
    s = _replica(tmp)
    _truncate(s / "results" / "depth000001.png", 0.6)
    return READ, ["--data-dir", str(s)], "depth000001.png", "truncated"


def case_principal_point_outside(tmp):
    s = _replica(tmp)
    _cam_params(s, W=1200, H=680, fx=600, fy=600, cx=1000, cy=-500)
    return READ, ["--data-dir", str(s)], "cam_params.txt", "principal point"


def case_focal_normalised(tmp):
    s = _replica(tmp)
    _cam_params(s, fx=0.5, fy=0.5)
    return READ, ["--data-dir", str(s)], "cam_params.txt", "field of view"


def case_focal_huge(tmp):
    s = _replica(tmp)
    _cam_params(s, fx=60000, fy=60000)
    return READ, ["--data-dir", str(s)], "cam_params.txt", "field of view"


def case_focal_nan(tmp):
    s = _replica(tmp)
    _cam_params(s, fx="nan")
    return READ, ["--data-dir", str(s)], "cam_params.txt", "not finite"


def case_width_zero(tmp):
    s = _replica(tmp)
    _cam_params(s, W=0)
    return READ, ["--data-dir", str(s)], "cam_params.txt", "positive whole numbers"


def case_width_fractional(tmp):
    s = _replica(tmp)
    _cam_params(s, W=120.5)
    return READ, ["--data-dir", str(s)], "cam_params.txt", "positive whole numbers"


def case_binary_cam_params(tmp):
    s = _replica(tmp)
    (s / "cam_params.txt").write_bytes(BINARY)
    return READ, ["--data-dir", str(s)], "cam_params.txt", "not UTF-8"


def case_binary_query_cam_params(tmp):
    s = _replica(tmp)
    (s / "query" / "cam_params.txt").write_bytes(BINARY)
    return READ, ["--data-dir", str(s)], "query/cam_params.txt", "not UTF-8"


def case_binary_traj(tmp):
    s = _replica(tmp)
    (s / "traj.txt").write_bytes(BINARY)
    return READ, ["--data-dir", str(s)], "traj.txt", "not UTF-8"


def case_depth_in_millimetres(tmp):
    s = tmp / "room0"
    write_nice_slam(s, 3, depth_raw=2000)  # 2 m stored as millimetres ...
    _cam_params(s, png_depth_scale=1)      # ... read with a scale of 1 per metre
    return READ, ["--data-dir", str(s)], "depth000000.png", "1000x too large"


def case_depth_scale_too_large(tmp):
    s = _replica(tmp)
    _cam_params(s, png_depth_scale=6553500)
    return READ, ["--data-dir", str(s)], "depth000000.png", "1000x too small"


def _export(tmp):
    exp = tmp / "office2" / "exported"
    write_export(exp, range(0, 30, 10), range(2000, 2002))
    return exp


def case_export_binary_pose(tmp):
    exp = _export(tmp)
    (exp / "pose" / "10.txt").write_bytes(BINARY)
    return (READ, ["--data-dir", str(tmp / "office2"), "--ref-step", "1"], "pose/10.txt",
            "not UTF-8")


def case_export_binary_intrinsics(tmp):
    exp = _export(tmp)
    (exp / "intrinsic" / "intrinsic_color.txt").write_bytes(BINARY)
    return READ, ["--data-dir", str(tmp / "office2")], "intrinsic_color.txt", "not UTF-8"


def case_export_principal_point_outside(tmp):
    exp = _export(tmp)
    np.savetxt(exp / "intrinsic" / "intrinsic_color.txt",
               [[30.0, 0, 500], [0, 31.0, 16.5], [0, 0, 1]])
    return READ, ["--data-dir", str(tmp / "office2")], "intrinsic_color.txt", "principal point"


def case_7scenes_binary_split(tmp):
    root = tmp / "chess"
    write_7scenes(root, n=1)
    (root / "TrainSplit.txt").write_bytes(BINARY)
    return READ, ["--dataset", "7scenes", "--data-dir", str(root)], "TrainSplit.txt", "not UTF-8"


def case_7scenes_8bit_depth(tmp):
    root = tmp / "chess"
    write_7scenes(root, n=1)
    p = root / "seq-01" / "frame-000000.depth.png"
    cv2.imwrite(str(p), np.full((480, 640), 15, np.uint8))
    return READ, ["--dataset", "7scenes", "--data-dir", str(root)], p.name, "is 8-bit"


def case_7scenes_binary_pose(tmp):
    root = tmp / "chess"
    write_7scenes(root, n=1)
    (root / "seq-02" / "frame-000000.pose.txt").write_bytes(BINARY)
    return (READ, ["--dataset", "7scenes", "--data-dir", str(root)],
            "seq-02/frame-000000.pose.txt", "not UTF-8")


def case_cambridge_binary_split(tmp):
    root = tmp / "KingsCollege"
    write_cambridge(root)
    (root / "dataset_test.txt").write_bytes(CAMB_HEADER.encode() + BINARY)
    return (READ, ["--dataset", "cambridge", "--data-dir", str(root)], "dataset_test.txt",
            "not UTF-8")


def case_cambridge_implausible_nvm_focal(tmp):
    root = tmp / "KingsCollege"
    write_cambridge(root, nvm=False)
    (root / "reconstruction.nvm").write_text("NVM_V3\n\n1\nseq1/frame00000.jpg 0.002 1 0 0 0 "
                                             "0 0 0 0 0\n0\n\n0\n")
    return (READ, ["--dataset", "cambridge", "--data-dir", str(root)], "seq1/frame00000.png",
            "field of view")


def case_train_binary_cam_params(tmp):
    s = _replica(tmp)
    (s / "cam_params.txt").write_bytes(BINARY)
    return (_train, ["--dataset", "replica", "--data-dir", str(s), "--out", str(tmp / "run")],
            "cam_params.txt", "not UTF-8")


# ---------------------------------------------------------------- output paths

def _a_file(tmp: Path) -> Path:
    (tmp / "taken").write_text("x")
    return tmp / "taken"


def case_train_out_is_file(tmp):
    return _train, ["--out", str(_a_file(tmp))], "taken", "names a file"


def case_train_out_under_file(tmp):
    out = _a_file(tmp) / "run"
    return _train, ["--out", str(out)], "taken/run", "a parent of this path is a file"


def case_eval_out_is_file(tmp):
    return _eval, ["--out", str(_a_file(tmp))], "taken", "names a file"


def case_eval_out_under_file(tmp):
    out = _a_file(tmp) / "res"
    return _eval, ["--out", str(out)], "taken/res", "a parent of this path is a file"


def case_eval_out_locked(tmp):
    out = tmp / "res"
    out.mkdir()
    (out / ".jaxloc.lock").write_text(
        '{"pid": %d, "host": "%s", "command": "python -m jaxloc.eval"}'
        % (os.getpid(), socket.gethostname()))
    return _eval, ["--out", str(out)], "res", f"in use by pid {os.getpid()}"


def case_synthetic_out_is_file(tmp):
    return _synthetic, [str(_a_file(tmp))], "taken", "names a file"


def case_synthetic_out_under_file(tmp):
    return _synthetic, [str(_a_file(tmp) / "scene")], "taken/scene", "parent of this path"


def _r2d2_args(tmp, *extra):
    return [str(tmp / "img.png"), "--weights", str(tmp / "w.npz"), *extra]


def case_r2d2_dense_existing_folder(tmp):
    (tmp / "outdir").mkdir()
    return (_r2d2, _r2d2_args(tmp, "--dense", str(tmp / "outdir")), "outdir",
            "--dense names an existing folder")


def case_r2d2_dense_under_file(tmp):
    return (_r2d2, _r2d2_args(tmp, "--dense", str(_a_file(tmp) / "d.npz")), "taken",
            "--dense's folder names a file")


def case_r2d2_keypoints_under_file(tmp):
    return (_r2d2, _r2d2_args(tmp, "--keypoints", str(_a_file(tmp) / "k.npz")), "taken",
            "--keypoints's folder names a file")


def case_r2d2_dense_two_levels_under_file(tmp):
    return (_r2d2, _r2d2_args(tmp, "--dense", str(_a_file(tmp) / "sub" / "d.npz")),
            "taken/sub", "a parent of this path is a file; choose another --dense's folder")


def case_r2d2_same_output_twice(tmp):
    out = str(tmp / "o.npz")
    return (_r2d2, _r2d2_args(tmp, "--dense", out, "--keypoints", out), "o.npz",
            "name the same file")


def case_r2d2_min_size_above_max(tmp):
    return (_r2d2, _r2d2_args(tmp, "--dense", str(tmp / "o.npz"), "--min-size", "600",
                              "--max-size", "300"), "r2d2", "exceed --max-size")


# ---------------------------------------------------------------- caches and maps of another scene

def _sift_map(tmp: Path, trained_on: Path, extractor: str = "sift",
              keypoints: bool = False) -> Path:
    """A tiny map recording that it was trained on the references of ``trained_on``; with
    ``keypoints``, every point matchable (a map eval gets past loading)."""
    import json

    from _map_fixtures import plane_map, with_keypoints
    from jaxloc.neural_map import save_map

    prov = {"scene": load_scene("replica", data_dir=trained_on).reference_identity(),
            "features": {"name": extractor, "weights_sha256": None}}
    nmap = plane_map(voxel=0.05, half=0.2).replace(extractor=extractor, provenance=json.dumps(prov))
    if keypoints:
        nmap = with_keypoints(nmap, np.ones(nmap.xyz_world.shape[0], bool))
    return save_map(nmap, tmp / "maprun").parent


def case_train_out_holds_points_of_another_scene(tmp):
    from jaxloc.configs import get_preset
    from jaxloc.features import get_extractor
    from jaxloc.train import cloud_provenance

    s, other = _replica(tmp), _replica(tmp / "other", n=5)
    out = tmp / "run"
    out.mkdir()
    prov = cloud_provenance(load_scene("replica", data_dir=other).reference_identity(),
                            get_extractor("sift"), get_preset("cpu"))
    np.savez(out / "points.npz", provenance=np.frombuffer(
        __import__("json").dumps(prov).encode(), np.uint8))
    return (_train, ["--dataset", "replica", "--data-dir", str(s), "--out", str(out)],
            "run/points.npz", "was built from another scene")


def case_train_out_holds_points_of_an_older_jaxloc(tmp):
    s = _replica(tmp)
    out = tmp / "run"
    out.mkdir()
    np.savez(out / "points.npz", xyz_world=np.zeros((3, 3), np.float32))
    return (_train, ["--dataset", "replica", "--data-dir", str(s), "--out", str(out)],
            "run/points.npz", "records no scene, features or config")


def case_eval_map_of_another_scene(tmp):
    s = _replica(tmp)
    run = _sift_map(tmp, _replica(tmp / "other", n=5))
    return (_eval, ["--dataset", "replica", "--data-dir", str(s), "--map", str(run), "--out",
                    str(tmp / "res")], f"map {run} was trained on", "not on the replica scene")


def case_eval_map_of_other_features(tmp):
    s = _replica(tmp)
    run = _sift_map(tmp, s, extractor="r2d2")
    return (_eval, ["--dataset", "replica", "--data-dir", str(s), "--map", str(run), "--out",
                    str(tmp / "res")], "maprun", "built with r2d2 features, not sift; use "
            "--features r2d2 or train a map with --features sift")


def case_eval_map_flipped_byte(tmp):
    s = _replica(tmp)
    run = _sift_map(tmp, s)
    p = run / "map.npz"
    data = bytearray(p.read_bytes())
    data[len(data) // 3] ^= 0x01
    p.write_bytes(bytes(data))
    return (_eval, ["--dataset", "replica", "--data-dir", str(s), "--map", str(run), "--out",
                    str(tmp / "res")], "maprun/map.npz", "corrupt")


def case_eval_corrupt_pose_floor(tmp):
    s = _replica(tmp)
    run = _sift_map(tmp, s, keypoints=True)
    (tmp / "res").mkdir()
    (tmp / "res" / "pose_floor.json").write_text('{"pnp": [1e-06, 2e-0')  # cut off mid-write
    return (_eval, ["--dataset", "replica", "--data-dir", str(s), "--map", str(run), "--out",
                    str(tmp / "res")], "res/pose_floor.json", "delete it to recalibrate")


ERROR_CASES = {name[5:]: fn for name, fn in dict(globals()).items() if name.startswith("case_")}


def _run(main: Callable, argv) -> int:
    try:
        return main(argv)
    except SystemExit as e:  # argparse
        return e.code


@pytest.mark.parametrize("name", sorted(ERROR_CASES))
def test_bad_input_is_one_line_naming_the_file(name, tmp_path, capsys):
    main, argv, names, says = ERROR_CASES[name](tmp_path)
    assert _run(main, argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ") and names in lines[0] and says in lines[0], lines[0]


# ---------------------------------------------------------------- numeric flags

FLAG_CASES = [
    (_eval, "--max-queries", "-8"), (_eval, "--max-queries", "0"),
    (_eval, "--ransac-threshold", "-1"), (_eval, "--ransac-iterations", "0"),
    (_eval, "--ransac-tight-threshold", "-2"), (_eval, "--score-threshold", "1.5"),
    (_eval, "--score-threshold", "nan"), (_eval, "--max-keypoints", "0"),
    (_eval, "--num-pixels", "0"), (_eval, "--rerenders", "-1"), (_eval, "--query-step", "0"),
    (_train, "--ref-step", "-3"),
    (_synthetic, "--width", "-64"), (_synthetic, "--height", "0"),
    (_synthetic, "--num-references", "0"), (_synthetic, "--num-queries", "-1"),
    (_synthetic, "--workers", "0"), (_synthetic, "--seed", "1.5"),
    (_r2d2, "--top-k", "-5"), (_r2d2, "--scale-f", "1"), (_r2d2, "--min-size", "0"),
    (_r2d2, "--min-scale", "-0.5"), (_r2d2, "--max-scale", "0"),
    (_r2d2, "--reliability-thr", "2"), (_r2d2, "--repeatability-thr", "-0.1"),
]
_BASE_ARGS = {_eval: ["--out", "unused"], _train: ["--out", "unused"],
              _synthetic: ["unused"], _r2d2: ["img.png", "--weights", "w.npz", "--dense", "o.npz"]}


@pytest.mark.parametrize("main, flag, value", FLAG_CASES,
                         ids=[f"{m.__name__[1:]}{f}={v}" for m, f, v in FLAG_CASES])
def test_out_of_range_flag_is_a_usage_error(main, flag, value, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert _run(main, [*_BASE_ARGS[main], f"{flag}={value}"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"error: argument {flag}: '{value}'" in err.strip().splitlines()[-1]
    assert not (tmp_path / "unused").exists()  # refused before anything was written


# ---------------------------------------------------------------- one bad query fails alone

def test_zero_byte_first_query_fails_only_that_query(tmp_path):
    from jaxloc.eval import EvalConfig, Localiser

    s = _replica(tmp_path, queries=3)
    (s / "query" / "results" / "frame000000.jpg").write_bytes(b"")
    scene = load_scene("replica", data_dir=s)
    cams = {(q.camera.width, q.camera.height, float(q.camera.fx)) for q in scene.queries}
    assert cams == {(120, 68, 60.0)}  # the camera came from the first readable query
    assert scene.queries[1].rgb().shape == (68, 120, 3)
    with pytest.raises(JaxlocError, match=r"query/results/frame000000.jpg: image file is empty"):
        scene.queries[0].rgb()
    # eval's per-query loop records the failure and goes on
    stub = object.__new__(Localiser)  # only the config: the image read fails first
    stub.config = EvalConfig()
    record, T_pnp, T_ref, times = Localiser.localise(stub, scene.queries[0])
    assert record["status"] == "error" and T_pnp is None and T_ref is None
    assert "frame000000.jpg" in record["status_detail"]


def test_zero_byte_first_reference_takes_the_camera_from_the_next(tmp_path):
    s = _replica(tmp_path)
    (s / "results" / "frame000000.jpg").write_bytes(b"")
    scene = load_scene("replica", data_dir=s)
    assert (scene.references[0].camera.width, scene.references[0].camera.height) == (120, 68)
    with pytest.raises(JaxlocError, match="frame000000.jpg: image file is empty"):
        scene.references[0].rgb()


def test_valid_scene_reads_cleanly(tmp_path, capsys):
    """The builders' scene is fine: the cases above fail because of their one defect."""
    assert READ(["--data-dir", str(_replica(tmp_path))]) == 0
    assert capsys.readouterr().err == ""


# ---------------------------------------------------------------- fuzzing

FUZZ = settings(max_examples=60, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])


def _write_tmp(data: bytes, suffix: str) -> Path:
    fd, name = tempfile.mkstemp(suffix=suffix)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)
    return Path(name)


def _only_jaxloc_errors(fn, *args):
    try:
        return fn(*args)
    except JaxlocError as e:
        assert "\n" not in str(e)
        return None


_numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                     st.integers(-10**6, 10**6).map(float))
_text_tokens = st.lists(st.one_of(_numbers.map(repr), st.sampled_from(
    ["nan", "inf", "-inf", "1e999", "#", ":", "=", "x", "0x10", "\x00", "\ufeff"])),
    max_size=24)


@FUZZ
@given(st.one_of(st.binary(max_size=200), _text_tokens.map(lambda t: " ".join(t).encode())))
def test_fuzz_pose_readers(data):
    p = _write_tmp(data, ".txt")
    try:
        T = _only_jaxloc_errors(read_pose_file, p)
        if T is not None:
            np.testing.assert_allclose(T @ np.linalg.inv(T), np.eye(4), atol=1e-9)
        poses = _only_jaxloc_errors(read_traj_file, p)
        assert poses is None or all(q.shape == (4, 4) for q in poses)
    finally:
        p.unlink()


@FUZZ
@given(st.one_of(
    st.integers(1, 5).flatmap(lambda n: st.lists(_numbers, min_size=n * n, max_size=n * n)
                              .map(lambda v: np.reshape(v, (n, n)))),
    st.lists(_numbers, min_size=16, max_size=16).map(
        lambda v: np.vstack([np.reshape(v, (4, 4))[:3], [0.0, 0.0, 0.0, 1.0]]))))
def test_fuzz_validate_pose(T):
    out = _only_jaxloc_errors(validate_pose, T, "fuzz")
    if out is not None:
        np.testing.assert_allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=1e-9)


_keys = st.sampled_from(["H", "W", "fx", "fy", "cx", "cy", "png_depth_scale", "width", "k"])


@FUZZ
@given(st.one_of(
    st.binary(max_size=200),
    st.lists(st.tuples(_keys, st.sampled_from([" ", ": ", "=", ""]), _numbers.map(repr)),
             max_size=9).map(lambda kv: "".join(f"{k}{s}{v}\n" for k, s, v in kv).encode())))
def test_fuzz_cam_params(data):
    p = _write_tmp(data, ".txt")
    try:
        params = _only_jaxloc_errors(read_cam_params, p)
        if params is not None:
            cam = Camera.create(params["fx"], params["fy"], params["cx"], params["cy"],
                                int(params["W"]), int(params["H"]))
            _only_jaxloc_errors(check_intrinsics, cam, str(p))
    finally:
        p.unlink()


@FUZZ
@given(_numbers, _numbers, _numbers, _numbers, st.integers(-5, 5000), st.integers(-5, 5000))
def test_fuzz_check_intrinsics(fx, fy, cx, cy, w, h):
    with np.errstate(over="ignore"):
        fx, fy, cx, cy = (np.float32(v) for v in (fx, fy, cx, cy))
    cam = Camera(fx, fy, cx, cy, w, h)
    if _only_jaxloc_errors(check_intrinsics, cam, "fuzz") is not None:
        assert 0 < fx and 0 < fy and -0.5 <= cx <= w - 0.5 and -0.5 <= cy <= h - 0.5


_MAGIC = st.sampled_from([b"", b"\xff\xd8\xff\xe0", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff\xda"])


@FUZZ
@given(_MAGIC, st.binary(max_size=300), st.sampled_from([".png", ".jpg"]))
def test_fuzz_image_readers(magic, data, suffix):
    p = _write_tmp(magic + data, suffix)
    try:
        _only_jaxloc_errors(read_image_rgb, p)
        _only_jaxloc_errors(read_depth_png, p, 1000.0)
        _only_jaxloc_errors(image_size, p)
    finally:
        p.unlink()


def _encoded(ext: str, img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(ext, img)
    assert ok
    return buf.tobytes()


_RNG = np.random.default_rng(0)
_JPEG = _encoded(".jpg", _RNG.integers(0, 255, (24, 32, 3), dtype=np.uint8))
_PNG = _encoded(".png", _RNG.integers(0, 255, (24, 32, 3), dtype=np.uint8))
_DEPTH = _encoded(".png", _RNG.integers(0, 65535, (24, 32), dtype=np.uint16))


@FUZZ
@given(st.sampled_from([(".jpg", _JPEG, read_image_rgb), (".png", _PNG, read_image_rgb),
                        (".png", _DEPTH, lambda p: read_depth_png(p, 1000.0))]),
       st.floats(0.0, 1.0, exclude_max=True))
def test_every_cut_off_image_is_refused(case, frac):
    """Any strict prefix of a JPEG or PNG is refused (a decoder would fill it with grey)."""
    suffix, data, reader = case
    cut = int(len(data) * frac)
    p = _write_tmp(data[:cut], suffix)
    try:  # only a stub shorter than the PNG signature is not recognised at all
        with pytest.raises(JaxlocError, match=r"empty|truncated" + ("|cannot decode" * (cut < 8))):
            reader(p)
    finally:
        p.unlink()


def test_whole_images_still_read(tmp_path):
    for name, data in (("a.jpg", _JPEG), ("b.png", _PNG)):
        (tmp_path / name).write_bytes(data + b"trailing bytes are ignored")
        assert read_image_rgb(tmp_path / name).shape == (24, 32, 3)
    (tmp_path / "d.png").write_bytes(_DEPTH)
    d = read_depth_png(tmp_path / "d.png", 1.0)
    np.testing.assert_array_equal(d, cv2.imdecode(np.frombuffer(_DEPTH, np.uint8),
                                                  cv2.IMREAD_UNCHANGED).astype(np.float32))
    write_rgb(tmp_path / "c.jpg", 16, 8, (10, 20, 30))
    assert image_size(tmp_path / "c.jpg") == (16, 8)
