"""The two radiance fields side by side (issue #17): the patch field (a residual on the texels
each point copies from its source image) and the paper's PointNeRF field (colour decoded by
the MLPs from learned point colours and features, no patches), each trained by the same loop
on the same points, on the default synthetic scene and on the real TUM RGB-D recording.

    python experiments/field_compare.py [--steps 150] [--max-queries 6] [--tum-dir DIR]

Per scene the point cloud is built once, with patches; the pointnerf run gets the same points
without them (:func:`strip_patches`), so the two differ only in the field. Both train for
``--steps`` steps of the cpu preset (fewer than the preset's, so that the whole script stays
within about 20 minutes on a 2-core CPU; the table prints the count), then localise the first
``--max-queries`` queries with ``python -m jaxloc.eval``'s defaults. Columns: held-out PSNR
and median depth error on the held-out references (train.json), PSNR on the first query
frames (on TUM the other half of the recording, never mapped), map file size, seconds of
optimiser steps, the refined and PnP-only median errors and the share of queries whose
refined pose was kept.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_out_argument, fmt_cm, fmt_deg, out_root, write_result  # noqa: E402

KINDS = ("patch", "pointnerf")
_PSNR_QUERIES = 4          # query frames rendered for the query PSNR
_PSNR_PIXELS = 20_000      # random pixels per frame


def strip_patches(cloud):
    """``cloud`` without its source patches: each point keeps its centre texel and that
    texel's own-surface bit, what ``build_point_cloud`` with ``patch_half = 0`` stores; the
    points, normals, colours and descriptors are unchanged."""
    h = cloud.patch.shape[1] // 2
    n = 2 * h + 1
    centre = h * n + h
    bit = (cloud.patch_mask[:, centre // 32] >> np.uint32(centre % 32)) & np.uint32(1)
    return dataclasses.replace(cloud, patch=np.ascontiguousarray(cloud.patch[:, h:h + 1, h:h + 1]),
                               patch_mask=bit[:, None].astype(np.uint32))


def train_both(scene, extractor, steps: int, out: Path) -> dict:
    """``{kind: (map, train.json report)}``: the patch run builds the cloud, the pointnerf run
    is given the same cloud without patches (its ``points.npz`` cache, recorded as built from
    its own settings)."""
    from jaxloc import train
    from jaxloc.configs import get_preset, with_field
    from jaxloc.neural_map import load_map

    runs = {}
    configs = {k: dataclasses.replace(with_field(get_preset("cpu"), k), steps=steps)
               for k in KINDS}
    for kind in KINDS:
        (out / kind).mkdir(parents=True, exist_ok=True)
    refs = train.load_references(scene, configs["patch"])
    cloud, labels = train.build_cloud(refs, configs["patch"], out / "patch", extractor)
    pn_dir = out / "pointnerf"
    if not (pn_dir / train.POINTS_FILE).is_file():
        train.save_cloud_cache(pn_dir / train.POINTS_FILE, strip_patches(cloud),
                               train.ScoreLabels(labels.idx, labels.value),
                               train.cloud_provenance(refs.identity, extractor,
                                                      configs["pointnerf"]))
    for kind in KINDS:
        report = out / kind / train.TRAIN_JSON
        done = report.is_file() and json.loads(report.read_text())["config"] == json.loads(
            json.dumps(dataclasses.asdict(configs[kind])))
        nmap = (load_map(out / kind) if done  # a finished run of this folder: reuse it
                else train.train_map(scene, configs[kind], out / kind, extractor))
        runs[kind] = (nmap, json.loads(report.read_text()))
    return runs


def localise(scene, nmap, extractor, out: Path, max_queries: int, run: Path) -> dict:
    """``python -m jaxloc.eval``'s results on the first ``max_queries`` queries, with the
    retrieval index of the map's run folder ``run`` as the CLI (read back when this folder
    already has them)."""
    from jaxloc.eval import EvalConfig, evaluate
    from jaxloc.retrieval import load_or_build_index

    path = out / "results.json"
    if path.is_file():
        res = json.loads(path.read_text())
        if res["num_queries"] == min(max_queries, len(scene.queries)):
            return res
    return evaluate(scene, nmap, extractor, out, EvalConfig(), max_queries=max_queries,
                    progress=False, retrieval_index=load_or_build_index(run, nmap))


def kept_share(results: dict) -> float:
    """Share of the queries whose refined pose was kept (status ``refined``)."""
    q = results["queries"]
    return sum(r["status"] == "refined" for r in q) / max(len(q), 1)


def scene_rows(label: str, scene, extractor, args, out: Path) -> list[str]:
    from jaxloc.train import holdout_metrics

    rows = []
    for kind, (nmap, rep) in train_both(scene, extractor, args.steps, out).items():
        frames = list(scene.queries)[:_PSNR_QUERIES]
        q_psnr, q_depth = holdout_metrics(nmap, frames, _PSNR_PIXELS)
        res = localise(scene, nmap, extractor, out / kind / "eval", args.max_queries, out / kind)
        rows.append(
            f"| {label} | {kind} | {rep['psnr_holdout']:.2f} | "
            f"{rep['depth_abs_err_holdout_median'] * 100:.2f} | {q_psnr:.2f} | "
            f"{q_depth * 100:.2f} | {rep['map_bytes'] / 1e6:.1f} | {rep['seconds_steps']:.0f} | "
            f"{fmt_cm(res['median_t_m'])} / {fmt_deg(res['median_r_deg'])} | "
            f"{fmt_cm(res['pnp_median_t_m'])} / {fmt_deg(res['pnp_median_r_deg'])} | "
            f"{kept_share(res) * 100:.0f} % of {res['num_queries']} |")
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=150, help="optimiser steps of each run")
    p.add_argument("--max-queries", type=int, default=6, help="queries localised per run")
    p.add_argument("--tum-dir", default=str(Path(__file__).resolve().parents[1].parent
                                            / "shared" / "data" / "tum-fr1-rpy"),
                   help="the TUM RGB-D recording (default: ../shared/data/tum-fr1-rpy)")
    p.add_argument("--split", default="alternate", help="TUM mapping / query split (--split)")
    p.add_argument("--only", choices=("synthetic", "tum"), default=None,
                   help="one scene only (the table then has its rows only)")
    add_out_argument(p, "runs/experiments/field_compare")
    args = p.parse_args(argv)
    out = out_root(args, "runs/experiments/field_compare")
    from jaxloc.data import load_scene
    from jaxloc.features import get_extractor

    ex = get_extractor("sift")
    rows = ["| scene | field | held-out PSNR (dB) | held-out depth err (cm) | query PSNR (dB) "
            "| query depth err (cm) | map (MB) | training (s) | refined median (cm / deg) "
            "| PnP-only median (cm / deg) | refined pose kept |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    if args.only in (None, "synthetic"):
        rows += scene_rows("synthetic seed 0", load_scene("synthetic", seed=0), ex, args,
                           out / "synthetic")
    if args.only in (None, "tum"):
        rows += scene_rows(f"TUM fr1/rpy ({args.split})",
                           load_scene("tum", data_dir=args.tum_dir, split=args.split), ex, args,
                           out / "tum")
    write_result(
        "field_compare", "Patch field vs PointNeRF field (same loop, same points)",
        "\n".join(rows),
        f"\nEach run: the cpu preset (`--field` patch or pointnerf) with {args.steps} optimiser "
        f"steps instead of the preset's 1000, {args.max_queries} queries localised with the eval "
        f"defaults. Held-out: the held-out references of the mapping frames; query PSNR: the "
        f"first {_PSNR_QUERIES} query frames ({_PSNR_PIXELS} random pixels each; on TUM the "
        "frames of the other half, never mapped). Training: seconds of optimiser steps "
        "(wall-clock, shared machine).")


if __name__ == "__main__":
    main()
