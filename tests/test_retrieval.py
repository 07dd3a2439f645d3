"""Retrieval: k-means vocabulary, tf-idf ranking, candidate points, persistence, the hook."""

from __future__ import annotations

import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.retrieval import (assign_words, build_index, default_k,
                              kmeans_vocabulary, load_index, query_vector, retrieve, save_index)


def _unit(x):
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _scene(seed=0, n_refs=12, n_places=40, per_ref=150, noise=0.05):
    """References that each see their own region (6 of 40 'places', a place = a cluster of
    descriptors), neighbouring references overlapping by half their places, so that a common
    place is in many references (low idf)."""
    rng = np.random.default_rng(seed)
    places = _unit(rng.normal(size=(n_places, 64)))
    ref_places = [np.r_[(3 * r + np.arange(6)) % (n_places - 1), n_places - 1]  # last: common
                  for r in range(n_refs)]
    desc, src = [], []
    for r, pl in enumerate(ref_places):
        c = rng.choice(pl, per_ref)
        desc.append(_unit(places[c] + noise * rng.normal(size=(per_ref, 64))))
        src.append(np.full(per_ref, r))
    return places, ref_places, np.concatenate(desc).astype(np.float32), np.concatenate(src)


def test_kmeans_recovers_separated_clusters():
    places, _, desc, _ = _scene()
    words = kmeans_vocabulary(desc, 40, seed=0)
    assert words.shape == (40, 64)
    np.testing.assert_allclose(np.linalg.norm(words, axis=1), 1.0, atol=1e-5)
    # every descriptor's word is (close to) its own place's centre
    sim = np.max(words @ places.T, axis=0)
    assert np.median(sim) > 0.99
    a = assign_words(desc, words)
    np.testing.assert_array_equal(a, np.argmax(_unit(desc) @ words.T, axis=1))  # brute force


def test_retrieval_ranks_the_overlapping_reference_first():
    """A query that sees reference 7's places (a new draw, noisier, with 30 % clutter from
    random places) ranks reference 7 first and its half-overlapping neighbours next."""
    places, ref_places, desc, src = _scene()
    index = build_index(desc, np.arange(len(desc)) + 1000, src, 12, n_words=40, seed=1)
    rng = np.random.default_rng(5)
    q = places[rng.choice(ref_places[7], 140)]
    q = np.r_[q, places[rng.integers(0, 40, 60)]]
    q = _unit(q + 0.1 * rng.normal(size=q.shape)).astype(np.float32)
    top = retrieve(index, q, 3)
    assert top[0] == 7 and set(top[1:]) == {6, 8}
    # the ranking is the cosine of tf-idf vectors, recomputed here from the definition
    w = assign_words(q, index.words)
    tf = np.bincount(w, minlength=40) / len(w)
    v = tf * index.idf
    np.testing.assert_allclose(query_vector(index, q), v / np.linalg.norm(v), atol=1e-6)
    for k in (3, 12):  # the compiled ranking is numpy's on the definition's vector
        np.testing.assert_array_equal(retrieve(index, q, k), np.argsort(
            -(index.ref_vectors @ (v / np.linalg.norm(v))), kind="stable")[:k])
    # padded to the keypoint cap (the Localiser's one retrieval shape): the same ranking
    np.testing.assert_array_equal(retrieve(index, q, 12, min_rows=1024), retrieve(index, q, 12))


def test_index_round_trip_and_missing_index(tmp_path, capsys):
    _, _, desc, src = _scene(n_refs=4)
    index = build_index(desc, np.arange(len(desc)), src, 4, n_words=16)
    save_index(index, tmp_path)
    back = load_index(tmp_path)
    for a, b in zip(vars(index).values(), vars(back).values()):
        np.testing.assert_array_equal(a, b)
    assert load_index(tmp_path / "nothing") is None
    assert "retrieval off" in capsys.readouterr().out
    with pytest.raises(JaxlocError, match="sources"):
        build_index(desc, np.arange(len(desc)), src + 10, 4)


def test_localiser_matches_only_the_retrieved_references_points(capsys):
    """The eval hook: with retrieval_k=2 the prepared map holds exactly the score-passing
    keypoint points of the query's two references; a map without an index matches it all."""
    from types import SimpleNamespace

    from jaxloc.eval import EvalConfig, Localiser

    _, _, desc, src = _scene()
    n = len(desc)
    rng = np.random.default_rng(2)
    scores = rng.uniform(size=n + 50).astype(np.float32)
    is_kp = np.r_[np.zeros(50, bool), np.ones(n, bool)]  # 50 field points first
    nmap = SimpleNamespace(scores=scores, is_keypoint=is_kp,
                           descriptors=desc,   # of the keypoint points only
                           xyz_world=rng.normal(size=(n + 50, 3)).astype(np.float32))
    index = build_index(desc, np.arange(n) + 50, src, 12, n_words=40)
    query = desc[src == 4][::2]
    loc = Localiser(nmap, None, EvalConfig(score_threshold=0.3, retrieval_k=2), None,
                    retrieval_index=index)
    mm = loc._candidates(query)
    top = retrieve(index, query, 2)
    want = np.flatnonzero(np.isin(np.r_[np.full(50, -1), src], top) & (scores >= 0.3))
    got = loc.keep[np.asarray(mm.index)[:int(mm.num_points)]]
    np.testing.assert_array_equal(got, want)
    # each reference's rows: its score-passing keypoint points, ascending, and no other
    src_of_point = np.r_[np.full(50, -1), src]
    assert len(loc._ref_rows) == 12
    for r, rows in enumerate(loc._ref_rows):
        np.testing.assert_array_equal(
            loc.keep[rows], np.flatnonzero((src_of_point == r) & (scores >= 0.3)))
    off = Localiser(nmap, None, EvalConfig(retrieval_k=2), None, retrieval_index=None)
    assert "no retrieval index" in capsys.readouterr().out
    assert off._candidates(query) is off.match_map


def test_default_k_is_three_tenths_of_the_references_within_its_floor_and_cap():
    """k(R) = min(R, max(10, min(60, ceil(0.3 R)))): every reference of a small map, 3/10 of a
    middling one (the 55-frame TUM map: 17; the 190-frame default scene: 57), 60 of a large
    one."""
    got = {r: default_k(r) for r in (0, 1, 7, 10, 33, 34, 55, 58, 190, 200, 201, 5000)}
    assert got == {0: 0, 1: 1, 7: 7, 10: 10, 33: 10, 34: 11, 55: 17, 58: 18, 190: 57, 200: 60,
                   201: 60, 5000: 60}
    with pytest.raises(JaxlocError, match="num_refs"):
        default_k(-1)


def _localiser(config):
    """A Localiser over the :func:`_scene` references' descriptors as the map's keypoint
    points (50 field points first), with its retrieval index."""
    from types import SimpleNamespace

    from jaxloc.eval import Localiser

    _, _, desc, src = _scene(n_refs=48)
    n = len(desc)
    rng = np.random.default_rng(2)
    nmap = SimpleNamespace(scores=rng.uniform(size=n + 50).astype(np.float32),
                           is_keypoint=np.r_[np.zeros(50, bool), np.ones(n, bool)],
                           descriptors=desc,   # of the keypoint points only
                           xyz_world=rng.normal(size=(n + 50, 3)).astype(np.float32))
    index = build_index(desc, np.arange(n) + 50, src, 48, n_words=40)
    return Localiser(nmap, None, config, None, retrieval_index=index), desc, src


def test_default_config_retrieves_and_retrieved_matching_is_brute_force_on_the_candidates():
    """With the default EvalConfig and an index, a query is matched against the keypoint
    points of its default_k(R) references (here 12 of 48) only; the match of every query
    keypoint is the brute-force argmax of cosine similarity over exactly those points.
    ``retrieval_k=0`` matches the whole map."""
    from jaxloc import match
    from jaxloc.eval import EvalConfig

    loc, desc, src = _localiser(EvalConfig())
    assert loc.retrieval_k == default_k(48) == 15
    rng = np.random.default_rng(3)
    query = _unit(desc[src == 20][::3] + 0.05 * rng.normal(size=(50, 64))).astype(np.float32)
    mm = loc._candidates(query)
    rows = np.asarray(mm.index)[:int(mm.num_points)]  # rows of loc.map_desc
    want_rows = np.flatnonzero(np.isin(src, retrieve(loc.retrieval, query, 15)))
    np.testing.assert_array_equal(rows, want_rows)  # score filter off: S_t = 0
    assert len(rows) < len(desc) / 3
    idx, sim, valid = match.match_descriptors(query, mm)
    brute = query @ _unit(loc.map_desc[rows]).T
    np.testing.assert_array_equal(idx, rows[np.argmax(brute, axis=1)])
    np.testing.assert_allclose(sim, brute.max(1), atol=1e-5)
    assert valid.all()
    off, *_ = _localiser(EvalConfig(retrieval_k=0))
    assert off.retrieval is None and off._candidates(query) is off.match_map


def test_load_or_build_index_rebuilds_a_stale_index(tmp_path, capsys):
    """An index saved with another vocabulary size (an older jaxloc's 256 words) is rebuilt
    from the run's points.npz and saved; a current one is read back as it is; without a
    points.npz the stale one is used with a warning, and no index at all means None."""
    from types import SimpleNamespace

    from jaxloc.retrieval import index_from_map, index_is_current, load_or_build_index

    _, _, desc, src = _scene(n_refs=6)
    n = len(desc)
    source = np.r_[np.zeros(50, np.int64), src]  # 50 field points first
    nmap = SimpleNamespace(is_keypoint=np.r_[np.zeros(50, bool), np.ones(n, bool)],
                           descriptors=desc, num_points=n + 50)
    stale = index_from_map(nmap, source, n_words=16)
    assert not index_is_current(stale, nmap, n_words=40)
    bare = tmp_path / "bare"
    bare.mkdir()
    save_index(stale, bare)
    assert load_or_build_index(bare, nmap, n_words=40).words.shape == (16, 64)
    assert "stale" in capsys.readouterr().out
    assert load_or_build_index(tmp_path / "none", nmap) is None
    save_index(stale, tmp_path)
    np.savez(tmp_path / "points.npz", source=source)
    got = load_or_build_index(tmp_path, nmap, n_words=40)
    assert got.words.shape == (40, 64) and index_is_current(got, nmap, n_words=40)
    assert "rebuilding" in capsys.readouterr().out
    assert load_index(tmp_path).words.shape == (40, 64)  # saved in place of the stale one
    again = load_or_build_index(tmp_path, nmap, n_words=40)
    np.testing.assert_array_equal(again.ref_vectors, got.ref_vectors)
    assert "rebuilding" not in capsys.readouterr().out
