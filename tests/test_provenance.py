"""Caches and maps know where they came from (#20): the references' identity is by content
(copies and other queries keep it; a pixel, pose or focal length changes it); points.npz and
checkpoint.msgpack of another scene, extractor or configuration are refused by name (or
rebuilt in a disposable cache); a map of another scene or other features is refused."""

from __future__ import annotations

import dataclasses
import json
import shutil

import cv2
import jax
import numpy as np
import pytest

from jaxloc import eval as jeval
from jaxloc.configs import get_preset
from jaxloc.data import load_scene
from jaxloc.errors import JaxlocError
from jaxloc.neural_map import load_map, save_map
from jaxloc.provenance import differences, extractor_identity, same_references
from jaxloc.train import (CHECKPOINT_FILE, POINTS_FILE, build_cloud, checkpoint_provenance,
                          load_checkpoint, load_references, save_checkpoint)
from jaxloc.train_state import init_state

from _map_fixtures import PatchExtractor, plane_map, plane_scene
from _scene_files import write_nice_slam
from test_train import TINY

CAM_PARAMS = "H 68\nW 120\nfx 60\nfy 60\ncx 59.5\ncy 33.5\npng_depth_scale 6553.5\n"


def _replica(folder, n=4, queries=2, cam=CAM_PARAMS, query_offset=100):
    write_nice_slam(folder, n)
    write_nice_slam(folder / "query", queries, offset=query_offset)
    (folder / "cam_params.txt").write_text(cam)
    return folder


def _identity(folder):
    return load_scene("replica", data_dir=folder).reference_identity()


# ---------------------------------------------------------------- identity by content

def test_identity_survives_a_copy_and_other_queries(tmp_path):
    a = _identity(_replica(tmp_path / "room0"))
    shutil.copytree(tmp_path / "room0", tmp_path / "elsewhere" / "copy")
    shutil.rmtree(tmp_path / "elsewhere" / "copy" / "query")
    write_nice_slam(tmp_path / "elsewhere" / "copy" / "query", 3, offset=300)
    b = _identity(tmp_path / "elsewhere" / "copy")
    assert a["root"] != b["root"] and a["scene"] != b["scene"]
    assert same_references(a, b) and differences({"scene": a}, {"scene": b}) == []
    assert a["num_references"] == 4 and a["intrinsics"] == [[60.0, 60.0, 59.5, 33.5, 120, 68]]
    json.dumps(a)  # JSON-able


def test_identity_changes_with_a_pixel_a_pose_or_the_intrinsics(tmp_path):
    base = _identity(_replica(tmp_path / "base"))

    def variant(name, edit):
        folder = tmp_path / name
        shutil.copytree(tmp_path / "base", folder)
        edit(folder)
        return _identity(folder)

    def one_pixel(folder):
        p = folder / "results" / "frame000002.jpg"
        img = cv2.imread(str(p))
        img[10, 10] = 255 - img[10, 10]
        cv2.imwrite(str(p), img)

    def one_pose(folder):
        lines = (folder / "traj.txt").read_text().splitlines()
        v = lines[1].split()
        v[3] = repr(float(v[3]) + 1e-3)  # x translation of reference 1
        lines[1] = " ".join(v)
        (folder / "traj.txt").write_text("\n".join(lines) + "\n")

    def focal(folder):
        (folder / "cam_params.txt").write_text(CAM_PARAMS.replace("fx 60", "fx 61"))

    for name, edit, field in (("pixel", one_pixel, "content_sha256"),
                              ("pose", one_pose, "poses_sha256"),
                              ("focal", focal, "intrinsics")):
        other = variant(name, edit)
        assert not same_references(base, other), name
        assert other[field] != base[field], name


def test_identity_of_in_memory_frames_hashes_the_arrays():
    a, b = plane_scene(4), plane_scene(4)
    assert same_references(a.reference_identity(), b.reference_identity())
    f = a.references[2]
    img = f.rgb().copy()
    img[0, 0, 0] += 0.1
    changed = dataclasses.replace(a, references=(*a.references[:2],
                                                 dataclasses.replace(f, load_rgb=lambda: img),
                                                 a.references[3]))
    assert not same_references(a.reference_identity(), changed.reference_identity())
    # cached per scene: the loaders are not called again
    calls = []
    counted = dataclasses.replace(f, load_rgb=lambda: calls.append(1) or img)
    s = dataclasses.replace(a, references=(counted, *a.references[1:]))
    s.reference_identity()
    s.reference_identity()
    assert len(calls) == 1


def test_extractor_identity_digests_weights():
    class Learned:
        name = "r2d2"

        def __init__(self, w):
            self.variables = {"conv": np.full((3, 3), w, np.float32)}

    assert extractor_identity(PatchExtractor()) == {"name": "patch", "weights_sha256": None}
    a, b = extractor_identity(Learned(1.0)), extractor_identity(Learned(2.0))
    assert a["name"] == "r2d2" and a["weights_sha256"] != b["weights_sha256"]
    assert a == extractor_identity(Learned(1.0))
    # SIFT records how it describes where it is not the default: caches of the default
    # descriptors (all built before it was recorded) still match, others are stale
    from jaxloc.features.sift import SiftConfig, SiftExtractor

    assert extractor_identity(SiftExtractor()) == {"name": "sift", "weights_sha256": None}
    two = extractor_identity(SiftExtractor(SiftConfig(descriptor_octave=2)))
    assert two["descriptor"] != extractor_identity(SiftExtractor(SiftConfig(upright=True)))[
        "descriptor"]
    assert two == extractor_identity(SiftExtractor(SiftConfig(descriptor_octave=2)))


# ---------------------------------------------------------------- points.npz

def test_points_cache_of_another_scene_is_refused_or_rebuilt(tmp_path, capsys):
    ex = PatchExtractor()
    refs_a = load_references(plane_scene(6), TINY)
    refs_b = load_references(plane_scene(6, spacing=0.05), TINY)
    cloud_a, _ = build_cloud(refs_a, TINY, tmp_path, ex)
    path = tmp_path / POINTS_FILE
    assert json.loads(np.load(path)["provenance"].tobytes())["scene"] == refs_a.identity
    again, _ = build_cloud(refs_a, TINY, tmp_path, ex)            # same scene: reused
    np.testing.assert_array_equal(again.xyz_world, cloud_a.xyz_world)

    with pytest.raises(JaxlocError, match=r"points.npz: point cloud cache was built from "
                                          r"another scene \(it was built from the ") as e:
        build_cloud(refs_b, TINY, tmp_path, ex)
    assert "\n" not in str(e.value) and "choose another --out" in str(e.value)

    other_cfg = dataclasses.replace(TINY, label_px=2.0)
    with pytest.raises(JaxlocError, match=r"another config \(label_px\)"):
        build_cloud(refs_a, other_cfg, tmp_path, ex)
    other_ex = type("Other", (PatchExtractor,), {"name": "other"})()
    with pytest.raises(JaxlocError, match=r"another features \(built with patch features\)"):
        build_cloud(refs_a, TINY, tmp_path, other_ex)

    # the disposable cache: rebuilt for the new scene, with a line saying why
    capsys.readouterr()
    cloud_b, _ = build_cloud(refs_b, TINY, tmp_path, ex, rebuild_stale=True)
    out = capsys.readouterr().out
    assert "points.npz: point cloud cache was built from another scene" in out
    assert out.strip().endswith("rebuilding it")
    assert json.loads(np.load(path)["provenance"].tobytes())["scene"] == refs_b.identity
    assert not np.array_equal(cloud_b.xyz_world, cloud_a.xyz_world)


def test_points_cache_of_an_older_jaxloc_is_not_trusted(tmp_path):
    ex = PatchExtractor()
    refs = load_references(plane_scene(6), TINY)
    build_cloud(refs, TINY, tmp_path, ex)
    path = tmp_path / POINTS_FILE
    with np.load(path) as z:
        legacy = {k: z[k] for k in z.files if k != "provenance"}
    np.savez(path, **legacy)
    with pytest.raises(JaxlocError, match="points.npz: point cloud cache records no scene, "
                                          "features or config .written by an older jaxloc."):
        build_cloud(refs, TINY, tmp_path, ex)


# ---------------------------------------------------------------- checkpoint.msgpack

def test_checkpoint_of_another_scene_is_refused(tmp_path):
    ex = PatchExtractor()
    refs = load_references(plane_scene(6), TINY)
    cloud, _ = build_cloud(refs, TINY, tmp_path, ex)
    state = init_state(cloud, TINY, jax.random.PRNGKey(0)).replace(step=7)
    path = tmp_path / CHECKPOINT_FILE
    mine = checkpoint_provenance(refs.identity, ex, TINY)
    save_checkpoint(path, state, provenance=mine)
    assert load_checkpoint(path, state, mine).step == 7
    # a longer run of the same training resumes it
    longer = checkpoint_provenance(refs.identity, ex, dataclasses.replace(TINY, steps=999))
    assert load_checkpoint(path, state, longer).step == 7

    other = checkpoint_provenance(load_references(plane_scene(6, spacing=0.05), TINY).identity,
                                  ex, TINY)
    with pytest.raises(JaxlocError, match=r"checkpoint.msgpack: checkpoint was built from "
                                          "another scene") as e:
        load_checkpoint(path, state, other)
    assert "\n" not in str(e.value)
    with pytest.raises(JaxlocError, match=r"another config \(lr_mlp\)"):
        load_checkpoint(path, state, checkpoint_provenance(
            refs.identity, ex, dataclasses.replace(TINY, lr_mlp=1e-4)))
    assert load_checkpoint(path, state, other, rebuild=True) is None and not path.exists()

    from flax import serialization  # a checkpoint of the old format: no provenance entry

    path.write_bytes(serialization.to_bytes(jax.device_get(state.to_state_dict())))
    with pytest.raises(JaxlocError, match="checkpoint records no scene"):
        load_checkpoint(path, state, mine)


# ---------------------------------------------------------------- maps

def _map_of(scene, extractor_name="sift", weights=None):
    prov = {"scene": scene.reference_identity(),
            "features": {"name": extractor_name, "weights_sha256": weights}}
    return plane_map(voxel=0.05, half=0.2).replace(extractor=extractor_name,
                                                   provenance=json.dumps(prov))


class _Named:
    def __init__(self, name, w=None):
        self.name = name
        if w is not None:
            self.variables = {"w": np.full(4, w, np.float32)}


def test_map_records_provenance_and_is_checked(tmp_path):
    a = load_scene("replica", data_dir=_replica(tmp_path / "a"))
    b = load_scene("replica", data_dir=_replica(tmp_path / "b", n=5))
    back = load_map(save_map(_map_of(a), tmp_path / "run"))
    jeval.check_map_fits(back, a, _Named("sift"))
    # the same references in another folder with other queries: fine
    shutil.copytree(tmp_path / "a", tmp_path / "copy")
    shutil.rmtree(tmp_path / "copy" / "query")
    write_nice_slam(tmp_path / "copy" / "query", 1, offset=500)
    jeval.check_map_fits(back, load_scene("replica", data_dir=tmp_path / "copy"), _Named("sift"))

    with pytest.raises(JaxlocError, match=r"map RUN was trained on the replica scene a at .* "
                                          r"\(4 references, digest [0-9a-f]{12}\.\.\.\), not on "
                                          r"the replica scene b .*\(5 references") as e:
        jeval.check_map_fits(back, b, _Named("sift"), "map RUN")
    assert "\n" not in str(e.value) and "retrain" in str(e.value)
    with pytest.raises(JaxlocError, match="map RUN was built with sift features, not r2d2; use "
                                          "--features sift or train a map with --features r2d2"):
        jeval.check_map_fits(back, a, _Named("r2d2", 1.0), "map RUN")
    learned = _map_of(a, "r2d2", extractor_identity(_Named("r2d2", 1.0))["weights_sha256"])
    jeval.check_map_fits(learned, a, _Named("r2d2", 1.0))
    with pytest.raises(JaxlocError, match="other r2d2 weights"):
        jeval.check_map_fits(learned, a, _Named("r2d2", 2.0))


def test_legacy_map_without_identity_still_loads_with_a_warning(tmp_path, capsys):
    a = load_scene("replica", data_dir=_replica(tmp_path / "a"))
    path = save_map(_map_of(a), tmp_path / "run")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "checksum"}
    meta = json.loads(arrays["meta"].tobytes())
    meta.update(version=4)
    del meta["provenance"]
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(path, **arrays)
    capsys.readouterr()
    nmap = load_map(path)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "warning" in err[0] and "no record of its scene" in err[0]
    jeval.check_map_fits(nmap, a, _Named("sift"))          # proceeds
    with pytest.raises(JaxlocError, match="built with sift features, not r2d2"):
        jeval.check_map_fits(nmap, a, _Named("r2d2"))    # its extractor name is still known


def test_cached_map_of_other_references_is_retrained(tmp_path, monkeypatch, capsys):
    from jaxloc import train
    from jaxloc.data import map_cache_dir

    monkeypatch.setenv("JAXLOC_CACHE", str(tmp_path / "cache"))
    a = load_scene("replica", data_dir=_replica(tmp_path / "x" / "room0"))
    b = load_scene("replica", data_dir=_replica(tmp_path / "y" / "room0", n=5))  # same name
    run = map_cache_dir("replica", "room0", 0, "sift", "cpu")
    save_map(_map_of(b), run)
    (run / "train.json").write_text("{}")
    calls = []
    monkeypatch.setattr(train, "train_map", lambda *a, **k: calls.append(k) or "trained")
    assert jeval.cached_map("replica", a, _Named("sift")) == ("trained", run)
    assert calls == [{"rebuild_stale": True}] and not run.exists()
    assert "unusable" in capsys.readouterr().out
    # its own map, trained with the preset's settings, is reused
    save_map(_map_of(a), run)
    cpu = json.loads(json.dumps(dataclasses.asdict(get_preset("cpu"))))
    (run / "train.json").write_text(json.dumps({"config": cpu}))
    nmap, _ = jeval.cached_map("replica", a, _Named("sift"))
    assert nmap != "trained" and len(calls) == 1
    # the same map recorded with another point-build setting, or before a setting existed
    for change in ({"patch_span_voxels": 0.5}, {"patch_span_voxels": None}):
        save_map(_map_of(a), run)
        points = {k: v for k, v in {**cpu["points"], **change}.items() if v is not None}
        (run / "train.json").write_text(json.dumps({"config": {**cpu, "points": points}}))
        capsys.readouterr()
        assert jeval.cached_map("replica", a, _Named("sift")) == ("trained", run)
        out = capsys.readouterr().out
        assert "config (points.patch_span_voxels)" in out and "retraining" in out, out
    # settings that do not change the map are not compared
    save_map(_map_of(a), run)
    neutral = {**cpu, **{k: "other" for k in jeval.MAP_NEUTRAL_SETTINGS}}
    (run / "train.json").write_text(json.dumps({"config": neutral}))
    nmap, _ = jeval.cached_map("replica", a, _Named("sift"))
    assert nmap != "trained" and len(calls) == 3

