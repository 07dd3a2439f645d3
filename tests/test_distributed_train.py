"""Training in two processes on localhost (``jax.distributed``, gloo on the CPU backend, one
device each) equals training in one process on two devices: the same loss history and map.
Process 1 is given a run folder of its own and writes nothing there (only process 0 writes);
the two-process run is stopped half way and resumed, process 0's checkpoint reaching process 1
through the broadcast (no shared folder). Marked slow: three processes compile the step.

The runs are subprocesses (``tests/_distributed_train_run.py``): the device count and
``jax.distributed`` must be set before jax starts.
"""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).parent / "_distributed_train_run.py"
LOSS_RTOL = 1e-5   # float32 sums of the gradient all-reduce, maybe in another order
MAP_ATOL = 1e-5
HALF = 6


def _start(*args, devices: int, port: int | None = None):
    """The runner in a subprocess with ``devices`` host devices; the compiled steps go to a
    persistent cache beside the runs, so the resumed two-process run reuses the first's."""
    env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}",
           "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": str(Path(args[1]).parent / "xla")}
    if port is not None:
        env["JAXLOC_TEST_PORT"] = str(port)
    for k in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(k, None)
    return subprocess.Popen([sys.executable, str(SCRIPT), *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _wait(*procs, timeout=600):
    outs = [p.communicate(timeout=timeout)[0] for p in procs]
    for p, out in zip(procs, outs):
        assert p.returncode == 0, out[-3000:]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def _two_processes(run0: Path, run1: Path, steps: str) -> None:
    port = _free_port()
    procs = [_start("process", run, steps, pid, devices=1, port=port)
             for pid, run in enumerate((run0, run1))]
    _wait(*procs)


@pytest.mark.slow
def test_two_process_training_equals_one_process_on_two_devices(tmp_path):
    from _distributed_train_run import STEPS_TOTAL

    from jaxloc.neural_map import load_map

    single, run0, run1 = tmp_path / "single", tmp_path / "mp", tmp_path / "mp_process1"
    _wait(_start("single", single, STEPS_TOTAL, devices=2))
    # stopped at HALF, then resumed from process 0's checkpoint (process 1's scratch is gone)
    _two_processes(run0, run1, f"{HALF},{STEPS_TOTAL}")
    assert not run1.exists()                  # process 1 wrote nothing

    a = json.loads((single / "train.json").read_text())
    b = json.loads((run0 / "train.json").read_text())
    assert b["steps"] == a["steps"] == STEPS_TOTAL
    assert b["resumed_from_steps"] == [HALF] and a["resumed_from_steps"] == []
    assert [h["step"] for h in a["history"]] == [1, STEPS_TOTAL]
    assert [h["step"] for h in b["history"]] == [1, HALF, STEPS_TOTAL]  # + where it stopped
    b_history = [h for h in b["history"] if h["step"] != HALF]
    for key in ("loss", "psnr_train"):
        np.testing.assert_allclose([h[key] for h in b_history], [h[key] for h in a["history"]],
                                   rtol=LOSS_RTOL, err_msg=key)
    assert b["nonfinite_steps"] == a["nonfinite_steps"] == 0
    ma, mb = load_map(single), load_map(run0)
    assert ma.num_points == mb.num_points
    for name in ("features", "scores", "rgb", "confidence", "patch", "xyz_world"):
        np.testing.assert_allclose(np.asarray(getattr(mb, name)), np.asarray(getattr(ma, name)),
                                   atol=MAP_ATOL, err_msg=name)


def test_one_process_helpers_are_the_single_process_path():
    """In one process the several-process helpers change nothing (single-process training stays
    as it was): the global mesh is the local one, the broadcast returns its input, the check of
    equal inputs passes."""
    from jaxloc import distributed

    assert distributed.global_mesh(1).devices.tolist() == distributed.local_mesh(1).devices.tolist()
    assert distributed.broadcast_bytes(b"abc") == b"abc"
    distributed.assert_same("x", [np.zeros(3)], "nothing")
