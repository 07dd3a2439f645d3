"""Score-threshold study (the paper's score figure): matching time and recall at (5 cm, 5 deg)
against the learned-score threshold S_t, on one synthetic scene.

    python experiments/score_threshold.py [--seed 0] [--thresholds 0 0.3 0.5 0.7 0.9]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_out_argument, fmt_cm, out_root, scene_and_map, write_result  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.0, 0.3, 0.5, 0.7, 0.8, 0.9])
    p.add_argument("--max-queries", type=int, default=30)
    add_out_argument(p, "runs/experiments/score")
    args = p.parse_args(argv)
    out = out_root(args, "runs/experiments/score")
    import numpy as np

    from jaxloc.eval import EvalConfig, evaluate

    from jaxloc.retrieval import load_or_build_index

    scene, ex, nmap, run = scene_and_map(seed=args.seed)
    index = load_or_build_index(run, nmap)  # the CLI's default retrieval
    scores = np.asarray(nmap.scores)
    is_kp = np.asarray(nmap.is_keypoint)
    rows = ["| S_t | keypoint points matched | matching s / query | PnP recall 5cm/5deg | refined recall 5cm/5deg | refined median t (cm) |",
            "|---|---|---|---|---|---|"]
    for st in args.thresholds:
        kept = int(((scores >= st) & is_kp).sum())
        if kept < 4:
            rows.append(f"| {st:.2f} | {kept} | - | - | - | - |")
            continue
        r = evaluate(scene, nmap, ex, out / f"st{st:.2f}", EvalConfig(score_threshold=st),
                     max_queries=args.max_queries, retrieval_index=index)
        rows.append(f"| {st:.2f} | {kept} ({kept / is_kp.sum() * 100:.1f} %) | {r['s_per_query_stages']['matching']:.3f} "
                    f"| {r['pnp_recall_5cm_5deg'] * 100:.1f} % | {r['recall_5cm_5deg'] * 100:.1f} % "
                    f"| {fmt_cm(r['median_t_m'])} |")
    write_result("score_threshold", f"Score threshold S_t: matching time and recall (synthetic seed {args.seed})",
                 "\n".join(rows))


if __name__ == "__main__":
    main()
