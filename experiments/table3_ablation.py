"""Table 3 analogue (ablation) on one synthetic scene: without refinement, without the blank
depth mask, photometric (iNeRF-style) loss instead of warping, warping + Adam (the paper's
optimiser), and the full model (warping + Levenberg-Marquardt), with seconds per image.

    python experiments/table3_ablation.py [--seed 0] [--max-queries 20]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_out_argument, fmt_cm, fmt_deg, out_root, scene_and_map, write_result  # noqa: E402

RAW = {"check_consistency": False}  # the optimisers' own result, without the PnP-inlier gate
VARIANTS = (  # (label, EvalConfig overrides, RefineConfig overrides)
    ("w/o refinement (PnP only)", {"refine": False}, {}),
    ("w/o blank depth mask", RAW, {"depth_mask": False}),
    ("photometric loss (iNeRF-style, Adam 250)", RAW, {"solver": "photometric"}),
    ("warping + Adam 250 (paper's optimiser)", RAW, {"solver": "adam"}),
    ("warping + LM (jaxopt)", RAW, {"solver": "jaxopt_lm"}),
    ("warping + LM (optimistix)", RAW, {}),
    ("full: warping + LM + PnP-inlier consistency gate (default)", {}, {}),
)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-queries", type=int, default=20)
    add_out_argument(p, "runs/experiments/table3")
    args = p.parse_args(argv)
    out = out_root(args, "runs/experiments/table3")
    from jaxloc.eval import EvalConfig, evaluate
    from jaxloc.refine import RefineConfig

    from jaxloc.retrieval import load_or_build_index

    scene, ex, nmap, run = scene_and_map(seed=args.seed)
    index = load_or_build_index(run, nmap)  # the CLI's default retrieval
    rows = ["| variant | median t (cm) | median R (deg) | recall 5cm/5deg | s / image (refine stage) | s / image (all) |",
            "|---|---|---|---|---|---|"]
    for i, (label, ecfg, rcfg) in enumerate(VARIANTS):
        r = evaluate(scene, nmap, ex, out / f"v{i}", EvalConfig(**ecfg),
                     refine_config=RefineConfig(**rcfg), max_queries=args.max_queries,
                     retrieval_index=index)
        st = r["s_per_query_stages"]
        rows.append(f"| {label} | {fmt_cm(r['median_t_m'])} | {fmt_deg(r['median_r_deg'])} "
                    f"| {r['recall_5cm_5deg'] * 100:.1f} % | {st['render'] + st['refine']:.3f} "
                    f"| {r['s_per_query']:.3f} |")
    write_result("table3_ablation", f"Table 3 analogue: ablation on synthetic seed {args.seed} "
                 f"({args.max_queries} queries)", "\n".join(rows),
                 "\nPaper (RTX 3090): 5.56 s per image (full, Adam), 3.20 s without refinement, "
                 "47.7 s with the photometric loss.")


if __name__ == "__main__":
    main()
