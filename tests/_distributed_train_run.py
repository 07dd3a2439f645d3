"""Subprocess side of tests/test_distributed_train.py (private).

``python tests/_distributed_train_run.py single OUT STEPS[,STEPS...]``: the tiny plane scene
trained in one process on a mesh of 2 devices (run with
``XLA_FLAGS=--xla_force_host_platform_device_count=2``), stopped after each STEPS in turn (each
call after the first resumes from the checkpoint). ``... process OUT STEPS[,...] PID``: process
PID of a 2-process run on localhost (one device each; coordinator port in $JAXLOC_TEST_PORT);
like ``python -m jaxloc.train --coordinator ...`` it starts ``jax.distributed`` before anything
touches a device, then trains on the mesh of both processes' devices.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).parent)]

STEPS_TOTAL = 12  # config.steps: a shorter STEPS stops early (max_steps), a later run resumes


def train(out: Path, steps: int) -> None:
    from jaxloc import distributed
    from jaxloc.train import train_map

    from _map_fixtures import PatchExtractor, plane_scene
    from test_train import TINY

    # no held-out frames: the held-out rendering (a compile of its own) is not what is tested
    cfg = dataclasses.replace(TINY, steps=STEPS_TOTAL, checkpoint_every=4, holdout_every=1)
    train_map(plane_scene(9), cfg, out, PatchExtractor(), progress=False, max_steps=steps,
              mesh=distributed.global_mesh())


def check_collectives(pid: int) -> None:
    """The broadcast gives process 0's bytes everywhere; inputs that differ raise in both."""
    import numpy as np

    from jaxloc import distributed
    from jaxloc.errors import JaxlocError

    assert distributed.broadcast_bytes(f"from {pid}".encode()) == b"from 0"
    assert distributed.broadcast_bytes(b"" if pid == 0 else b"x") == b""
    distributed.assert_same("the same", [np.arange(3)], "-")
    try:
        distributed.assert_same("the probe", [np.array([pid])], "fix it")
    except JaxlocError as e:
        assert "the probe of process(es) [1] differ(s) from process 0's; fix it" in str(e), e
    else:
        raise AssertionError("assert_same let differing inputs through")


if __name__ == "__main__":
    mode, out = sys.argv[1], Path(sys.argv[2])
    if mode == "process":
        from jaxloc import distributed

        pid = int(sys.argv[4])
        distributed.initialize(f"localhost:{os.environ['JAXLOC_TEST_PORT']}", 2, pid)
        check_collectives(pid)
    for steps in map(int, sys.argv[3].split(",")):
        train(out, steps)
