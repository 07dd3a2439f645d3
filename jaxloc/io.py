"""Files the CLIs write: atomic writes under unique temp names, output folders checked before
any long work starts, and a lock that keeps one writer per output folder.

Every function here turns an OS error into a one-line :class:`JaxlocError` naming the path,
so a CLI never prints a traceback for ``--out`` being a file, read-only or full.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import tempfile
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import numpy.typing as npt

from jaxloc.errors import JaxlocError

LOCK_FILE = ".jaxloc.lock"
_UMASK = os.umask(0o022)
os.umask(_UMASK)  # read once: mkstemp's private 0600 mode is widened to the usual one


def os_error_message(path: Path, err: OSError, doing: str, what: str = "--out") -> str:
    """``"<path>: cannot <doing>: <reason>; <fix>"`` for an :class:`OSError`; the fix names
    the flag ``what`` that chose the path."""
    reason = err.strerror or str(err)
    fix = {
        errno.ENOSPC: f"free some disk space or choose another {what}",
        errno.EDQUOT: f"free some disk space or choose another {what}",
        errno.EACCES: "choose a folder you can write to",
        errno.EPERM: "choose a folder you can write to",
        errno.EROFS: f"the file system is read-only; choose another {what}",
        errno.ENOTDIR: f"a parent of this path is a file; choose another {what}",
        errno.EEXIST: f"a file of that name is in the way; choose another {what}",
    }.get(err.errno, "check the path")
    return f"{path}: cannot {doing}: {reason}; {fix}"


def _json_default(o: Any):
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


@contextlib.contextmanager
def _atomic_file(path: Path) -> Iterator[Any]:
    """A binary file handle on a unique temp file in ``path``'s folder; on a clean exit it is
    flushed, fsynced and renamed to ``path``, on any error removed (OS errors as one line)."""
    path = Path(path)
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:
        raise JaxlocError(os_error_message(path.parent, e, "write")) from None
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as e:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise JaxlocError(os_error_message(path, e, "write")) from None
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a unique temp file in the same folder, fsync, rename.

    A reader sees the old file or the new one, never a half-written one; two writers never
    share a temp name.
    """
    with _atomic_file(path) as fh:
        fh.write(data)
    return Path(path)


def atomic_write_text(path: Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def _finite_or_null(obj: Any) -> Any:
    """``obj`` with every non-finite float (NaN, inf; numpy scalars and arrays included) made
    ``None``: JSON has no NaN, and a reader must see "no value", not a number."""
    if isinstance(obj, dict):
        return {k: _finite_or_null(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite_or_null(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite_or_null(obj.tolist())
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    return obj


def atomic_write_json(path: Path, obj: Any, indent: int | None = 1) -> Path:
    """JSON with numpy scalars and arrays converted and non-finite numbers written as null."""
    text = json.dumps(_finite_or_null(obj), indent=indent, default=_json_default,
                      allow_nan=False)
    return atomic_write_text(path, text)


def atomic_savez(path: Path, **arrays: npt.ArrayLike) -> Path:
    """``np.savez`` to ``path`` (kept exactly as named: no ``.npz`` appended), atomically,
    streamed into the temp file member by member: the archive is never whole in memory."""
    with _atomic_file(path) as fh:
        np.savez(fh, **arrays)
    return Path(path)


def prepare_out_dir(path: Path, what: str = "--out") -> Path:
    """Create the output folder ``path`` (and parents) and prove it is writable, before work.

    Raises a one-line :class:`JaxlocError` when ``path`` is a file, cannot be created, or is
    not writable (read-only, permissions, disk full).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise JaxlocError(f"{path}: {what} names a file, not a folder; choose a folder path")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise JaxlocError(os_error_message(path, e, "create the folder", what)) from None
    try:
        fd, probe = tempfile.mkstemp(prefix=".jaxloc-write-test.", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise JaxlocError(os_error_message(path, e, "write into the folder", what)) from None
    return path


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def out_dir_lock(path: Path, command: str = "jaxloc") -> Iterator[Path]:
    """Hold ``path/.jaxloc.lock`` while the block runs: one writer per output folder.

    The lock file is created with ``O_EXCL`` (atomic); it records the holder's pid, host,
    command and start time. A lock left by a dead process on this host is taken over; a live
    holder makes this raise a one-line error that names it.
    """
    path = prepare_out_dir(path)
    lock = path / LOCK_FILE
    me = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
          "started": time.strftime("%Y-%m-%d %H:%M:%S")}
    for _ in range(3):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                holder = json.loads(lock.read_text())
            except (OSError, ValueError):
                holder = {}
            pid = holder.get("pid")
            same_host = holder.get("host") == me["host"]
            if isinstance(pid, int) and same_host and not _pid_alive(pid):
                with contextlib.suppress(OSError):
                    lock.unlink()
                continue
            who = (f"pid {pid} on {holder.get('host', '?')} ({holder.get('command', '?')}, "
                   f"since {holder.get('started', '?')})") if holder else "another process"
            raise JaxlocError(f"{path}: is in use by {who}; wait for it to finish, choose "
                              f"another --out, or delete {lock} if that process is gone")
        except OSError as e:
            raise JaxlocError(os_error_message(lock, e, "create the lock file")) from None
        with os.fdopen(fd, "w") as fh:
            json.dump(me, fh)
        break
    else:
        raise JaxlocError(f"{lock}: could not take the lock; delete it if no jaxloc run is using "
                          f"{path}")
    try:
        yield path
    finally:
        with contextlib.suppress(OSError):
            lock.unlink()
