"""Map storage: save/load round trip, older format versions, corrupt files, descriptor
quantisation."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.neural_map import dequantise_descriptors, load_map, quantise_descriptors, save_map
from jaxloc.render import render_pixels

_render = jax.jit(render_pixels)  # one compile, not one per primitive as eager dispatch has

from _map_fixtures import camera, plane_map, with_keypoints


def test_save_load_roundtrip_and_corrupt(tmp_path):
    nmap = plane_map(voxel=0.02, half=0.2)
    kp = np.arange(nmap.num_points) % 3 == 0
    nmap = with_keypoints(nmap, kp)
    with pytest.raises(JaxlocError, match="descriptors of the keypoint points only"):
        save_map(nmap.replace(descriptors=jnp.zeros((nmap.num_points, 4))), tmp_path)
    path = save_map(nmap, tmp_path)
    back = load_map(tmp_path)
    # the keypoint points' descriptors, in point order (int8: within 1e-2 of the unit rows)
    assert back.descriptors.shape == (kp.sum(), 4)
    np.testing.assert_allclose(np.asarray(back.descriptors), np.asarray(nmap.descriptors),
                               atol=1e-2)
    uv = jnp.asarray([[23.5, 17.5], [21.0, 16.0]], jnp.float32)
    a = _render(nmap, camera(), jnp.eye(4), uv)
    b = _render(back, camera(), jnp.eye(4), uv)
    np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), atol=1e-2)  # float16 storage
    np.testing.assert_allclose(np.asarray(back.scores), np.asarray(nmap.scores), atol=1e-3)
    # a map of an older format version names the cause, not "corrupt"
    with np.load(path) as z:
        arrays = dict(z)
    meta = json.loads(arrays["meta"].tobytes().decode())
    arrays["meta"] = np.frombuffer(json.dumps({**meta, "version": 1}).encode(), np.uint8)
    stale = tmp_path / "stale.npz"
    np.savez(stale, **arrays)
    with pytest.raises(JaxlocError, match="older jaxloc"):
        load_map(stale)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(JaxlocError, match="truncated or corrupt") as e:
        load_map(tmp_path)
    assert "\n" not in str(e.value)
    with pytest.raises(JaxlocError, match="not found"):
        load_map(tmp_path / "nowhere")


def _rewrite(path, out, keep_checksum=False, **changes):
    """Copy the map file at ``path`` to ``out`` with arrays replaced/added and meta updated;
    without ``keep_checksum`` as an older jaxloc wrote it (no checksum, no provenance)."""
    with np.load(path) as z:
        arrays = dict(z)
    if not keep_checksum:
        del arrays["checksum"]
        changes.setdefault("meta", {}).setdefault("provenance", None)
    meta = json.loads(arrays["meta"].tobytes().decode())
    meta.update(changes.pop("meta", {}))
    arrays.update(changes)
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), np.uint8)
    np.savez(out, **arrays)
    return out


def test_version_3_maps_still_load(tmp_path):
    # version 3 stored an (empty, for patch maps) rgb_grad array; it loads to the same map
    nmap = plane_map(voxel=0.02, half=0.2)
    path = save_map(nmap, tmp_path)
    v3 = _rewrite(path, tmp_path / "v3.npz", meta={"version": 3},
                  rgb_grad=np.zeros((0, 3, 3), np.float16))
    back, back3 = load_map(path), load_map(v3)
    uv = jnp.asarray([[23.5, 17.5], [21.0, 16.0]], jnp.float32)
    a = _render(back, camera(), jnp.eye(4), uv)
    b = _render(back3, camera(), jnp.eye(4), uv)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    # one with real colour gradients (the dropped first-order model) is refused, by name
    grads = _rewrite(path, tmp_path / "grads.npz", meta={"version": 3},
                     rgb_grad=np.ones((nmap.num_field_points, 3, 3), np.float16))
    with pytest.raises(JaxlocError, match="first-order colour model"):
        load_map(grads)


def test_descriptor_quantisation_error_bound():
    rng = np.random.default_rng(0)
    d = np.abs(rng.normal(size=(500, 128))).astype(np.float32) ** 2   # SIFT-like, peaky rows
    d[0] = 0.0                                                         # an empty row stays empty
    n = np.linalg.norm(d, axis=1, keepdims=True)
    d = d / np.where(n > 0, n, 1)
    z = quantise_descriptors(d)
    assert z["descriptors_q"].dtype == np.int8 and z["descriptors_scale"].dtype == np.float16
    back = dequantise_descriptors(z["descriptors_q"], z["descriptors_scale"])
    np.testing.assert_array_equal(back[0], 0.0)
    other = rng.normal(size=(128,)).astype(np.float32)
    other /= np.linalg.norm(other)
    bound = np.sqrt(128) * np.abs(d).max(1) / 127
    dcos = np.abs(back @ other - d @ other)
    assert np.all(dcos[1:] <= bound[1:] + 1e-4)
    assert np.median(np.abs(np.sum(back * d, 1)[1:] - 1)) < 1e-4   # rows barely turn


def _flip_byte_of(path, member: str, at: int = 300):
    """Flip one bit of ``member``'s array data in the (uncompressed) .npz, past its .npy header."""
    import zipfile

    with zipfile.ZipFile(path) as z:
        info = z.getinfo(member + ".npy")
    data = bytearray(path.read_bytes())
    name_len, extra_len = (int.from_bytes(data[info.header_offset + o:info.header_offset + o + 2],
                                          "little") for o in (26, 28))
    data[info.header_offset + 30 + name_len + extra_len + at] ^= 0x01
    path.write_bytes(bytes(data))


def test_checksum_catches_a_flipped_byte_and_an_edited_array(tmp_path):
    import json as _json

    nmap = plane_map(voxel=0.02, half=0.2).replace(provenance=_json.dumps({"scene": {"x": 1}}))
    path = save_map(nmap, tmp_path / "a")
    assert _json.loads(load_map(path).provenance) == {"scene": {"x": 1}}  # round trip
    _flip_byte_of(path, "xyz_world")
    with pytest.raises(JaxlocError, match=r"map.npz: map is corrupt \(checksum mismatch\); "
                                          "retrain or restore it") as e:
        load_map(path)
    assert "\n" not in str(e.value)
    # an array rewritten consistently (zip CRC fine) still fails the map's own checksum
    good = save_map(nmap, tmp_path / "b")
    with np.load(good) as z:
        scores = z["scores"].copy()
    scores[0] = 0.5 if scores[0] != 0.5 else 0.25
    edited = _rewrite(good, tmp_path / "edited.npz", keep_checksum=True, scores=scores)
    with pytest.raises(JaxlocError, match="checksum mismatch"):
        load_map(edited)
    # a version 5 map without its checksum is not trusted either
    with np.load(good) as z:
        arrays = {k: z[k] for k in z.files if k != "checksum"}
    np.savez(tmp_path / "nosum.npz", **arrays)
    with pytest.raises(JaxlocError, match="checksum mismatch"):
        load_map(tmp_path / "nosum.npz")


def test_version_4_map_without_checksum_loads_with_one_warning(tmp_path, capsys):
    nmap = plane_map(voxel=0.02, half=0.2)
    path = save_map(nmap, tmp_path)
    v4 = _rewrite(path, tmp_path / "v4.npz", meta={"version": 4})
    capsys.readouterr()
    back = load_map(v4)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warning: ") and "v4.npz" in err[0]
    assert "no checksum" in err[0] and back.provenance == ""
    load_map(v4)
    assert capsys.readouterr().err == ""   # once per file
    np.testing.assert_array_equal(np.asarray(back.xyz_world), np.asarray(load_map(path).xyz_world))


def test_memory_mapped_load_equals_the_plain_load(tmp_path):
    import jax

    from jaxloc.neural_map import _npz_members

    nmap = plane_map(voxel=0.02, half=0.2)
    nmap = with_keypoints(nmap, np.arange(nmap.num_points) % 4 == 0)
    path = save_map(nmap, tmp_path)
    members = _npz_members(path)
    with np.load(path) as z:
        assert sorted(members) == sorted(z.files)
        for name in z.files:
            got = members[name]()
            assert isinstance(got, np.memmap)   # np.savez stores uncompressed: all mapped
            np.testing.assert_array_equal(got, z[name])
            assert got.dtype == z[name].dtype and got.shape == z[name].shape
    mapped, plain = load_map(path, mmap=True), load_map(path, mmap=False)
    leaves_m, tree_m = jax.tree_util.tree_flatten(mapped)
    leaves_p, tree_p = jax.tree_util.tree_flatten(plain)
    assert tree_m == tree_p
    for m, p in zip(leaves_m, leaves_p):
        assert m.dtype == p.dtype
        np.testing.assert_array_equal(np.asarray(m), np.asarray(p))
    # a flipped byte inside a mapped member is still caught by the checksum
    _flip_byte_of(path, "patch")
    with pytest.raises(JaxlocError, match="checksum mismatch"):
        load_map(path, mmap=True)


def test_compressed_members_are_read_whole(tmp_path):
    from jaxloc.neural_map import _npz_members

    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    np.savez_compressed(tmp_path / "c.npz", a=a, e=np.zeros((0, 3)))
    got = _npz_members(tmp_path / "c.npz")
    assert not isinstance(got["a"](), np.memmap)
    np.testing.assert_array_equal(got["a"](), a)
    assert got["e"]().shape == (0, 3)


def _assert_same_grid(got, want):
    import jax

    leaves_g, tree_g = jax.tree_util.tree_flatten(got)
    leaves_w, tree_w = jax.tree_util.tree_flatten(want)
    assert tree_g == tree_w   # the static settings (probe lengths, dense box) included
    for g, w in zip(leaves_g, leaves_w):
        assert g.dtype == w.dtype
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


@pytest.mark.parametrize("mmap", [True, False])
def test_stored_grid_equals_a_fresh_build(tmp_path, mmap):
    """The map file stores the neighbour grid; the loaded one equals a grid built afresh over
    the loaded field points, array for array, and a file written before the grid was stored
    (no ``grid_*`` arrays) builds the same grid."""
    from jaxloc.neighbours import build_grid

    nmap = plane_map(voxel=0.02, half=0.2)
    nmap = with_keypoints(nmap, np.arange(nmap.num_points) % 5 == 0)
    path = save_map(nmap, tmp_path)
    with np.load(path) as z:
        assert {"grid_candidates", "grid_empty_dense"} <= set(z.files)
    back = load_map(path, mmap=mmap)
    xyz = np.asarray(back.xyz_world)[:back.num_field_points]
    g = nmap.grid
    fresh = build_grid(xyz, g.radius, g.k, cell_size=g.cell_size)
    _assert_same_grid(back.grid, fresh)
    with np.load(path) as z:
        old = {k: z[k] for k in z.files if not k.startswith("grid_") and k != "checksum"}
    meta = json.loads(old["meta"].tobytes().decode())
    del meta["grid"]
    old["meta"] = np.frombuffer(json.dumps({**meta, "version": 4, "provenance": None}).encode(),
                                np.uint8)
    np.savez(tmp_path / "old.npz", **old)
    _assert_same_grid(load_map(tmp_path / "old.npz", mmap=mmap).grid, fresh)
