"""The pose covariance as an error bar (issue 17), with and without the map's own error.

For the TUM fr1/rpy recording and the default synthetic scene, ``python -m jaxloc.eval``'s
pipeline (:func:`jaxloc.eval.evaluate` with the map's held-out references, which calibrate the
floor of :mod:`jaxloc.pose_floor`) localises the queries once; from its records, four
covariances per query are scored: PnP's at the PnP pose and the returned pose's (the
refinement's where it was kept, else PnP's: what eval reports), each as measured and with the
map's floor added. Scores: Spearman rank correlation of the predicted camera-centre std with
the actual error, and the share of queries whose truth lies in the 95 % ellipsoid (6 dof).

    python experiments/covariance.py [--tum-map RUN] [--synthetic-map RUN] [--max-queries N]

Without ``--tum-map`` / ``--synthetic-map`` the cached map of each scene is used (trained on
first use: :func:`jaxloc.eval.cached_map`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_out_argument, out_root, write_result  # noqa: E402

TUM_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum-fr1-rpy"


def _localise(dataset, data_dir, map_dir, out, max_queries):
    """(records, floor, map folder) of one scene's eval run in ``out`` (resumed if there)."""
    from jaxloc import neural_map
    from jaxloc.data import load_scene
    from jaxloc.eval import EvalConfig, cached_map, evaluate
    from jaxloc.features import get_extractor
    from jaxloc.pose_floor import PoseFloor

    scene = load_scene(dataset, data_dir=data_dir)
    ex = get_extractor("sift")
    if map_dir is None:
        nmap, map_dir = cached_map(dataset, scene, ex)
    else:
        nmap = neural_map.load_map(Path(map_dir))
    from jaxloc.retrieval import load_or_build_index

    results = evaluate(scene, nmap, ex, out, EvalConfig(), max_queries=max_queries,
                       progress=False, map_dir=map_dir,
                       retrieval_index=load_or_build_index(map_dir, nmap))  # as the CLI
    records = [json.loads(p.read_text()) for p in sorted((out / "queries").glob("[0-9]*.json"))]
    return records, PoseFloor.from_json(results["pose_floor"]), map_dir


def _scores(records, floor, T_world_cam_gt: dict):
    """Table cells (median std mm, median error mm, rank corr., coverage) per covariance."""
    import numpy as np

    from jaxloc.eval import covariance_calibration, covariance_figures
    from jaxloc.status import Status

    def score(pose_key, err_key, cov_of):
        rows = []
        for r in records:
            cov = cov_of(r)
            if r.get(pose_key) is None or cov is None or r.get(err_key) is None:
                continue
            cal = covariance_calibration(T_world_cam_gt[r["name"]], np.array(r[pose_key]), cov)
            if cal is not None:
                rows.append({"covariance_std_t_m": cal[0], "covariance_d2": cal[1],
                             "t_err_m": r[err_key]})
        fig = covariance_figures(rows)
        med = lambda k: np.median([x[k] for x in rows]) * 1e3 if rows else float("nan")  # noqa: E731
        return (f"{med('covariance_std_t_m'):.2f}", f"{med('t_err_m'):.2f}",
                _fmt(fig["covariance_rank_corr"], "{:.2f}"),
                _fmt(fig["covariance_coverage_95"], "{:.0%}"))

    def refined(r):
        return r.get("status") == Status.REFINED.value

    def pnp(r):
        return r.get("covariance_pnp")

    def returned_measured(r):  # eval's record holds the floored covariance: take it off
        c = r.get("covariance")
        return None if c is None else np.array(c) - (floor.add_to(np.zeros((6, 6)), refined(r)))

    return {"PnP, as measured": score("T_world_cam_pnp", "pnp_t_err_m", pnp),
            "PnP + map floor": score("T_world_cam_pnp", "pnp_t_err_m",
                                     lambda r: None if pnp(r) is None
                                     else floor.add_to(pnp(r), False)),
            "returned, without the floor": score("T_world_cam", "t_err_m", returned_measured),
            "returned + map floor (eval now)": score("T_world_cam", "t_err_m",
                                                     lambda r: r.get("covariance"))}


def _fmt(v, spec):
    return "n/a" if v is None else spec.format(v)


def _error_predictors(records, scene) -> dict:
    """Spearman rank correlation of each query's PnP camera-centre error with what might
    predict it: PnP's own predicted std, its inlier count (fewer: larger), the image's
    sharpness (variance of its Laplacian; blurrier: larger), the camera's speed at capture
    (the recorded centres of the frames before and after it, in name order: ground truth, not
    known to a query, a diagnosis only) and the errors of the 3 queries whose PnP centres are
    nearest (a map error shared by nearby views would show here)."""
    import cv2
    import numpy as np
    from scipy.stats import spearmanr

    rows = [r for r in records if r.get("T_world_cam_pnp") is not None]
    if len(rows) < 5:
        return {}
    frames = {f.name: f for f in scene.queries}
    order = sorted([*scene.references, *scene.queries], key=lambda f: f.name)
    at = {f.name: i for i, f in enumerate(order)}
    err = np.array([r["pnp_t_err_m"] for r in rows])
    centre = np.array([np.asarray(r["T_world_cam_pnp"])[:3, 3] for r in rows])
    near = np.linalg.norm(centre[:, None] - centre[None], axis=-1) + np.diag([np.inf] * len(rows))
    nearest = np.argsort(near, axis=1)[:, :3]

    def speed(name):
        i = at[name]
        a, b = order[max(i - 1, 0)], order[min(i + 1, len(order) - 1)]
        return float(np.linalg.norm(np.asarray(a.T_world_cam)[:3, 3] - np.asarray(b.T_world_cam)[:3, 3]))

    def blur(name):
        grey = cv2.cvtColor(np.asarray(frames[name].rgb(), np.float32), cv2.COLOR_RGB2GRAY)
        return -float(cv2.Laplacian(grey, cv2.CV_32F).var())

    cues = {"PnP predicted std": [r["pnp_std_t_m"] for r in rows],
            "fewer PnP inliers": [-r["inliers"] for r in rows],
            "image blur (-var of Laplacian)": [blur(r["name"]) for r in rows],
            "camera speed at capture (ground truth)": [speed(r["name"]) for r in rows],
            "error of the 3 nearest queries": list(np.mean(err[nearest] ** 2, axis=1))}
    return {k: float(spearmanr(v, err).statistic) for k, v in cues.items()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path, default=TUM_DIR, help="the TUM recording")
    p.add_argument("--tum-map", default=None, help="map trained on it (python -m jaxloc.train)")
    p.add_argument("--synthetic-map", default=None, help="map of the default synthetic scene")
    p.add_argument("--max-queries", type=int, default=None, help="only the first N per scene")
    add_out_argument(p, "runs/experiments/covariance")
    args = p.parse_args(argv)
    out = out_root(args, "runs/experiments/covariance")

    import numpy as np

    from jaxloc.data import load_scene
    from jaxloc.status import Status

    lines = ["| scene | covariance | queries (refined kept) | map floor, camera-centre std (mm) "
             "| median predicted std (mm) | median error (mm) | rank corr. | 95 % coverage |",
             "|---|---|---|---|---|---|---|---|"]
    notes, cues = [], {}
    for label, dataset, data_dir, map_dir in (("TUM fr1/rpy", "tum", args.data_dir, args.tum_map),
                                              ("synthetic", "synthetic", None, args.synthetic_map)):
        scene = load_scene(dataset, data_dir=data_dir)
        gt = {f.name: np.asarray(f.T_world_cam, np.float64) for f in scene.queries}
        records, floor, used = _localise(dataset, data_dir, map_dir, out / dataset,
                                                 args.max_queries)
        kept = sum(r.get("status") == Status.REFINED.value for r in records)
        cues[label] = _error_predictors(records, scene)
        for name, cells in _scores(records, floor, gt).items():
            source = floor.refined if "returned" in name and kept else floor.pnp
            lines.append(f"| {label} | {name} | {len(records)} ({kept}) | "
                         f"{np.sqrt(3 * source[0]) * 1e3:.2f} | " + " | ".join(cells) + " |")
        notes.append(f"- {label}: map `{used}`; floor from {floor.num_pnp} references of known "
                     f"pose localised by PnP (held-out ones and training ones left out), "
                     f"{floor.num_refined} held-out refinements kept.")
        print("\n".join(lines), flush=True)
    notes.append("- 'as measured' is this code's covariance without the floor: PnP's is the larger "
                 "of the i.i.d. and the block-sandwich estimate (jaxloc.pnp.pose_covariance).")
    notes.append("- A training reference left out has its nearest remaining references farther "
                 "away than a query has (on an alternate split its neighbours are queries), so "
                 "its PnP error, and the PnP floor, err large: the floor is conservative.")
    notes.append("- 'returned' is the pose eval reports (the refined one where kept, else PnP's); "
                 "its floor column shows the refined floor where any refinement was kept (the PnP "
                 "floor applies to the queries that fell back).")
    labels = [k for k in cues if cues[k]]
    if labels:
        notes += ["", "What each query's PnP camera-centre error follows (Spearman rank "
                  "correlation; 0.5 is the issue's bar for the predicted std):", "",
                  "| cue | " + " | ".join(labels) + " |", "|---|" + "---|" * len(labels)]
        for cue in cues[labels[0]]:
            notes.append(f"| {cue} | " + " | ".join(f"{cues[k][cue]:.2f}" for k in labels) + " |")
    write_result("covariance", "Pose covariance as an error bar: the map's own error as a floor",
                 "\n".join(lines), "\n" + "\n".join(notes))


if __name__ == "__main__":
    main()
