"""Shared pytest setup: x64 off by default (the package runs float32); shared/ locator; one
persistent XLA compilation cache for the session.

The cache: many tests train or localise with the same tiny configurations, and every
``train_map`` / ``Localiser`` jits fresh closures, so the same programs were compiled again in
every test and in every CLI subprocess. A session-fresh folder (inherited by the subprocesses
through ``JAX_COMPILATION_CACHE_DIR``) hands back the executable XLA built the first time: the
same program, so the numbers are the same; nothing outlives the session. A user's own
``JAX_COMPILATION_CACHE_DIR`` is respected. Tests that count compilations count the cache's hits
too (``tests/test_compile.py``).
"""

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest

if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _XLA_CACHE = tempfile.mkdtemp(prefix="jaxloc-tests-xla-")
    atexit.register(shutil.rmtree, _XLA_CACHE, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _XLA_CACHE
    # every program, not only those over a second: most of the suite's are small
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    import jax  # already imported by jaxtyping's hook, before this file: set its config too

    jax.config.update("jax_compilation_cache_dir", _XLA_CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def shared_dir() -> Path:
    if not SHARED.is_dir():
        pytest.skip(f"{SHARED} is absent (it holds research-licensed data that a user's clone lacks)")
    return SHARED


@pytest.fixture(scope="session")
def resumed_run(tmp_path_factory):
    """(run folder, train.json after 0, 40 and 80 steps, the map): tests/test_train.py's TINY
    run on the 9-frame plane, started with no steps, stopped at 40, resumed to the end. One per
    session: tests/test_train.py checks the run and its resumption, tests/test_compile.py only
    localises with its map (neither writes to the folder)."""
    import json

    from jaxloc.train import TRAIN_JSON, train_map

    from _map_fixtures import PatchExtractor, plane_scene
    from test_train import TINY

    out = tmp_path_factory.mktemp("run")
    scene = plane_scene(9)
    train_map(scene, TINY, out, PatchExtractor(), progress=False, max_steps=0)
    untrained = json.loads((out / TRAIN_JSON).read_text())
    train_map(scene, TINY, out, PatchExtractor(), progress=False, max_steps=40)
    first = json.loads((out / TRAIN_JSON).read_text())
    nmap = train_map(scene, TINY, out, PatchExtractor(), progress=False)
    second = json.loads((out / TRAIN_JSON).read_text())
    return out, untrained, first, second, nmap
