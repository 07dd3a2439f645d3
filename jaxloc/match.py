"""Score-filtered 2D-3D descriptor matching (paper Sec. 3.3, Eq. 7 and the filter P_s).

For every query keypoint i the match is the map point of highest cosine similarity among the
points whose learned score passes the threshold (Eq. 7, with P_s = {j | S_j >= S_t}):

    M(i) = argmax_{j in P_s}  F_q^i . F_r^j / (|F_q^i| |F_r^j|)

Descriptors are L2-normalised by the extractors, so cosine similarity is the dot product; this
module normalises its inputs once more so that un-normalised rows are also handled exactly.

The map is never multiplied against the queries in one piece: :func:`match_descriptors` runs
a JAX loop over map chunks of ``chunk`` rows, keeping for each query a running best similarity,
its index and the second-best similarity (for the ratio test), and, when ``mutual=True``, the
best query of every map point (for the mutual-nearest test). Memory is O(M * chunk), not
O(M * P).

Static shapes, so that nothing recompiles per query or per map:

* the (score-filtered) map is padded to ``n_chunks_padded * chunk`` rows, with
  ``n_chunks_padded`` taken from a coarse bucket sequence (1, 2, 3, 4, 6, 8, 12, 16, ...); the
  loop only runs over the chunks that hold real points (the trip count is a traced value), so
  padding costs memory, not time;
* the queries are padded to a power-of-two multiple of :data:`QUERY_BUCKET` rows
  (:func:`query_bucket`: 256, 512, 1024, ...), and to at least ``min_queries``
  (:func:`match_descriptors`): queries of up to the extractor's cap of 1024 keypoints compile
  at most three shapes, and a small query does not pay for the cap's padded rows (padded
  rows cost compute, unlike padded map chunks).

Prepare the map once with :func:`prepare_map` (host-side score filter, normalisation, padding,
one transfer to the device) and pass the :class:`MatchMap` to :func:`match_descriptors` for
every query; passing a raw array works too but redoes that preparation on each call.

Ratio test (Lowe), in descriptor distance as hloc does: with unit vectors the distance is
``d = sqrt(2 - 2 s)``, and a match is kept when ``d_best <= ratio * d_second``.
Mutual test: query i and map point j = M(i) are kept only when i is also the best query of j.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Bool, Float, Int

from jaxloc import threads
from jaxloc.errors import JaxlocError

DEFAULT_CHUNK = 512
"""Map rows per loop step. 1024 queries x 512 x float32 is a 2 MB similarity block, which
stays in cache between the matmul and the reductions, where larger chunks spill; smaller
ones add loop steps (benchmarks/bench_structure.py compares chunk sizes, and
``match_chunk_default_vs_1024_speedup`` this one against the previous 1024)."""

QUERY_BUCKET = 256
"""The smallest query bucket; larger ones double it (:func:`query_bucket`, one compile each)."""

_NEG = -3.0  # below any cosine similarity: marks padded rows/columns
_BIG_INDEX = np.int32(2**30)


def filter_by_score(scores: np.ndarray, threshold: float = 0.7) -> np.ndarray:
    """Indices of the map points kept by the score filter, ``{j | S_j >= S_t}`` (Sec. 3.3).

    Args:
        scores: (P,) per-point scores S (NaN counts as failing the filter).
        threshold: S_t; the paper uses 0.7.
    Returns:
        (P_s,) int64 indices into the map, ascending.
    """
    scores = np.asarray(scores)
    if scores.ndim != 1:
        raise JaxlocError(f"match.filter_by_score: scores must be 1-D, got shape {scores.shape}; "
                          "pass one score per map point")
    with np.errstate(invalid="ignore"):
        return np.flatnonzero(scores >= threshold)


def _chunk_bucket(n_chunks: int) -> int:
    """Smallest value >= n_chunks in 1, 2, 3, 4, 6, 8, 12, 16, 24, ... (2^k and 1.5 * 2^k)."""
    b = 1
    while True:
        for c in (b, b + b // 2):
            if c >= n_chunks:
                return max(c, 1)
        b *= 2


def query_bucket(m: int) -> int:
    """Rows a query of ``m`` descriptors is padded to: the smallest ``QUERY_BUCKET * 2^k >= m``
    (256, 512, 1024, ...), so that queries of any size share a few compiled shapes."""
    b = QUERY_BUCKET
    while b < m:
        b *= 2
    return b


@struct.dataclass
class MatchMap:
    """A map prepared for matching: score-filtered, normalised, padded, on the device.

    Attributes:
        desc: (n_chunks_padded, chunk, D) float32 unit rows; rows past ``num_points`` are zero.
        index: (n_chunks_padded * chunk,) int32, original map index of each row (-1 = padding).
        num_points: number of real rows (a traced scalar so map size never recompiles).
        chunk: rows per chunk (static).
    """

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    desc: Float[Array, "c k d"]
    index: Int[Array, "n"]
    num_points: Int[Array, ""]
    chunk: int = struct.field(pytree_node=False)

    @property
    def num_chunks_padded(self) -> int:
        return int(self.desc.shape[0])


def normalise_rows(x: np.ndarray) -> np.ndarray:
    """(N, D) float32 rows scaled to unit L2 norm (zero rows stay zero)."""
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return (x / np.where(n > 0, n, 1.0)).astype(np.float32)


def prepare_map(map_desc: np.ndarray, *, chunk: int = DEFAULT_CHUNK,
                map_mask: np.ndarray | None = None, min_rows: int = 0) -> MatchMap:
    """Score-filter (host-side select), normalise, pad and upload the map descriptors.

    Args:
        map_desc: (P, D) map descriptors (any float dtype; rows are L2-normalised here).
        chunk: rows per loop step of :func:`match_descriptors`.
        map_mask: optional (P,) bool, True = candidate (e.g. ``scores >= S_t``); points with
            False are removed before matching, so they cost no compute.
        min_rows: pad to at least this many rows, so that maps of varying size up to it
            (e.g. the retrieved points of each query) share one shape and one compile;
            padding costs memory, not time.
    """
    map_desc = np.asarray(map_desc)
    if map_desc.ndim != 2:
        raise JaxlocError(f"match.prepare_map: map descriptors must be (P, D), got shape "
                          f"{map_desc.shape}; stack one descriptor per map point")
    if chunk < 1:
        raise JaxlocError(f"match.prepare_map: chunk must be >= 1, got {chunk}; "
                          f"use e.g. {DEFAULT_CHUNK}")
    index = np.arange(map_desc.shape[0])
    if map_mask is not None:
        map_mask = np.asarray(map_mask, dtype=bool)
        if map_mask.shape != (map_desc.shape[0],):
            raise JaxlocError(f"match.prepare_map: map_mask shape {map_mask.shape} does not match "
                              f"{map_desc.shape[0]} map points; pass one bool per point")
        index = np.flatnonzero(map_mask)
    p, d = len(index), map_desc.shape[1]
    n_pad = _chunk_bucket(-(-max(p, int(min_rows)) // chunk)) * chunk
    desc = np.zeros((n_pad, d), np.float32)
    desc[:p] = normalise_rows(map_desc[index] if map_mask is not None else map_desc)
    desc[:p][~np.isfinite(desc[:p]).all(1)] = 0.0
    index_pad = np.full(n_pad, -1, np.int32)
    index_pad[:p] = index
    return MatchMap(jnp.asarray(desc.reshape(-1, chunk, d)), jnp.asarray(index_pad),
                    jnp.asarray(p, jnp.int32), chunk)



@functools.partial(jax.jit, static_argnames=("n_pad", "chunk"))
def _gather_rows(desc: Float[Array, "c0 k0 d"], index: Int[Array, "n"], rows: Int[Array, "r"],
                 num_rows: Int[Array, ""], n_pad: int, chunk: int
                 ) -> tuple[Float[Array, "c k d"], Int[Array, "r"]]:
    keep = jnp.arange(n_pad) < num_rows
    sub = jnp.where(keep[:, None], desc.reshape(-1, desc.shape[-1])[rows], 0.0)
    return sub.reshape(-1, chunk, desc.shape[-1]), jnp.where(keep, index[rows], -1)


def select_rows(mmap: MatchMap, rows: np.ndarray, *, min_rows: int = 0) -> MatchMap:
    """The prepared map restricted to its rows ``rows`` (positions among its ``num_points``
    real rows, e.g. one query's retrieved points), gathered on the device: the same
    :class:`MatchMap` as :func:`prepare_map` with the matching ``map_mask`` (``index`` keeps
    the original map indices), without normalising or uploading descriptors again. Padded as
    there to at least ``min_rows`` rows (one shape, one compile)."""
    rows = np.asarray(rows, np.int64).reshape(-1)
    n_real = int(mmap.num_points)
    if rows.size and (rows.min() < 0 or rows.max() >= n_real):
        raise JaxlocError(f"match.select_rows: rows must lie in [0, {n_real}), got "
                          f"[{rows.min()}, {rows.max()}]; index the rows of the prepared map")
    p, chunk = len(rows), mmap.chunk
    n_pad = _chunk_bucket(-(-max(p, int(min_rows)) // chunk)) * chunk
    rows_pad = np.zeros(n_pad, np.int32)
    rows_pad[:p] = rows
    desc, index = _gather_rows(mmap.desc, mmap.index,
                               jnp.asarray(rows_pad), jnp.asarray(p, jnp.int32), n_pad, chunk)
    return MatchMap(desc, index, jnp.asarray(p, jnp.int32), chunk)


def first_argmax(sim: Float[Array, "a b"], best: Float[Array, "n"], axis: int,
                 positions: Int[Array, "n2"]) -> Int[Array, "n"]:
    """First position along ``axis`` where ``sim`` reaches its maximum: ``np.argmax(sim,
    axis)`` given that maximum.

    Args:
        sim: (A, B) values.
        best: ``sim.max(axis)``, (B,) for ``axis=0`` or (A,) for ``axis=1``.
        axis: 0 or 1, the axis reduced.
        positions: (A,) or (B,) int32, the label of each position along ``axis`` (usually
            ``arange``); the smallest label among the maxima is returned.
    Returns:
        int32 labels, ``best``'s shape; ``2**30`` where no entry equals ``best`` (a NaN row).

    Written as a min over an int32 mask: XLA's CPU variadic (value, index) reduce behind
    jnp.argmax is several times slower than a plain reduce (benchmarks/bench_structure.py).
    """
    hit = sim == jnp.expand_dims(best, axis)
    return jnp.min(jnp.where(hit, jnp.expand_dims(positions, 1 - axis), _BIG_INDEX), axis=axis)


@functools.partial(jax.jit, static_argnames=("mutual", "second"))
def _match_kernel(query: Float[Array, "m d"], query_valid: Bool[Array, "m"], mmap: MatchMap,
                  mutual: bool, second: bool):
    """Running best / argmax (/ second best) over map chunks (see module docstring).

    Returns (best_sim (m,), best_row (m,) int32 row of the padded map, second_sim (m,) (or
    _NEG when ``second`` is False), best_query_of_row (n_chunks_padded, chunk) int32 (or a
    dummy (1, 1) when ``mutual`` is False)).
    """
    m = query.shape[0]
    n_chunks_pad, chunk, _ = mmap.desc.shape
    n_real_chunks = (mmap.num_points + chunk - 1) // chunk
    col = jnp.arange(chunk, dtype=jnp.int32)
    rows = jnp.arange(m, dtype=jnp.int32)

    def body(c, carry):
        best, arg, sec, colbest = carry
        block = jax.lax.dynamic_index_in_dim(mmap.desc, c, 0, keepdims=False)  # (chunk, d)
        sim = query @ block.T  # (m, chunk)
        sim = jnp.where((c * chunk + col < mmap.num_points)[None, :], sim, _NEG)
        cbest = jnp.max(sim, axis=1)
        carg = first_argmax(sim, cbest, 1, col)
        better = cbest > best  # strict: an earlier chunk wins ties, as np.argmax does
        if second:
            csec = jnp.max(jnp.where(col[None, :] == carg[:, None], _NEG, sim), axis=1)
            sec = jnp.maximum(jnp.maximum(sec, csec), jnp.minimum(best, cbest))
        if mutual:
            simq = jnp.where(query_valid[:, None], sim, _NEG)
            qbest = first_argmax(simq, jnp.max(simq, axis=0), 0, rows)
            colbest = jax.lax.dynamic_update_index_in_dim(colbest, qbest, c, 0)
        return (jnp.where(better, cbest, best), jnp.where(better, c * chunk + carg, arg),
                sec, colbest)

    init = (jnp.full((m,), _NEG, jnp.float32), jnp.zeros((m,), jnp.int32),
            jnp.full((m,), _NEG, jnp.float32),
            jnp.zeros((n_chunks_pad, chunk) if mutual else (1, 1), jnp.int32))
    return jax.lax.fori_loop(0, n_real_chunks, body, init)


def match_descriptors(query_desc: np.ndarray, map_desc: np.ndarray | MatchMap, *,
                      chunk: int = DEFAULT_CHUNK, mutual: bool = False,
                      ratio: float | None = None, map_mask: np.ndarray | None = None,
                      min_queries: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest map point by cosine similarity for each query descriptor (Eq. 7).

    Args:
        query_desc: (M, D) query descriptors.
        map_desc: (P, D) map descriptors, or a :class:`MatchMap` from :func:`prepare_map`
            (then ``chunk`` and ``map_mask`` are taken from it and must not be given).
        chunk: map rows per loop step.
        mutual: keep only mutual nearest neighbours.
        ratio: Lowe ratio on descriptor distance (e.g. 0.8); None = no ratio test.
        map_mask: (P,) bool candidates, e.g. ``scores >= S_t`` (removed host-side).
        min_queries: pad the queries to at least this many rows before bucketing
            (:func:`query_bucket`): one compile for all query sizes up to it, at the cost of
            computing the padded rows.
    Returns:
        idx: (M,) int32 index into the original (unfiltered) map; -1 where there is no
            candidate at all.
        similarity: (M,) float32 cosine similarity of that match (-3 where idx is -1).
        valid: (M,) bool, False where a test rejected the match, the map had no candidate,
            or the query descriptor was not finite / zero.
    """
    if isinstance(map_desc, MatchMap):
        if map_mask is not None:
            raise JaxlocError("match.match_descriptors: map_mask given with a prepared MatchMap; "
                              "pass map_mask to prepare_map instead")
        mmap = map_desc
    else:
        mmap = prepare_map(map_desc, chunk=chunk, map_mask=map_mask)
    q, q_ok = _prepare_queries(query_desc, mmap)
    m = q.shape[0]
    if m == 0:
        return np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros(0, bool)
    m_pad = query_bucket(max(m, int(min_queries)))
    q_pad = np.zeros((m_pad, q.shape[1]), np.float32)
    q_pad[:m] = q
    qv_pad = np.zeros(m_pad, bool)
    qv_pad[:m] = q_ok
    # numpy in: the call transfers it (jnp.asarray would compile a transfer per bucket)
    parts = 1 if mutual else row_parts(m_pad)
    size = m_pad // parts
    outs = threads.run_parts(lambda i: jax.device_get(_match_kernel(
        q_pad[i * size:(i + 1) * size], qv_pad[i * size:(i + 1) * size], mmap, mutual,
        ratio is not None)), [(i,) for i in range(parts)])
    best, row, second = (np.concatenate([o[k] for o in outs]) for k in range(3))
    return _matches(best[:m], row[:m], second[:m], outs[0][3], q_ok, mmap, mutual, ratio)


def row_parts(rows: int) -> int:
    """How many parts :func:`match_descriptors` splits ``rows`` padded query rows into (each
    matched on a thread of its own, :mod:`jaxloc.threads`; only without the mutual test,
    which compares every query of a map point): on CPU, :func:`jaxloc.threads.even_parts` of
    at least :data:`QUERY_BUCKET` rows, so a part is a bucket too; 1 on other backends. Each
    query row is matched alone, so the parts give the matches one kernel call gives, and XLA
    runs one call on fewer than two cores."""
    if jax.default_backend() != "cpu":
        return 1
    return threads.even_parts(int(rows), QUERY_BUCKET)


def compile_kernel(mmap: MatchMap, rows: int, *, mutual: bool = False,
                   ratio: float | None = None) -> None:
    """Compile, without running it, :func:`match_descriptors`' kernel for queries padded to
    ``rows`` rows (a :func:`query_bucket`) against maps of ``mmap``'s shape: a lowered and
    compiled program lands in the same cache as the calls, so the first such query compiles
    nothing. The kernel compiled is the one for a part of the rows (:func:`row_parts`)."""
    d = mmap.desc.shape[2]
    if not mutual:
        rows = int(rows) // row_parts(rows)
    _match_kernel.lower(jax.ShapeDtypeStruct((int(rows), d), jnp.float32),
                        jax.ShapeDtypeStruct((int(rows),), jnp.bool_), mmap, mutual,
                        ratio is not None).compile()


def _prepare_queries(query_desc: np.ndarray, mmap: MatchMap) -> tuple[np.ndarray, np.ndarray]:
    """(normalised descriptors (m, d), usable (m,)): rows not finite or zero are zeroed."""
    query_desc = np.asarray(query_desc)
    d = mmap.desc.shape[2]
    if query_desc.ndim != 2 or query_desc.shape[1] != d:
        raise JaxlocError(f"match.match_descriptors: query descriptors have shape "
                          f"{query_desc.shape} but the map has dimension {d}; "
                          "use the same extractor for both")
    if query_desc.shape[0] == 0:
        return np.zeros((0, d), np.float32), np.zeros(0, bool)
    q = normalise_rows(query_desc)
    q_ok = np.isfinite(q).all(1) & (np.abs(q).sum(1) > 0)
    q[~q_ok] = 0.0
    return q, q_ok


def _matches(best, row, second, colbest, q_ok, mmap: MatchMap, mutual: bool,
             ratio: float | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The kernel's output of one query's m rows -> (idx, similarity, valid) (see
    :func:`match_descriptors`)."""
    m = len(q_ok)
    has_candidate = int(mmap.num_points) > 0
    index = np.asarray(mmap.index)
    idx = np.where(has_candidate, index[row], -1).astype(np.int32)
    valid = q_ok & has_candidate
    if ratio is not None:
        d1 = np.sqrt(np.maximum(2.0 - 2.0 * best.astype(np.float64), 0.0))
        d2 = np.sqrt(np.maximum(2.0 - 2.0 * second.astype(np.float64), 0.0))
        # a map with a single candidate has no second best (second = _NEG): the test passes
        valid &= d1 <= ratio * d2
    if mutual and has_candidate:
        valid &= colbest.reshape(-1)[row] == np.arange(m)
    return idx, best.astype(np.float32), valid


def batch_kernel(ratio: bool = False) -> Callable:
    """``kernel(mmap, query (R, d), query_valid (R,)) -> (best, row, second)`` over the rows
    of several queries at once, each row on its own (no mutual test: that one compares
    a map point's queries, and rows of other queries would compete). Wrap it in
    :func:`jaxloc.distributed.shard_over_axis` to split the rows over devices."""
    def kernel(mmap, query, query_valid):
        best, row, second, _ = _match_kernel(query, query_valid, mmap, False, ratio)
        return best, row, second

    return kernel


@functools.lru_cache(maxsize=None)
def _one_device_kernel(ratio: bool) -> Callable:
    return jax.jit(batch_kernel(ratio))


def match_batch(query_descs: Sequence[np.ndarray], mmap: MatchMap, rows_per_query: int,
                batch: int, kernel: Callable | None = None, ratio: float | None = None
                ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`match_descriptors` of several queries in one kernel call of static shape:
    each query's descriptors padded to ``rows_per_query`` rows, the queries padded to
    ``batch``; ``kernel`` (default :func:`batch_kernel` on one device) runs on the
    ``(batch * rows_per_query, d)`` block."""
    if len(query_descs) > batch:
        raise JaxlocError(f"match.match_batch: {len(query_descs)} queries exceed the batch "
                          f"of {batch}")
    prepared = [_prepare_queries(q, mmap) for q in query_descs]
    if any(len(ok) > rows_per_query for _, ok in prepared):
        raise JaxlocError(f"match.match_batch: a query has more than {rows_per_query} "
                          "descriptors; raise rows_per_query")
    d = mmap.desc.shape[2]
    q_pad = np.zeros((batch, rows_per_query, d), np.float32)
    qv_pad = np.zeros((batch, rows_per_query), bool)
    for b, (q, ok) in enumerate(prepared):
        q_pad[b, :len(ok)], qv_pad[b, :len(ok)] = q, ok
    if kernel is None:
        kernel = _one_device_kernel(ratio is not None)
    best, row, second = jax.device_get(kernel(
        mmap, jnp.asarray(q_pad.reshape(batch * rows_per_query, d)),
        jnp.asarray(qv_pad.reshape(-1))))
    shape = (batch, rows_per_query)
    best, row, second = best.reshape(shape), row.reshape(shape), second.reshape(shape)
    out = []
    for b, (_, ok) in enumerate(prepared):
        m = len(ok)
        out.append(_matches(best[b, :m], row[b, :m], second[b, :m], None, ok, mmap, False,
                            ratio))
    return out


__all__ = ["DEFAULT_CHUNK", "QUERY_BUCKET", "query_bucket", "MatchMap", "filter_by_score",
           "prepare_map", "select_rows", "normalise_rows", "match_descriptors", "match_batch",
           "batch_kernel", "compile_kernel", "first_argmax", "row_parts"]
