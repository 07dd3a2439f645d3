"""TUM maps trained with and without ``--refine-ref-poses``, side by side.

For each map (``python -m jaxloc.train --dataset tum ... [--refine-ref-poses]``, then
``python -m jaxloc.eval --dataset tum --map RUN --out RUN/eval ...``): held-out PSNR at the
recorded poses (``psnr_holdout``) and at the held-out poses aligned to the references
(``psnr_holdout_aligned``; the aligned poses of the ``--refine-ref-poses`` run are used for
both maps, so the two rows render the same views), the eval's refined share kept and its median
errors against PnP's.

    python experiments/tum_ref_poses.py --base RUN_A --aligned RUN_B
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # this checkout's jaxloc

from common import add_out_argument, out_root, write_result  # noqa: E402

TUM_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum-fr1-rpy"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--base", required=True, help="run trained without --refine-ref-poses")
    p.add_argument("--aligned", required=True, help="run trained with --refine-ref-poses")
    p.add_argument("--data-dir", default=str(TUM_DIR))
    p.add_argument("--name", default="tum_ref_poses")
    add_out_argument(p, "runs/experiments/tum_ref_poses")
    args = p.parse_args(argv)
    out_root(args, "runs/experiments/tum_ref_poses")
    import numpy as np

    from jaxloc.configs import TrainConfig
    from jaxloc.data import load_scene
    from jaxloc.neural_map import load_map
    from jaxloc.ref_poses import REF_POSES_FILE
    from jaxloc.train import TRAIN_JSON, holdout_metrics, split_references

    scene = load_scene("tum", data_dir=args.data_dir)
    cfg = TrainConfig()
    _, ho_idx = split_references(len(scene.references), cfg.holdout_every)
    held = [scene.references[i] for i in ho_idx]
    with np.load(Path(args.aligned) / REF_POSES_FILE) as z:
        T_held = z["holdout"]
        summary = json.loads(z["summary"].tobytes())
    held_aligned = [dataclasses.replace(f, T_world_cam=T) for f, T in zip(held, T_held)]
    lines = ["| map | steps | psnr_holdout (dB, recorded poses) | psnr_holdout_aligned (dB) | "
             "depth err (cm) | refined kept | refined median cm / deg | PnP median cm / deg | "
             "queries |", "|---|---|---|---|---|---|---|---|---|"]
    for label, run in (("recorded poses", args.base), ("--refine-ref-poses", args.aligned)):
        run = Path(run)
        rep = json.loads((run / TRAIN_JSON).read_text())
        nmap = load_map(run)
        psnr, derr = holdout_metrics(nmap, held, cfg.holdout_pixels, cfg.seed)
        psnr_al, _ = holdout_metrics(nmap, held_aligned, cfg.holdout_pixels, cfg.seed)
        res = json.loads((run / "eval" / "results.json").read_text())
        qs = res["queries"]
        kept = sum(q["status"] == "refined" for q in qs)
        lines.append(f"| {label} | {rep['steps']} | {psnr:.2f} | {psnr_al:.2f} | {derr * 100:.1f} | "
                     f"{kept} / {len(qs)} | {res['median_t_m'] * 100:.2f} / "
                     f"{res['median_r_deg']:.2f} | {res['pnp_median_t_m'] * 100:.2f} / "
                     f"{res['pnp_median_r_deg']:.2f} | {res['num_queries']} |")
    notes = ("\n- the pose graph moved the training references by a median "
             f"{summary.get('move_m_median', float('nan')) * 100:.2f} cm / "
             f"{summary.get('rotate_deg_median', float('nan')):.2f} deg (max "
             f"{summary.get('move_m_max', float('nan')) * 100:.2f} cm / "
             f"{summary.get('rotate_deg_max', float('nan')):.2f} deg), from {summary['edges']} of "
             f"{summary['edges_tried']} neighbour alignments; the held-out frames by a median "
             f"{summary.get('holdout', {}).get('move_m_median', float('nan')) * 100:.2f} cm / "
             f"{summary.get('holdout', {}).get('rotate_deg_median', float('nan')):.2f} deg;\n"
             "- eval errors are against the recorded (motion-capture) query poses; a map built on "
             "moved references localises the queries in its own frame, so its errors include "
             "how far the pose graph moved the map as a whole.\n")
    write_result(args.name, "TUM fr1/rpy: maps on recorded vs aligned reference poses",
                 "\n".join(lines), notes)


if __name__ == "__main__":
    main()
