"""Hashed-grid K-NN and cell occupancy against brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.neighbours import build_grid, cell_occupied, empty_cells, query_neighbours

DIST_TOL = 1e-6  # metres, float32 distances vs the numpy reference


def brute_force(xyz: np.ndarray, q: np.ndarray, radius: float, k: int):
    """Reference: all points with d^2 <= r^2 (float32 like the grid), sorted by (d^2, index)."""
    d2 = np.sum((xyz[None].astype(np.float32) - q[:, None].astype(np.float32)) ** 2, -1)
    out = []
    for i in range(len(q)):
        m = np.flatnonzero(d2[i] <= np.float32(radius) ** 2)
        out.append(m[np.lexsort((m, d2[i][m]))][:k])
    return out, d2


def check_against_brute_force(xyz, q, radius, k=8, **kw):
    grid = build_grid(xyz, radius, k, **kw)
    idx, dist, valid = (np.asarray(a) for a in query_neighbours(grid, jnp.asarray(q)))
    ref, d2 = brute_force(xyz, q, radius, k)
    for i, want in enumerate(ref):
        got = idx[i][valid[i]]
        assert np.array_equal(got, want), (i, got, want)
        # valid slots come first, invalid ones are idx 0 / dist radius
        assert np.all(valid[i][: len(want)]) and not np.any(valid[i][len(want):])
        assert np.all(idx[i][len(want):] == 0)
        np.testing.assert_allclose(dist[i][: len(want)], np.sqrt(d2[i][want]), atol=DIST_TOL)
        assert np.all(np.diff(dist[i][: len(want)]) >= 0)
    return idx, dist, valid


def test_random_cloud_matches_brute_force():
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 1, (3000, 3)).astype(np.float32)
    q = rng.uniform(-0.1, 1.1, (600, 3)).astype(np.float32)
    _, _, valid = check_against_brute_force(xyz, q, 0.07, k=8)
    assert 0 < valid.mean() < 1  # both full and partial neighbourhoods occur


def test_surface_cloud_and_cell_sizes():
    """Points on the faces of a box (like a voxel-downsampled room), queries near the faces."""
    rng = np.random.default_rng(1)
    n = 4000
    xyz = rng.uniform(0, 1, (n, 3))
    axis = rng.integers(0, 3, n)
    xyz[np.arange(n), axis] = rng.integers(0, 2, n)  # snap one coordinate to a face
    xyz = xyz.astype(np.float32)
    q = xyz[rng.integers(0, n, 500)] + rng.normal(0, 0.02, (500, 3)).astype(np.float32)
    for cell_size in (None, 0.02, 0.1):  # default (= radius), finer and coarser cells
        check_against_brute_force(xyz, q, 0.04, k=8, cell_size=cell_size)


def test_duplicates_ties_lower_index_first():
    rng = np.random.default_rng(2)
    base = rng.uniform(0, 1, (200, 3)).astype(np.float32)
    xyz = np.concatenate([base, base, base[:50], base[:50]])  # up to 4 copies of a point
    q = np.concatenate([base[:60], rng.uniform(0, 1, (100, 3)).astype(np.float32)])
    idx, dist, valid = check_against_brute_force(xyz, q, 0.15, k=8)
    # a query on a 4-times duplicated point gets the 4 copies first, in index order
    np.testing.assert_array_equal(idx[0][:4], [0, 200, 400, 450])
    np.testing.assert_array_equal(dist[0][:4], 0.0)
    # many exact ties: all points at the same distance from the query
    ring = np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]] * 3,
                    np.float32) * 0.5
    check_against_brute_force(ring, np.zeros((1, 3), np.float32), 0.6, k=8)


def test_far_and_non_finite_queries_are_invalid():
    rng = np.random.default_rng(3)
    xyz = rng.uniform(0, 1, (500, 3)).astype(np.float32)
    grid = build_grid(xyz, 0.1)
    q = np.array([[5, 5, 5], [-3, 0.5, 0.5], [1e10, 0, 0], [-1e30, 1e30, 0],
                  [np.nan, 0.5, 0.5], [np.inf, 0, 0]], np.float32)
    idx, dist, valid = query_neighbours(grid, jnp.asarray(q))
    assert not np.any(np.asarray(valid))
    assert np.all(np.asarray(idx) == 0)
    assert np.all(np.isfinite(np.asarray(dist)))


def test_large_outdoor_coordinates_and_sparse_cloud():
    """Hundreds of metres across, far from the origin: the hash table, not a dense grid."""
    rng = np.random.default_rng(4)
    centres = rng.uniform(-400, 400, (30, 3)) + np.array([1000.0, -2000.0, 50.0])
    xyz = (centres[:, None] + rng.normal(0, 0.3, (30, 100, 3))).reshape(-1, 3).astype(np.float32)
    q = (xyz[rng.integers(0, len(xyz), 300)] + rng.normal(0, 0.2, (300, 3))).astype(np.float32)
    grid, *_ = build_grid(xyz, 0.25), None
    assert grid.num_cells < 1e6  # no dense allocation over the 800 m box
    check_against_brute_force(xyz, q, 0.25, k=8)


def test_k_larger_than_neighbourhood_and_batch_shapes():
    rng = np.random.default_rng(5)
    xyz = rng.uniform(0, 1, (50, 3)).astype(np.float32)
    grid = build_grid(xyz, 0.3, k=64)
    q = rng.uniform(0, 1, (4, 5, 3)).astype(np.float32)
    idx, dist, valid = query_neighbours(grid, jnp.asarray(q))
    assert idx.shape == dist.shape == valid.shape == (4, 5, 64)
    assert idx.dtype == jnp.int32 and dist.dtype == jnp.float32 and valid.dtype == jnp.bool_
    flat = check_against_brute_force(xyz, q.reshape(-1, 3), 0.3, k=64)[0]
    np.testing.assert_array_equal(np.asarray(idx).reshape(-1, 64), flat)
    # processing in chunks (lax.map, padded last chunk) gives the same answer
    for chunk in (3, 7):
        out_c = query_neighbours(grid, jnp.asarray(q), chunk=chunk)
        for a, b in zip(out_c, (idx, dist, valid)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # vmap over a batch axis gives the same answer
    idx_v = jax.vmap(lambda x: query_neighbours(grid, x)[0])(jnp.asarray(q))
    np.testing.assert_array_equal(np.asarray(idx_v), np.asarray(idx))


def test_distance_gradient_finite():
    xyz = np.array([[0, 0, 0], [0.05, 0, 0]], np.float32)
    grid = build_grid(xyz, 0.1, k=2)
    g = jax.grad(lambda x: jnp.sum(query_neighbours(grid, x)[1]))(jnp.zeros((1, 3)))
    assert np.all(np.isfinite(np.asarray(g)))  # also at distance 0 (query on a point)
    g = jax.grad(lambda x: jnp.sum(query_neighbours(grid, x)[1]))(jnp.array([[0.01, 0.0, 0.0]]))
    np.testing.assert_allclose(np.asarray(g), [[0.0, 0.0, 0.0]], atol=1e-5)  # +1 - 1 along x


def test_bad_input_raises():
    with pytest.raises(JaxlocError):
        build_grid(np.zeros((5, 2)), 0.1)
    with pytest.raises(JaxlocError):
        build_grid(np.zeros((0, 3)), 0.1)
    with pytest.raises(JaxlocError):
        build_grid(np.array([[0, 0, np.nan]]), 0.1)
    with pytest.raises(JaxlocError):
        build_grid(np.zeros((5, 3)), 0.0)


def test_cell_occupied_matches_the_cells_of_the_points():
    rng = np.random.default_rng(8)
    xyz = rng.uniform(0, 1, (300, 3)).astype(np.float32)
    grid = build_grid(xyz, 0.1, cell_size=0.05)
    q = np.concatenate([rng.uniform(-0.2, 1.2, (2000, 3)), xyz[:50],
                        [[np.nan, 0, 0], [np.inf, 0, 0]]]).astype(np.float32)
    origin, inv = np.asarray(grid.origin), np.float32(1.0 / grid.cell_size)
    cells = {tuple(c) for c in np.floor((xyz - origin) * inv).astype(np.int64)}
    with np.errstate(invalid="ignore"):
        qc = np.floor((q - origin) * inv)
    want = np.array([np.all(np.isfinite(c)) and tuple(c.astype(np.int64)) in cells for c in qc])
    assert grid.dense_dims is not None  # small box: the dense mask; the hash table agrees
    for g in (grid, grid.replace(dense_dims=None)):
        got = np.asarray(cell_occupied(g, jnp.asarray(q.reshape(2, -1, 3)))).reshape(-1)
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("k", [1, 8, 20])
def test_smallest_k_matches_lexsort_with_ties(k):
    """The K-rounds selection (and top_k above K = 16) against (value, column) lexsort, on rows
    full of exact ties and with an infinite entry."""
    from jaxloc.neighbours import _smallest_k
    rng = np.random.default_rng(3)
    d2 = rng.integers(0, 6, (64, 40)).astype(np.float32)  # many equal values per row
    d2[:, 5] = np.inf
    vals, cols = (np.asarray(a) for a in _smallest_k(jnp.asarray(d2), k))
    for i in range(len(d2)):
        want = np.lexsort((np.arange(d2.shape[1]), d2[i]))[:k]
        assert np.array_equal(cols[i], want), (i, cols[i], want)
        assert np.array_equal(vals[i], d2[i][want])


def test_empty_cells_is_the_chebyshev_distance_to_the_occupied_cells():
    """Brute force over the occupied cells: exact inside the box below the int8 clip, 0 exactly
    where cell_occupied is True, and a lower bound outside the box and for NaN/inf."""
    from jaxloc.neighbours import _MAX_EMPTY_CELLS

    rng = np.random.default_rng(9)
    xyz = np.concatenate([rng.uniform(0, 1, (40, 3)),
                          rng.uniform(0, 0.2, (40, 3)) + [0.8, 0.0, 0.0]]).astype(np.float32)
    grid = build_grid(xyz, 0.1, cell_size=0.02)
    q = np.concatenate([rng.uniform(-0.3, 1.3, (3000, 3)), xyz[:20],
                        [[np.nan, 0, 0], [np.inf, 0, 0]]]).astype(np.float32)
    origin, inv = np.asarray(grid.origin), np.float32(1.0 / grid.cell_size)
    occ_cells = np.unique(np.floor((xyz - origin) * inv).astype(np.int64), axis=0)
    got = np.asarray(empty_cells(grid, jnp.asarray(q)))
    occupied = np.asarray(cell_occupied(grid, jnp.asarray(q)))
    np.testing.assert_array_equal(got == 0, occupied)
    finite = np.all(np.isfinite(q), 1)
    qc = np.floor((q[finite] - origin) * inv).astype(np.int64)
    want = np.abs(qc[:, None] - occ_cells[None]).max(-1).min(1)
    dims = np.asarray(grid.dense_dims)
    inside = np.all((qc >= 0) & (qc < dims), 1)
    np.testing.assert_array_equal(got[finite][inside], np.minimum(want[inside], _MAX_EMPTY_CELLS))
    assert np.all(got[finite] <= np.maximum(want, 1)) and np.all(got[finite][~inside] >= 1)
    assert np.all(got[~finite] > 1000)
    assert inside.mean() > 0.1 and (got[finite][inside] > 3).any()  # the test covers far cells
    with pytest.raises(JaxlocError):
        empty_cells(grid.replace(dense_dims=None), jnp.asarray(q))
