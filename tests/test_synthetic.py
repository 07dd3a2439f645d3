"""The synthetic scene generator: layout, determinism, depth/pose consistency, query spread."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from jaxloc.data import synthetic
from jaxloc.errors import JaxlocError

TINY = dict(width=80, height=48, num_references=40, num_queries=6, workers=1, progress=False)
# depth reprojection: the PNG step is 0.15 mm, ray casting is float32 (~1 um at 5 m)
_REPROJ_MEDIAN_M = 0.002
_REPROJ_P90_M = 0.004
_VISIBLE_TOL_M = 0.02   # larger errors are taken for occlusion / disocclusion
_PLANAR_TOL = 1e-3      # 1/m: mixed difference of inverse depth on a 2x2 cell (0 on a plane)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("synthetic")
    return {name: synthetic.generate(root / name, seed=seed, **TINY)
            for name, seed in (("a", 0), ("b", 0), ("c", 1))}


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _poses(path: Path) -> np.ndarray:
    rows = np.loadtxt(path, ndmin=2)
    assert rows.shape[1] == 16
    return rows.reshape(-1, 4, 4)


def _depth(path: Path) -> np.ndarray:
    d = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert d is not None and d.dtype == np.uint16 and d.ndim == 2
    return d.astype(np.float64) / synthetic.PNG_DEPTH_SCALE


def _gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert img is not None
    return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY).astype(np.float64) / 255.0


def _intrinsics(root: Path) -> dict[str, float]:
    return {k: float(v) for k, v in (line.split() for line in
                                     (root / "cam_params.txt").read_text().splitlines())}


def test_layout_and_metadata(scenes):
    root = scenes["a"]
    cam = _intrinsics(root)
    assert cam == {"H": 48, "W": 80, "fx": 40.0, "fy": 40.0, "cx": 39.5, "cy": 23.5,
                   "png_depth_scale": 6553.5}
    facts = json.loads((root / "scene.json").read_text())
    assert facts["seed"] == 0 and facts["generator_version"] == synthetic.GENERATOR_VERSION
    assert (facts["num_references"], facts["num_queries"]) == (40, 6)
    for sub, n in (("", 40), ("query/", 6)):
        assert _poses(root / f"{sub}traj.txt").shape == (n, 4, 4)
        for i in (0, n - 1):
            img = cv2.imread(str(root / f"{sub}results/frame{i:06d}.jpg"))
            assert img.shape == (48, 80, 3)
            assert _depth(root / f"{sub}results/depth{i:06d}.png").shape == (48, 80)
        assert not (root / f"{sub}results/frame{n:06d}.jpg").exists()
    # poses are rigid and camera heights are those of a hand-held camera
    T = np.concatenate([_poses(root / "traj.txt"), _poses(root / "query/traj.txt")])
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    assert (T[:, 3] == [0, 0, 0, 1]).all()
    refs_z = _poses(root / "traj.txt")[:, 2, 3]
    assert 1.2 <= refs_z.min() and refs_z.max() <= 1.8


def test_same_seed_same_bytes_other_seed_differs(scenes):
    a, b, c = (_files(scenes[k]) for k in "abc")
    assert a.keys() == b.keys()
    for name in a:
        assert a[name] == b[name], name
    assert a["traj.txt"] != c["traj.txt"]
    assert a["results/frame000000.jpg"] != c["results/frame000000.jpg"]
    assert json.loads(a["scene.json"])["room_size_m"] != json.loads(c["scene.json"])["room_size_m"]


def _bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of ``img`` at (u, v), and each 2x2 cell's mixed difference a-b-c+d."""
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    fu, fv = u - u0, v - v0
    a, b = img[v0, u0], img[v0, u0 + 1]
    c, d = img[v0 + 1, u0], img[v0 + 1, u0 + 1]
    return (a * (1 - fu) + b * fu) * (1 - fv) + (c * (1 - fu) + d * fu) * fv, a - b - c + d


def _reprojection_errors(root: Path, i: int, j: int, T_world_j: np.ndarray):
    """|z| errors of frame i's depth moved into camera ``T_world_j`` vs frame j's depth, and
    the share of frame i's pixels compared (planar, non-occluded, inside frame j)."""
    cam = _intrinsics(root)
    T_world_i = _poses(root / "traj.txt")[i]
    d_i = _depth(root / f"results/depth{i:06d}.png")
    d_j = _depth(root / f"results/depth{j:06d}.png")
    v, u = np.mgrid[0:d_i.shape[0], 0:d_i.shape[1]].astype(np.float64)
    xyz_cam_i = np.stack([(u - cam["cx"]) / cam["fx"] * d_i, (v - cam["cy"]) / cam["fy"] * d_i,
                          d_i], -1).reshape(-1, 3)
    T_j_i = np.linalg.inv(T_world_j) @ T_world_i
    xyz_cam_j = xyz_cam_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]
    z = xyz_cam_j[:, 2]
    uj = cam["fx"] * xyz_cam_j[:, 0] / z + cam["cx"]
    vj = cam["fy"] * xyz_cam_j[:, 1] / z + cam["cy"]
    inside = (z > 0.1) & (uj >= 0) & (uj < cam["W"] - 1) & (vj >= 0) & (vj < cam["H"] - 1)
    inv_z_j, mixed = _bilinear(1.0 / d_j, uj[inside], vj[inside])
    err = np.abs(1.0 / inv_z_j - z[inside])
    compared = (err < _VISIBLE_TOL_M) & (np.abs(mixed) < _PLANAR_TOL)
    return err[compared], compared.sum() / len(z)


@pytest.mark.parametrize("i,j", [(3, 4), (17, 18), (30, 29)])
def test_depth_reprojects_into_the_next_frame(scenes, i, j):
    """Back-project frame i's PNG depth with traj.txt, move it into frame j, compare with frame
    j's PNG depth (inverse depth interpolated bilinearly: exact on planes). Compared: points
    landing on a planar 2x2 cell of frame j (not across a depth edge) and not occluded."""
    root = scenes["a"]
    T_world_j = _poses(root / "traj.txt")[j]
    err, share = _reprojection_errors(root, i, j, T_world_j)
    assert share > 0.3, "consecutive references should overlap"
    assert np.median(err) < _REPROJ_MEDIAN_M
    assert np.percentile(err, 90) < _REPROJ_P90_M
    # negative control: frame j's pose 1 cm off along its optical axis is detected
    shifted = T_world_j.copy()
    shifted[:3, 3] += 0.01 * T_world_j[:3, 2]
    err, _ = _reprojection_errors(root, i, j, shifted)
    assert np.median(err) > 2 * _REPROJ_MEDIAN_M


def test_depth_valid_everywhere_and_images_textured(scenes):
    root = scenes["a"]
    size = json.loads((root / "scene.json").read_text())["room_size_m"]
    diagonal = float(np.linalg.norm(size))
    for sub, n in (("", 40), ("query/", 6)):
        for k in range(n):
            d = _depth(root / f"{sub}results/depth{k:06d}.png")
            assert d.min() > 0.2 and d.max() < diagonal, (sub, k)
            g = _gray(root / f"{sub}results/frame{k:06d}.jpg")
            assert g.std() > 0.08, (sub, k)
            grad = np.hypot(*np.gradient(g))
            assert grad.mean() > 0.02, (sub, k)
            # no large uniform areas: 8x8 blocks with almost no variation are rare
            blocks = g[:48, :80].reshape(6, 8, 10, 8).transpose(0, 2, 1, 3).reshape(60, 64)
            assert (blocks.std(1) < 0.01).mean() < 0.1, (sub, k)


def test_queries_are_large_view_changes(scenes):
    root = scenes["a"]
    refs, queries = _poses(root / "traj.txt"), _poses(root / "query/traj.txt")
    dist = np.linalg.norm(queries[:, None, :3, 3] - refs[None, :, :3, 3], axis=-1)
    nearest = dist.argmin(1)
    min_dist = dist.min(1)
    angle = synthetic.rotation_angle_deg(refs[nearest, :3, :3], queries[:, :3, :3])
    rules = synthetic.QueryRules()
    assert (min_dist >= rules.min_ref_distance - 1e-9).all()
    assert (min_dist <= rules.offset[1] + 1e-9).all()
    assert (angle >= rules.min_ref_angle).all()
    # consecutive references along the loop are closer to each other than queries to any
    steps = np.linalg.norm(np.diff(refs[:, :3, 3], axis=0), axis=1)
    assert np.median(steps) < np.median(min_dist)


def test_trajectory_is_smooth_and_inside_the_free_area():
    rng = np.random.default_rng(3)
    size = (5.0, 4.0, 2.7)
    T = synthetic.reference_trajectory(rng, size, 200)
    xyz = T[:, :3, 3]
    assert (xyz[:, 0] > 1.1).all() and (xyz[:, 0] < 3.9).all()
    assert (xyz[:, 1] > 1.1).all() and (xyz[:, 1] < 2.9).all()
    step = np.linalg.norm(np.diff(xyz, axis=0, append=xyz[:1]), axis=1)   # a closed loop
    assert step.max() < 0.06
    turn = synthetic.rotation_angle_deg(T[:, :3, :3], np.roll(T[:, :3, :3], -1, axis=0))
    assert turn.max() < 10.0
    pitch = np.degrees(np.arcsin(T[:, 2, 2]))   # optical axis elevation
    assert pitch.min() < -15 and pitch.max() < 0


def test_look_rotation_axes():
    R = synthetic.look_rotation(np.pi / 2, 0.0)       # looking along world +y, level
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)    # camera z = forward
    np.testing.assert_allclose(R[:, 0], [1, 0, 0], atol=1e-12)    # camera x = right
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)   # camera y = down
    R = synthetic.look_rotation(0.3, -0.4, 0.2)
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_rendered_depth_matches_an_analytic_plane():
    """A camera at the room centre looking straight down sees the floor at z = height."""
    spec, caster = synthetic.build_scene(0, 64, 48, 4, 0)
    lx, ly, _ = spec.facts["room_size_m"]
    cam = synthetic.Intrinsics.default(64, 48)
    R = np.array([[1.0, 0, 0], [0, -1, 0], [0, 0, -1]])    # looking down (z forward = -z world)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [lx / 2 + 1.0, ly / 2 + 1.2, 0.5]   # off the centre table, 0.5 m up
    depth = synthetic.cast_depth(caster, cam, T)
    np.testing.assert_allclose(np.median(depth), 0.5, atol=1e-5)
    rgb, d = synthetic.render_frame(spec.world, caster, cam, T)
    assert rgb.shape == (48, 64, 3) and rgb.dtype == np.uint8
    np.testing.assert_allclose(d, depth, atol=1e-6)


def test_bad_sizes_raise_one_line_errors(tmp_path):
    with pytest.raises(JaxlocError, match="too small"):
        synthetic.generate(tmp_path / "x", width=8, height=8)
    with pytest.raises(JaxlocError, match="references"):
        synthetic.generate(tmp_path / "x", num_references=1)


_UNGUARDED_SCRIPT = """
import sys
from jaxloc.data import load_scene, synthetic

print("top level:", synthetic._workers_can_start())
if __name__ == "__main__":
    print("guarded:", synthetic._workers_can_start())
out = synthetic.generate(sys.argv[1], width=64, height=48, num_references=6, num_queries=3,
                         workers=2, progress=False)
print("queries:", len(load_scene("replica", data_dir=out).queries))
"""


def test_script_without_main_guard_generates_in_one_process(tmp_path):
    """Spawned workers would re-run an unguarded script's top level (and hang); the generator
    sees that and renders in-process; under the guard it may use workers."""
    script = tmp_path / "make_scene.py"
    script.write_text(_UNGUARDED_SCRIPT)
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.run([sys.executable, str(script), str(tmp_path / "scene")], env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split("\n")[:3] == ["top level: False", "guarded: True", "queries: 3"]
    assert "rendering in one process" in proc.stderr and "Traceback" not in proc.stderr
    assert (tmp_path / "scene" / "scene.json").is_file()


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as e:
        synthetic.main(["--help"])
    assert e.value.code == 0
    assert "--seed" in capsys.readouterr().out


def test_replica_reader_reads_the_scene(scenes):
    data = pytest.importorskip("jaxloc.data")
    if not hasattr(data, "load_scene"):
        pytest.skip("jaxloc.data.load_scene not landed yet")
    scene = data.load_scene("replica", data_dir=str(scenes["a"]))
    assert len(scene.references) == 40 and len(scene.queries) == 6
    f = scene.references[5]
    assert f.camera.width == 80 and float(f.camera.fx) == pytest.approx(40.0)
    np.testing.assert_allclose(f.T_world_cam, _poses(scenes["a"] / "traj.txt")[5], atol=1e-12)
    np.testing.assert_allclose(f.depth(), _depth(scenes["a"] / "results/depth000005.png"),
                               atol=1e-6)


def test_embree_and_trimesh_backends_agree():
    spec, embree = synthetic.build_scene(0, 32, 24, 4, 0)
    if embree.backend != "embree":
        pytest.skip("embreex is not installed")
    slow = synthetic.RayCaster(spec.world.mesh.vertices, spec.world.mesh.faces, "trimesh")
    cam = synthetic.Intrinsics.default(32, 24)
    for T in spec.refs_T[:2]:
        np.testing.assert_allclose(synthetic.cast_depth(slow, cam, T),
                                   synthetic.cast_depth(embree, cam, T), atol=1e-5)


@pytest.mark.slow
def test_parallel_rendering_writes_the_same_bytes(tmp_path):
    """Worker processes (spawned) render exactly what the in-process path renders."""
    opts = dict(TINY, num_references=6, num_queries=2)
    serial = synthetic.generate(tmp_path / "serial", seed=0, **opts)
    parallel = synthetic.generate(tmp_path / "parallel", seed=0, **dict(opts, workers=2))
    assert _files(serial) == _files(parallel)


def test_regenerating_removes_stale_frames(tmp_path):
    out = synthetic.generate(tmp_path / "s", seed=0, **dict(TINY, num_references=5,
                                                             num_queries=1))
    synthetic.generate(out, seed=0, **dict(TINY, num_references=3, num_queries=1))
    assert sorted(p.name for p in (out / "results").glob("frame*.jpg")) == [
        "frame000000.jpg", "frame000001.jpg", "frame000002.jpg"]


def test_cache_of_another_generator_version_is_regenerated_with_its_maps(tmp_path, monkeypatch):
    """A cached scene written by another generator version is rebuilt, and the maps trained
    on it are dropped (they would silently describe another scene); a current one is reused."""
    from jaxloc.data import _synthetic_cache

    monkeypatch.setenv("JAXLOC_CACHE", str(tmp_path))
    calls = []

    def fake_generate(out, seed):
        calls.append(seed)
        Path(out).mkdir(parents=True)
        (Path(out) / "scene.json").write_text(json.dumps(
            {"generator_version": _synthetic_cache.GENERATOR_VERSION, "seed": seed}))
        return out

    monkeypatch.setattr(synthetic, "generate", fake_generate)
    old = tmp_path / "synthetic-seed3"
    old.mkdir()
    (old / "scene.json").write_text(json.dumps({"generator_version": "0", "seed": 3}))
    stale_map = tmp_path / "maps" / "synthetic-synthetic-seed3-seed3-sift-cpu"
    other_map = tmp_path / "maps" / "synthetic-synthetic-seed4-seed4-sift-cpu"
    for m in (stale_map, other_map):
        m.mkdir(parents=True)
        (m / "train.json").write_text("{}")

    got = _synthetic_cache.synthetic_scene_dir(3)
    assert calls == [3] and got == old
    assert json.loads((got / "scene.json").read_text())["generator_version"] == \
        _synthetic_cache.GENERATOR_VERSION
    assert not stale_map.exists() and other_map.exists()
    assert _synthetic_cache.synthetic_scene_dir(3) == old and calls == [3]  # now reused
