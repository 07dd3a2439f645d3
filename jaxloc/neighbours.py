"""K nearest neural points within a radius, by grid hashing, and cell occupancy.

The point-based radiance field (paper Sec. 3.1, after PointNeRF) needs, at every ray sample
``x``, the ``K`` nearest points ``p_i`` with ``|p_i - x| <= radius``. This module answers that
query exactly, with fixed shapes, so that it jit-compiles and vmaps.

Data structure (built once on the host with numpy, :func:`build_grid`):

* Space is cut into cubic cells of side ``s`` (default ``s = radius``); cell coordinates are
  ``c = floor((x - origin) / s)`` (int32).
* For every cell ``c`` whose box lies within ``radius`` of at least one point, the grid stores
  the *candidate list* of that cell: the sorted indices of all points within ``radius`` of the
  box, padded with a sentinel to a static length ``L`` (the longest list, so nothing is ever
  cut off). Any query ``x`` inside the box can only have neighbours in that list, hence the
  lookup is exact for any input cloud (duplicates, dense clusters, ...), and a query costs
  one row gather of ``L`` indices instead of 27 padded cells.
* Cells are found through an open-addressing hash table (power-of-two size ``T >= 4 C``,
  multiplicative xor hash of the three int32 cell coordinates). Every stored key sits at most
  ``max_probe`` slots after its home slot (static, measured at build), so probing
  ``max_probe + 1`` slots and comparing the full key is exact; it works for scenes hundreds
  of metres wide because no dense array over the bounding box is ever allocated.
* Every query pays for the longest list (fixed shapes), and a few cells (room edges and
  corners, clutter) have lists 2-3x the median; those cells are split into 8 octants with
  their own (shorter, still exact) lists, found by the query's octant bits without another
  hash lookup.
* The sentinel is one extra point far away (``1e18`` m), so padded slots fail the radius test
  without extra masking; cells that are not in the table map to an all-sentinel row.
* A second, smaller table (or, for a small bounding box, a dense mask) holds only the
  occupied cells (those containing a point) for :func:`cell_occupied`.
* With the dense mask comes a dense distance field: for every cell of the box, the Chebyshev
  (L-infinity) distance in cells to the nearest occupied cell (clipped to int8), so that a ray
  can skip the empty space around it (:func:`empty_cells`, :func:`jaxloc.render.march_rays`).

Query (:func:`query_neighbours`): hash -> row -> gather ``L`` candidate positions -> squared
distances -> the ``K`` smallest by ``K`` rounds of (row min, lowest column at it, mask it)
(ties: lower point index first, because the candidate lists are sorted by index). Returned
sorted by distance. Queries run in fixed-size chunks (``lax.map``): big enough for XLA CPU to
split each chunk's loops over the cores, small enough for the intermediates to stay in cache.
Alternatives that were slower on CPU (``benchmarks/bench_neighbours.py`` compares the first):
``lax.top_k`` (a scalar partial sort per row; still used above K = 16), a full ``argsort``,
a bitonic block sort + merge of (distance, column) keys packed in float64, a Batcher sorting
network over the candidates (also long compiles), storing candidate coordinates per cell
(one contiguous row gather, no faster for more memory), and splitting cells recursively (the
shorter lists do not pay for the extra descent gathers).

One module though over 400 lines: the host-side build and the jitted query share one data
structure and its invariants (cell keys, list padding, sentinel), which read best together.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int

from jaxloc.errors import JaxlocError

_SENTINEL_XYZ = 1e18  # metres; position of the padding point (its squared distance stays finite)
_EMPTY_KEY = np.iinfo(np.int32).min  # cell coordinate stored in empty hash slots
_COORD_CLIP = 2.0**30  # query cell coordinates are clipped to +-2^30 (far from any stored cell)
_MAX_CELLS_PER_AXIS = 2**28  # cloud extent / cell size must stay below this (int32 headroom)
_MAX_DENSE_CELLS = 2**24  # bounding boxes up to this many cells also get a dense occupancy mask
_HASH_PRIMES = (73856093, 19349663, 83492791)  # Teschner et al. 2003 spatial hash
_MAX_EMPTY_CELLS = 127  # the empty-space distance field is int8: distances clip here


@struct.dataclass
class HashGrid:
    """Hashed grid over a point cloud (see the module docstring). Arrays are leaves.

    Attributes:
        xyz: (P + 1, 3) float32 points, the last row is the far-away sentinel.
        xyz_soa: the same, transposed (3, P + 1): one gather per coordinate is faster on CPU.
        origin: (3,) float32 world position of cell (0, 0, 0)'s minimum corner.
        table_keys: (T, 3) int32 cell coordinates per hash slot (``INT32_MIN`` = empty).
        table_rows: (T,) int32 cell id per slot (``C`` = no cell, i.e. no candidates).
        cell_row: (C + 1,) int32 first row of the cell in ``candidates``.
        cell_split: (C + 1,) int32, 1 where the cell's list was split into 8 octant lists
            (rows ``cell_row + octant``), 0 where the cell has one row.
        candidates: (R + 1, L) int32 sorted point indices within ``radius`` of each cell's (or
            octant's) box, padded with ``P`` (the sentinel); the last row is all sentinel.
        occupied: (C + 1,) bool, True where the cell itself contains at least one point.
        radius: neighbour radius (m), static.
        cell_size: cell side ``s`` (m), static.
        k: number of neighbours returned, static.
        occupied_keys: (To, 3) int32 hash table (same scheme) of the occupied cells only,
            smaller and so faster for :func:`cell_occupied`.
        occupied_dense: (nx ny nz,) bool dense occupancy over the bounding box when it has at
            most ``_MAX_DENSE_CELLS`` cells (one gather per ray candidate), else (1,) unused.
        max_probe, occupied_probe: longest probe distance of any key in each table, static.
        dense_dims: (nx, ny, nz) of ``occupied_dense``, or None (use ``occupied_keys``).
        empty_dense: (nx ny nz,) int8 Chebyshev distance (cells) of each cell of the box to the
            nearest occupied cell, clipped to ``_MAX_EMPTY_CELLS`` (0 = occupied), with the
            dense mask; else (1,) unused.
    """

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    xyz: Float[Array, "p1 3"]
    xyz_soa: Float[Array, "3 p1"]
    origin: Float[Array, "3"]
    table_keys: Int[Array, "t 3"]
    table_rows: Int[Array, "t"]
    cell_row: Int[Array, "c1"]
    cell_split: Int[Array, "c1"]
    candidates: Int[Array, "r1 l"]
    occupied: Bool[Array, "c1"]
    occupied_keys: Int[Array, "to 3"]
    occupied_dense: Bool[Array, "v"]
    empty_dense: Int[Array, "ve"]
    radius: float = struct.field(pytree_node=False)
    cell_size: float = struct.field(pytree_node=False)
    k: int = struct.field(pytree_node=False)
    max_probe: int = struct.field(pytree_node=False)
    occupied_probe: int = struct.field(pytree_node=False)
    dense_dims: tuple[int, int, int] | None = struct.field(pytree_node=False, default=None)

    @property
    def num_points(self) -> int:
        return self.xyz.shape[0] - 1

    @property
    def num_cells(self) -> int:
        return self.cell_row.shape[0] - 1


def _hash_np(cells: np.ndarray, mask: int) -> np.ndarray:
    """Slot of int32 cell coordinates (n, 3); uint32 wrap-around arithmetic, like :func:`_hash`."""
    c = cells.astype(np.int32).view(np.uint32)
    h = (c[:, 0] * np.uint32(_HASH_PRIMES[0])) ^ (c[:, 1] * np.uint32(_HASH_PRIMES[1])) \
        ^ (c[:, 2] * np.uint32(_HASH_PRIMES[2]))
    return (h & np.uint32(mask)).astype(np.int64)


def _hash(cells: Int[Array, "n 3"], mask: int) -> Int[Array, "n"]:
    c = jax.lax.bitcast_convert_type(cells, jnp.uint32)
    h = (c[:, 0] * np.uint32(_HASH_PRIMES[0])) ^ (c[:, 1] * np.uint32(_HASH_PRIMES[1])) \
        ^ (c[:, 2] * np.uint32(_HASH_PRIMES[2]))
    return (h & np.uint32(mask)).astype(jnp.int32)


def _table_size(n_keys: int) -> int:
    """Power of two >= 4 n_keys: load factor <= 1/4 keeps probe sequences short (~5)."""
    return 1 << int(np.ceil(np.log2(max(4 * n_keys, 2))))


def _insert(keys: np.ndarray, table_size: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Open addressing with linear probing, vectorised by rounds.

    In round ``d`` every key not yet placed tries slot ``(home + d) mod T``; when several want
    the same free slot the first wins. A key placed in round ``d`` is found by probing
    ``home .. home + d``, so ``max_probe = max d`` makes the lookup exact.

    Returns (table_keys (T, 3), table_rows (T,) with -1 = empty, max_probe).
    """
    mask = table_size - 1
    home = _hash_np(keys, mask)
    table_rows = np.full(table_size, -1, np.int64)
    todo = np.arange(len(keys))
    d = 0
    while todo.size:
        slot = (home[todo] + d) & mask
        free = table_rows[slot] < 0
        slot_f, todo_f = slot[free], todo[free]
        _, first = np.unique(slot_f, return_index=True)
        table_rows[slot_f[first]] = todo_f[first]
        placed = np.zeros(len(todo), bool)
        placed[np.flatnonzero(free)[first]] = True
        todo = todo[~placed]
        if todo.size:
            d += 1
    table_keys = np.full((table_size, 3), _EMPTY_KEY, np.int32)
    used = table_rows >= 0
    table_keys[used] = keys[table_rows[used]]
    return table_keys, table_rows, d


def _split_long_lists(cand: np.ndarray, count: np.ndarray, cells: np.ndarray, xyz: np.ndarray,
                      origin: np.ndarray, s: float, reach2: float, k: int
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Replace the longest candidate lists by 8 octant lists, to shorten the padded width L.

    Every query pays for the longest list (fixed shapes), and a few cells (room edges and
    corners, clutter) have lists 2-3x the median. A cell with ``count > tau`` gets 8 rows, one
    per octant (box of side s/2), each holding the cell's points within ``radius`` of the
    octant box -- a subset, so still exact. ``tau`` is chosen among quantiles of ``count`` to
    minimise the new width ``max(tau, longest octant list)`` (then the fewest splits).

    Returns (candidates (R + 1, L), cell_row (C + 1,), cell_split (C + 1,)).
    """
    n_cells, width = len(count), cand.shape[1]
    sentinel = len(xyz)
    long_ = np.flatnonzero(count > np.quantile(count, 0.5))
    if len(long_) == 0:
        return cand, np.append(np.arange(n_cells), n_cells).astype(np.int32), \
            np.zeros(n_cells + 1, np.int32)
    # octant lists of the candidate cells: (n_long, 8, width) membership
    pts = np.concatenate([xyz, np.full((1, 3), np.nan, np.float32)]).astype(np.float64)
    octs = np.stack(np.meshgrid(*[np.arange(2)] * 3, indexing="ij"), -1).reshape(8, 3)
    inside = np.zeros((len(long_), 8, width), bool)                 # octant membership
    for part in np.array_split(np.arange(len(long_)), max(1, len(long_) * width // 200_000)):
        p = pts[cand[long_[part]]] - origin                         # (n, width, 3)
        box_lo = (cells[long_[part]][:, None, :] + octs[None] * 0.5) * s  # (n, 8, 3)
        gap = np.maximum(np.maximum(box_lo[:, :, None] - p[:, None],
                                    p[:, None] - (box_lo[:, :, None] + 0.5 * s)), 0.0)
        inside[part] = np.sum(gap * gap, -1) <= reach2               # NaN (padding) -> False
    sub_count = inside.sum(-1).max(-1)                              # longest octant list per cell
    best = (width, 0, None)
    for q in np.linspace(0.5, 1.0, 26):
        tau = int(np.quantile(count, q))
        split = count[long_] > tau
        new_width = max(tau, int(sub_count[split].max()) if split.any() else 0, k)
        key = (new_width, int(split.sum()))
        if key < best[:2]:
            best = (new_width, int(split.sum()), split)
    new_width, _, split = best
    if split is None or not split.any():
        return cand, np.append(np.arange(n_cells), n_cells).astype(np.int32), \
            np.zeros(n_cells + 1, np.int32)
    is_split = np.zeros(n_cells, bool)
    is_split[long_[split]] = True
    n_rows = np.where(is_split, 8, 1)
    cell_row = np.concatenate([[0], np.cumsum(n_rows)]).astype(np.int32)   # (C + 1,), last = R
    out = np.full((int(cell_row[-1]) + 1, new_width), sentinel, np.int32)
    keep = ~is_split
    out[cell_row[:-1][keep]] = cand[:n_cells][keep, :new_width]
    sub = inside[split]                                             # (n_split, 8, width)
    src = cand[long_[split]]
    order = np.argsort(~sub, axis=-1, kind="stable")                # members first, in order
    lists = np.where(np.take_along_axis(sub, order, -1),
                     np.take_along_axis(np.broadcast_to(src[:, None], sub.shape), order, -1),
                     sentinel)[..., :new_width]
    rows = cell_row[:-1][long_[split]][:, None] + np.arange(8)
    out[rows.reshape(-1)] = lists.reshape(-1, new_width)
    cell_split = np.append(is_split, False).astype(np.int32)
    return out, cell_row, cell_split


def build_grid(xyz_world: np.ndarray, radius: float, k: int = 8, *,
               cell_size: float | None = None) -> HashGrid:
    """Build the hashed grid over ``xyz_world`` on the host (numpy), once per point cloud.

    Args:
        xyz_world: (P, 3) point positions (world frame, metres), P >= 1, finite.
        radius: neighbour radius ``r`` > 0.
        k: neighbours per query ``K`` >= 1.
        cell_size: cell side ``s``; default ``radius``. Any ``s > 0`` gives exact answers;
            smaller cells give shorter candidate lists (faster queries, finer ray-sampling
            occupancy) and a bigger table.

    Returns:
        the :class:`HashGrid` (device arrays).
    """
    xyz = np.asarray(xyz_world, np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.shape[0] < 1:
        raise JaxlocError(f"neighbours.py: points have shape {xyz.shape}, expected (P, 3) with "
                          "P >= 1; pass an (N, 3) array of positions")
    if not np.all(np.isfinite(xyz)):
        raise JaxlocError("neighbours.py: point positions contain NaN/inf; drop those points "
                          "before building the grid")
    if not (radius > 0 and np.isfinite(radius)) or int(k) < 1:
        raise JaxlocError(f"neighbours.py: radius={radius}, k={k}; need radius > 0 and k >= 1")
    s = float(radius if cell_size is None else cell_size)
    if not (s > 0 and np.isfinite(s)):
        raise JaxlocError(f"neighbours.py: cell_size={cell_size}; need a positive cell size")
    origin = xyz.min(0) - np.float32(radius)
    extent = (xyz.max(0) - origin + radius) / s
    if np.any(extent >= _MAX_CELLS_PER_AXIS):
        raise JaxlocError(f"neighbours.py: the cloud spans {extent.max():.3g} cells of "
                          f"{s:g} m; use a larger radius/cell_size or split the cloud")

    # (point, cell) pairs with dist(point, cell box) <= r, cell box = [c s, (c + 1) s).
    rel = (xyz.astype(np.float64) - origin) / s
    # Margin against float32 rounding of the query's cell coordinate (the query computes
    # (x - origin) / s in float32); extra candidates are harmless, missing ones are not.
    margin = 1e-5 * (s + float(np.abs(xyz - origin).max()))
    reach2 = (float(radius) + margin) ** 2
    lo = np.floor(rel - (radius + margin) / s).astype(np.int64)
    hi = np.floor(rel + (radius + margin) / s).astype(np.int64)
    span = int((hi - lo).max()) + 1
    offs = np.stack(np.meshgrid(*[np.arange(span)] * 3, indexing="ij"), -1).reshape(-1, 3)
    # Cells are packed into one int64 key (lexicographic, so key order is cell order); a pair
    # is its point (int32) and its key, the fewest bytes per pair: pairs are the build's peak.
    base = lo.min(0)
    dims = hi.max(0) - base + 1

    def pack(c):
        c = c - base
        return (c[..., 0] * dims[1] + c[..., 1]) * dims[2] + c[..., 2]

    pt_list, key_list = [], []
    for chunk in np.array_split(np.arange(len(xyz)), max(1, len(xyz) * len(offs) // 4_000_000)):
        cells = lo[chunk, None, :] + offs[None]                      # (n, span^3, 3)
        box_lo = cells * s
        gap = np.maximum(np.maximum(box_lo - rel[chunk, None] * s,
                                    rel[chunk, None] * s - (box_lo + s)), 0.0)
        ok = (np.sum(gap * gap, -1) <= reach2) & np.all(cells <= hi[chunk, None], -1)
        ii, jj = np.nonzero(ok)
        pt_list.append(chunk[ii].astype(np.int32))
        key_list.append(pack(cells[ii, jj]))
    pts, key = np.concatenate(pt_list), np.concatenate(key_list)
    del pt_list, key_list
    # A point's own cell, computed exactly as the query computes cells (float32 ops), so that
    # ``occupied`` agrees with what :func:`cell_occupied` looks up.
    own = np.floor((xyz - origin) * np.float32(1.0 / s)).astype(np.int64)

    # pairs come in point order, so a stable sort by key leaves each cell's points sorted
    order = np.argsort(key, kind="stable")
    key, pts = key[order], pts[order]
    del order
    start = np.flatnonzero(np.r_[True, key[1:] != key[:-1]])
    ukey = key[start]
    count = np.diff(np.r_[start, len(key)])
    del key
    n_cells = len(ukey)
    length = max(int(count.max()), int(k))
    cand = np.full((n_cells + 1, length), len(xyz), np.int32)
    cand[:-1][np.arange(length) < count[:, None]] = pts   # row-major: each cell's pairs in order
    del pts
    rest, c2 = np.divmod(ukey, dims[2])
    ucells_all = np.stack(np.divmod(rest, dims[1]) + (c2,), -1) + base
    occupied = np.zeros(n_cells + 1, bool)
    own_row = np.searchsorted(ukey, pack(own))
    assert np.all(ukey[own_row] == pack(own)), "own cell missing from the table"
    occupied[own_row] = True
    ucells = ucells_all.astype(np.int32)

    cand, cell_row, cell_split = _split_long_lists(cand, count, ucells_all, xyz, origin, s,
                                                   reach2, int(k))

    table_keys, table_rows, max_probe = _insert(ucells, _table_size(n_cells))
    occ_cells = ucells[occupied[:-1]]
    occupied_keys, _, occupied_probe = _insert(occ_cells, _table_size(len(occ_cells)))
    dims_box = own.max(0) + 1
    if np.prod(dims_box.astype(np.float64)) <= _MAX_DENSE_CELLS:
        dense_dims = tuple(int(d) for d in dims_box)
        occupied_dense = np.zeros(dense_dims, bool)
        occupied_dense[own[:, 0], own[:, 1], own[:, 2]] = True
        empty_dense = _chebyshev_distance(occupied_dense).reshape(-1)
        occupied_dense = occupied_dense.reshape(-1)
    else:
        dense_dims, occupied_dense, empty_dense = None, np.zeros(1, bool), np.zeros(1, np.int8)
    table_rows = np.where(table_rows < 0, n_cells, table_rows).astype(np.int32)
    xyz_pad = np.concatenate([xyz, np.full((1, 3), _SENTINEL_XYZ, np.float32)])
    return HashGrid(xyz=jnp.asarray(xyz_pad), xyz_soa=jnp.asarray(xyz_pad.T.copy()),
                    origin=jnp.asarray(origin, jnp.float32),
                    table_keys=jnp.asarray(table_keys), table_rows=jnp.asarray(table_rows),
                    cell_row=jnp.asarray(cell_row), cell_split=jnp.asarray(cell_split),
                    candidates=jnp.asarray(cand), occupied=jnp.asarray(occupied),
                    occupied_keys=jnp.asarray(occupied_keys),
                    occupied_dense=jnp.asarray(occupied_dense),
                    empty_dense=jnp.asarray(empty_dense), dense_dims=dense_dims,
                    radius=float(radius), cell_size=s, k=int(k), max_probe=int(max_probe),
                    occupied_probe=int(occupied_probe))


# the arrays of a HashGrid that grid_state stores (all but the points)
GRID_ARRAYS = ("origin", "table_keys", "table_rows", "cell_row", "cell_split", "candidates",
                  "occupied", "occupied_keys", "occupied_dense", "empty_dense")


def grid_state(grid: HashGrid) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, statics) from which :func:`grid_from_state` rebuilds ``grid`` exactly, without
    the search :func:`build_grid` does: every array but the points (which the grid's owner
    stores already) and the static settings as JSON-ready values."""
    arrays = {name: np.asarray(getattr(grid, name)) for name in GRID_ARRAYS}
    statics = {"radius": grid.radius, "cell_size": grid.cell_size, "k": grid.k,
               "max_probe": grid.max_probe, "occupied_probe": grid.occupied_probe,
               "dense_dims": None if grid.dense_dims is None else list(grid.dense_dims)}
    return arrays, statics


def grid_from_state(xyz_world: np.ndarray, read, statics: dict) -> HashGrid:
    """The grid over ``xyz_world`` (the points it was built on) from :func:`grid_state`'s
    statics and ``read(name)``, which returns that stored array (asked once per array, so a
    memory-mapped reader holds one array's pages at a time)."""
    xyz = np.asarray(xyz_world, np.float32)
    xyz_pad = np.concatenate([xyz, np.full((1, 3), _SENTINEL_XYZ, np.float32)])
    dims = statics["dense_dims"]
    return HashGrid(xyz=jnp.asarray(xyz_pad), xyz_soa=jnp.asarray(xyz_pad.T.copy()),
                    **{name: jnp.array(read(name)) for name in GRID_ARRAYS},
                    radius=float(statics["radius"]), cell_size=float(statics["cell_size"]),
                    k=int(statics["k"]), max_probe=int(statics["max_probe"]),
                    occupied_probe=int(statics["occupied_probe"]),
                    dense_dims=None if dims is None else tuple(int(d) for d in dims))


def _chebyshev_distance(occupied: np.ndarray) -> np.ndarray:
    """int8 L-infinity distance (cells) of every cell to the nearest True cell of ``occupied``
    (3-D bool, at least one True), clipped to ``_MAX_EMPTY_CELLS``."""
    from scipy.ndimage import distance_transform_cdt

    d = distance_transform_cdt(~occupied, metric="chessboard")
    return np.minimum(d, _MAX_EMPTY_CELLS).astype(np.int8)


def _cells(grid: HashGrid, x: Float[Array, "n 3"]
           ) -> tuple[Int[Array, "n 3"], Float[Array, "n 3"], Bool[Array, "n"]]:
    """Integer cell of each position, its float cell coordinate ``rel``, and finiteness."""
    rel = (x - grid.origin) * np.float32(1.0 / grid.cell_size)
    finite = jnp.all(jnp.isfinite(rel), -1)
    rel = jnp.clip(jnp.where(finite[:, None], rel, np.float32(-_COORD_CLIP)),
                   -_COORD_CLIP, _COORD_CLIP)
    return jnp.floor(rel).astype(jnp.int32), rel, finite


def _probe(keys: Int[Array, "t 3"], max_probe: int, cell: Int[Array, "n 3"]
           ) -> tuple[Int[Array, "n d"], Bool[Array, "n d"]]:
    """Slots ``home .. home + max_probe`` of each cell and where the stored key matches."""
    mask = keys.shape[0] - 1
    home = _hash(cell, mask)
    slots = (home[:, None] + jnp.arange(max_probe + 1, dtype=jnp.int32)) & mask  # (n, D+1)
    stored = keys.at[slots].get(mode="promise_in_bounds")                      # (n, D+1, 3)
    return slots, jnp.all(stored == cell[:, None, :], -1)


def _cell_ids(grid: HashGrid, x: Float[Array, "n 3"]
              ) -> tuple[Int[Array, "n"], Int[Array, "n 3"], Float[Array, "n 3"]]:
    """Cell id of each position (``C`` if its cell is not stored), its cell, and ``rel``."""
    cell, rel, finite = _cells(grid, x)
    slots, hit = _probe(grid.table_keys, grid.max_probe, cell)
    ids = jnp.where(hit & finite[:, None],
                    grid.table_rows.at[slots].get(mode="promise_in_bounds"), grid.num_cells)
    return jnp.min(ids, -1), cell, rel  # at most one slot matches; C otherwise


def _is_occupied(grid: HashGrid, x: Float[Array, "n 3"]) -> Bool[Array, "n"]:
    """True where the cell of ``x`` contains at least one point."""
    cell, _, finite = _cells(grid, x)
    if grid.dense_dims is not None:  # small bounding box: one gather in a dense mask
        nx, ny, nz = grid.dense_dims
        inside = finite & jnp.all((cell >= 0) & (cell < jnp.array([nx, ny, nz])), -1)
        flat = jnp.where(inside, (cell[:, 0] * ny + cell[:, 1]) * nz + cell[:, 2], 0)
        return grid.occupied_dense.at[flat].get(mode="promise_in_bounds") & inside
    return jnp.any(_probe(grid.occupied_keys, grid.occupied_probe, cell)[1], -1) & finite


def _empty_cells(grid: HashGrid, x: Float[Array, "n 3"]) -> Int[Array, "n"]:
    """Chebyshev distance (cells) from the cell of ``x`` to the nearest occupied cell, a lower
    bound where clipped or outside the box (there, the distance to the box); 0 = occupied."""
    cell, _, finite = _cells(grid, x)
    dims = jnp.array(grid.dense_dims, jnp.int32)
    outside = jnp.max(jnp.maximum(-cell, cell - (dims - 1)), -1)
    inside = finite & (outside <= 0)
    flat = jnp.where(inside, (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2], 0)
    inner = grid.empty_dense.at[flat].get(mode="promise_in_bounds").astype(jnp.int32)
    return jnp.where(inside, inner, jnp.maximum(outside, 1))


def _candidate_rows(grid: HashGrid, x: Float[Array, "n 3"]) -> Int[Array, "n"]:
    """Row of ``grid.candidates`` for each position (its cell's, or its octant's if split)."""
    cid, cell, rel = _cell_ids(grid, x)
    octant_xyz = jnp.floor(rel * 2.0).astype(jnp.int32) - 2 * cell      # 0/1 per axis (exact)
    octant = (octant_xyz[:, 0] * 4 + octant_xyz[:, 1] * 2 + octant_xyz[:, 2])
    first = grid.cell_row.at[cid].get(mode="promise_in_bounds")
    split = grid.cell_split.at[cid].get(mode="promise_in_bounds")
    return first + split * jnp.clip(octant, 0, 7)


def _chunked(fn, x: Float[Array, "n 3"], chunk: int):
    """``fn(x)`` evaluated ``chunk`` rows at a time (``lax.map``; last chunk padded)."""
    n = x.shape[0]
    if n <= chunk:
        return fn(x)
    pad = (-n) % chunk
    xp = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, 3))]) if pad else x
    out = jax.lax.map(fn, xp.reshape(-1, chunk, 3))
    return jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:])[:n], out)


_ROUNDS_MAX_K = 16  # up to this K, K rounds of min beat lax.top_k (below); above, top_k


def _smallest_k(d2: Float[Array, "n l"], k: int) -> tuple[Float[Array, "n k"], Int[Array, "n k"]]:
    """The ``k`` smallest values per row and their columns, ascending; ties: lower column first.

    For small ``k``: ``k`` rounds of (row min, lowest column holding it, mask that column).
    Each round is two vectorised reductions and a select over the row, where XLA CPU's
    ``top_k`` is a scalar partial sort, slower at the K and L of the maps
    (benchmarks/bench_neighbours.py). Same result as ``lax.top_k(-d2, k)`` for finite rows.
    """
    if k > _ROUNDS_MAX_K:
        return smallest_k_top_k(d2, k)
    width = d2.shape[-1]
    iota = jnp.arange(width, dtype=jnp.int32)
    vals, cols = [], []
    for _ in range(k):
        m = jnp.min(d2, -1, keepdims=True)
        c = jnp.min(jnp.where(d2 == m, iota, width - 1), -1, keepdims=True)  # NaN row: last
        vals.append(m)
        cols.append(c)
        d2 = jnp.where(iota == c, jnp.inf, d2)
    return jnp.concatenate(vals, -1), jnp.concatenate(cols, -1)


def smallest_k_top_k(d2: Float[Array, "n l"], k: int
                     ) -> tuple[Float[Array, "n k"], Int[Array, "n k"]]:
    """:func:`_smallest_k` by ``lax.top_k`` (stable: ties by column); the benchmark's variant."""
    neg, col = jax.lax.top_k(-d2, k)
    return -neg, col


def _query_flat(grid: HashGrid, x: Float[Array, "n 3"], smallest_k=_smallest_k
                ) -> tuple[Int[Array, "n k"], Float[Array, "n k"], Bool[Array, "n k"]]:
    # Gathers with in-bounds promises (all indices are valid by construction): no clamping.
    cand = grid.candidates.at[_candidate_rows(grid, x)].get(mode="promise_in_bounds")  # (n, L)
    d2 = sum((grid.xyz_soa[i].at[cand].get(mode="promise_in_bounds") - x[:, i:i + 1]) ** 2
             for i in range(3))                                                  # (n, L)
    d2k, col = smallest_k(d2, grid.k)
    valid = d2k <= np.float32(grid.radius) ** 2
    idx = jnp.where(valid, jnp.take_along_axis(cand, col, -1), 0)
    safe = jnp.where(valid & (d2k > 0), d2k, 1.0)
    dist = jnp.where(valid, jnp.where(d2k > 0, jnp.sqrt(safe), 0.0), np.float32(grid.radius))
    return idx, dist, valid


@partial(jax.jit, static_argnames=("chunk",))
def query_neighbours(grid: HashGrid, xyz: Float[Array, "... 3"], *, chunk: int = 16384
                     ) -> tuple[Int[Array, "... k"], Float[Array, "... k"], Bool[Array, "... k"]]:
    """The ``K = grid.k`` nearest points within ``grid.radius`` of each query, exactly.

    Args:
        grid: from :func:`build_grid`.
        xyz: (..., 3) query positions (world frame). NaN/inf queries get no neighbours.
        chunk: queries are processed ``chunk`` at a time (``lax.map``); the default was the
            fastest of the powers of two on the 2-core CPU of ``bench_neighbours``.

    Returns:
        idx: (..., K) int32 point indices sorted by increasing distance (ties: lower index
            first); 0 in invalid slots.
        dist: (..., K) float32 Euclidean distances ``|p_idx - x|``; ``radius`` in invalid slots.
        valid: (..., K) bool, True where a neighbour with ``dist <= radius`` was found.
    """
    batch = xyz.shape[:-1]
    x = jnp.asarray(xyz, jnp.float32).reshape(-1, 3)
    idx, dist, valid = _chunked(partial(_query_flat, grid), x, chunk)
    shape = batch + (grid.k,)
    return idx.reshape(shape), dist.reshape(shape), valid.reshape(shape)


@partial(jax.jit, static_argnames=("chunk",))
def cell_occupied(grid: HashGrid, xyz: Float[Array, "... 3"], *, chunk: int = 16384
                  ) -> Bool[Array, "..."]:
    """True where the grid cell of each position (side ``grid.cell_size``) contains at least one
    point: the occupancy by which :func:`jaxloc.render.sample_rays` skips empty space. NaN/inf
    positions are not occupied."""
    batch = xyz.shape[:-1]
    x = jnp.asarray(xyz, jnp.float32).reshape(-1, 3)
    return _chunked(partial(_is_occupied, grid), x, chunk).reshape(batch)


def empty_cells(grid: HashGrid, xyz: Float[Array, "... 3"]) -> Int[Array, "..."]:
    """Empty space around each position: the Chebyshev (L-infinity) distance in cells from its
    cell to the nearest occupied cell (0 exactly where :func:`cell_occupied` is True), or a
    lower bound of it (clipped to ``_MAX_EMPTY_CELLS``, or the distance to the occupied box
    outside it; NaN/inf positions get a huge one). Every position whose cell lies within
    ``D - 1`` cells of this one on each axis is empty, which is what
    :func:`jaxloc.render.march_rays` skips. Needs the dense box (``grid.dense_dims``)."""
    if grid.dense_dims is None:
        raise JaxlocError("neighbours.py: empty_cells needs the dense occupancy box, which a "
                          "grid over this many cells lacks; use cell_occupied instead")
    batch = xyz.shape[:-1]
    x = jnp.asarray(xyz, jnp.float32).reshape(-1, 3)
    return _empty_cells(grid, x).reshape(batch)
