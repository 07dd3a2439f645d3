"""When is the tight second PnP-RANSAC needed? (issue 18: "one RANSAC where one is enough")

On every query of the default synthetic scene and of the TUM fr1/rpy recording (its cached
200-step map), the features are detected and matched once (the default ``EvalConfig``:
retrieval on, S_t = 0), then PnP is solved from the same matches by three variants in turn:

* ``default``: the wide (12 px) RANSAC and, beside it on another thread, the tight (4 px)
  one, whose pose is weighed only when the first is ambiguous
  (:data:`jaxloc.pnp.DEFAULT_TIGHT_BELOW_CORE_FRACTION` of its inliers within the 2 px polish
  core);
* ``wide only``: the paper's single 12 px RANSAC;
* ``tight only``: a single RANSAC at 4 px (inliers and polish core at 4 and 2 px).

The table gives the RANSACs whose pose is weighed per query (1, or 2 where the first is
ambiguous: what a run that starts the tight RANSAC only then would run), PnP seconds per
query (wall, variants interleaved), recall and median error against the ground truth; the
notes give the core fraction (inliers within 2 px over inliers within 12 px, at the wide-only
pose) of the queries the second RANSAC rescued and of the others: a rule on it could only skip
the second RANSAC where these distributions do not overlap.

    python experiments/second_ransac.py [--data-dir ../shared/data/tum-fr1-rpy] [--max-queries N]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import add_out_argument, out_root, write_result  # noqa: E402

VARIANTS = ("default", "wide only", "tight only")


def _variant_kwargs(cfg) -> dict:
    wide = dict(iterations=cfg.ransac_iterations, threshold_px=cfg.ransac_threshold_px)
    tight = float(cfg.ransac_tight_threshold_px)
    return {"default": dict(wide, tight_threshold_px=tight),
            "wide only": dict(wide, tight_threshold_px=None),
            "tight only": dict(iterations=cfg.ransac_iterations, threshold_px=tight,
                               polish_threshold_px=cfg.ransac_threshold_px / 6.0,
                               tight_threshold_px=None)}


def run_scene(scene, nmap, run_dir, max_queries) -> list[dict]:
    from jaxloc import pnp
    from jaxloc.eval import EvalConfig, Localiser, _errors
    from jaxloc.features import get_extractor
    from jaxloc.retrieval import load_or_build_index

    loc = Localiser(nmap, get_extractor("sift"), EvalConfig(),
                    retrieval_index=load_or_build_index(run_dir, nmap))
    kwargs = _variant_kwargs(loc.config)
    rows = []
    for f in list(scene.queries)[:max_queries]:
        uv_m, xyz_m = loc.matches(f)
        row = {"name": f.name}
        for name in VARIANTS:
            t0 = time.perf_counter()
            res = pnp.solve_pnp(uv_m, xyz_m, f.camera, **kwargs[name])
            seconds = time.perf_counter() - t0
            t, r = _errors(f.T_world_cam, res.T_world_cam) if res.ok else (None, None)
            row[name] = {"t": np.inf if t is None else t, "r": np.inf if r is None else r,
                         "s": seconds, "ransacs": 1 + int(res.ambiguous)}
            if name == "wide only" and res.ok:
                err, _ = pnp.reprojection_errors(np.linalg.inv(res.T_world_cam), uv_m, xyz_m,
                                                 f.camera.K())
                wide = loc.config.ransac_threshold_px
                row["core_fraction"] = float((err < wide / 6).sum() / max(1, (err < wide).sum()))
        rows.append(row)
        print(row, flush=True)
    return rows


def summarise(label: str, rows: list[dict]) -> tuple[str, str]:
    lines = []
    for name in VARIANTS:
        t = np.array([r[name]["t"] for r in rows])
        d = np.array([r[name]["r"] for r in rows])
        lines.append(f"| {label} | {name} | {np.mean([r[name]['ransacs'] for r in rows]):.2f} | "
                     f"{np.mean([r[name]['s'] for r in rows]):.3f} | "
                     f"{np.mean((t < 0.05) & (d < 5)) * 100:.1f} % | "
                     f"{np.mean((t < 0.02) & (d < 2)) * 100:.1f} % | "
                     f"{np.median(t) * 100:.2f} / {np.median(d):.2f} |")
    # rescued: the wide-only pose is more than twice as far off as the default's, and > 1 cm
    rescued = [r for r in rows if r["wide only"]["t"] > max(2 * r["default"]["t"], 0.01)]
    others = [r for r in rows if r not in rescued and "core_fraction" in r]
    cf = lambda rs: ", ".join(f"{r['core_fraction']:.2f}" for r in  # noqa: E731
                              sorted(rs, key=lambda r: r["core_fraction"]))
    low = [r for r in others if r["core_fraction"] < max((r2["core_fraction"] for r2 in rescued),
                                                          default=0.0)]
    note = (f"- {label}: the second RANSAC was weighed on "
            f"{sum(r['default']['ransacs'] > 1 for r in rows)} "
            f"of {len(rows)} queries and rescued {len(rescued)} (wide-only error -> default: "
            + ", ".join(f"{r['wide only']['t'] * 100:.1f} -> {r['default']['t'] * 100:.1f} cm"
                        for r in rescued)
            + f"); core fractions of the rescued: {cf(rescued) or '-'}; "
            f"{len(low)} of the other {len(others)} queries have a core fraction below the "
            f"largest rescued one (a threshold that keeps every rescue runs the second RANSAC "
            f"on them too)")
    return "\n".join(lines), note


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", default=None, help="TUM fr1/rpy (default: ../shared/data/...)")
    p.add_argument("--max-queries", type=int, default=None)
    add_out_argument(p, "runs/experiments/second_ransac")
    args = p.parse_args(argv)
    import json

    from benchmarks import bench_e2e
    from jaxloc.data import load_scene
    from jaxloc.eval import cached_map
    from jaxloc.features import get_extractor

    out = out_root(args, "runs/experiments/second_ransac")
    out.mkdir(parents=True, exist_ok=True)
    tables, notes = [], []
    scene = load_scene("synthetic")
    nmap, run_dir = cached_map("synthetic", scene, get_extractor("sift"))
    scenes = [("synthetic", scene, nmap, run_dir)]
    if args.data_dir is not None:
        bench_e2e.TUM_DIR = Path(args.data_dir)
    if bench_e2e.TUM_DIR.is_dir():
        scenes.append(("TUM fr1/rpy", *bench_e2e.tum_map(get_extractor("sift"))))
    for label, scene, nmap, run_dir in scenes:
        rows = run_scene(scene, nmap, run_dir, args.max_queries)
        (out / f"{label.split()[0].lower()}.json").write_text(json.dumps(rows, default=float))
        table, note = summarise(label, rows)
        tables.append(table)
        notes.append(note)
    header = ("| scene | PnP | RANSACs weighed / query | PnP s / query | recall 5 cm, 5° "
              "| recall 2 cm, 2° | median cm / deg |\n|---|---|---|---|---|---|---|\n")
    write_result("second_ransac", "PnP: the tight second RANSAC against one RANSAC (every query)",
                 header + "\n".join(tables), "\n".join(notes))


if __name__ == "__main__":
    main()
