"""Chunked matching vs brute-force numpy (argmax, mutual and ratio tests, score filter)."""

import jax.numpy as jnp
import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.match import (DEFAULT_CHUNK, _chunk_bucket, filter_by_score, first_argmax,
                          match_descriptors, prepare_map, select_rows)

_SIM_TOL = 1e-5  # float32 dot products of unit 32-d vectors, different summation orders


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _brute(q, m, mutual=False, ratio=None):
    """Reference: full similarity matrix in float64."""
    s = _unit(q.astype(np.float64)) @ _unit(m.astype(np.float64)).T
    idx = s.argmax(1)
    best = s.max(1)
    valid = np.ones(len(q), bool)
    if ratio is not None:
        s2 = s.copy()
        s2[np.arange(len(q)), idx] = -np.inf
        second = s2.max(1)
        valid &= np.sqrt(2 - 2 * best) <= ratio * np.sqrt(np.maximum(2 - 2 * second, 0))
    if mutual:
        valid &= s.argmax(0)[idx] == np.arange(len(q))
    return idx, best, valid, s


def _clear_margin(s, tol=_SIM_TOL):
    """Queries whose best and second-best similarities differ by more than ``tol``."""
    top2 = np.sort(s, axis=1)[:, -2:]
    return top2[:, 1] - top2[:, 0] > tol


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    m = rng.standard_normal((2345, 32)).astype(np.float32)
    q = rng.standard_normal((300, 32)).astype(np.float32)
    q[:150] = m[rng.choice(2345, 150, replace=False)] + 0.3 * q[:150]  # true-ish matches
    return q, m


@pytest.mark.parametrize("chunk", [7, 256, DEFAULT_CHUNK, 1000, 2345, 5000])
def test_argmax_matches_brute_force(data, chunk):
    q, m = data
    idx_ref, best_ref, _, s = _brute(q, m)
    idx, sim, valid = match_descriptors(q, m, chunk=chunk)
    ok = _clear_margin(s)
    assert ok.mean() > 0.9
    np.testing.assert_array_equal(idx[ok], idx_ref[ok])
    np.testing.assert_allclose(sim, best_ref, atol=_SIM_TOL)
    assert valid.all() and idx.dtype == np.int32 and sim.dtype == np.float32


@pytest.mark.parametrize("axis", [0, 1])
def test_first_argmax_is_numpy_argmax_with_ties(axis):
    rng = np.random.default_rng(3)
    sim = rng.integers(0, 4, (37, 53)).astype(np.float32)  # many exact ties per row/column
    positions = np.arange(sim.shape[axis], dtype=np.int32)
    got = np.asarray(first_argmax(jnp.asarray(sim), jnp.asarray(sim.max(axis)), axis,
                                  jnp.asarray(positions)))
    np.testing.assert_array_equal(got, sim.argmax(axis))
    labels = positions[::-1].copy()  # the smallest label among the maxima, not the first
    got = np.asarray(first_argmax(jnp.asarray(sim), jnp.asarray(sim.max(axis)), axis,
                                  jnp.asarray(labels)))
    ref = np.where(sim == sim.max(axis, keepdims=True), np.expand_dims(labels, 1 - axis),
                   2**30).min(axis)
    np.testing.assert_array_equal(got, ref)


def test_exact_ties_pick_first_index():
    m = np.eye(4, dtype=np.float32)[[0, 1, 1, 2, 1]]  # rows 1, 2, 4 identical
    q = np.eye(4, dtype=np.float32)[[1, 2]]
    for chunk in (1, 2, 3, 8):
        idx, _, _ = match_descriptors(q, m, chunk=chunk)
        np.testing.assert_array_equal(idx, [1, 3])


@pytest.mark.parametrize("chunk", [64, 4096])
def test_mutual_and_ratio_match_brute_force(data, chunk):
    q, m = data
    for mutual, ratio in [(True, None), (False, 0.9), (True, 0.8)]:
        idx_ref, _, valid_ref, s = _brute(q, m, mutual, ratio)
        idx, _, valid = match_descriptors(q, m, chunk=chunk, mutual=mutual, ratio=ratio)
        ok = _clear_margin(s) & _clear_margin(s.T)[idx_ref]
        if ratio is not None:  # away from the ratio boundary
            top2 = np.sort(s, axis=1)[:, -2:]
            r = np.sqrt(2 - 2 * top2[:, 1]) / np.sqrt(2 - 2 * top2[:, 0])
            ok &= np.abs(r - ratio) > 1e-4
        np.testing.assert_array_equal(valid[ok], valid_ref[ok])
        assert 0 < valid_ref.sum() < len(q)


def test_score_filter_and_mask(data):
    q, m = data
    rng = np.random.default_rng(1)
    scores = rng.uniform(size=len(m)).astype(np.float32)
    scores[3] = np.nan
    keep = filter_by_score(scores, 0.7)
    np.testing.assert_array_equal(keep, np.flatnonzero(np.nan_to_num(scores, nan=0) >= 0.7))
    assert 3 not in keep
    idx_ref, best_ref, _, s = _brute(q, m[keep])
    idx, sim, _ = match_descriptors(q, m, chunk=100, map_mask=scores >= 0.7)
    ok = _clear_margin(s)
    np.testing.assert_array_equal(idx[ok], keep[idx_ref[ok]])  # indices into the full map
    assert np.all(scores[idx] >= 0.7)
    # a prepared map gives the same answer
    mm = prepare_map(m, chunk=100, map_mask=scores >= 0.7)
    idx2, sim2, _ = match_descriptors(q, mm)
    np.testing.assert_array_equal(idx2, idx)
    np.testing.assert_allclose(sim2, sim)


def test_edge_cases():
    rng = np.random.default_rng(2)
    m = rng.standard_normal((10, 8)).astype(np.float32)
    q = rng.standard_normal((5, 8)).astype(np.float32)
    q[1] = np.nan
    q[2] = 0.0
    idx, sim, valid = match_descriptors(q, m, chunk=4)
    assert valid.tolist() == [True, False, False, True, True]
    # empty map after filtering: no candidate
    idx, sim, valid = match_descriptors(q, m, map_mask=np.zeros(10, bool))
    assert (idx == -1).all() and not valid.any()
    # no queries
    idx, sim, valid = match_descriptors(q[:0], m)
    assert idx.shape == (0,)
    # single candidate: ratio test has no second best and passes
    idx, _, valid = match_descriptors(q[[0]], m[:1], ratio=0.8)
    assert idx[0] == 0 and valid[0]
    with pytest.raises(JaxlocError):
        match_descriptors(q[:, :4], m)


def test_chunk_buckets_are_coarse():
    seq = [_chunk_bucket(n) for n in range(0, 50)]
    assert seq[:9] == [1, 1, 2, 3, 4, 6, 6, 8, 8]
    assert all(b >= n for n, b in enumerate(seq)) and all(b <= 1.5 * n for n, b in
                                                            enumerate(seq) if n > 1)


def test_query_buckets_are_powers_of_two_from_256():
    """A query of up to the keypoint cap (1024) compiles one of three shapes, and a small one
    is padded to 256 rows, not to the cap."""
    from jaxloc.match import QUERY_BUCKET, query_bucket

    got = {m: query_bucket(m) for m in (0, 1, 256, 257, 512, 513, 1000, 1024, 1025)}
    assert got == {0: 256, 1: 256, 256: 256, 257: 512, 512: 512, 513: 1024, 1000: 1024,
                   1024: 1024, 1025: 2048}
    assert QUERY_BUCKET == 256 and len({query_bucket(m) for m in range(1, 1025)}) == 3


def test_no_recompile_within_buckets():
    """Map sizes in the same chunk bucket and query counts in the same bucket share a compile."""
    from jaxloc import match

    rng = np.random.default_rng(3)
    m = rng.standard_normal((1000, 16)).astype(np.float32)
    match_descriptors(m[:300], m, chunk=256)  # 4 chunks, 512 query rows
    n = match._match_kernel._cache_size()
    for p, q in [(900, 400), (769, 257), (1000, 512)]:
        match_descriptors(m[:q], m[:p], chunk=256)
    assert match._match_kernel._cache_size() == n


def test_compile_kernel_compiles_what_the_matching_then_runs():
    """:func:`compile_kernel` of a bucket and a map shape, then a query of that bucket against
    another map of that shape: the call compiles nothing, neither the kernel (the lowered
    program is reused) nor a transfer of the padded queries (counted by JAX's
    backend-compile events, as tests/test_compile.py does)."""
    import jax

    from jaxloc import match

    compiled = []
    jax.monitoring.register_event_duration_secs_listener(  # cannot be unregistered: a flag
        lambda event, _, **kw: compiled.append(kw.get("fun_name")) if compiled is not None
        and event == "/jax/core/compile/backend_compile_duration" else None)
    rng = np.random.default_rng(4)
    m = rng.standard_normal((900, 24)).astype(np.float32)
    mm, mm2 = prepare_map(m[:700], chunk=128), prepare_map(m[:650], chunk=128)  # 6 chunks
    compiled.clear()
    match.compile_kernel(mm, 512)
    assert "jit(_match_kernel)" in compiled
    compiled.clear()
    idx, _, _ = match_descriptors(m[:300], mm2)  # 512 query rows
    assert compiled == []
    compiled = None
    np.testing.assert_array_equal(idx, np.arange(300))


def test_min_rows_pads_to_one_shape_with_the_same_matches():
    """Maps of 100 to 700 rows padded to min_rows=700 share one compile and match as the
    unpadded ones (brute force)."""
    from jaxloc import match

    rng = np.random.default_rng(4)
    m = rng.standard_normal((800, 16)).astype(np.float32)
    q = rng.standard_normal((300, 16)).astype(np.float32)
    match_descriptors(q, prepare_map(m[:50], chunk=128, min_rows=700))
    n = match._match_kernel._cache_size()
    for p in (100, 333, 700):
        mm = prepare_map(m, chunk=128, map_mask=np.arange(800) < p, min_rows=700)
        assert mm.num_chunks_padded == match._chunk_bucket(-(-700 // 128))
        idx, sim, valid = match_descriptors(q, mm)
        mn = m[:p] / np.linalg.norm(m[:p], axis=1, keepdims=True)
        qn = q / np.linalg.norm(q, axis=1, keepdims=True)
        np.testing.assert_array_equal(idx, np.argmax(qn @ mn.T, axis=1))
        assert valid.all()
    assert match._match_kernel._cache_size() == n


def test_min_queries_pads_every_query_size_to_one_shape_with_the_same_matches(data):
    """Queries of 40 to 600 rows padded to min_queries=600 share one compile (a query of 40
    rows alone is bucketed to 256, of 600 to 1024) and match as brute force does, with the
    mutual and ratio tests."""
    from jaxloc import match

    q, m = data
    q = np.concatenate([q, q])  # 600 rows
    mm = prepare_map(m, chunk=256)
    match_descriptors(q[:1], mm, mutual=True, ratio=0.8, min_queries=600)
    n = match._match_kernel._cache_size()
    for rows in (40, 257, 600):
        idx, sim, valid = match_descriptors(q[:rows], mm, mutual=True, ratio=0.8,
                                            min_queries=600)
        want_idx, want_sim, want_valid, s = _brute(q[:rows], m, mutual=True, ratio=0.8)
        clear = _clear_margin(s)
        np.testing.assert_array_equal(idx[clear], want_idx[clear])
        np.testing.assert_allclose(sim, want_sim, atol=_SIM_TOL)
        np.testing.assert_array_equal(valid[clear], want_valid[clear])
    assert match._match_kernel._cache_size() == n


@pytest.mark.parametrize("p", [0, 1, 77, 300])
def test_select_rows_equals_preparing_the_masked_map(p):
    """Rows gathered from the prepared full map (a zero and a non-finite row among them) are
    the map prepare_map builds from the same mask: same descriptors, indices, padding."""
    rng = np.random.default_rng(5)
    m = rng.standard_normal((300, 16)).astype(np.float32)
    m[3] = 0.0
    m[7, 2] = np.nan
    mask = np.zeros(300, bool)
    mask[rng.choice(300, p, replace=False)] = True
    mask[[3, 7]] = p > 1
    want = prepare_map(m, chunk=64, map_mask=mask, min_rows=200)
    got = select_rows(prepare_map(m, chunk=64), np.flatnonzero(mask), min_rows=200)
    assert got.chunk == want.chunk and int(got.num_points) == int(want.num_points)
    np.testing.assert_array_equal(np.asarray(got.desc), np.asarray(want.desc))
    np.testing.assert_array_equal(np.asarray(got.index), np.asarray(want.index))
    with pytest.raises(JaxlocError, match="select_rows"):
        select_rows(prepare_map(m[:10], chunk=64), np.array([10]))


@pytest.mark.parametrize("cores", [2, 4])
def test_rows_matched_in_parts_equal_one_call(monkeypatch, cores):
    """The query rows split over threads (:func:`jaxloc.match.row_parts`) give exactly the
    matches, similarities and ratio tests of one kernel call: each row is matched alone."""
    from jaxloc import match, threads

    rng = np.random.default_rng(5)
    m = rng.standard_normal((3000, 32)).astype(np.float32)
    q = m[rng.choice(3000, 900, replace=False)] + 0.5 * rng.standard_normal((900, 32))
    mm = prepare_map(m)
    monkeypatch.setattr(threads, "cores", lambda: 1)
    assert match.row_parts(1024) == 1
    one = match_descriptors(q, mm, ratio=0.9)
    monkeypatch.setattr(threads, "cores", lambda: cores)
    assert match.row_parts(1024) == cores
    split = match_descriptors(q, mm, ratio=0.9)
    assert 0 < one[2].sum() < len(q)
    for a, b in zip(one, split):
        np.testing.assert_array_equal(a, b)
