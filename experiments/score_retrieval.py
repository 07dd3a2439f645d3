"""Matching that scales with the map: matched points, matching time and PnP recall against the
score threshold S_t and against the number k of retrieved references (bag of words,
:mod:`jaxloc.retrieval`), on one synthetic scene. PnP only (no refinement): the two knobs
only change which map points the matching sees, and the PnP pose is what they can cost.

    python experiments/score_retrieval.py [--seed 0] [--max-queries 30]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_out_argument, out_root, scene_and_map, write_result  # noqa: E402


def run_config(loc, queries, errors):
    """(mean candidates, mean matching s, per-query records, PnP recall 5 cm / 5 deg)."""
    import numpy as np

    cand, t_match, records, ok = [], [], [], []
    for f in queries:
        rec, T_pnp, _, times = loc.localise(f)
        cand.append(rec.get("num_candidates", 0))
        t_match.append(times["matching"])
        t, r = errors(f.T_world_cam, T_pnp)
        ok.append(t is not None and t < 0.05 and r < 5.0)
        records.append({**rec, "t_err_m": t, "r_err_deg": r, "stage_seconds": times})
    return np.mean(cand), np.mean(t_match), records, np.mean(ok)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--thresholds", type=float, nargs="+", default=[0.0, 0.3, 0.7])
    p.add_argument("--ks", type=int, nargs="+", default=[2, 5, 10, 20])
    p.add_argument("--combined-ks", type=int, nargs="*", default=[],
                   help="k crossed with every S_t > 0")
    p.add_argument("--max-queries", type=int, default=30)
    add_out_argument(p, "runs/experiments/score_retrieval")
    args = p.parse_args(argv)
    out = out_root(args, "runs/experiments/score_retrieval")
    out.mkdir(parents=True, exist_ok=True)
    from jaxloc.io import atomic_write_json
    from jaxloc.eval import EvalConfig, Localiser, _errors
    from jaxloc.retrieval import INDEX_FILE, index_for_run, load_index

    scene, ex, nmap, run = scene_and_map(seed=args.seed)
    t0 = time.perf_counter()
    index = load_index(run) if (run / INDEX_FILE).is_file() else index_for_run(run, nmap)
    t_index = time.perf_counter() - t0
    queries = list(scene.queries)[:args.max_queries]
    configs = [(st, 0) for st in args.thresholds] + [(0.0, k) for k in args.ks]
    configs += [(st, k) for st in args.thresholds[1:] for k in args.combined_ks]
    rows = ["| S_t | retrieved references k | map points matched / query | fewer than all | "
            "matching s / query | PnP recall 5cm/5deg |",
            "|---|---|---|---|---|---|"]
    base = None
    for st, k in configs:
        loc = Localiser(nmap, ex, EvalConfig(score_threshold=st, retrieval_k=k, refine=False),
                        retrieval_index=index)
        loc.localise(queries[0])  # compile apart
        cand, tm, records, rec = run_config(loc, queries, _errors)
        atomic_write_json(out / f"st{st:.2f}_k{k}.json", records)
        base = cand if base is None else base
        rows.append(f"| {st:.2f} | {k or 'off'} | {cand:.0f} | {base / cand:.1f}x | {tm:.4f} "
                    f"| {rec * 100:.1f} % |")
        print(rows[-1], flush=True)
    notes = (f"\n{len(queries)} queries, {index.num_refs} references, {len(index.words)} words; "
             f"retrieval index built in {t_index:.1f} s (or read from the run). Matching time "
             "includes the retrieval (word assignment, ranking, preparing the candidate map).\n")
    write_result("score_retrieval",
                 f"Score threshold and retrieval: matched points, matching time and PnP recall "
                 f"(synthetic seed {args.seed})", "\n".join(rows), notes)


if __name__ == "__main__":
    main()
