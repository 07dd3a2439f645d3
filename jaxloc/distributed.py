"""Several devices and several hosts: the device mesh, its shardings, and the processes' shares.

JAX's own machinery does the work; nothing here schedules or talks over sockets itself:

* one 1-D :class:`jax.sharding.Mesh` of this process's devices, axis :data:`AXIS`
  (:func:`local_mesh`). Localisation runs the per-query stages jitted with the batch split
  over it (:func:`shard_over_axis`): each device runs the vmapped stage on its block of the
  batch (queries do not interact, so only the loops' trip counts are agreed). Training shards the
  ray batch over it (:func:`ray_sharding`) with the parameters replicated
  (:func:`replicated`); jit's SPMD partitioner inserts the gradient all-reduce.
* several processes (hosts): :func:`initialize` starts ``jax.distributed`` from flags or the
  ``JAX_COORDINATOR_ADDRESS`` / ``JAX_NUM_PROCESSES`` / ``JAX_PROCESS_ID`` environment
  variables. Evaluation gives each process every ``process_count``-th query
  (:func:`process_share`); process 0 gathers the other processes' records through a JAX
  all-gather (:func:`gather_records`), so no shared file system is needed. Training runs one
  SPMD program over the mesh of every process's devices (:func:`global_mesh`; ``jax.device_put``
  of the same value in every process makes a global replicated array); process 0's checkpoint
  reaches the others through a JAX broadcast (:func:`broadcast_bytes`) and :func:`assert_same`
  checks that the processes built the same inputs.

Batches have one static size (:func:`batch_size_for`: a multiple of the mesh size), the last
one padded by repeating a query (:func:`pad_batch`), so nothing recompiles.
"""

from __future__ import annotations

import json
import os
from typing import Callable, Sequence

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxloc.errors import JaxlocError

AXIS = "batch"
"""The mesh axis: queries in evaluation, rays in training."""

_ENV = {"coordinator": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
        "process_id": "JAX_PROCESS_ID"}


# ----------------------------------------------------------------------------- processes

def add_args(parser, what: str) -> None:
    """``--devices`` and the ``jax.distributed`` flags (``what``: the sharded axis, for help)."""
    from jaxloc.cli import nonneg_int, positive_int

    g = parser.add_argument_group("devices and hosts (README: Scaling out)")
    g.add_argument("--devices", type=positive_int, default=None,
                   help=f"local devices to shard the {what} over [default: all of this "
                        "process's devices]")
    g.add_argument("--coordinator", default=None,
                   help=f"host:port of process 0, for a run of several processes "
                        f"[default: ${_ENV['coordinator']}]")
    g.add_argument("--num-processes", type=positive_int, default=None,
                   help=f"processes in the run [default: ${_ENV['num_processes']}, else 1]")
    g.add_argument("--process-id", type=nonneg_int, default=None,
                   help=f"this process's rank, 0 .. N-1 [default: ${_ENV['process_id']}]")


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> bool:
    """Start ``jax.distributed`` when a run of several processes is asked for (flags, else the
    environment variables); -> whether it was started. On the CPU backend the cross-process
    collectives go through gloo. Call before anything touches a device."""
    env = {k: os.environ.get(v) for k, v in _ENV.items()}
    coordinator = coordinator or env["coordinator"]
    try:
        num_processes = num_processes or (int(env["num_processes"]) if env["num_processes"]
                                          else None)
        process_id = process_id if process_id is not None else (
            int(env["process_id"]) if env["process_id"] else None)
    except ValueError:
        raise JaxlocError(f"${_ENV['num_processes']} / ${_ENV['process_id']} must be integers; "
                          "fix the environment or pass --num-processes / --process-id") from None
    if (num_processes or 1) <= 1 and coordinator is None:
        return False
    if coordinator is None or num_processes is None or process_id is None:
        raise JaxlocError("a run of several processes needs --coordinator HOST:PORT, "
                          "--num-processes N and --process-id I (or the JAX_* variables); "
                          "give all three")
    if not 0 <= process_id < num_processes:
        raise JaxlocError(f"--process-id {process_id} is not in 0 .. {num_processes - 1}; "
                          "number the processes from 0")
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator, num_processes, process_id)
    return True


def initialize_from_args(args) -> bool:
    """:func:`initialize` from the flags of :func:`add_args`."""
    return initialize(args.coordinator, args.num_processes, args.process_id)


def process_share(n: int) -> list[int]:
    """The query indices this process localises: every ``process_count``-th, from its rank
    (balanced, and a rerun with the same processes resumes the same ones)."""
    return list(range(jax.process_index(), n, jax.process_count()))


def gather_records(records: dict[int, dict]) -> dict[int, dict]:
    """Every process's ``{query index: record}`` merged (collective: every process calls it;
    each gets the merge). One process: returned as is."""
    if jax.process_count() == 1:
        return records
    from jax.experimental import multihost_utils

    blob = np.frombuffer(json.dumps({str(k): v for k, v in records.items()}).encode(), np.uint8)
    sizes = multihost_utils.process_allgather(np.array([blob.size], np.int64))
    padded = np.zeros(int(np.max(sizes)), np.uint8)
    padded[:blob.size] = blob
    blobs = multihost_utils.process_allgather(padded)
    merged: dict[int, dict] = {}
    for size, b in zip(np.asarray(sizes).reshape(-1), np.asarray(blobs)):
        merged.update({int(k): v for k, v in json.loads(b[:int(size)].tobytes()).items()})
    return merged


def broadcast_bytes(blob: bytes) -> bytes:
    """Process 0's ``blob`` in every process (collective: every process calls it; the others'
    ``blob`` is ignored). One process: returned as is."""
    if jax.process_count() == 1:
        return blob
    from jax.experimental import multihost_utils

    size = int(multihost_utils.broadcast_one_to_all(np.array([len(blob)], np.int64))[0])
    padded = np.zeros(max(size, 1), np.uint8)
    if jax.process_index() == 0:
        padded[:size] = np.frombuffer(blob, np.uint8)
    return np.asarray(multihost_utils.broadcast_one_to_all(padded))[:size].tobytes()


def assert_same(what: str, arrays: Sequence[np.ndarray], fix: str) -> None:
    """Raise the same one-line error in every process unless every process holds the same
    ``arrays`` (a SHA-256 of their bytes, all-gathered; collective). ``fix``: what to do."""
    if jax.process_count() == 1:
        return
    import hashlib

    from jax.experimental import multihost_utils

    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    digests = np.asarray(multihost_utils.process_allgather(np.frombuffer(h.digest(), np.uint8)))
    differ = [p for p in range(len(digests)) if not np.array_equal(digests[p], digests[0])]
    if differ:
        raise JaxlocError(f"{what} of process(es) {differ} differ(s) from process 0's; {fix}")


# ----------------------------------------------------------------------------- the mesh

def local_mesh(devices: int | None = None) -> Mesh:
    """1-D mesh (axis :data:`AXIS`) of this process's first ``devices`` devices (None: all)."""
    local = jax.local_devices()
    n = len(local) if devices is None else devices
    if not 1 <= n <= len(local):
        raise JaxlocError(f"--devices {n}: this process has {len(local)} "
                          f"{local[0].platform} device(s); pass at most {len(local)} (on CPU, "
                          "XLA_FLAGS=--xla_force_host_platform_device_count=N makes N)")
    return Mesh(np.array(local[:n]), (AXIS,))


def global_mesh(devices: int | None = None) -> Mesh:
    """1-D mesh (axis :data:`AXIS`) of the first ``devices`` devices (None: all) of every
    process, by process then device id; one process: :func:`local_mesh`. Every process must
    pass the same ``devices``."""
    if jax.process_count() == 1:
        return local_mesh(devices)
    local_mesh(devices)  # the range check, in this process's words
    n = len(jax.local_devices()) if devices is None else devices
    by_process: dict[int, list] = {}
    for d in sorted(jax.devices(), key=lambda d: (d.process_index, d.id)):
        by_process.setdefault(d.process_index, []).append(d)
    short = [p for p, ds in by_process.items() if len(ds) < n]
    if short:
        raise JaxlocError(f"--devices {n}: process(es) {short} have fewer devices; pass at most "
                          f"{min(len(ds) for ds in by_process.values())}")
    return Mesh(np.array([d for p in sorted(by_process) for d in by_process[p][:n]]), (AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    """Every device holds the whole array (parameters, the map, the training frames)."""
    return NamedSharding(mesh, PartitionSpec())


def ray_sharding(mesh: Mesh) -> NamedSharding:
    """The leading (batch) axis split over the mesh."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def shard_over_axis(fn: Callable, mesh: Mesh, n_replicated: int) -> Callable:
    """``fn`` jitted with its first ``n_replicated`` arguments replicated and the others (and
    every output) split along their leading axis over ``mesh``; ``fn`` must treat the rows
    independently (vmap), so that each device computes its block.

    jit with ``NamedSharding`` in/out shardings, not ``shard_map``: lineax (under
    optimistix's LM) flattens its vectors against a ``jax.eval_shape`` structure, which the
    manual-axis avals inside ``shard_map`` do not match. The SPMD partitioner splits the
    vmapped loops along the batch; their trip count (the slowest query's) is agreed between
    the devices each iteration, as it is between the rows of one device's vmap."""
    compiled: dict[int, Callable] = {}

    def call(*args):
        n = len(args)
        if n not in compiled:
            compiled[n] = jax.jit(fn, in_shardings=(replicated(mesh),) * n_replicated
                                  + (ray_sharding(mesh),) * (n - n_replicated),
                                  out_shardings=ray_sharding(mesh))
        return compiled[n](*args)

    return call


# ----------------------------------------------------------------------------- batches

def batch_size_for(batch_size: int, mesh: Mesh) -> int:
    """The static batch: ``batch_size`` rounded up to a multiple of the mesh's devices."""
    n = mesh.devices.size
    return -(-max(batch_size, 1) // n) * n


def pad_batch(rows: Sequence[np.ndarray], size: int) -> np.ndarray:
    """``rows`` stacked and padded to ``size`` by repeating the last (its results dropped)."""
    if not rows:
        raise JaxlocError("distributed.pad_batch: nothing to pad; pass at least one row")
    if len(rows) > size:
        raise JaxlocError(f"distributed.pad_batch: {len(rows)} rows exceed the batch of {size}")
    return np.stack(list(rows) + [rows[-1]] * (size - len(rows)))


def chunks(items: Sequence, size: int) -> list[list]:
    """``items`` in consecutive batches of ``size`` (the last may be shorter)."""
    return [list(items[i:i + size]) for i in range(0, len(items), size)]


__all__ = ["AXIS", "add_args", "initialize", "initialize_from_args", "process_share",
           "gather_records", "broadcast_bytes", "assert_same", "local_mesh", "global_mesh",
           "replicated", "ray_sharding",
           "shard_over_axis", "batch_size_for", "pad_batch", "chunks"]
