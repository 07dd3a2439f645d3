"""The synthetic building (``--rooms N``): rooms disjoint, doorways connect them, every camera
inside a room, doorways free of furniture."""

from __future__ import annotations

import json

import numpy as np
import pytest

from jaxloc.data import _room, synthetic
from jaxloc.errors import JaxlocError

_ROOMS = 3
_HIT_TOL_M = 1e-3   # float32 ray casting against walls a few metres away


@pytest.fixture(scope="module")
def building():
    spec, caster = synthetic.build_scene(0, 64, 48, 12, 6, rooms=_ROOMS)
    return spec, caster


def _boxes(spec, name):
    return np.array(spec.facts[f"{name}_lo_m"]), np.array(spec.facts[f"{name}_hi_m"])


def test_rooms_are_disjoint_and_in_a_row(building):
    spec, _ = building
    lo, hi = _boxes(spec, "rooms")
    assert lo.shape == hi.shape == (_ROOMS, 3) and np.all(hi > lo)
    for i in range(_ROOMS):
        for j in range(i + 1, _ROOMS):
            overlap = np.minimum(hi[i], hi[j]) - np.maximum(lo[i], lo[j])
            assert np.any(overlap <= 0), (i, j)
    np.testing.assert_allclose(lo[1:, 0] - hi[:-1, 0], _room.WALL_THICKNESS, atol=1e-5)


def test_doorways_connect_neighbouring_rooms_and_walls_separate_them(building):
    spec, caster = building
    lo, hi = _boxes(spec, "rooms")
    d_lo, d_hi = _boxes(spec, "doors")
    assert d_lo.shape == (_ROOMS - 1, 3)
    for i in range(_ROOMS - 1):
        # a ray along +x through the doorway's middle, from 1 m inside room i, reaches the
        # far wall of room i + 1 or beyond (nothing blocks the doorway or the way to it) ...
        y, z = (d_lo[i, 1] + d_hi[i, 1]) / 2, 1.0
        start = np.array([[hi[i, 0] - 1.0, y, z]])
        face, t = caster.cast(start, np.array([[1.0, 0.0, 0.0]]))
        assert t[0] > 1.0 + _room.WALL_THICKNESS + 0.3, (i, t)
        # ... and one 1 m beside the doorway stops at the partition
        y_wall = d_lo[i, 1] - 0.5 if d_lo[i, 1] - 0.5 > lo[i, 1] + 0.2 else d_hi[i, 1] + 0.5
        _, t = caster.cast(np.array([[hi[i, 0] - 0.2, y_wall, 2.3]]), np.array([[1.0, 0, 0]]))
        np.testing.assert_allclose(t, 0.2, atol=_HIT_TOL_M)
        # the doorway is the partition's thickness deep, within the rooms' common y range
        assert d_lo[i, 0] == pytest.approx(hi[i, 0]) and d_hi[i, 0] == pytest.approx(lo[i + 1, 0])
        assert lo[i, 1] < d_lo[i, 1] < d_hi[i, 1] < hi[i, 1]


def test_every_camera_is_inside_a_room_and_each_room_has_some(building):
    spec, _ = building
    lo, hi = _boxes(spec, "rooms")
    margin = synthetic.QueryRules().wall_margin
    for poses, n_min, m in ((spec.refs_T, 12 // _ROOMS, 0.5), (spec.queries_T, 6 // _ROOMS,
                                                                margin)):
        xyz = poses[:, :3, 3]
        inside = np.all((xyz[:, None] >= lo[None] + [m, m, 0]) & (xyz[:, None] <= hi[None]
                                                                   - [m, m, 0]), -1)
        assert np.all(inside.sum(1) == 1), xyz
        assert np.all(np.bincount(inside.argmax(1), minlength=_ROOMS) >= n_min)


def test_doorways_are_free_of_furniture(building):
    spec, caster = building
    d_lo, d_hi = _boxes(spec, "doors")
    rng = np.random.default_rng(0)
    for i in range(_ROOMS - 1):
        # rays along +-x at random heights and offsets within the doorway, started 0.5 m in
        # front of it, cross the whole doorway
        n = 64
        y = rng.uniform(d_lo[i, 1] + 0.02, d_hi[i, 1] - 0.02, n)
        z = rng.uniform(0.05, _room.DOOR_HEIGHT - 0.05, n)
        for x0, sign in ((d_lo[i, 0] - 0.5, 1.0), (d_hi[i, 0] + 0.5, -1.0)):
            origins = np.stack([np.full(n, x0), y, z], 1)
            _, t = caster.cast(origins, np.tile([sign, 0.0, 0.0], (n, 1)))
            assert np.all(t > 0.5 + _room.WALL_THICKNESS), (i, sign, t.min())


def test_one_room_is_the_default_room():
    a, _ = synthetic.build_scene(3, 32, 24, 4, 0)
    b, _ = synthetic.build_scene(3, 32, 24, 4, 0, rooms=1)
    np.testing.assert_array_equal(a.world.mesh.vertices, b.world.mesh.vertices)
    np.testing.assert_array_equal(a.refs_T, b.refs_T)


def test_building_scene_files_and_cli(tmp_path):
    out = synthetic.generate(tmp_path / "b", seed=1, width=32, height=24, num_references=4,
                             num_queries=2, rooms=2, workers=1, progress=False)
    facts = json.loads((out / "scene.json").read_text())
    assert facts["rooms"] == 2 and len(facts["doors_lo_m"]) == 1
    assert len(list((out / "results").glob("frame*.jpg"))) == 4
    with pytest.raises(JaxlocError, match="--num-references"):
        synthetic.build_scene(0, 32, 24, 3, 0, rooms=2)
