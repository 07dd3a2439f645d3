"""Compile once: localising several queries of one image size compiles every stage during the
first query only (counted by JAX's backend-compile events). Slow: it needs the session's tiny
trained map (tests/conftest.py)."""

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


@pytest.fixture(scope="module")
def localiser(resumed_run):
    """Localisers on the session's trained plane map (tests/conftest.py: 9 references at 8 cm
    spacing, 6 of them trained on) and three queries inside it."""
    out, *_, nmap = resumed_run
    queries = tuple(plane_frame(90 + i, x, y) for i, (x, y) in
                    enumerate([(0.05, 0.03), (0.02, 0.06), (0.08, 0.01)]))
    rcfg = RefineConfig(num_pixels=256, margin_px=4)
    loc = Localiser(nmap, PatchExtractor(), EvalConfig(ransac_iterations=500), rcfg)
    # 3 of the 6 trained references: each query's candidates are another subset of the map
    retrieving = Localiser(nmap, PatchExtractor(), EvalConfig(ransac_iterations=500,
                                                              retrieval_k=3), rcfg,
                           retrieval_index=load_index(out))
    return loc, retrieving, queries


@pytest.mark.slow
@pytest.mark.parametrize("retrieval", [False, True], ids=["whole-map", "retrieval"])
def test_no_compile_after_the_first_query(localiser, retrieval):
    """With retrieval too: each query's retrieved candidates are padded to one shape."""
    loc, retrieving, queries = localiser
    loc = retrieving if retrieval else loc
    counter = CompileCounter()
    counter.active = True
    first = loc.localise(queries[0])
    compiled_first = list(counter.names)
    counter.names.clear()
    later = [loc.localise(q) for q in queries[1:]]
    counter.active = False
    # the queries ran every stage, so the test covers the render and the refinement
    for record, T_pnp, _, times in [first, *later]:
        assert T_pnp is not None and times["render"] > 0, record
    if retrieval:  # each query matched a subset of the map: the padding did its work
        assert all(0 < r["num_candidates"] < int(loc.match_map.num_points)
                   for r, *_ in [first, *later])
    assert compiled_first, "the first query compiled nothing: the counter is not listening"
    assert counter.names == [], f"recompiled after the first query: {counter.names}"
