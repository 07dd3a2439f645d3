"""SIFT descriptor variants on the cached maps without retraining: localisation side by side.

    python -m benchmarks.compare_sift_descriptors [--queries 60] [--octaves 1,2] [--scenes tum,synthetic]

A map's matched points are its keypoint points, whose descriptors are the extractor's at the
point's source pixel in its source reference (``RUN/points.npz``: ``source``, ``uv_source``).
For each ``SiftConfig(descriptor_octave=o)`` the keypoint points are re-described there, the
retrieval index is rebuilt from those descriptors, and every query (described by the same
extractor) is localised by each variant in turn, so a changing load falls on all alike. The
field (geometry, features) is the cached map's for all variants: only matching and PnP see the
change (a retrained map would also feed the new descriptors to the adaptation module). Prints
per variant the re-described descriptors' agreement with the stored ones (the default must
reproduce them up to the int8 quantisation), recall at 5 cm / 5 deg of the final and the PnP
pose, median errors, mean PnP inliers, and the per-query paired differences against the first
variant. Reads the maps that ``python -m benchmarks --only e2e`` caches (TUM fr1/rpy at
``steps=200`` and the default synthetic scene); it trains none.
"""

from __future__ import annotations

import argparse

import numpy as np

from benchmarks.bench_e2e import TUM_DIR, TUM_STEPS


def _scene_and_run(which: str):
    from jaxloc.data import load_scene, map_cache_dir

    if which == "tum":
        scene = load_scene("tum", data_dir=TUM_DIR)
        return scene, map_cache_dir("tum", scene.name, 0, "sift", f"cpu-steps{TUM_STEPS}")
    scene = load_scene("synthetic")
    return scene, map_cache_dir("synthetic", scene.name, 0, "sift", "cpu")


def compare(which: str, octaves: list[int], n_queries: int) -> None:
    import jax.numpy as jnp

    from jaxloc.configs import get_preset
    from jaxloc.eval import EvalConfig, Localiser, _errors
    from jaxloc.features.sift import SiftConfig, SiftExtractor
    from jaxloc.neural_map import load_map
    from jaxloc.retrieval import index_from_map
    from jaxloc.train import load_references

    scene, run = _scene_and_run(which)
    if not (run / "points.npz").is_file():
        print(f"[{which}] no cached map at {run}: run python -m benchmarks --quick --only e2e")
        return
    nmap = load_map(run)
    refs = load_references(scene, get_preset("cpu"))
    with np.load(run / "points.npz") as z:
        source, uv_src, is_kp = z["source"], z["uv_source"], z["is_keypoint"]
    kp = np.flatnonzero(is_kp)
    stored = np.asarray(nmap.descriptors)
    locs = {}
    for o in octaves:
        ex = SiftExtractor(SiftConfig(descriptor_octave=o))
        d = np.zeros((len(kp), ex.dim), np.float32)
        for k in np.unique(source[kp]):
            sel = np.flatnonzero(source[kp] == k)
            d[sel] = ex.describe(refs.rgbs[k].astype(np.float32) / 255.0, uv_src[kp[sel]])
        dot = (d * stored).sum(1)
        print(f"[{which}] octave {o}: {len(kp)} keypoint points re-described; dot with the "
              f"stored descriptors median {np.median(dot):.5f}, min {dot.min():.5f}", flush=True)
        m = nmap.replace(descriptors=jnp.asarray(d))
        locs[o] = Localiser(m, ex, EvalConfig(), retrieval_index=index_from_map(m, source))
    queries = list(scene.queries)[:n_queries]
    keys = ("t", "r", "t_pnp", "r_pnp", "inliers")
    res = {o: {k: [] for k in keys} for o in locs}
    for f in queries:
        for o, loc in locs.items():
            rec, T_pnp, T, _ = loc.localise(f)
            (t, r), (tp, rp) = _errors(f.T_world_cam, T), _errors(f.T_world_cam, T_pnp)
            for k, v in zip(keys, (t, r, tp, rp, rec.get("inliers", 0))):
                res[o][k].append(np.inf if v is None else float(v))
    print(f"[{which}] {len(queries)} queries")
    first = octaves[0]
    for o, R in res.items():
        R = {k: np.asarray(v) for k, v in R.items()}
        rec = np.mean((R["t"] < 0.05) & (R["r"] < 5.0))
        rec_p = np.mean((R["t_pnp"] < 0.05) & (R["r_pnp"] < 5.0))
        line = (f"[{which}] octave {o}: recall {rec:.3f} (PnP {rec_p:.3f}), median "
                f"{100 * np.median(R['t']):.2f} cm {np.median(R['r']):.3f} deg (PnP "
                f"{100 * np.median(R['t_pnp']):.2f} cm {np.median(R['r_pnp']):.3f} deg), "
                f"inliers mean {R['inliers'].mean():.1f}")
        if o != first:
            a, b = np.asarray(res[first]["t_pnp"]), R["t_pnp"]
            ok = np.isfinite(a) & np.isfinite(b)
            ia, ib = np.asarray(res[first]["inliers"]), R["inliers"]
            line += (f"; against octave {first}: PnP error lower in {int((b[ok] < a[ok]).sum())}"
                     f" of {int(ok.sum())} queries, fewer inliers in {int((ib < ia).sum())}")
        print(line, flush=True)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m benchmarks.compare_sift_descriptors",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--queries", type=int, default=60)
    p.add_argument("--octaves", default="1,2", help="descriptor octaves, the first the baseline")
    p.add_argument("--scenes", default="tum,synthetic")
    args = p.parse_args(argv)
    for which in args.scenes.split(","):
        compare(which, [int(o) for o in args.octaves.split(",")], args.queries)


if __name__ == "__main__":
    main()
