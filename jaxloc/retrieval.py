"""Image retrieval before matching: the few references that share the most with the query.

hloc localises against the top-k database images by a global descriptor and matches only the
3D points those images observe, so matching touches a bounded set of points however large the
map grows. Here the global descriptor is a bag of visual words over the extractor's own
descriptors (Sivic & Zisserman 2003; Nister & Stewenius 2006, with a flat vocabulary):

* vocabulary: spherical k-means on the map's keypoint descriptors (unit rows), ``V`` words;
  a descriptor's word is the centroid of highest cosine similarity;
* an image's vector is tf-idf over its words, ``v_w = (n_w / n) log((R + 1) / (df_w + 1))``
  with ``df_w`` the references holding word w, L2-normalised; similarity is the dot product;
* a reference's keypoint points are the map points back-projected from its own keypoints
  (each keypoint point has one source reference), so the candidates of a query are the
  keypoint points of its ``k`` most similar references: at most ``k`` times the keypoints
  per reference.

The index is built at training time from the map and the cloud's ``source`` and stored next
to the map (``RUN/retrieval.npz``); a map without one localises without retrieval.

How many references a query retrieves by default scales with the map (:func:`default_k`): a
fixed fraction of its ``R`` references, so that the candidates are a bounded share of the map,
with a floor (a small map's few references each see little of the query's view) and a cap (a
large map's matching cost stays bounded as it grows):

    k(R) = min(R, max(K_MIN, min(K_MAX, ceil(K_FRACTION * R))))

``experiments/retrieval_k.py`` measures recall and matching time against this rule's
alternatives on every query of a scene: a lower cap, and an adaptive k (the references
scoring at least a fraction of the best, between a floor and a cap). On the default synthetic
scene, whose repeated textures make a twin place rank above a query's own references, every
cheaper rule tried there lost queries; on TUM recall is flat from k = 10. So the fraction stays
the rule, and what bounds the cost on large maps is the cap.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike
from jaxtyping import Array, Bool, Float, Int

from jaxloc.errors import JaxlocError
from jaxloc.match import first_argmax, normalise_rows

INDEX_FILE = "retrieval.npz"
DEFAULT_WORDS = 1024
"""Vocabulary size. Common enough words to recur between views of the same place, fine
enough that a repeated texture elsewhere in the scene (a twin place) does not rank its
references as high as the query's own: coarser vocabularies retrieve the twin."""
DEFAULT_K_FRACTION = 0.3
"""Share of the map's references retrieved per query by default (:func:`default_k`)."""
DEFAULT_K_MIN = 10
"""Fewest references retrieved by default (all of them in a map of fewer)."""
DEFAULT_K_MAX = 60
"""Most references retrieved by default, however many the map holds (hloc retrieves 20-50)."""
_KMEANS_SAMPLES = 50_000  # descriptors the vocabulary is fitted on (a random subset)
_KMEANS_ITERATIONS = 15
_CHUNK = 8192


@dataclasses.dataclass(frozen=True)
class RetrievalIndex:
    """Vocabulary, reference vectors and the keypoint points of each reference.

    Attributes:
        words: (V, D) float32 unit centroids.
        idf: (V,) float32 inverse document frequencies.
        ref_vectors: (R, V) float32 unit tf-idf vectors of the references.
        point_index: (N,) int64 map indices of the keypoint points.
        point_ref: (N,) int32 source reference of each of them (row of ``ref_vectors``).
    """

    words: Float[np.ndarray, "v d"]
    idf: Float[np.ndarray, "v"]
    ref_vectors: Float[np.ndarray, "r v"]
    point_index: Int[np.ndarray, "n"]
    point_ref: Int[np.ndarray, "n"]

    @property
    def num_refs(self) -> int:
        return int(self.ref_vectors.shape[0])


def assign_words(desc: Float[np.ndarray, "n d"], words: Float[np.ndarray, "v d"]) -> np.ndarray:
    """(N,) int64 word of each descriptor: the centroid of highest cosine similarity."""
    desc = normalise_rows(np.asarray(desc, np.float32))
    out = np.empty(len(desc), np.int64)
    for s in range(0, len(desc), _CHUNK):
        out[s:s + _CHUNK] = np.argmax(desc[s:s + _CHUNK] @ words.T, axis=1)
    return out


def kmeans_vocabulary(desc: Float[np.ndarray, "n d"], n_words: int = DEFAULT_WORDS,
                      seed: int = 0) -> np.ndarray:
    """(V, D) float32 spherical k-means centroids (unit rows) of the descriptors.

    Initialised at distinct random descriptors; an emptied word is re-seeded at the descriptor
    farthest from its centroid. ``V = min(n_words, number of descriptors)``.
    """
    desc = normalise_rows(np.asarray(desc, np.float32))
    rng = np.random.default_rng(seed)
    if len(desc) > _KMEANS_SAMPLES:
        desc = desc[rng.choice(len(desc), _KMEANS_SAMPLES, replace=False)]
    v = min(int(n_words), len(desc))
    if v < 1:
        raise JaxlocError("retrieval.kmeans_vocabulary: no descriptors; the map has no keypoint "
                          "points to build a vocabulary from")
    words = desc[rng.choice(len(desc), v, replace=False)]
    for _ in range(_KMEANS_ITERATIONS):
        a = assign_words(desc, words)
        sums = np.zeros_like(words)
        np.add.at(sums, a, desc)
        empty = np.flatnonzero(np.bincount(a, minlength=v) == 0)
        if empty.size:
            sim = np.einsum("nd,nd->n", desc, words[a])
            sums[empty] = desc[np.argsort(sim)[:empty.size]]
        words = normalise_rows(sums)
    return words


def _tfidf(word_lists: list[np.ndarray], n_words: int, idf: np.ndarray) -> np.ndarray:
    out = np.zeros((len(word_lists), n_words), np.float32)
    for i, w in enumerate(word_lists):
        if len(w):
            out[i] = np.bincount(w, minlength=n_words) / len(w)
    return normalise_rows(out * idf[None])


def build_index(map_desc: Float[np.ndarray, "n d"], point_index: Int[np.ndarray, "n"],
                point_ref: Int[np.ndarray, "n"], num_refs: int, n_words: int = DEFAULT_WORDS,
                seed: int = 0) -> RetrievalIndex:
    """Index of the keypoint points ``point_index`` (their descriptors ``map_desc``, their
    source references ``point_ref`` in ``[0, num_refs)``)."""
    point_ref = np.asarray(point_ref, np.int32)
    if len(point_ref) != len(map_desc) or len(point_index) != len(map_desc):
        raise JaxlocError(f"retrieval.build_index: {len(map_desc)} descriptors but "
                          f"{len(point_index)} indices and {len(point_ref)} sources; pass one "
                          "of each per keypoint point")
    if len(point_ref) and (point_ref.min() < 0 or point_ref.max() >= num_refs):
        raise JaxlocError(f"retrieval.build_index: sources outside [0, {num_refs}); pass the "
                          "cloud's source frame of each point")
    words = kmeans_vocabulary(map_desc, n_words, seed)
    v = len(words)
    word = assign_words(map_desc, words)
    lists = [word[point_ref == r] for r in range(num_refs)]
    df = np.array([np.bincount(np.unique(w), minlength=v) for w in lists]).sum(0) if lists \
        else np.zeros(v)
    idf = np.log((num_refs + 1.0) / (df + 1.0)).astype(np.float32)
    return RetrievalIndex(words, idf, _tfidf(lists, v, idf),
                          np.asarray(point_index, np.int64), point_ref)


@jax.jit
def _query_scores(query: Float[ArrayLike, "m d"], valid: Bool[ArrayLike, "m"],
                  words: Float[ArrayLike, "v d"], idf: Float[ArrayLike, "v"],
                  ref_vectors: Float[ArrayLike, "r v"]
                  ) -> tuple[Float[Array, "v"], Float[Array, "r"]]:
    """(unit tf-idf vector of the valid query rows (V,), its similarity to each reference
    (R,)): :func:`assign_words`, :func:`_tfidf` and the ranking's dot products in one
    compiled call (numpy's matmul of the query against the vocabulary is the cost of a
    retrieval, several times XLA's on a loaded CPU)."""
    norm = jnp.linalg.norm(query, axis=1, keepdims=True)
    q = query / jnp.where(norm > 0, norm, 1.0)
    sim = q @ words.T  # (m, V)
    v = words.shape[0]
    # = jnp.argmax(sim, axis=1), at the cost of a plain reduce (match.first_argmax)
    word = first_argmax(sim, jnp.max(sim, axis=1), 1, jnp.arange(v, dtype=jnp.int32))
    counts = jnp.zeros(v, jnp.float32).at[word].add(valid.astype(jnp.float32))
    vec = counts / jnp.maximum(jnp.sum(valid), 1) * idf
    n = jnp.linalg.norm(vec)
    vec = vec / jnp.where(n > 0, n, 1.0)
    return vec, ref_vectors @ vec


def _scores(index: RetrievalIndex, query_desc: Float[np.ndarray, "m d"], min_rows: int = 0
            ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_query_scores` with the query rows padded to their bucket
    (:func:`jaxloc.match.query_bucket`) of at least ``min_rows``: a few compiled shapes for
    every query size, one for all sizes up to ``min_rows``."""
    from jaxloc.match import query_bucket

    q = np.asarray(query_desc, np.float32)
    if q.ndim != 2 or q.shape[1] != index.words.shape[1]:
        raise JaxlocError(f"retrieval: query descriptors have shape {q.shape} but the "
                          f"vocabulary dimension {index.words.shape[1]}; use the map's extractor")
    m = len(q)
    valid = np.zeros(query_bucket(max(m, int(min_rows))), bool)
    valid[:m] = np.isfinite(q).all(1)  # a non-finite descriptor has no word
    pad = np.zeros((len(valid), q.shape[1]), np.float32)
    pad[:m][valid[:m]] = q[valid[:m]]
    vec, sim = jax.device_get(_query_scores(pad, valid, index.words, index.idf,
                                            index.ref_vectors))
    return vec, sim


def query_vector(index: RetrievalIndex, query_desc: Float[np.ndarray, "m d"]) -> np.ndarray:
    """(V,) unit tf-idf vector of a query's descriptors (:func:`assign_words` + tf-idf)."""
    return _scores(index, query_desc)[0]


def retrieve(index: RetrievalIndex, query_desc: Float[np.ndarray, "m d"], k: int,
             min_rows: int = 0) -> np.ndarray:
    """(min(k, R),) int64 references, most similar first (ties: lower index first).
    ``min_rows``: pad the query to at least this many rows (one compile for every query of
    up to that many descriptors; the padded rows cost a little compute)."""
    sim = _scores(index, query_desc, min_rows)[1]
    return np.argsort(-sim, kind="stable")[:max(int(k), 0)]


def default_k(num_refs: int) -> int:
    """References retrieved per query by default for a map of ``num_refs`` references (module
    docstring): ``min(R, max(DEFAULT_K_MIN, min(DEFAULT_K_MAX, ceil(DEFAULT_K_FRACTION R))))``."""
    if num_refs < 0:
        raise JaxlocError(f"retrieval.default_k: {num_refs} references; pass the index's "
                          "num_refs (>= 0)")
    k = min(DEFAULT_K_MAX, math.ceil(round(DEFAULT_K_FRACTION * num_refs, 6)))  # 0.3*190 = 57
    return min(int(num_refs), max(DEFAULT_K_MIN, k))


def reference_rows(index: RetrievalIndex, keep: Int[np.ndarray, "p"]) -> list[np.ndarray]:
    """For each of the R references, the rows of its keypoint points in a prepared map whose
    row ``i`` holds map point ``keep[i]`` (:class:`jaxloc.eval.Localiser`'s ``keep``),
    ascending; a point not in ``keep`` (score-filtered out) is in none. The Localiser's
    candidates per reference and the leave-one-out of :func:`jaxloc.pose_floor.calibrate`."""
    keep = np.asarray(keep, np.int64).reshape(-1)
    size = max(int(index.point_index.max(initial=-1)), int(keep.max(initial=-1))) + 1
    row_of_point = np.full(size, -1, np.int64)  # map index -> row of the prepared map
    row_of_point[keep] = np.arange(len(keep))
    rows = row_of_point[index.point_index]
    ok = rows >= 0
    ref = index.point_ref[ok]
    order = np.lexsort((rows[ok], ref))
    return np.split(rows[ok][order], np.cumsum(np.bincount(ref, minlength=index.num_refs))[:-1])


def save_index(index: RetrievalIndex, run_dir: Path) -> Path:
    from jaxloc.io import atomic_savez

    path = Path(run_dir) / INDEX_FILE
    atomic_savez(path, **dataclasses.asdict(index))
    return path


def load_index(run_dir: Path | None) -> RetrievalIndex | None:
    """The index stored with the map in ``run_dir``; None with a one-line warning when the
    map has none (a map from before retrieval: localise without it)."""
    path = None if run_dir is None else Path(run_dir) / INDEX_FILE
    if path is None or not path.is_file():
        print(f"warning: {path or 'the map'} not found: the map has no retrieval index "
              "(retrain it, or build one with jaxloc.retrieval.index_for_run); retrieval off")
        return None
    try:
        with np.load(path) as z:
            return RetrievalIndex(**{f.name: z[f.name] for f in dataclasses.fields(RetrievalIndex)})
    except (OSError, KeyError, ValueError) as e:
        raise JaxlocError(f"{path}: unreadable retrieval index ({type(e).__name__}); delete it "
                          "and rebuild with jaxloc.retrieval.index_for_run") from e


def index_for_run(run_dir: Path, nmap, n_words: int = DEFAULT_WORDS,
                  seed: int = 0) -> RetrievalIndex:
    """Build (and save) the index of a trained run from its map and ``RUN/points.npz`` (the
    cloud's source reference of each point): for maps trained before retrieval existed."""
    path = Path(run_dir) / "points.npz"
    if not path.is_file():
        raise JaxlocError(f"{path} not found: the run has no point cloud cache to read the "
                          "points' source references from; retrain the map")
    with np.load(path) as z:
        source = z["source"]
    if len(source) != nmap.num_points:
        raise JaxlocError(f"{path} holds {len(source)} points but the map {nmap.num_points}; "
                          "the cache is of another map: retrain it")
    index = index_from_map(nmap, source, seed=seed, n_words=n_words)
    save_index(index, run_dir)
    return index


def index_is_current(index: RetrievalIndex, nmap, n_words: int = DEFAULT_WORDS) -> bool:
    """Whether ``index`` indexes exactly ``nmap``'s keypoint points with a vocabulary of
    ``n_words`` (fewer only when the map has fewer keypoint points): an index saved by an
    older jaxloc (a coarser vocabulary) or for another map is not."""
    kp = np.flatnonzero(np.asarray(nmap.is_keypoint))
    return (len(index.words) == min(int(n_words), len(kp))
            and np.array_equal(np.asarray(index.point_index), kp))


def load_or_build_index(run_dir: Path, nmap, n_words: int = DEFAULT_WORDS
                        ) -> RetrievalIndex | None:
    """The retrieval index of the map of ``run_dir``, as the CLI uses it: ``RUN/retrieval.npz``
    when it is current (:func:`index_is_current`), else built from ``RUN/points.npz`` and
    saved (:func:`index_for_run`; a stale one is replaced); without a point cloud cache to
    build from, the stale index with a warning, or None when there is none (retrieval off,
    :func:`load_index` warns)."""
    run_dir = Path(run_dir)
    index = load_index(run_dir) if (run_dir / INDEX_FILE).is_file() else None
    if index is not None and index_is_current(index, nmap, n_words):
        return index
    if not (run_dir / "points.npz").is_file():
        if index is None:
            return load_index(run_dir)
        print(f"warning: {run_dir / INDEX_FILE} is stale (another vocabulary size or map) and "
              f"{run_dir / 'points.npz'} is absent to rebuild it from; using it as it is")
        return index
    if index is not None:
        print(f"{run_dir / INDEX_FILE} is stale (another vocabulary size or map): rebuilding it")
    return index_for_run(run_dir, nmap, n_words)


def index_from_map(nmap, source: np.ndarray, n_words: int = DEFAULT_WORDS,
                   seed: int = 0) -> RetrievalIndex:
    """Index of a map's keypoint points, given each point's source reference."""
    kp = np.flatnonzero(np.asarray(nmap.is_keypoint))
    source = np.asarray(source)
    return build_index(np.asarray(nmap.descriptors), kp, source[kp],
                       int(source.max()) + 1 if len(source) else 0, n_words, seed)


__all__ = ["INDEX_FILE", "DEFAULT_WORDS", "DEFAULT_K_FRACTION", "DEFAULT_K_MIN",
           "DEFAULT_K_MAX", "default_k", "RetrievalIndex", "assign_words", "kmeans_vocabulary",
           "build_index", "query_vector", "retrieve", "reference_rows", "save_index",
           "load_index", "index_for_run", "index_is_current", "load_or_build_index",
           "index_from_map"]
