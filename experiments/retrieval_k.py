"""How many references to retrieve: PnP and refined recall and matching time against the rule
that picks a query's references, on every query of one scene (one process per scene).

A rule is ``k_max`` (most references), ``k_min`` (fewest) and ``fraction``: keep the top
``k_max`` references whose bag-of-words similarity is at least ``fraction`` times the best
one's, and at least ``k_min`` of them (``fraction`` 0: a fixed k = k_max). Each query's
features are detected once; every rule matches, solves PnP and refines from them (a refined
pose is reused where a rule's PnP pose is bit-identical to an earlier rule's).

    python experiments/retrieval_k.py --dataset synthetic [--rules 10 20 30 60 10:30:0.7]
    python experiments/retrieval_k.py --dataset tum --data-dir ../shared/data/tum-fr1-rpy \\
        --map /root/.cache/jaxloc/maps/tum-tum-fr1-rpy-seed0-sift-cpu-steps200
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def parse_rule(text: str) -> tuple[int, int, float]:
    """``K`` (fixed k) or ``KMIN:KMAX:FRACTION``."""
    parts = text.split(":")
    if len(parts) == 1:
        return int(parts[0]), int(parts[0]), 0.0
    return int(parts[0]), int(parts[1]), float(parts[2])


def pick_refs(sim: np.ndarray, k_min: int, k_max: int, fraction: float) -> np.ndarray:
    order = np.argsort(-sim, kind="stable")[:k_max]
    n = max(min(k_min, len(order)), int(np.sum(sim[order] >= fraction * sim[order[0]])))
    return order[:n]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default="synthetic")
    p.add_argument("--data-dir", default=None)
    p.add_argument("--map", default=None, help="run folder of a trained map (default: cached)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rules", nargs="+", default=["5", "10", "15", "20", "30", "60"])
    p.add_argument("--max-queries", type=int, default=None)
    p.add_argument("--out", default=None, help="JSON of the per-query records")
    args = p.parse_args(argv)

    import dataclasses

    from jaxloc import match, retrieval
    from jaxloc.data import load_scene
    from jaxloc.eval import EvalConfig, Localiser, _errors, cached_map
    from jaxloc.features import get_extractor
    from jaxloc.neural_map import load_map

    scene = load_scene(args.dataset, data_dir=args.data_dir, seed=args.seed)
    ex = get_extractor("sift", None)
    if args.map:
        run, nmap = Path(args.map), load_map(Path(args.map))
    else:
        nmap, run = cached_map(args.dataset, scene, ex, args.seed, "sift", "cpu")
    index = retrieval.load_index(run)
    rules = [parse_rule(r) for r in args.rules]
    k_top = max(r[1] for r in rules)
    loc = Localiser(nmap, ex, EvalConfig(retrieval_k=min(k_top, index.num_refs)),
                    retrieval_index=index)
    per_ref = np.sort([len(r) for r in loc._ref_rows])[::-1]
    queries = list(scene.queries)[:args.max_queries]
    print(f"{scene.name}: {len(queries)} queries, {index.num_refs} references, "
          f"{len(loc.keep)} matchable points", flush=True)

    rule = {"k": rules[0]}

    def candidates(query_desc):  # Localiser._candidates with the rule under test
        sim = retrieval._scores(index, query_desc)[1]
        refs = pick_refs(sim, *rule["k"])
        rule["n_refs"] = len(refs)
        rows = np.sort(np.concatenate([loc._ref_rows[r] for r in refs]))
        return match.select_rows(loc.match_map, rows,
                                 min_rows=int(per_ref[:rule["k"][1]].sum()))

    loc._candidates = candidates
    for k in rules:  # compile every rule's shapes apart from the timed pass
        rule["k"] = k
        loc.localise(queries[0])
    loc.compile_matching()
    refined_cache: dict = {}
    records = {r: [] for r in args.rules}
    for i, f in enumerate(queries):
        q0 = loc._detect(f)
        for name, k in zip(args.rules, rules):
            rule["k"] = k
            q = dataclasses.replace(q0, record=dict(q0.record), times=dict(q0.times))
            rule["n_refs"] = None
            if q.result is None:
                loc._match_all([q])
                loc._solve_pnp(q)
            if q.result is None:
                key = (i, q.T_pnp.tobytes())
                if key not in refined_cache:
                    loc._refine_all([q])
                    refined_cache[key] = q.result
                q.result = refined_cache[key]
            rec, T_pnp, T_ref, times = q.result
            tp, rp = _errors(f.T_world_cam, T_pnp)
            tr, rr = _errors(f.T_world_cam, T_ref)
            records[name].append({"name": f.name, "num_candidates": q.record.get("num_candidates"),
                                  "matching_s": q.times.get("matching"),
                                  "num_refs": rule.get("n_refs"),
                                  "inliers": q.record.get("inliers"),
                                  "pnp_ok": tp is not None and tp < 0.05 and rp < 5.0,
                                  "ref_ok": tr is not None and tr < 0.05 and rr < 5.0,
                                  "t_err_m": tr, "r_err_deg": rr, "pnp_t_err_m": tp})
        print(f"query {i + 1}/{len(queries)}", end="\r", flush=True)
    print()
    import os
    print(f"load average {os.getloadavg()}")
    print("| rule (k_min:k_max:fraction) | references / query | candidates / query | "
          "matching s / query | PnP recall 5cm/5deg | refined recall 5cm/5deg | "
          "refined median t cm |")
    print("|---|---|---|---|---|---|---|")
    for name, k in zip(args.rules, rules):
        rs = records[name]
        t = [r["t_err_m"] for r in rs if r["t_err_m"] is not None]
        print(f"| {name} | {np.mean([r['num_refs'] or 0 for r in rs]):.1f} | {np.mean([r['num_candidates'] or 0 for r in rs]):.0f} | "
              f"{np.mean([r['matching_s'] or 0 for r in rs]):.4f} | "
              f"{100 * np.mean([r['pnp_ok'] for r in rs]):.1f} % | "
              f"{100 * np.mean([r['ref_ok'] for r in rs]):.1f} % | "
              f"{100 * np.median(t) if t else float('nan'):.2f} |")
    if args.out:
        Path(args.out).write_text(json.dumps(records, indent=1))


if __name__ == "__main__":
    main()
