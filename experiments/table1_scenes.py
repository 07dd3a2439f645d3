"""Table 1 analogue: median errors per scene over several synthetic scenes (seeds).

    python experiments/table1_scenes.py [--seeds 0 1 2] [--max-queries N]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_out_argument, fmt_cm, fmt_deg, out_root, scene_and_map, write_result  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--max-queries", type=int, default=None)
    add_out_argument(p, "runs/experiments/table1")
    args = p.parse_args(argv)
    out = out_root(args, "runs/experiments/table1")
    from jaxloc.eval import EvalConfig, evaluate

    rows = ["| scene | PnP only (cm / deg) | refined (cm / deg) | recall 5cm/5deg | s / query | PSNR held-out (dB) |",
            "|---|---|---|---|---|---|"]
    import json

    from jaxloc.retrieval import load_or_build_index

    for seed in args.seeds:
        scene, ex, nmap, run = scene_and_map(seed=seed)
        r = evaluate(scene, nmap, ex, out / f"seed{seed}", EvalConfig(),
                     max_queries=args.max_queries,
                     retrieval_index=load_or_build_index(run, nmap))  # as the CLI
        psnr = json.loads((run / "train.json").read_text())["psnr_holdout"]
        rows.append(f"| synthetic seed {seed} | {fmt_cm(r['pnp_median_t_m'])} / {fmt_deg(r['pnp_median_r_deg'])} "
                    f"| {fmt_cm(r['median_t_m'])} / {fmt_deg(r['median_r_deg'])} "
                    f"| {r['recall_5cm_5deg'] * 100:.1f} % | {r['s_per_query']:.3f} | {psnr:.2f} |")
    write_result("table1_scenes", "Table 1 analogue: median pose errors per synthetic scene",
                 "\n".join(rows),
                 "\nPaper (Replica, RTX 3090): 0.5-2.2 cm / 0.23-0.92 deg median.")


if __name__ == "__main__":
    main()
