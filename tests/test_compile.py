"""Compile once: localising several queries of one image size compiles every stage during the
first query only, and the matching once more for the first query of each other keypoint
bucket (counted by JAX's backend-compile events). Slow: it needs the session's tiny trained map
(tests/conftest.py)."""

import jax
import numpy as np
import pytest

from jaxloc.eval import EvalConfig, Localiser
from jaxloc.refine import RefineConfig
from jaxloc.retrieval import load_index

from _map_fixtures import PatchExtractor, plane_frame

_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"
_CACHE_HIT_EVENT = "/jax/compilation_cache/cache_hits"  # an executable from the persistent cache


class CompileCounter:
    """Names of the functions XLA compiles while ``active``, and one entry per executable read
    from the persistent compilation cache (tests/conftest.py turns it on: a hit is a compile
    that an earlier test happened to do first); a module-wide listener, because JAX offers no
    way to unregister one."""

    def __init__(self):
        self.active, self.names = False, []
        jax.monitoring.register_event_duration_secs_listener(self._on_event)
        jax.monitoring.register_event_listener(self._on_hit)

    def _on_event(self, event: str, duration: float, **kwargs) -> None:
        if self.active and event == _COMPILE_EVENT:
            self.names.append(kwargs.get("fun_name", "?"))

    def _on_hit(self, event: str, **kwargs) -> None:
        if self.active and event == _CACHE_HIT_EVENT:
            self.names.append("(persistent cache hit)")


class SizedExtractor(PatchExtractor):
    """:class:`PatchExtractor` keeping at most ``n`` keypoints, set before each query: the
    test picks each query's keypoint count, hence its matching bucket."""

    n = 1024

    def detect(self, rgb, max_keypoints):
        return super().detect(rgb, min(max_keypoints, self.n))


@pytest.fixture(scope="module")
def localiser(resumed_run):
    """Localisers on the session's trained plane map (tests/conftest.py: 9 references at 8 cm
    spacing, 6 of them trained on) and three queries inside it."""
    out, *_, nmap = resumed_run
    queries = tuple(plane_frame(90 + i, x, y) for i, (x, y) in
                    enumerate([(0.05, 0.03), (0.02, 0.06), (0.08, 0.01)]))
    rcfg = RefineConfig(num_pixels=256, margin_px=4)
    ex = SizedExtractor()
    loc = Localiser(nmap, ex, EvalConfig(ransac_iterations=500), rcfg)
    # 3 of the 6 trained references: each query's candidates are another subset of the map
    retrieving = Localiser(nmap, ex, EvalConfig(ransac_iterations=500, retrieval_k=3), rcfg,
                           retrieval_index=load_index(out))
    return loc, retrieving, ex, queries


# (query, keypoints): the first of each bucket (1024, 512, 256 rows) may compile the
# matching and retrieval of that size; the second of each must compile nothing
_SEQUENCE = [(0, 1024), (1, 1000), (2, 500), (0, 300), (1, 256), (2, 200)]


@pytest.mark.slow
@pytest.mark.parametrize("retrieval", [False, True], ids=["whole-map", "retrieval"])
def test_no_compile_after_the_first_query_of_each_bucket(localiser, retrieval):
    """Queries of one keypoint bucket (:func:`jaxloc.match.query_bucket`) share every compiled
    program: after the first query of a bucket, the next one compiles nothing. With retrieval
    too: each query's retrieved candidates are padded to one shape."""
    from jaxloc.match import query_bucket

    loc, retrieving, ex, queries = localiser
    loc = retrieving if retrieval else loc
    counter = CompileCounter()
    counter.active = True
    compiled, seen, done = [], set(), []
    for i, n in _SEQUENCE:
        ex.n = n
        counter.names.clear()
        done.append(loc.localise(queries[i]))
        bucket = query_bucket(done[-1][0]["num_keypoints"])
        compiled.append((bucket, bucket in seen, list(counter.names)))
        seen.add(bucket)
    counter.active = False
    assert [b for b, *_ in compiled] == [1024, 1024, 512, 512, 256, 256]
    # the queries ran every stage, so the test covers the render and the refinement
    for record, T_pnp, _, times in done:
        assert T_pnp is not None and times["render"] > 0, record
    if retrieval:  # each query matched a subset of the map: the padding did its work
        assert all(0 < r["num_candidates"] < int(loc.match_map.num_points) for r, *_ in done)
    assert compiled[0][2], "the first query compiled nothing: the counter is not listening"
    again = [(b, names) for b, repeat, names in compiled if repeat and names]
    assert again == [], f"recompiled within a bucket: {again}"


@pytest.mark.slow
def test_compile_matching_compiles_every_bucket_before_the_timed_queries(localiser):
    """``Localiser.compile_matching`` (the eval warm-up, after the first query) compiles the
    other buckets' matching, so that no later query compiles, whatever its keypoints."""
    _, loc, ex, queries = localiser
    jax.clear_caches()  # as a fresh process: every program compiles (or is read) again
    counter = CompileCounter()
    ex.n = 1024
    loc.localise(queries[0])
    counter.active = True
    loc.compile_matching()
    warmed = list(counter.names)
    counter.names.clear()
    for i, n in _SEQUENCE[1:]:
        ex.n = n
        record, T_pnp, *_ = loc.localise(queries[i])
        assert T_pnp is not None, record
    counter.active = False
    assert warmed, "compile_matching compiled nothing: the counter is not listening"
    assert counter.names == [], f"a query compiled after the warm-up: {counter.names}"


def test_matches_are_what_localise_solves_pnp_from(localiser):
    """``Localiser.matches`` gives the 2D-3D matches of :meth:`localise`: PnP on them with the
    localiser's settings finds the inliers the localise record reports, and the map points are
    the map's."""
    from jaxloc.pnp import solve_pnp

    loc, _, ex, queries = localiser
    ex.n = 1024
    uv, xyz = loc.matches(queries[0])
    record = loc.localise(queries[0])[0]
    assert uv.shape == (record["num_matches"], 2) and xyz.shape == (len(uv), 3)
    assert np.isin(xyz[:, 0], np.asarray(loc.map_xyz)[:, 0]).all()
    cfg = loc.config
    res = solve_pnp(uv, xyz, queries[0].camera, iterations=cfg.ransac_iterations,
                    threshold_px=cfg.ransac_threshold_px,
                    tight_threshold_px=cfg.ransac_tight_threshold_px)
    assert res.num_inliers == record["inliers"] > 20
