"""Queries under other lighting (issue 17, per-image appearance): recall and refined vs PnP-only
error on the default synthetic scene's queries, clean and relit (brighter and warmer, the
generator's ``--query-exposure`` / ``--query-temperature``, references unchanged), with the
refinement solving for the pose alone and for the pose and the query's affine colour (6 + 6,
``RefineConfig.photometric``). One cached map (trained on the clean references) serves both.

    python experiments/lighting.py [--seed 0] [--exposure 1.4] [--temperature 4500]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_out_argument, fmt_deg, out_root, scene_and_map, write_result  # noqa: E402


def cm(v) -> str:
    return "fail" if v is None else f"{v * 100:.3f}"


def relit_queries(clean: Path, out: Path, seed: int, exposure: float, temperature: float,
                  max_queries: int | None) -> Path:
    """A scene folder with the clean scene's references (linked: the same files, so its map
    fits) and its first ``max_queries`` queries rendered again under the lighting gain; what
    ``python -m jaxloc.data.synthetic --query-exposure E --query-temperature K`` writes, less
    rendering the references again."""
    import json
    import shutil

    import numpy as np

    from jaxloc.data import synthetic

    if (out / "scene.json").is_file():
        return out
    facts = json.loads((clean / "scene.json").read_text())
    spec, caster = synthetic.build_scene(seed, facts["width"], facts["height"],
                                         facts["num_references"], facts["num_queries"], None,
                                         "auto")
    gain = synthetic.lighting_gain(exposure, temperature)
    poses = spec.queries_T[:max_queries]
    clean_poses = np.loadtxt(clean / "query" / "traj.txt").reshape(-1, 4, 4)[:len(poses)]
    assert np.allclose(poses, clean_poses, atol=1e-9), "the generator's queries changed"
    (out / "query" / "results").mkdir(parents=True, exist_ok=True)
    for name in ("results", "traj.txt", "cam_params.txt"):
        if not (out / name).exists():
            (out / name).symlink_to((clean / name).resolve())
    for i, T in enumerate(poses):
        rgb, depth = synthetic.render_frame(spec.world, caster, spec.camera, T, gain=gain)
        synthetic._write_frame(out / "query" / "results", i, rgb, depth)
    (out / "query" / "traj.txt").write_text(
        "".join(" ".join(f"{x:.17g}" for x in T.ravel()) + "\n" for T in poses))
    shutil.copy(clean / "query" / "cam_params.txt", out / "query" / "cam_params.txt")
    facts.update(num_queries=len(poses), query_exposure=exposure, query_temperature=temperature,
                 query_gain=[float(x) for x in gain])
    (out / "scene.json").write_text(json.dumps(facts, indent=2) + "\n")
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--exposure", type=float, default=1.4)
    p.add_argument("--temperature", type=float, default=4500.0)
    p.add_argument("--max-queries", type=int, default=None)
    p.add_argument("--lit-dir", type=Path, default=None,
                   help="relit scene folder (written there when absent)")
    add_out_argument(p, "runs/experiments/lighting")
    args = p.parse_args(argv)
    out = out_root(args, "runs/experiments/lighting")

    from jaxloc import report
    from jaxloc.data import load_scene
    from jaxloc.refine import RefineConfig

    from jaxloc.retrieval import load_or_build_index

    scene, ex, nmap, run = scene_and_map(seed=args.seed)
    lit_dir = args.lit_dir or out / f"lit-seed{args.seed}"
    relit_queries(Path(scene.root), lit_dir, args.seed, args.exposure, args.temperature,
                  args.max_queries)
    lit = load_scene("synthetic", data_dir=lit_dir)
    sets = {"clean": scene, f"relit x{args.exposure:g}, {args.temperature:g} K": lit}
    configs = {"pose (6)": RefineConfig(photometric=False),
               "pose + affine (6+6)": RefineConfig(photometric=True)}
    records = localise_interleaved(sets, configs, nmap, ex, out / "records.jsonl",
                                   args.max_queries, load_or_build_index(run, nmap))
    rows = ["| queries | refinement | queries done | recall 5cm/5deg | PnP recall | "
            "PnP median t (cm) | refined median t (cm) | refined median r (deg) | "
            "refined pose kept |", "|---|---|---|---|---|---|---|---|---|"]
    for set_name in sets:
        for cfg_name in configs:
            recs = records.get((set_name, cfg_name), [])
            if not recs:
                continue
            r = report.summarise(recs)
            kept = sum(q["status"] == "refined" for q in recs)
            rows.append(f"| {set_name} | {cfg_name} | {len(recs)} | {r['recall_5cm_5deg']:.3f} | "
                        f"{r['pnp_recall_5cm_5deg']:.3f} | {cm(r['pnp_median_t_m'])} | "
                        f"{cm(r['median_t_m'])} | {fmt_deg(r['median_r_deg'])} | "
                        f"{kept} / {len(recs)} |")
    print("\n".join(rows))
    write_result("lighting", "Queries under other lighting: the query's affine colour in the LM",
                 "\n".join(rows),
                 notes="\nThe map is the cached default map of the clean references; the relit "
                       "queries are the same poses rendered with the per-channel gain "
                       "`jaxloc.data.synthetic.lighting_gain(exposure, temperature)`. Query i "
                       "of every set and configuration is localised before query i + 1 (so an "
                       "interrupted run still compares like with like).")


def localise_interleaved(sets: dict, configs: dict, nmap, extractor, path: Path,
                         max_queries: int | None, retrieval_index=None) -> dict:
    """Each query index of each scene under each refinement config (``jaxloc.eval.Localiser``,
    the eval's own pipeline and acceptance, with the map's ``retrieval_index`` as the CLI),
    appended to ``path`` (JSON lines; resumed) -> {(set, config): [record]}."""
    import json

    from jaxloc.eval import EvalConfig, Localiser, _errors

    done = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            rec = json.loads(line)
            done[(rec["set"], rec["config"], rec["index"])] = rec
    locs = {name: Localiser(nmap, extractor, EvalConfig(), cfg, retrieval_index=retrieval_index)
            for name, cfg in configs.items()}
    n = min(len(sc.queries) for sc in sets.values())
    n = n if max_queries is None else min(n, max_queries)
    with path.open("a") as f:
        for i in range(n):
            for set_name, sc in sets.items():
                frame = sc.queries[i]
                for cfg_name, loc in locs.items():
                    if (set_name, cfg_name, i) in done:
                        continue
                    rec, T_pnp, T_ref, _ = loc.localise(frame)
                    rec["pnp_t_err_m"], rec["pnp_r_err_deg"] = _errors(frame.T_world_cam, T_pnp)
                    rec["t_err_m"], rec["r_err_deg"] = _errors(frame.T_world_cam, T_ref)
                    rec.update(set=set_name, config=cfg_name, index=i)
                    done[(set_name, cfg_name, i)] = rec
                    f.write(json.dumps(rec) + "\n")
                    f.flush()
                    print(set_name, cfg_name, i, rec["status"], rec["pnp_t_err_m"],
                          rec["t_err_m"], flush=True)
    out = {}
    for (set_name, cfg_name, _), rec in sorted(done.items(), key=lambda kv: kv[0][2]):
        out.setdefault((set_name, cfg_name), []).append(rec)
    return out


if __name__ == "__main__":
    main()
