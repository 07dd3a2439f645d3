"""Neighbour lookup speed: K = 8 nearest points within a radius, 200k points on a room's walls.

Scene: the six faces of a 4 x 3 x 2.5 m box sampled on a jittered lattice of spacing ``h``
(~1.7 cm, 200k points, like a voxel-downsampled indoor map); radius ``3 h``. Queries lie near
the surfaces like real ray samples: a random surface point moved along the normal by
``U[-r, r]``. Reported:

* ``neighbour_queries_per_s``: :func:`jaxloc.neighbours.query_neighbours` (jitted, run time
  only, median of repeats), and ``neighbour_compile_s`` (lower + compile) apart.
* ``neighbour_naive_queries_per_s`` and ``neighbour_speedup_vs_naive``: the textbook variant
  measured in the same run -- cells of side ``r``, each padded to the maximum occupancy ``M``,
  the 3 x 3 x 3 cells around the query gathered (27 M candidates) and fully sorted.
* ``neighbour_queries_per_cpu_s``: the same per CPU-second of this process (time.process_time),
  a figure less inflated by other users of a shared machine.
* ``neighbour_queries_per_s_2threads``: the same function called from two threads on the two
  halves of the batch (XLA runs one query call on one core; this uses both).
* ``neighbour_topk_queries_per_s`` and ``neighbour_rounds_vs_topk``: the same query with the
  K smallest taken by ``lax.top_k`` (the previous selection), measured in the same run.
* ``neighbour_build_s``: host-side :func:`build_grid` time.
* ``sample_rays_per_s``: :func:`jaxloc.render.sample_rays` with 400 candidates and 24
  samples per ray from cameras inside the room.
"""

from __future__ import annotations

import statistics
import time
from concurrent.futures import ThreadPoolExecutor
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.common import compile_and_time
from jaxloc import neighbours as nb
from jaxloc.render import sample_rays

ROOM = np.array([4.0, 3.0, 2.5], np.float32)


def room_points(n_points: int, seed: int = 0) -> tuple[np.ndarray, float]:
    """About ``n_points`` points on a jittered lattice over the faces of the box ``[0, ROOM]``."""
    rng = np.random.default_rng(seed)
    area = 2 * (ROOM[0] * ROOM[1] + ROOM[0] * ROOM[2] + ROOM[1] * ROOM[2])
    h = float(np.sqrt(area / n_points))
    pts = []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        ua = np.arange(h / 2, ROOM[a], h)
        ub = np.arange(h / 2, ROOM[b], h)
        ga, gb = np.meshgrid(ua, ub, indexing="ij")
        for side in (0.0, ROOM[axis]):
            p = np.zeros((ga.size, 3))
            p[:, a], p[:, b], p[:, axis] = ga.ravel(), gb.ravel(), side
            pts.append(p)
    xyz = np.concatenate(pts)
    xyz += rng.normal(0, 0.1 * h, xyz.shape)
    return xyz.astype(np.float32), h


def surface_queries(xyz: np.ndarray, n: int, radius: float, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    q = xyz[rng.integers(0, len(xyz), n)].astype(np.float64)
    # the normal of a face point is the axis along which it sits on 0 or ROOM
    dist_to_face = np.minimum(np.abs(q), np.abs(q - ROOM))
    axis = np.argmin(dist_to_face, 1)
    q[np.arange(n), axis] += rng.uniform(-radius, radius, n)
    return q.astype(np.float32)


def topk_query(grid: nb.HashGrid, x: jax.Array):
    """:func:`jaxloc.neighbours.query_neighbours` with ``lax.top_k`` as the K-smallest step."""
    return nb._chunked(partial(nb._query_flat, grid, smallest_k=nb.smallest_k_top_k), x, 16384)


# ---- the naive variant: 27 padded cells + full sort ------------------------------------------

def build_naive(xyz: np.ndarray, radius: float) -> dict:
    origin = xyz.min(0) - radius
    cells = np.floor((xyz - origin) / radius).astype(np.int64)
    dims = cells.max(0) + 2
    key = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    order = np.argsort(key, kind="stable")
    ukey, start, count = np.unique(key[order], return_index=True, return_counts=True)
    m = int(count.max())
    lists = np.full((len(ukey) + 1, m), len(xyz), np.int32)
    rows = np.repeat(np.arange(len(ukey)), count)
    cols = np.arange(len(order)) - np.repeat(start, count)
    lists[rows, cols] = order
    ucells = cells[order][start].astype(np.int32)
    size = 1 << int(np.ceil(np.log2(2 * len(ukey))))
    tkeys, trows, probe = nb._insert(ucells, size)
    trows = np.where(trows < 0, len(ukey), trows).astype(np.int32)
    pad = np.concatenate([xyz, np.full((1, 3), 1e18, np.float32)])
    return dict(xyz=jnp.asarray(pad), origin=jnp.asarray(origin), keys=jnp.asarray(tkeys),
                rows=jnp.asarray(trows), lists=jnp.asarray(lists), probe=probe, radius=radius,
                m=m)


def make_naive_query(g: dict, k: int):
    offs = jnp.asarray(np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1)
                       .reshape(-1, 3), jnp.int32)
    mask = g["rows"].shape[0] - 1
    n_empty = g["lists"].shape[0] - 1

    @jax.jit
    def query(xyz_pad, origin, keys, rows, lists, x):
        c = jnp.floor((x - origin) / g["radius"]).astype(jnp.int32)
        c27 = (c[:, None, :] + offs).reshape(-1, 3)
        h = nb._hash(c27, mask)
        slots = (h[:, None] + jnp.arange(g["probe"] + 1)) & mask
        hit = jnp.all(keys[slots] == c27[:, None, :], -1)
        row = jnp.min(jnp.where(hit, rows[slots], n_empty), -1).reshape(len(x), 27)
        cand = lists[row].reshape(len(x), -1)                     # (n, 27 M)
        d2 = jnp.sum((xyz_pad[cand] - x[:, None]) ** 2, -1)
        order = jnp.argsort(d2, -1)[:, :k]
        d2k = jnp.take_along_axis(d2, order, -1)
        valid = d2k <= g["radius"] ** 2
        return jnp.where(valid, jnp.take_along_axis(cand, order, -1), 0), jnp.sqrt(d2k), valid

    args = (g["xyz"], g["origin"], g["keys"], g["rows"], g["lists"])
    return query, args


def run(quick: bool = False) -> dict:
    n_points = 200_000
    n_queries = 65_536 if quick else 262_144
    repeats = 3 if quick else 5
    xyz, h = room_points(n_points)
    radius = 3 * h
    q = jnp.asarray(surface_queries(xyz, n_queries, radius))

    t0 = time.perf_counter()
    grid = nb.build_grid(xyz, radius, k=8)
    jax.block_until_ready(grid)
    build_s = time.perf_counter() - t0
    compile_s, run_s = compile_and_time(nb.query_neighbours, grid, q, repeats=repeats)
    # CPU seconds of this process per query: less sensitive to other users of the machine
    cpu0 = time.process_time()
    for _ in range(repeats):
        jax.block_until_ready(nb.query_neighbours(grid, q))
    cpu_s = (time.process_time() - cpu0) / repeats
    # XLA runs most of this query on one core: two Python threads,
    # each querying half of the batch, use both cores of the machine
    halves = (q[: n_queries // 2], q[n_queries // 2:])
    for half in halves:
        jax.block_until_ready(nb.query_neighbours(grid, half))
    with ThreadPoolExecutor(2) as pool:
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            list(pool.map(lambda x: jax.block_until_ready(nb.query_neighbours(grid, x)), halves))
            runs.append(time.perf_counter() - t0)
    threads_s = statistics.median(runs)

    topk = jax.jit(topk_query)
    _, topk_s = compile_and_time(topk, grid, q, repeats=repeats)
    topk_agree = bool(np.array_equal(np.asarray(topk(grid, q)[0]),
                                     np.asarray(nb.query_neighbours(grid, q)[0])))

    naive = build_naive(xyz, radius)
    nq, nargs = make_naive_query(naive, 8)
    q_naive = q[: n_queries // 4]
    _, naive_s = compile_and_time(nq, *nargs, q_naive, repeats=repeats)
    naive_rate = len(q_naive) / naive_s
    # the two must agree
    a = nb.query_neighbours(grid, q_naive)
    b = nq(*nargs, q_naive)
    agree = float(np.mean(np.all(np.asarray(a[0]) == np.asarray(b[0]), -1)))

    # ray sampling from cameras inside the room
    rng = np.random.default_rng(2)
    n_rays = 4096 if quick else 16384
    origins = jnp.asarray(rng.uniform([1, 1, 0.8], [3, 2, 1.7], (n_rays, 3)), jnp.float32)
    dirs = rng.normal(size=(n_rays, 3))
    dirs = jnp.asarray(dirs / np.linalg.norm(dirs, axis=1, keepdims=True), jnp.float32)
    sample = jax.jit(lambda g, o, d: sample_rays(g, o, d, 0.1, 6.0, 24, 400))
    _, ray_s = compile_and_time(sample, grid, origins, dirs, repeats=repeats)

    rate = n_queries / run_s
    return {
        "neighbour_queries_per_s": rate,
        "neighbour_compile_s": compile_s,
        "neighbour_queries_per_cpu_s": n_queries / cpu_s,
        "neighbour_queries_per_s_2threads": n_queries / threads_s,
        "neighbour_topk_queries_per_s": n_queries / topk_s,
        "neighbour_rounds_vs_topk": topk_s / run_s,
        "neighbour_topk_agreement": float(topk_agree),
        "neighbour_build_s": build_s,
        "neighbour_naive_queries_per_s": naive_rate,
        "neighbour_speedup_vs_naive": rate / naive_rate,
        "neighbour_naive_agreement": agree,
        "neighbour_candidates_per_query": float(grid.candidates.shape[1]),
        "neighbour_naive_candidates_per_query": float(27 * naive["m"]),
        "sample_rays_per_s": n_rays / ray_s,
    }


if __name__ == "__main__":
    import json

    print(json.dumps(run(quick=True), indent=1))
