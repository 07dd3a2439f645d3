"""jaxloc.io: atomic writes, output-folder preflight and the one-writer lock."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.io import (LOCK_FILE, atomic_savez, atomic_write_bytes, atomic_write_json,
                       atomic_write_text, out_dir_lock, prepare_out_dir)

_AS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


def test_atomic_writes_leave_only_the_file(tmp_path):
    atomic_write_text(tmp_path / "a.txt", "old")
    atomic_write_text(tmp_path / "a.txt", "new")
    atomic_write_json(tmp_path / "b.json", {"x": np.float32(1.5), "v": np.arange(3)})
    atomic_write_bytes(tmp_path / "c.bin", b"\x00\x01")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "b.json", "c.bin"]
    assert (tmp_path / "a.txt").read_text() == "new"
    assert json.loads((tmp_path / "b.json").read_text()) == {"x": 1.5, "v": [0, 1, 2]}
    umask = os.umask(0)
    os.umask(umask)
    assert (tmp_path / "a.txt").stat().st_mode & 0o777 == 0o666 & ~umask  # not mkstemp's 0600


def test_atomic_json_writes_non_finite_numbers_as_null(tmp_path):
    obj = {"x": float("nan"), "y": [np.float32(np.inf), 1.5], "z": np.array([-np.inf, 2.0])}
    atomic_write_json(tmp_path / "n.json", obj)
    text = (tmp_path / "n.json").read_text()
    assert json.loads(text) == {"x": None, "y": [None, 1.5], "z": [None, 2.0]}
    assert "NaN" not in text and "Infinity" not in text
    assert [p.name for p in tmp_path.iterdir()] == ["n.json"]  # no temp file left


def test_failed_write_removes_its_temp_file(tmp_path):
    (tmp_path / "d").mkdir()  # os.replace of a file onto a folder fails
    with pytest.raises(JaxlocError, match=r"d: cannot write"):
        atomic_write_bytes(tmp_path / "d", b"x")
    assert [p.name for p in tmp_path.iterdir()] == ["d"] and not any((tmp_path / "d").iterdir())


def test_atomic_savez_keeps_the_exact_name(tmp_path):
    atomic_savez(tmp_path / "dense.out", a=np.arange(4))
    assert [p.name for p in tmp_path.iterdir()] == ["dense.out"]
    np.testing.assert_array_equal(np.load(tmp_path / "dense.out")["a"], np.arange(4))


def test_atomic_savez_streams_to_its_temp_file(tmp_path):
    """The archive is written member by member: the peak of Python allocations stays far
    under the array's bytes (an in-memory archive would hold all of them; numpy writes a
    member in buffers of a fixed size), and a member that
    fails mid-write leaves neither the target nor a temp file."""
    import tracemalloc

    big = np.arange(8_000_000, dtype=np.float64)
    tracemalloc.start()
    try:
        atomic_savez(tmp_path / "big.npz", big=big, small=np.arange(3))
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < big.nbytes / 2
    with np.load(tmp_path / "big.npz") as z:
        np.testing.assert_array_equal(z["big"], big)

    class Broken:
        def __array__(self, *a, **k):
            raise RuntimeError("no array")

    with pytest.raises(RuntimeError, match="no array"):
        atomic_savez(tmp_path / "bad.npz", a=np.arange(4), b=Broken())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.npz"]


def test_prepare_out_dir(tmp_path):
    out = prepare_out_dir(tmp_path / "a" / "b")
    assert out.is_dir() and list(out.iterdir()) == []  # the write probe is gone
    (tmp_path / "f").write_text("x")
    with pytest.raises(JaxlocError, match=r"f: --out names a file"):
        prepare_out_dir(tmp_path / "f")
    with pytest.raises(JaxlocError, match=r"f/g: cannot create the folder: .*a parent of this "
                                          r"path is a file; choose another --flag"):
        prepare_out_dir(tmp_path / "f" / "g", "--flag")


@pytest.mark.skipif(_AS_ROOT, reason="root ignores folder permissions")
def test_prepare_out_dir_read_only(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(JaxlocError, match=r"ro: cannot write into the folder"):
            prepare_out_dir(ro)
        with pytest.raises(JaxlocError, match=r"ro/sub: cannot create the folder"):
            prepare_out_dir(ro / "sub")
    finally:
        ro.chmod(0o700)


def test_lock_is_exclusive_and_released(tmp_path):
    with out_dir_lock(tmp_path, "first") as out:
        holder = json.loads((out / LOCK_FILE).read_text())
        assert holder["pid"] == os.getpid() and holder["command"] == "first"
        with pytest.raises(JaxlocError, match=rf"is in use by pid {os.getpid()} .*\(first"):
            with out_dir_lock(tmp_path, "second"):
                pass
    assert not (tmp_path / LOCK_FILE).exists()
    with pytest.raises(RuntimeError):
        with out_dir_lock(tmp_path):
            raise RuntimeError
    assert not (tmp_path / LOCK_FILE).exists()  # released on errors too


def _write_lock(folder, pid, host):
    (folder / LOCK_FILE).write_text(json.dumps({"pid": pid, "host": host, "command": "old"}))


def test_lock_of_a_dead_process_is_taken_over(tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    _write_lock(tmp_path, dead.pid, socket.gethostname())
    with out_dir_lock(tmp_path, "new"):
        assert json.loads((tmp_path / LOCK_FILE).read_text())["command"] == "new"


def test_lock_of_another_host_or_unreadable_is_respected(tmp_path):
    _write_lock(tmp_path, 1, "elsewhere")
    with pytest.raises(JaxlocError, match=r"in use by pid 1 on elsewhere"):
        with out_dir_lock(tmp_path):
            pass
    (tmp_path / LOCK_FILE).write_bytes(b"\xff garbage")
    with pytest.raises(JaxlocError, match=r"in use by another process; .* delete"):
        with out_dir_lock(tmp_path):
            pass
