"""How much of the TUM reprojection gap do the recorded poses explain? (issue #17, real data)

For every held-out frame and its two nearest reference frames (by camera centre), the held-out
frame's colour is compared with the reference's at the same surface points (the held-out
frame's sensor depth, a relative pose; no map, no exposure correction):

(a) relative pose from the motion-capture ground truth, interpolated at the colour timestamps;
(b) the same after one global time offset ``dt`` between the ground-truth and camera clocks
    (ground truth re-interpolated at ``t + dt``; ``dt`` grid-searched over +-50 ms by the
    median PSNR over reference-reference neighbour pairs only, so the held-out frames do not
    choose it);
(c) the relative pose aligned by direct RGB-D alignment (:mod:`jaxloc.rgbd_align`: photometric
    + depth residual, Levenberg-Marquardt, started at the ground truth).

(c) is what any map could agree to at best if the poses were right; the rest of the gap is
exposure, blur, rolling shutter and depth.

    python experiments/tum_pose_alignment.py [--data-dir D] [--max-queries N]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # this checkout's jaxloc

from common import add_out_argument, out_root, write_result  # noqa: E402

TUM_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum-fr1-rpy"
DT_GRID_MS = tuple(range(-50, 51, 5))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", default=str(TUM_DIR))
    p.add_argument("--split", default="alternate")
    p.add_argument("--max-queries", type=int, default=0, help="0 = all")
    p.add_argument("--name", default="tum_pose_alignment", help="results file name")
    add_out_argument(p, "runs/experiments/tum_pose_alignment")
    args = p.parse_args(argv)
    out_root(args, "runs/experiments/tum_pose_alignment")
    import numpy as np

    from jaxloc import rgbd_align as ra
    from jaxloc.data import load_scene
    from jaxloc.geometry import pose_error
    import time_offset as to  # experiments/, beside this script

    scene = load_scene("tum", data_dir=args.data_dir, split=args.split)
    refs, queries = list(scene.references), list(scene.queries)
    if args.max_queries:
        queries = queries[:args.max_queries]
    cam = refs[0].camera
    img = {f.name: (f.rgb(), f.depth()) for f in refs + queries}
    gt = to.read_scene_groundtruth(scene.root)
    stamps = {f.name: to.frame_stamp(f.name) for f in refs + queries}

    # (b) the offset, chosen on reference-reference neighbour pairs only
    ref_pairs = to.neighbour_pairs([f.T_world_cam for f in refs])
    dt_scores = {}
    for dt_ms in DT_GRID_MS:
        dt_scores[dt_ms] = to.pairs_median_psnr(
            [(img[refs[i].name], img[refs[j].name], stamps[refs[i].name], stamps[refs[j].name])
             for i, j in ref_pairs], gt, dt_ms / 1000.0, cam)
    dt_best = max(dt_scores, key=dt_scores.get)
    print("dt scores", dt_scores, "best", dt_best, flush=True)

    rows = []
    centres = np.array([np.asarray(r.T_world_cam)[:3, 3] for r in refs])
    for qi, q in enumerate(queries):
        near = np.argsort(np.linalg.norm(centres - np.asarray(q.T_world_cam)[:3, 3], axis=1))[:2]
        for k in near:
            r = refs[k]
            (rgb_q, d_q), (rgb_r, d_r) = img[q.name], img[r.name]
            T_rq = ra.relative_pose(q.T_world_cam, r.T_world_cam)
            psnr_a = ra.reprojection_psnr(rgb_q, d_q, rgb_r, cam, T_rq)
            psnr_ae = ra.reprojection_psnr(rgb_q, d_q, rgb_r, cam, T_rq, fit_exposure=True)
            T_wq = to.pose_at(gt, stamps[q.name] + dt_best / 1000.0)
            T_wr = to.pose_at(gt, stamps[r.name] + dt_best / 1000.0)
            psnr_b = None if T_wq is None or T_wr is None else \
                ra.reprojection_psnr(rgb_q, d_q, rgb_r, cam, ra.relative_pose(T_wq, T_wr))
            al = ra.align_pair(rgb_q, d_q, rgb_r, d_r, cam, T_rq)
            psnr_c = ra.reprojection_psnr(rgb_q, d_q, rgb_r, cam, al.T_b_a) if al.ok else None
            psnr_ce = ra.reprojection_psnr(rgb_q, d_q, rgb_r, cam, al.T_b_a, fit_exposure=True) \
                if al.ok else None
            dt_, dr_ = pose_error(T_rq, al.T_b_a)
            rows.append(dict(q=Path(q.name).stem, r=Path(r.name).stem, a=psnr_a, b=psnr_b,
                             c=psnr_c, ae=psnr_ae, ce=psnr_ce, ok=al.ok, corr_cm=float(dt_) * 100, corr_deg=float(dr_),
                             gap_ms=(stamps[r.name] - stamps[q.name]) * 1000))
            print(qi, rows[-1], flush=True)

    def med(key, rs):
        v = [x[key] for x in rs if x[key] is not None]
        return float(np.median(v)) if v else float("nan")

    def best_of_two(key):
        by_q = {}
        for x in rows:
            if x[key] is not None:
                by_q[x["q"]] = max(by_q.get(x["q"], -np.inf), x[key])
        return float(np.median(list(by_q.values()))) if by_q else float("nan")

    lines = ["| poses | median PSNR over pairs (dB) | median best of two per query (dB) | "
             "pairs at >= 24 dB |", "|---|---|---|---|"]
    for key, label in (("a", "(a) ground truth"),
                       ("b", f"(b) ground truth at t {dt_best:+d} ms"),
                       ("c", "(c) direct RGB-D alignment"),
                       ("ae", "(a) + per-pair gain and bias fitted"),
                       ("ce", "(c) + per-pair gain and bias fitted")):
        n24 = sum(x[key] is not None and x[key] >= 24 for x in rows)
        lines.append(f"| {label} | {med(key, rows):.1f} | {best_of_two(key):.1f} | "
                     f"{n24} / {len(rows)} |")
    per = ["", "Per pair (held-out frame, reference): PSNR (a) / (b) / (c), and the correction "
           "that (c) applied to the ground-truth relative pose.", "",
           "| held-out | reference | time apart (ms) | (a) | (b) | (c) | correction cm / deg |",
           "|---|---|---|---|---|---|---|"]

    def f(x):
        return "-" if x is None else f"{x:.1f}"

    for x in rows:
        per.append(f"| {x['q']} | {x['r']} | {x['gap_ms']:+.0f} | {f(x['a'])} | {f(x['b'])} | "
                   f"{f(x['c'])} | {x['corr_cm']:.2f} / {x['corr_deg']:.2f} |")
    dt_line = ", ".join(f"{k:+d}: {v:.2f}" for k, v in dt_scores.items())
    notes = "\n".join([
        "", f"- time offset search (median PSNR of {len(ref_pairs)} reference-reference "
        f"neighbour pairs per offset, ms: dB): {dt_line}; chosen {dt_best:+d} ms;",
        f"- (c) converged on {sum(x['ok'] for x in rows)} of {len(rows)} pairs; median "
        f"correction {np.median([x['corr_cm'] for x in rows]):.2f} cm / "
        f"{np.median([x['corr_deg'] for x in rows]):.2f} deg.",
    ] + per)
    write_result(args.name, f"TUM fr1/rpy: reprojection agreement under three pose sources "
                 f"({len(queries)} held-out frames x 2 nearest references, split {args.split})",
                 "\n".join(lines), notes)


if __name__ == "__main__":
    main()
