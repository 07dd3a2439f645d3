"""Query-side SIFT detection from OpenCV's first octave (-1, the default) or from the image
halved (``first_octave=0``) against the same map, on every query.

    python -m benchmarks.compare_sift_octave [--scene tum|synthetic]

The map's descriptors are the same either way (``describe`` at a fixed size), so one cached
map serves both (TUM: ``bench_e2e.tum_map``; the default synthetic scene's). Each query is
localised by both in turn; prints per variant the recall (5 cm / 5 deg and 2 cm / 2 deg) and
median error of the returned and the PnP poses, the share of refined poses kept, the median
PnP inliers and the mean seconds per query (all stages) and of the features stage.
"""

from __future__ import annotations

import argparse

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", choices=("tum", "synthetic"), default="tum")
    args = p.parse_args(argv)

    from benchmarks import bench_e2e
    from jaxloc.eval import STAGES, EvalConfig, Localiser, _errors, cached_map
    from jaxloc.features import get_extractor
    from jaxloc.features.sift import SiftConfig, SiftExtractor
    from jaxloc.retrieval import load_or_build_index

    ex = get_extractor("sift")
    if args.scene == "tum":
        scene, nmap, run_dir = bench_e2e.tum_map(ex)
    else:
        from jaxloc.data import load_scene

        scene = load_scene("synthetic")
        nmap, run_dir = cached_map("synthetic", scene, ex)
    index = load_or_build_index(run_dir, nmap)
    locs = {o: Localiser(nmap, SiftExtractor(SiftConfig(first_octave=o)), EvalConfig(),
                         retrieval_index=index) for o in (-1, 0)}
    queries = list(scene.queries)
    for loc in locs.values():
        loc.compile_matching()
        loc.localise(queries[0])
    res = {o: {k: [] for k in ("t", "r", "tp", "rp", "s", "feat", "kept", "inl")} for o in locs}
    for f in queries:
        for o, loc in locs.items():
            rec, T_pnp, T, times = loc.localise(f)
            for (kt, kr), T_est in ((("t", "r"), T), (("tp", "rp"), T_pnp)):
                t, r = _errors(f.T_world_cam, T_est) if T_est is not None else (None, None)
                res[o][kt].append(np.inf if t is None else t)
                res[o][kr].append(np.inf if t is None else r)
            res[o]["s"].append(sum(times.get(k, 0.0) for k in STAGES))
            res[o]["feat"].append(times.get("features", 0.0))
            res[o]["kept"].append(rec.get("status") == "refined")
            res[o]["inl"].append(rec.get("inliers", 0))
    for o, r in res.items():
        t, d, tp, dp = (np.array(r[k]) for k in ("t", "r", "tp", "rp"))
        print(f"first_octave={o}: {len(t)} queries; recall 5cm/5deg "
              f"{np.mean((t < .05) & (d < 5)) * 100:.1f} %, 2cm/2deg "
              f"{np.mean((t < .02) & (d < 2)) * 100:.1f} %, median {np.median(t) * 100:.2f} cm "
              f"{np.median(d):.3f} deg; PnP median {np.median(tp) * 100:.2f} cm "
              f"{np.median(dp):.3f} deg; refined kept {np.mean(r['kept']) * 100:.0f} %; "
              f"inliers {np.median(r['inl']):.0f}; s / query {np.mean(r['s']):.3f}, "
              f"features {np.mean(r['feat']):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
