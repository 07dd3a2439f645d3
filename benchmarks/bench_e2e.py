"""End to end per 640x480 query on the real TUM recording and on the default synthetic scene,
after compilation, per stage; SIFT next to OpenCV's own; map points matched at the default S_t.

* ``end_to_end_s_per_query_vga`` (TUM fr1/rpy in ``../shared/data/tum-fr1-rpy``, its map from a
  short training, ``steps=200``, cached under the map cache as preset ``cpu-steps200``) and
  ``end_to_end_s_per_query_synthetic`` (the default scene and its cached map), each with
  ``..._<stage>_s`` for the stages of :data:`jaxloc.eval.STAGES` (their sum is the total) and
  the first query's time apart (``..._first_query_s``: compilation);
  at the default ``EvalConfig`` (S_t = 0, retrieval of :func:`jaxloc.retrieval.default_k`
  references);
* the same matching the whole map (``EvalConfig(retrieval_k=0)``, the behaviour before
  retrieval was the default), suffix ``_whole_map``; each query is localised by both
  configurations in turn, so a changing load falls on both alike;
* ``match_points_at_default_st``: map points the matching sees per query at the default
  ``EvalConfig`` (S_t, retrieval) on the synthetic scene (``..._vga`` on TUM);
  ``match_points_all`` (``..._vga``): all keypoint points, what the whole map matches;
* ``sift_opencv_s_vga``: ``cv2.SIFT_create().detectAndCompute`` on a TUM frame, and
  ``sift_ours_s_vga`` / ``sift_ours_octave0_s_vga``: :class:`SiftExtractor` ``detect`` (1024
  keypoints, oriented RootSIFT) with OpenCV's first octave and with ``first_octave=0``, and
  ``sift_ours_descriptor_octave2_s_vga`` with the coarser descriptors of
  ``descriptor_octave=2``, calls alternating so a changing load falls on all alike.

Quick mode: 10 timed queries per scene (full: 20; a few seconds each, and with 3 the
means moved by a third between runs); ``queries=N`` (``python -m benchmarks --only
e2e --e2e-queries N``) times N per scene (at most the scene's, after the first). Each
configuration also reports the median translation / rotation errors of its PnP and refined
poses (``..._pnp_median_t_m`` etc.) and the share of queries whose wide RANSAC was ambiguous,
so that the tight one's pose was weighed (``..._pnp_ambiguous``; the tight RANSAC runs beside
the wide one on every query).
"""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import numpy as np

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
TUM_DIR = SHARED / "data" / "tum-fr1-rpy"
TUM_STEPS = 200


def _median_times(fns: dict, repeats: int) -> dict:
    out = {k: [] for k in fns}
    for f in fns.values():
        f()  # warm
    for _ in range(repeats):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f()
            out[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in out.items()}


def sift_side_by_side(rgb: np.ndarray, repeats: int) -> dict:
    import cv2

    from jaxloc.features.sift import SiftConfig, SiftExtractor, to_gray_uint8

    opencv = cv2.SIFT_create()
    ours, ours0 = SiftExtractor(), SiftExtractor(SiftConfig(first_octave=0))
    ours_d2 = SiftExtractor(SiftConfig(descriptor_octave=2))
    gray = to_gray_uint8(rgb)
    t = _median_times({"opencv": lambda: opencv.detectAndCompute(gray, None),
                       "ours": lambda: ours.detect(rgb, 1024),
                       "ours0": lambda: ours0.detect(rgb, 1024),
                       "ours_d2": lambda: ours_d2.detect(rgb, 1024)}, repeats)
    return {"sift_opencv_s_vga": t["opencv"], "sift_ours_s_vga": t["ours"],
            "sift_ours_octave0_s_vga": t["ours0"],
            "sift_ours_descriptor_octave2_s_vga": t["ours_d2"],
            "sift_opencv_threads": cv2.getNumThreads(),
            "sift_ours_keypoints": int(len(ours.detect(rgb, 1024).uv)),
            "sift_ours_octave0_keypoints": int(len(ours0.detect(rgb, 1024).uv))}


def time_queries(locs: dict, queries) -> dict:
    """Per localiser (name -> Localiser): the first query apart (compilation), then the mean
    stage seconds, matched points and recall over the others, each query localised by every
    localiser in turn."""
    from jaxloc.eval import STAGES, _errors

    first, buckets = {}, {}
    for name, loc in locs.items():
        t0 = time.perf_counter()
        loc.localise(queries[0])
        first[name] = time.perf_counter() - t0
        loc.compile_matching()  # the other keypoint buckets, as the eval warm-up does
        buckets[name] = time.perf_counter() - t0 - first[name]
    stages = {name: {k: [] for k in STAGES} for name in locs}
    cand = {name: [] for name in locs}
    err = {name: {"": [], "pnp_": []} for name in locs}
    second = {name: [] for name in locs}
    ambiguous = _count_ambiguous()
    for f in queries[1:]:
        for name, loc in locs.items():
            ambiguous.clear()
            rec, T_pnp, T, times = loc.localise(f)
            second[name].append(any(ambiguous))
            for k in STAGES:
                stages[name][k].append(times.get(k, 0.0))
            cand[name].append(rec.get("num_candidates", 0))
            for T_est, kind in ((T, ""), (T_pnp, "pnp_")):
                e = _errors(f.T_world_cam, T_est)
                err[name][kind].append((np.inf, np.inf) if e[0] is None else e)
    out = {}
    for name in locs:
        r = {f"{k}_s": float(np.mean(v)) for k, v in stages[name].items()}
        r["s_per_query"] = float(sum(r[f"{k}_s"] for k in STAGES))
        r.update(first_query_s=first[name], compile_other_buckets_s=buckets[name],
                 match_points=float(np.mean(cand[name])),
                 num_timed_queries=len(queries) - 1,
                 retrieval_k=int(locs[name].retrieval_k),
                 pnp_ambiguous=float(np.mean(second[name])))
        for kind, e in err[name].items():
            t, deg = np.array(e).T
            r[f"{kind}recall_5cm_5deg"] = float(np.mean((t < 0.05) & (deg < 5.0)))
            r[f"{kind}median_t_m"], r[f"{kind}median_r_deg"] = (float(np.median(t)),
                                                               float(np.median(deg)))
        out[name] = r
    return out


def _count_ambiguous() -> list:
    """A list that gets one entry per :func:`jaxloc.pnp.solve_pnp` call, its
    ``PnPResult.ambiguous`` (the module's ``solve_pnp`` wrapped once per process; the
    :class:`jaxloc.eval.Localiser` looks it up on the module at each call)."""
    from jaxloc import pnp

    if not hasattr(pnp.solve_pnp, "calls"):
        inner = pnp.solve_pnp

        def counted(*args, **kwargs):
            res = inner(*args, **kwargs)
            counted.calls.append(bool(res.ambiguous))
            return res

        counted.calls = []
        pnp.solve_pnp = counted
    return pnp.solve_pnp.calls


def _scene_rows(tag: str, nmap, ex, index, queries) -> dict:
    from jaxloc.eval import EvalConfig, Localiser

    configs = {"": EvalConfig(), "_whole_map": EvalConfig(retrieval_k=0)}
    timed = time_queries({suffix: Localiser(nmap, ex, cfg, retrieval_index=index)
                          for suffix, cfg in configs.items()}, queries)
    out = {}
    for suffix, r in timed.items():
        out[f"end_to_end_s_per_query_{tag}{suffix}"] = r.pop("s_per_query")
        out.update({f"end_to_end_{tag}{suffix}_{k}": v for k, v in r.items()})
    return out


def tum_map(ex):
    """The TUM recording and its map from a short training, cached like the others."""
    from jaxloc.configs import get_preset
    from jaxloc.data import load_scene
    from jaxloc.eval import cached_map

    scene = load_scene("tum", data_dir=TUM_DIR)
    cfg = dataclasses.replace(get_preset("cpu"), steps=TUM_STEPS)
    nmap, run = cached_map("tum", scene, ex, 0, "sift", f"cpu-steps{TUM_STEPS}", config=cfg)
    return scene, nmap, run


def run(quick: bool, queries: int | None = None) -> dict:
    from jaxloc.data import load_scene
    from jaxloc.eval import cached_map
    from jaxloc.features import get_extractor
    from jaxloc.retrieval import load_or_build_index as _index

    n = (11 if quick else 21) if queries is None else int(queries) + 1  # + the first
    ex = get_extractor("sift")
    out = {}
    if TUM_DIR.is_dir():
        scene, nmap, run_dir = tum_map(ex)
        queries = list(scene.queries)[:n]
        out.update(sift_side_by_side(queries[0].rgb(), 5 if quick else 15))
        rows = _scene_rows("vga", nmap, ex, _index(run_dir, nmap), queries)
        out.update(rows)
        out["match_points_at_default_st_vga"] = rows["end_to_end_vga_match_points"]
        out["match_points_all_vga"] = rows["end_to_end_vga_whole_map_match_points"]
    scene = load_scene("synthetic")
    nmap, run_dir = cached_map("synthetic", scene, ex)
    rows = _scene_rows("synthetic", nmap, ex, _index(run_dir, nmap), list(scene.queries)[:n])
    out.update(rows)
    out["match_points_at_default_st"] = rows["end_to_end_synthetic_match_points"]
    out["match_points_all"] = rows["end_to_end_synthetic_whole_map_match_points"]
    return out


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run("--quick" in sys.argv), indent=1))  # python -m benchmarks: --e2e-queries
    os._exit(0)
