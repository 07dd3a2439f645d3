"""Structure-based stage speed: features + score-filtered matching + PnP-RANSAC per query.

Synthetic problem of the default scene's size: a map of P points (P = 200k; 100k in quick
mode) with random unit 128-d descriptors and scores S ~ U[0, 1], of which those with
S >= 0.7 (Sec. 3.3) are matched; a query of 1000 keypoints on the default camera
(600 x 340, f = 300) at a known pose, 40 % of them noisy copies (descriptor noise 0.3 per
unit row, 0.7 px pixel noise) of filtered map points placed at 1-6 m in front of the
camera, the rest random descriptors (their matches are outliers). Features are timed with
jaxloc's SIFT extractor (``get_extractor("sift").detect``, 1000 keypoints) on
``skimage.data.astronaut`` resized to 600 x 340, and raw ``cv2.SIFT`` detectAndCompute for
reference.

Keys (seconds, median of repeats after a warm-up; compile time apart):

* ``features_s_per_query``, ``features_cv2_sift_s_per_query``
* ``match_s_per_query`` (``match_descriptors`` against the prepared, filtered map),
  ``match_compile_s``, ``match_matmul_only_s`` (the same chunked matmul with only a running
  max, no argmax: what the matmul alone costs), ``match_vs_matmul_ratio``, ``match_gflops``
* full mode only: ``match_chunk8192_s``, ``match_chunk1024_s`` and
  ``match_chunk_default_vs_8192_speedup``, ``match_chunk_default_vs_1024_speedup`` (the
  default chunk, :data:`jaxloc.match.DEFAULT_CHUNK` rows, vs 8192 and vs 1024, the default
  before it), ``match_mutual_ratio_s`` (mutual + ratio tests on)
* ``pnp_s_per_query`` (``solve_pnp`` with the paper's 20k iterations / 12 px, default solver)
* ``structure_s_per_query`` = features + match + pnp
* ``match_prepare_s`` (once per map: filter, normalise, pad, upload), ``structure_map_points``,
  ``structure_map_points_filtered``, ``structure_pnp_t_err_m``, ``structure_pnp_r_err_deg``
"""

from __future__ import annotations

import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxloc.geometry import Camera
from jaxloc.match import filter_by_score, match_descriptors, prepare_map
from jaxloc.pnp import solve_pnp

CAMERA = Camera.create(300.0, 300.0, 299.5, 169.5, 600, 340)
SCORE_THRESHOLD = 0.7
NUM_KEYPOINTS = 1000
TRUE_FRACTION = 0.4


def _median_time(fn, repeats):
    out = fn()  # warm-up
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        runs.append(time.perf_counter() - t0)
    return statistics.median(runs), out


def _interleaved_medians(fns: dict, repeats: int) -> dict[str, float]:
    """Median seconds of each function, calls alternating so that load changes on a shared
    machine hit every variant alike (one warm-up call each first)."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    runs = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            runs[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in runs.items()}


@jax.jit
def _matmul_max_only(q, blocks, n_chunks):
    """Lower bound for any argmax matcher: the same chunked matmul + one max reduce."""
    def body(c, best):
        return jnp.maximum(best, jnp.max(q @ blocks[c].T, axis=1))
    return jax.lax.fori_loop(0, n_chunks, body, jnp.full((q.shape[0],), -3.0, jnp.float32))


def _unit(x):
    return (x / np.linalg.norm(x, axis=-1, keepdims=True)).astype(np.float32)


def synthetic_problem(num_points: int, seed: int = 0):
    """Map (descriptors, scores, xyz) and one query (uv, descriptors) with its true pose."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(seed)
    desc = _unit(rng.standard_normal((num_points, 128), dtype=np.float32))
    scores = rng.uniform(size=num_points).astype(np.float32)
    xyz = rng.uniform(-4, 4, (num_points, 3))
    T_world_cam = np.eye(4)
    T_world_cam[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
    T_world_cam[:3, 3] = rng.uniform(-1, 1, 3)
    n_true = int(TRUE_FRACTION * NUM_KEYPOINTS)
    kept = filter_by_score(scores, SCORE_THRESHOLD)
    true_idx = rng.choice(kept, n_true, replace=False)
    uv = rng.uniform([0, 0], [599, 339], (NUM_KEYPOINTS, 2))
    z = rng.uniform(1.0, 6.0, n_true)
    xyz_cam = np.stack([(uv[:n_true, 0] - 299.5) / 300 * z,
                        (uv[:n_true, 1] - 169.5) / 300 * z, z], 1)
    xyz[true_idx] = xyz_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    uv[:n_true] += rng.normal(scale=0.7, size=(n_true, 2))
    q_desc = _unit(rng.standard_normal((NUM_KEYPOINTS, 128), dtype=np.float32))
    q_desc[:n_true] = _unit(desc[true_idx] + 0.3 / np.sqrt(128)
                            * rng.standard_normal((n_true, 128), dtype=np.float32))
    return desc, scores, xyz, uv.astype(np.float32), q_desc, T_world_cam


def _query_image():
    import cv2
    from skimage import data
    rgb = cv2.resize(data.astronaut(), (600, 340), interpolation=cv2.INTER_AREA)
    return rgb.astype(np.float32) / 255


def run(quick: bool) -> dict[str, float]:
    import cv2
    repeats = 3 if quick else 7
    num_points = 100_000 if quick else 200_000
    out: dict[str, float] = {}

    rgb = _query_image()
    try:
        from jaxloc.features import get_extractor
        sift = get_extractor("sift")
        out["features_s_per_query"], kp = _median_time(
            lambda: sift.detect(rgb, NUM_KEYPOINTS), repeats)
        out["features_num_keypoints"] = float(len(kp.uv))
    except ImportError:  # the extractor is someone else's module; fall back to raw cv2
        out["features_s_per_query"] = float("nan")
    gray = cv2.cvtColor((rgb * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
    cv_sift = cv2.SIFT_create(nfeatures=NUM_KEYPOINTS)
    out["features_cv2_sift_s_per_query"], _ = _median_time(
        lambda: cv_sift.detectAndCompute(gray, None), repeats)
    if not np.isfinite(out["features_s_per_query"]):
        out["features_s_per_query"] = out["features_cv2_sift_s_per_query"]

    desc, scores, xyz, uv, q_desc, T_gt = synthetic_problem(num_points)
    t0 = time.perf_counter()
    mmap = jax.block_until_ready(prepare_map(desc, map_mask=scores >= SCORE_THRESHOLD))
    out["match_prepare_s"] = time.perf_counter() - t0
    out["structure_map_points"] = float(num_points)
    out["structure_map_points_filtered"] = float(mmap.num_points)
    t0 = time.perf_counter()
    match_descriptors(q_desc, mmap)
    out["match_compile_s"] = time.perf_counter() - t0
    idx, _, valid = match_descriptors(q_desc, mmap)

    q_pad = jnp.zeros((1024, 128), jnp.float32).at[:NUM_KEYPOINTS].set(q_desc)
    n_chunks = -(-int(mmap.num_points) // mmap.chunk)
    variants = {"match_s_per_query": lambda: match_descriptors(q_desc, mmap),
                "match_matmul_only_s": lambda: _matmul_max_only(q_pad, mmap.desc, n_chunks)}
    if not quick:  # the chunk-size choice and the optional tests, side by side in one run
        mmap_big = prepare_map(desc, chunk=8192, map_mask=scores >= SCORE_THRESHOLD)
        variants["match_chunk8192_s"] = lambda: match_descriptors(q_desc, mmap_big)
        mmap_1024 = prepare_map(desc, chunk=1024, map_mask=scores >= SCORE_THRESHOLD)
        variants["match_chunk1024_s"] = lambda: match_descriptors(q_desc, mmap_1024)
        variants["match_mutual_ratio_s"] = lambda: match_descriptors(q_desc, mmap, mutual=True,
                                                                     ratio=0.9)
    out.update(_interleaved_medians(variants, repeats))
    out["match_vs_matmul_ratio"] = out["match_s_per_query"] / out["match_matmul_only_s"]
    out["match_gflops"] = 2e-9 * 1024 * 128 * float(mmap.num_points) / out["match_s_per_query"]
    if not quick:
        for rows in (8192, 1024):
            out[f"match_chunk_default_vs_{rows}_speedup"] = (out[f"match_chunk{rows}_s"]
                                                             / out["match_s_per_query"])

    out["pnp_s_per_query"], res = _median_time(
        lambda: solve_pnp(uv[valid], xyz[idx[valid]], CAMERA), repeats)
    from scipy.spatial.transform import Rotation
    out["structure_pnp_t_err_m"] = float(np.linalg.norm(res.T_world_cam[:3, 3] - T_gt[:3, 3]))
    out["structure_pnp_r_err_deg"] = float(np.degrees(Rotation.from_matrix(
        T_gt[:3, :3].T @ res.T_world_cam[:3, :3]).magnitude()))
    out["structure_s_per_query"] = (out["features_s_per_query"] + out["match_s_per_query"]
                                    + out["pnp_s_per_query"])
    return out


if __name__ == "__main__":
    import json
    import sys
    print(json.dumps(run(quick="--quick" in sys.argv), indent=1))
