"""Sharded localisation equals the single-device run; a run of two processes on localhost gives
one merged results.json; the batching helpers. The sharded refinement and data-parallel
training (the slowest runs, on these helpers): tests/test_sharding_refine_train.py.

The sharded runs need 2 devices: ``tests/_sharding_run.py`` runs in a subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (it must be set before jax is imported).
Those runs compile the pipeline afresh, more than a minute each on 2 cores: marked slow.
"""

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxloc import distributed
from jaxloc.errors import JaxlocError

SCRIPT = Path(__file__).parent / "_sharding_run.py"
POSE_T_TOL_M = 1e-6
POSE_R_TOL_DEG = 1e-5
LOSS_RTOL = 1e-5      # float32 sums over the rays in another order
PARAM_ATOL = 1e-5
COST_RTOL = 1e-4
BATCHED_STAT_RTOL = 1e-3  # vmapped against unbatched LM: float32 sums in another order


def _run(*args, timeout=900):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2",
           "JAX_PLATFORMS": "cpu"}
    return subprocess.Popen([sys.executable, str(SCRIPT), *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _check(proc, timeout=900):
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out[-3000:]


def _records(d: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((d / "queries").glob("[0-9]*.json"))]


def _rotation_deg(a, b) -> float:
    R = np.asarray(a)[:3, :3].T @ np.asarray(b)[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def _words(detail: str | None) -> str:
    return re.sub(r"[-+0-9.e]+", "#", detail or "")


def _assert_same_records(a: list[dict], b: list[dict], stat_rtol: float = COST_RTOL) -> None:
    """The same statuses, poses to the tolerances, costs and consistency statistics (of the
    candidate pose, kept or not) to ``stat_rtol``."""
    assert [r["name"] for r in a] == [r["name"] for r in b]
    for ra, rb in zip(a, b):
        assert ra["status"] == rb["status"], (ra["name"], ra["status"], rb["status"])
        assert _words(ra.get("status_detail")) == _words(rb.get("status_detail"))
        for key in ("T_world_cam_pnp", "T_world_cam"):
            if ra[key] is None:
                assert rb[key] is None
                continue
            Ta, Tb = np.array(ra[key]), np.array(rb[key])
            assert np.abs(Ta[:3, 3] - Tb[:3, 3]).max() <= POSE_T_TOL_M, (ra["name"], key)
            assert _rotation_deg(Ta, Tb) <= POSE_R_TOL_DEG, (ra["name"], key)
        for key in ("cost_initial", "cost_final", "consistency_stat"):
            if ra.get(key) is not None:
                assert rb[key] == pytest.approx(ra[key], rel=stat_rtol), (ra["name"], key)


def _assert_outcome(d: Path, refined: bool) -> None:
    from _sharding_run import BROKEN

    recs = _records(d)
    assert len(recs) == 5
    assert recs[BROKEN]["status"] == "error" and "cannot read" in recs[BROKEN]["status_detail"]
    others = [r for i, r in enumerate(recs) if i != BROKEN]
    assert all(r["T_world_cam_pnp"] is not None for r in others)  # the rest went on
    if refined:
        assert all(r.get("cost_final") is not None for r in others)  # the refinement ran
    assert json.loads((d / "results.json").read_text())["num_queries"] == 5


@pytest.fixture(scope="module")
def plain_eval(tmp_path_factory):
    """The refinement-off runs (unbatched, 1-device and 2-device mesh), shared by the tests that
    compare against them: each subprocess compiles the pipeline afresh."""
    out = tmp_path_factory.mktemp("plain_eval")
    _check(_run("eval", out))
    return out


@pytest.mark.slow
def test_sharded_matching_and_pnp_equal_single_device(plain_eval):
    """Matching (one sharded kernel call for the batch) and PnP (thread pool), refinement off:
    the records on 1 and 2 devices equal the unbatched run's."""
    single = _records(plain_eval / "single")
    _assert_outcome(plain_eval / "single", refined=False)
    for name in ("d1", "d2"):
        _assert_same_records(single, _records(plain_eval / name))
        assert json.loads((plain_eval / name / "results.json").read_text())["batch_size"] == 4
    assert json.loads((plain_eval / "d2" / "results.json").read_text())["devices"] == 2


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_merge_one_results_json(tmp_path, plain_eval):
    """Two processes on localhost (jax.distributed, gloo): each localises every other query,
    process 0 writes the merged records; they equal the one-process run."""
    os.environ["JAXLOC_TEST_PORT"] = str(_free_port())
    try:
        procs = [_run("process", tmp_path, pid) for pid in (0, 1)]
        for p in procs:
            _check(p)
    finally:
        del os.environ["JAXLOC_TEST_PORT"]
    mp = tmp_path / "mp"
    _assert_outcome(mp, refined=False)
    own = [json.loads(p.read_text())["name"]
           for p in sorted((mp / "processes" / "1" / "queries").glob("[0-9]*.json"))]
    assert own == ["f091", "f093"]  # process 1's share: queries 1 and 3
    assert not (mp / "processes" / "1" / "results.json").exists()
    _assert_same_records(_records(plain_eval / "single"), _records(mp))


# ---------------------------------------------------------------- helpers (this process)

def test_batches_are_static_and_padded():
    mesh = distributed.local_mesh(1)
    assert distributed.batch_size_for(5, mesh) == 5
    rows = [np.full(2, i) for i in range(3)]
    padded = distributed.pad_batch(rows, 5)
    assert padded.shape == (5, 2) and (padded[3:] == 2).all() and (padded[:3, 0] == [0, 1, 2]).all()
    assert distributed.chunks(list(range(7)), 3) == [[0, 1, 2], [3, 4, 5], [6]]
    with pytest.raises(JaxlocError, match="exceed"):
        distributed.pad_batch(rows, 2)
    with pytest.raises(JaxlocError, match="--devices 9"):
        distributed.local_mesh(9)


def test_one_process_share_and_merge():
    assert distributed.process_share(4) == [0, 1, 2, 3]
    recs = {0: {"name": "a"}}
    assert distributed.gather_records(recs) is recs
    assert distributed.initialize() is False


def test_incomplete_process_flags_one_line(monkeypatch):
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        monkeypatch.delenv(k, raising=False)
    with pytest.raises(JaxlocError, match="give all three"):
        distributed.initialize(num_processes=2)
    with pytest.raises(JaxlocError, match="not in 0 .. 1"):
        distributed.initialize("localhost:1", 2, 5)
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(JaxlocError, match="must be integers"):
        distributed.initialize()


def test_match_batch_equals_match_descriptors():
    from jaxloc import match

    rng = np.random.default_rng(0)
    mmap = match.prepare_map(rng.normal(size=(1500, 16)).astype(np.float32))
    queries = [rng.normal(size=(n, 16)).astype(np.float32) for n in (40, 0, 7)]
    for ratio in (None, 0.9):
        got = match.match_batch(queries, mmap, 256, 4, ratio=ratio)
        for q, g in zip(queries, got):
            for a, b in zip(match.match_descriptors(q, mmap, ratio=ratio), g):
                np.testing.assert_array_equal(a, b)
