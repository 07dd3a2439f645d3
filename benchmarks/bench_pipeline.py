"""End-to-end localisation per query (features -> matching -> PnP -> render -> LM), after
compilation, on a synthetic scene: ``end_to_end_s_per_query`` with the per-stage split.

Full mode uses the default synthetic scene and its cached map (trained on first use, as the
main job does); quick mode a small scene (240x136, 48 references) with a briefly trained map,
so it fits in CI. Accuracy is reported too, since a fast wrong pose is no result.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import time
from pathlib import Path


def run(quick: bool) -> dict:
    from jaxloc.configs import get_preset
    from jaxloc.data import load_scene
    from jaxloc.eval import EvalConfig, cached_map, evaluate
    from jaxloc.features import get_extractor
    from jaxloc.train import train_map

    ex = get_extractor("sift")
    tmp = Path(tempfile.mkdtemp(prefix="jaxloc-bench-"))
    t0 = time.perf_counter()
    if quick:
        from jaxloc.data.synthetic import generate

        generate(tmp / "scene", seed=1, width=240, height=136, num_references=48,
                 num_queries=8, progress=False)
        scene = load_scene("replica", data_dir=tmp / "scene")
        nmap = train_map(scene, dataclasses.replace(get_preset("cpu"), steps=100),
                         tmp / "map", ex, progress=False)
    else:
        scene = load_scene("synthetic")
        nmap, _ = cached_map("synthetic", scene, ex)
    setup_s = time.perf_counter() - t0
    r = evaluate(scene, nmap, ex, tmp / "eval", EvalConfig(), progress=False,
                 max_queries=None if not quick else 8)
    out = {"end_to_end_s_per_query": r["s_per_query"],
           "pipeline_setup_s": setup_s,
           "pipeline_median_t_m": r["median_t_m"],
           "pipeline_pnp_median_t_m": r["pnp_median_t_m"],
           "pipeline_recall_5cm_5deg": r["recall_5cm_5deg"],
           "pipeline_num_queries": r["num_queries"]}
    for k, v in r["s_per_query_stages"].items():
        out[f"end_to_end_{k}_s"] = v
    st = r["s_per_query_stages"]
    out["structure_pipeline_s_per_query"] = st["features"] + st["matching"] + st["pnp"]
    return out


if __name__ == "__main__":
    import json
    import sys

    print(json.dumps(run("--quick" in sys.argv), indent=1))
    os._exit(0)
