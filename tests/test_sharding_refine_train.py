"""Sharded refinement and data-parallel training equal the single-device runs (the subprocess
runs of tests/_sharding_run.py, with its helpers in tests/test_sharding.py). The two slowest runs
of the sharding tests, in a file of their own so that pytest-xdist's ``--dist loadfile`` can run
them beside the rest of tests/test_sharding.py: they share no run with it."""

import numpy as np
import pytest

from test_sharding import (BATCHED_STAT_RTOL, LOSS_RTOL, PARAM_ATOL, _assert_outcome,
                           _assert_same_records, _check, _records, _run)


@pytest.mark.slow
def test_sharded_refinement_equals_single_device(tmp_path):
    """With the render-once + LM refinement vmapped and split over 2 devices: the batch on 2
    devices equals it on 1; the unbatched run's poses are equal too, its statistics close."""
    _check(_run("eval", tmp_path, "refine"), timeout=1800)
    single = _records(tmp_path / "single")
    _assert_outcome(tmp_path / "single", refined=True)
    d1, d2 = _records(tmp_path / "d1"), _records(tmp_path / "d2")
    _assert_same_records(d1, d2)  # the same batch on 1 and on 2 devices
    _assert_same_records(single, d1, BATCHED_STAT_RTOL)


@pytest.mark.slow
def test_data_parallel_steps_equal_single_device(tmp_path):
    _check(_run("train", tmp_path), timeout=1800)
    z = np.load(tmp_path / "train.npz")
    assert bool(z["two_sharded"])
    np.testing.assert_allclose(z["two_loss"], z["one_loss"], rtol=LOSS_RTOL)
    np.testing.assert_allclose(z["two_params"], z["one_params"], atol=PARAM_ATOL)
    assert not np.array_equal(z["one_params"][:0], z["one_params"])  # non-empty
