"""Kill-and-resume: ``python -m jaxloc.train`` and ``python -m jaxloc.eval`` SIGKILLed at a
random point (seeded) and run again end where an uninterrupted run ends: the same map, bit for
bit, with a training log that has every logged step once; every query once, with the same
records (timings aside)."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

_STEPS = 100                  # logged steps: 1, 51 (every 50th) and 100 (the last)
_LOGGED = [1, 51, 100]
_CHECKPOINT_SECONDS = 0.5     # checkpoints on time only (checkpoint_every > _STEPS)
_QUERIES = 6
_POSE_ATOL = 1e-9             # resumed poses against uninterrupted ones (same code, same inputs)
_TIMING_KEYS = {"seconds", "stage_seconds"}
_KILL_SEED = 20               # seeds the kill points (one generator per test)


def _env(tmp: Path) -> dict:
    """The runs share one JAX compilation cache (this module's, fresh each session): the same
    programs compile once, not in each of the six processes; a cached executable is the one
    XLA would build again, so the comparisons are unchanged. A killed process may leave a
    truncated entry: JAX then warns and compiles afresh."""
    return dict(os.environ, JAXLOC_CACHE=str(tmp / "cache"),
                JAX_COMPILATION_CACHE_DIR=str(tmp / "jax_cache"),
                JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
                JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")


def _train_cmd(scene: Path, run: Path) -> list[str]:
    return [sys.executable, "-m", "jaxloc.train", "--dataset", "replica", "--data-dir",
            str(scene), "--out", str(run), "--steps", str(_STEPS), "--rays-per-step", "256",
            "--checkpoint-seconds", str(_CHECKPOINT_SECONDS)]


def _eval_cmd(scene: Path, run: Path, out: Path) -> list[str]:
    return [sys.executable, "-m", "jaxloc.eval", "--dataset", "replica", "--data-dir",
            str(scene), "--map", str(run), "--out", str(out)]


def _run(cmd: list[str], tmp: Path, log: Path) -> None:
    with open(log, "w") as fh:
        rc = subprocess.run(cmd, env=_env(tmp), stdout=fh, stderr=subprocess.STDOUT,
                            timeout=600).returncode
    assert rc == 0, log.read_text()[-3000:]


def _kill_when(cmd: list[str], tmp: Path, log: Path, ready, delay: float,
               timeout: float = 600) -> None:
    """Start ``cmd``, wait until ``ready()``, then ``delay`` seconds more, then SIGKILL it;
    fails if it ended on its own first."""
    with open(log, "w") as fh:
        proc = subprocess.Popen(cmd, env=_env(tmp), stdout=fh, stderr=subprocess.STDOUT)
        try:
            t_end = time.monotonic() + timeout
            while not ready():
                assert proc.poll() is None, log.read_text()[-3000:]
                assert time.monotonic() < t_end, "timed out waiting for the kill point"
                time.sleep(0.01)
            time.sleep(delay)
            assert proc.poll() is None, "the run ended before it could be killed"
            proc.send_signal(signal.SIGKILL)
        finally:
            proc.wait()
    assert proc.returncode == -signal.SIGKILL


def _checkpoint_step(run: Path) -> int:
    from flax import serialization

    from jaxloc.train import CHECKPOINT_FILE

    return int(serialization.msgpack_restore((run / CHECKPOINT_FILE).read_bytes())["step"])


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(tmp, scene, uninterrupted run folder, its train.json)."""
    from jaxloc.data.synthetic import generate

    tmp = tmp_path_factory.mktemp("resume")
    scene = generate(tmp / "scene", seed=0, width=128, height=96, num_references=8,
                     num_queries=_QUERIES, workers=1, progress=False)
    run = tmp / "run_full"
    _run(_train_cmd(scene, run), tmp, tmp / "train_full.log")
    return tmp, scene, run, json.loads((run / "train.json").read_text())


def test_training_killed_at_random_resumes_exactly(trained):
    from jaxloc.train import CHECKPOINT_FILE

    tmp, scene, full_run, full = trained
    run = tmp / "run_killed"
    # after the first checkpoint, somewhere in the first 40 % of the rest of the loop (the
    # uninterrupted run's loop time less its first step, which holds the compilation): the
    # killed run can be over twice as fast as the uninterrupted one (the compile cache is
    # warm, and under pytest-xdist the other worker may have gone idle), so a later kill
    # point can come after the run has ended
    rest = full["seconds_steps"] - full["compile_s"] - _CHECKPOINT_SECONDS
    delay = random.Random(_KILL_SEED).uniform(0.0, 0.4) * max(rest, 0.0)
    _kill_when(_train_cmd(scene, run), tmp, tmp / "train_killed.log",
               lambda: (run / CHECKPOINT_FILE).is_file(), delay)
    killed_at = _checkpoint_step(run)
    print(f"training killed {delay:.2f} s after its first checkpoint; resumes from step "
          f"{killed_at} of {_STEPS}")
    assert 0 < killed_at < _STEPS and not (run / "map.npz").exists()

    _run(_train_cmd(scene, run), tmp, tmp / "train_resumed.log")
    with np.load(full_run / "map.npz") as a, np.load(run / "map.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for k in a.files:
            np.testing.assert_array_equal(b[k], a[k], err_msg=k)

    resumed = json.loads((run / "train.json").read_text())
    steps = [h["step"] for h in resumed["history"]]
    assert steps == _LOGGED == [h["step"] for h in full["history"]]   # each once, none lost
    for h, g in zip(resumed["history"], full["history"]):
        assert (h["loss"], h["psnr_train"]) == (g["loss"], g["psnr_train"]), h["step"]
    assert [(s["start_step"], s["end_step"]) for s in resumed["sessions"]] == [
        (0, killed_at), (killed_at, _STEPS)]
    assert resumed["resumed_from_steps"] == [killed_at] and full["resumed_from_steps"] == []
    assert resumed["steps"] == _STEPS and resumed["nonfinite_steps"] == full["nonfinite_steps"]
    assert resumed["seconds_steps"] == pytest.approx(
        sum(s["seconds_steps"] for s in resumed["sessions"]), rel=1e-12)


def _records(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "queries").glob("[0-9]*.json"))]


def test_eval_killed_at_random_loses_and_repeats_no_query(trained):
    tmp, scene, run, _ = trained
    full_out, out = tmp / "eval_full", tmp / "eval_killed"
    _run(_eval_cmd(scene, run, full_out), tmp, tmp / "eval_full.log")
    full = _records(full_out)
    assert len(full) == _QUERIES and any(r["T_world_cam"] for r in full)

    n_done = random.Random(_KILL_SEED + 1).randint(1, _QUERIES - 1)
    _kill_when(_eval_cmd(scene, run, out), tmp, tmp / "eval_killed.log",
               lambda: len(list((out / "queries").glob("[0-9]*.json"))) >= n_done, 0.0)
    kept = len(_records(out))
    print(f"eval killed after {n_done} query records; {kept} of {_QUERIES} kept")
    assert n_done <= kept < _QUERIES and not (out / "results.json").exists()

    _run(_eval_cmd(scene, run, out), tmp, tmp / "eval_resumed.log")
    assert f"resuming: {kept} of {_QUERIES}" in (tmp / "eval_resumed.log").read_text()
    resumed = _records(out)
    assert [p.name for p in sorted((out / "queries").glob("[0-9]*.json"))] == [
        f"{i:05d}.json" for i in range(_QUERIES)]
    names = [q["name"] for q in json.loads((out / "results.json").read_text())["queries"]]
    assert names == [r["name"] for r in full] and len(set(names)) == _QUERIES
    for r, g in zip(resumed, full):
        assert set(r) == set(g), r["name"]
        for k in set(g) - _TIMING_KEYS:
            if k.startswith("T_world_cam") and g[k] is not None:
                np.testing.assert_allclose(r[k], g[k], rtol=0, atol=_POSE_ATOL, err_msg=k)
            elif isinstance(g[k], float):
                assert r[k] == pytest.approx(g[k], rel=1e-9, abs=_POSE_ATOL), (r["name"], k)
            else:
                assert r[k] == g[k], (r["name"], k)
