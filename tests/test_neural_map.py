"""Map storage: save/load round trip, older format versions, corrupt files, descriptor
quantisation."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.neural_map import dequantise_descriptors, load_map, quantise_descriptors, save_map
from jaxloc.render import render_pixels

from _map_fixtures import camera, plane_map


def test_save_load_roundtrip_and_corrupt(tmp_path):
    nmap = plane_map(voxel=0.02, half=0.2)
    kp = np.arange(nmap.num_points) % 3 == 0
    nmap = nmap.replace(is_keypoint=jnp.asarray(kp))
    path = save_map(nmap, tmp_path)
    back = load_map(tmp_path)
    # only the keypoint points' descriptors are kept (int8: within 1e-2 of the unit rows)
    np.testing.assert_allclose(np.asarray(back.descriptors)[kp], np.asarray(nmap.descriptors)[kp],
                               atol=1e-2)
    np.testing.assert_array_equal(np.asarray(back.descriptors)[~kp], 0.0)
    uv = jnp.asarray([[23.5, 17.5], [21.0, 16.0]], jnp.float32)
    a = render_pixels(nmap, camera(), jnp.eye(4), uv)
    b = render_pixels(back, camera(), jnp.eye(4), uv)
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


def _rewrite(path, out, **changes):
    """Copy the map file at ``path`` to ``out`` with arrays replaced/added and meta updated."""
    with np.load(path) as z:
        arrays = dict(z)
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
    a = render_pixels(back, camera(), jnp.eye(4), uv)
    b = render_pixels(back3, camera(), jnp.eye(4), uv)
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
