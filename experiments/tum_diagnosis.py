"""Why is the rendering-based refinement rejected on real TUM queries? (issue #17 item 5)

Per query: the gate that fired and its numbers, the refined pose's error against the PnP pose's
(is the refined pose worse, or is the gate wrong?), the robust warping cost on the PnP rendering
at the PnP pose, at the refined pose and at the ground truth (does the objective's minimum lie
near the truth?), the render quality at the ground-truth pose (PSNR, depth error against the
query's own sensor depth), and where the ground-truth residual sits (depth edges, depth holes,
over-exposed pixels, image edges) with the image's sharpness (motion blur).

    python experiments/tum_diagnosis.py --map RUN [--max-queries 20] [--split alternate]

``--map``: a map trained on the TUM recording (``python -m jaxloc.train --dataset tum``);
without it the cached map of that scene is used (trained on first use).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parent.parent))  # this checkout's jaxloc

from common import RESULTS, add_out_argument, out_root, write_result  # noqa: E402

TUM_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "tum-fr1-rpy"
# pixel classes of the ground-truth residual
_EDGE_REL = 0.05      # a query depth pixel whose 3x3 neighbours differ by > 5 % is a depth edge
_OVEREXPOSED = 0.95   # any channel above this
_GRAD_EDGE = 0.08     # query image gradient magnitude (per pixel, colour units) of an image edge


def pixel_classes(rgb, depth, uv):
    """Bool masks (n,) of the sampled pixels ``uv``: depth edge, depth hole, over-exposed and
    image edge, from the query's own image and sensor depth (nearest pixel)."""
    import numpy as np

    H, W = depth.shape
    ui = np.clip(np.round(uv[:, 0]).astype(int), 1, W - 2)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 1, H - 2)
    z = depth[vi, ui]
    hole = z <= 0
    zmax = np.max([depth[vi + dv, ui + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], 0)
    zmin = np.min([np.where(depth[vi + dv, ui + du] > 0, depth[vi + dv, ui + du], np.inf)
                   for dv in (-1, 0, 1) for du in (-1, 0, 1)], 0)
    edge = ~hole & ((zmax - zmin > _EDGE_REL * np.maximum(z, 1e-6)) | (zmin == np.inf))
    over = np.max(rgb[vi, ui], -1) > _OVEREXPOSED
    gray = rgb.mean(-1)
    g = np.hypot(gray[vi, ui + 1] - gray[vi, ui - 1], gray[vi + 1, ui] - gray[vi - 1, ui]) / 2
    return {"depth edge": edge, "depth hole": hole, "over-exposed": over,
            "image edge": g > _GRAD_EDGE}


def sharpness(rgb) -> float:
    """Variance of the Laplacian of the grey image (low = blurred)."""
    import numpy as np

    g = rgb.mean(-1)
    lap = g[1:-1, :-2] + g[1:-1, 2:] + g[:-2, 1:-1] + g[2:, 1:-1] - 4 * g[1:-1, 1:-1]
    return float(lap.var())


def reference_reprojection_psnr(frame, refs, uv) -> float | None:
    """The better :func:`jaxloc.rgbd_align.reprojection_psnr` of the query against its two
    nearest reference frames (by camera centre), at the query's pixels ``uv`` with its sensor
    depth and both ground-truth poses: how consistent the recording's poses, exposure and blur
    are, with no learned map; a map rendered from the references can hardly agree better."""
    import numpy as np

    from jaxloc.rgbd_align import relative_pose, reprojection_psnr

    T_q = np.asarray(frame.T_world_cam, np.float64)
    near = np.argsort([np.linalg.norm(np.asarray(r.T_world_cam)[:3, 3] - T_q[:3, 3]) for r in refs])
    rgb, depth = frame.rgb(), frame.depth()
    got = [reprojection_psnr(rgb, depth, refs[k].rgb(), frame.camera,
                             relative_pose(T_q, refs[k].T_world_cam), uv_a=uv)
           for k in near[:2]]
    got = [g for g in got if g is not None]
    return max(got) if got else None


def diagnose_query(loc, frame, rcfg, refs):
    """One query's record (see the module docstring)."""
    import jax.numpy as jnp
    import numpy as np

    from jaxloc import refine
    from jaxloc.geometry import pose_error, se3_log
    from jaxloc.refine.robust import robust_rho, robust_weight, scale_from
    from jaxloc.refine.solve import problem_from
    from jaxloc.eval import covariance_calibration
    from jaxloc.refine.covariance import covariance_from, log_left_jacobian
    from jaxloc.warp import residual_and_jacobian, residual_and_mask

    # the stages of Localiser.localise, kept apart so that the rejected candidate is visible
    cfg, rgb = loc.config, frame.rgb()
    row = {"name": Path(frame.name).stem}
    kps = loc.extractor.detect(rgb, cfg.max_keypoints)
    idx, _, valid = loc._match.match_descriptors(kps.descriptors, loc.match_map)
    idx, valid = np.asarray(idx), np.asarray(valid)
    uv_m, xyz_m = kps.uv[valid].astype(np.float64), loc.map_xyz[idx[valid]]
    res = loc._pnp.solve_pnp(uv_m, xyz_m, frame.camera, iterations=cfg.ransac_iterations,
                             threshold_px=cfg.ransac_threshold_px,
                             tight_threshold_px=cfg.ransac_tight_threshold_px)
    row["inliers"] = int(res.num_inliers)
    if not res.ok:
        row.update(status=res.status.value, detail=res.detail)
        return row
    T_pnp = np.asarray(res.T_world_cam, np.float64)
    depth_q = frame.depth()
    cam, T_gt = frame.camera, np.asarray(frame.T_world_cam, np.float64)
    rendered = refine.render_reference(loc.render_fn, rgb, cam, T_pnp, rcfg, loc.key)
    out = refine.refine_pose(loc.render_fn, rgb, cam, T_pnp, rcfg, loc.key, rendered=rendered)
    T_ref = np.asarray(out.T_world_cam, np.float64)
    st = out.status_names()
    row["status"], row["detail"], row["stat"] = st.value, "", None
    if st.value == "refined":
        inl = np.asarray(res.inliers)
        ok, stat = loc._pnp.consistent_with_inliers(T_ref, T_pnp, uv_m[inl], xyz_m[inl], cam,
                                                     core_px=cfg.ransac_threshold_px / 6.0)
        row["stat"] = stat
        if not ok:
            row["status"] = "fallback: inconsistent with PnP inliers"
            row["detail"] = f"statistic {stat:.1f} > {loc._pnp.CONSISTENCY_CHI2_6DOF_99}"
    elif st.value == "fallback: cost increased":
        row["detail"] = f"cost {float(out.cost_initial):.4g} -> {float(out.cost_final):.4g}"
    row["pnp_err"] = [float(x) for x in pose_error(T_gt, T_pnp)]
    row["ref_err"] = [float(x) for x in pose_error(T_gt, T_ref)]
    # covariance calibration of the candidate (block sandwich and i.i.d.) and of PnP's
    row["cal_pnp"] = covariance_calibration(T_gt, T_pnp, res.covariance)
    uv, rgb_r, depth_r = rendered
    prob0 = problem_from(jnp.asarray(rgb, jnp.float32), cam, uv, rgb_r, depth_r, rcfg)
    T_new_init = jnp.asarray(np.linalg.inv(T_ref) @ T_pnp, jnp.float32)
    rf, Jf, vf = residual_and_jacobian(se3_log(T_new_init), prob0)
    e2f = jnp.sum(rf * rf, 0)
    w = jnp.sqrt(robust_weight(e2f, rcfg, scale_from(e2f, vf, rcfg)))  # as the solver weighs
    D = log_left_jacobian(T_new_init)
    for name, extra in (("iid", {}), ("sandwich", {"uv_pixels": uv})):
        cov = covariance_from(rf * w, Jf * w, vf, D, **extra)
        row[f"cal_{name}"] = covariance_calibration(T_gt, T_ref, np.asarray(cov))
    # costs on the PnP rendering at three poses (delta = log(T_cam_world_new @ T_world_cam_pnp))
    prob = prob0

    def e2_at(T):
        d = se3_log(jnp.asarray(np.linalg.inv(T) @ T_pnp, jnp.float32))
        r, v = residual_and_mask(d, prob)
        return np.asarray(jnp.sum(r * r, -1)), np.asarray(v)

    e2 = {k: e2_at(T) for k, T in (("pnp", T_pnp), ("ref", T_ref), ("gt", T_gt))}
    both = e2["pnp"][1] & e2["ref"][1] & e2["gt"][1]
    for k, (e, _) in e2.items():
        row[f"cost_{k}"] = float(np.mean(np.asarray(robust_rho(jnp.asarray(e[both]), rcfg))))
    # render at the ground truth: PSNR over the rendered (non-blank) pixels, depth error
    uv_np = np.asarray(uv)
    rgb_gt, dep_gt = loc.render_fn(cam, jnp.asarray(T_gt, jnp.float32), uv)
    rgb_gt, dep_gt = np.asarray(rgb_gt), np.asarray(dep_gt)
    from jaxloc.pointcloud import sample_bilinear

    q = sample_bilinear(rgb, uv_np)
    hit = dep_gt > rcfg.min_depth
    mse = np.mean((rgb_gt[hit] - q[hit]) ** 2)
    row["psnr_gt"] = float(-10 * np.log10(max(mse, 1e-12)))
    row["blank_frac"] = float(1 - hit.mean())
    zq = depth_q[np.clip(np.round(uv_np[:, 1]).astype(int), 0, depth_q.shape[0] - 1),
                 np.clip(np.round(uv_np[:, 0]).astype(int), 0, depth_q.shape[1] - 1)]
    okz = hit & (zq > 0)
    row["depth_err_gt"] = float(np.median(np.abs(dep_gt[okz] - zq[okz]))) if okz.any() else None
    e2_gt = np.sum((rgb_gt - q) ** 2, -1)
    # what a per-image affine colour model (gain + bias per channel) would leave
    X = np.concatenate([rgb_gt[hit], np.ones((int(hit.sum()), 1))], 1)
    fit = np.stack([np.linalg.lstsq(X[:, [c, 3]], q[hit, c], rcond=None)[0] for c in range(3)])
    q_aff = rgb_gt[hit] * fit[:, 0] + fit[:, 1]
    row["psnr_gt_affine"] = float(-10 * np.log10(max(np.mean((q_aff - q[hit]) ** 2), 1e-12)))
    # pixels whose rendered depth agrees with the query's sensor depth within 2 cm
    agree = okz & (np.abs(dep_gt - zq) < 0.02)
    row["psnr_gt_depth_ok"] = float(-10 * np.log10(max(np.mean(e2_gt[agree]) / 3, 1e-12)))
    row["depth_ok_frac"] = float(agree.sum() / max(okz.sum(), 1))
    # share of the pixels beyond the robust scale (saturated in the Geman-McClure cost)
    row["saturated"] = float(np.mean(np.sqrt(e2_gt[hit]) > rcfg.robust_scale))
    cls = pixel_classes(rgb, depth_q, uv_np)
    tot = float(e2_gt[hit].sum()) + 1e-12
    row["share"] = {k: (float(m[hit].mean()), float(e2_gt[hit & m].sum() / tot))
                    for k, m in cls.items()}
    row["sharpness"] = sharpness(rgb)
    row["psnr_ref"] = reference_reprojection_psnr(frame, refs, uv_np)
    row["_maps"] = (uv_np, e2_gt, hit)
    return row


def figure(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rs = [r for r in rows if "pnp_err" in r]
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.5))
    p = np.array([r["pnp_err"][0] for r in rs]) * 100
    f = np.array([r["ref_err"][0] for r in rs]) * 100
    col = ["tab:green" if r["status"] == "refined" else "tab:red" for r in rs]
    ax[0].scatter(p, f, c=col)
    m = max(p.max(), f.max()) * 1.1
    ax[0].plot([0, m], [0, m], "k--", lw=0.8)
    ax[0].set(xlabel="PnP error (cm)", ylabel="refined candidate error (cm)",
              title="green: kept, red: rejected")
    cg = np.array([r["cost_gt"] for r in rs])
    cp = np.array([r["cost_pnp"] for r in rs])
    cr = np.array([r["cost_ref"] for r in rs])
    x = np.arange(len(rs))
    ax[1].plot(x, cp / cp, "o-", label="PnP")
    ax[1].plot(x, cr / cp, "s-", label="refined")
    ax[1].plot(x, cg / cp, "^-", label="ground truth")
    ax[1].set(xlabel="query", ylabel="robust cost / cost at PnP", title="warping cost")
    ax[1].legend()
    r0 = rs[0]
    uv, e2, hit = r0["_maps"]
    sc = ax[2].scatter(uv[hit, 0], uv[hit, 1], c=np.sqrt(e2[hit]), s=3, cmap="magma", vmax=0.4)
    ax[2].invert_yaxis()
    ax[2].set(title=f"|residual| at GT pose, {r0['name']}", aspect="equal")
    fig.colorbar(sc, ax=ax[2])
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", default=None, help="map trained on the TUM recording")
    p.add_argument("--data-dir", default=str(TUM_DIR))
    p.add_argument("--split", default="alternate")
    p.add_argument("--max-queries", type=int, default=20)
    p.add_argument("--name", default="tum_diagnosis", help="results file name")
    add_out_argument(p, "runs/experiments/tum_diagnosis")
    args = p.parse_args(argv)
    out_root(args, "runs/experiments/tum_diagnosis")
    import numpy as np

    from jaxloc import neural_map
    from jaxloc.data import load_scene
    from jaxloc.eval import EvalConfig, Localiser, cached_map, check_map_fits
    from jaxloc.features import get_extractor

    scene = load_scene("tum", data_dir=args.data_dir, split=args.split)
    ex = get_extractor("sift")
    if args.map:
        run = Path(args.map)
        nmap = neural_map.load_map(run)
        check_map_fits(nmap, scene, ex, f"map {args.map}")
    else:
        nmap, run = cached_map("tum", scene, ex)
    from jaxloc.retrieval import load_or_build_index

    loc = Localiser(nmap, ex, EvalConfig(), retrieval_index=load_or_build_index(run, nmap))
    queries = list(scene.queries)[:args.max_queries]
    rows = []
    for i, fr in enumerate(queries):
        rows.append(diagnose_query(loc, fr, loc.refine_config, list(scene.references)))
        print(i, {k: v for k, v in rows[-1].items() if k not in ("_maps", "share")}, flush=True)

    def cm(x):
        return f"{x * 100:.2f}"

    lines = ["| query | status (gate) | gate numbers | PnP err cm / deg | refined cand. err cm / deg "
             "| cost PnP / refined / GT | PSNR at GT (dB): all / affine-corrected / depth within 2 cm "
             "| nearest reference reprojected (dB) | depth err at GT (cm); share within 2 cm "
             "| beyond robust scale | blank | sharpness |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if "pnp_err" not in r:
            lines.append(f"| {r['name']} | {r['status']} | {r['detail']} |" + " - |" * 9)
            continue
        gate = r["detail"] or (f"stat {r['stat']:.1f}" if r["stat"] is not None else "")
        dz = "-" if r["depth_err_gt"] is None else cm(r["depth_err_gt"])
        lines.append(
            f"| {r['name']} | {r['status']} | {gate}; {r['inliers']} inliers | "
            f"{cm(r['pnp_err'][0])} / {r['pnp_err'][1]:.2f} | {cm(r['ref_err'][0])} / "
            f"{r['ref_err'][1]:.2f} | {r['cost_pnp']:.3g} / {r['cost_ref']:.3g} / {r['cost_gt']:.3g} "
            f"| {r['psnr_gt']:.1f} / {r['psnr_gt_affine']:.1f} / {r['psnr_gt_depth_ok']:.1f} "
            f"| {'-' if r['psnr_ref'] is None else format(r['psnr_ref'], '.1f')} | {dz}; "
            f"{r['depth_ok_frac'] * 100:.0f} % | {r['saturated'] * 100:.0f} % "
            f"| {r['blank_frac'] * 100:.0f} % | {r['sharpness'] * 1e3:.2f} |")
    rs = [r for r in rows if "pnp_err" in r]
    classes = list(rs[0]["share"]) if rs else []
    agg = ["", "Where the squared colour residual at the ground-truth pose sits (mean over queries): "
           "share of the rendered pixels in each class, and share of the residual they carry.", "",
           "| class | pixels | residual |", "|---|---|---|"]
    for k in classes:
        agg.append(f"| {k} | {np.mean([r['share'][k][0] for r in rs]) * 100:.1f} % | "
                   f"{np.mean([r['share'][k][1] for r in rs]) * 100:.1f} % |")
    n = len(rs)
    worse = sum(r["ref_err"][0] > r["pnp_err"][0] for r in rs)
    gt_above = sum(r["cost_gt"] > r["cost_ref"] for r in rs)
    gt_above_pnp = sum(r["cost_gt"] > r["cost_pnp"] for r in rs)
    kept = sum(r["status"] == "refined" for r in rs)
    summary = [
        "", f"- refined pose kept on {kept} of {n} queries;",
        f"- the refined candidate is farther from the truth than PnP on {worse} of {n} queries "
        f"(median PnP {cm(np.median([r['pnp_err'][0] for r in rs]))} cm, median candidate "
        f"{cm(np.median([r['ref_err'][0] for r in rs]))} cm);",
        f"- the warping cost at the ground truth exceeds the cost at the refined candidate on "
        f"{gt_above} of {n} queries and the cost at the PnP pose on {gt_above_pnp}: where it does, "
        "the objective's minimum is not at the truth, i.e. the map, not the solver or the gate, "
        "limits the refinement;",
        f"- render at the ground truth: median PSNR {np.median([r['psnr_gt'] for r in rs]):.1f} dB "
        f"over rendered pixels ({np.median([r['psnr_gt_affine'] for r in rs]):.1f} dB after a "
        f"per-image affine colour fit, {np.median([r['psnr_gt_depth_ok'] for r in rs]):.1f} dB on "
        "the pixels whose rendered depth is within 2 cm of the sensor's), median blank "
        f"{np.median([r['blank_frac'] for r in rs]) * 100:.0f} %; a median "
        f"{np.median([r['saturated'] for r in rs]) * 100:.0f} % of the pixels lie beyond the "
        "robust scale at the truth, where the Geman-McClure cost is flat;",
        "- the nearest reference frame reprojected into the query with the sensor depth and the "
        "ground-truth poses (no map) agrees to a median "
        f"{np.median([r['psnr_ref'] for r in rs if r['psnr_ref'] is not None]):.1f} dB: the "
        "recording's own consistency (pose and time-sync error, exposure, blur, rolling shutter) "
        "bounds what a map rendered from the references can reach.",
    ]
    from jaxloc.eval import COVERAGE_CHI2_6DOF_95
    from scipy.stats import spearmanr

    cov_lines = ["", "Covariance as an error bar: Spearman rank correlation between the predicted "
                 "camera-centre std and the actual error, and the share of queries whose truth "
                 "lies in the 95 % ellipsoid (6 dof), for PnP's covariance at the PnP pose and "
                 "the refinement's (i.i.d. and block sandwich, robust-weighted as the solver "
                 "weighs) at the refined candidate.", "",
                 "| covariance | median predicted std (mm) | median error (mm) | rank corr. | "
                 "95 % coverage |", "|---|---|---|---|---|"]
    for key, err_key, label in (("cal_pnp", "pnp_err", "PnP"), ("cal_iid", "ref_err", "refined, i.i.d."),
                                ("cal_sandwich", "ref_err", "refined, block sandwich")):
        ok = [r for r in rs if r.get(key) is not None]
        if len(ok) < 3:
            continue
        sig = np.array([r[key][0] for r in ok])
        err = np.array([r[err_key][0] for r in ok])
        cov_lines.append(f"| {label} | {np.median(sig) * 1e3:.2f} | {np.median(err) * 1e3:.2f} | "
                         f"{spearmanr(sig, err).statistic:.2f} | "
                         f"{np.mean([r[key][1] <= COVERAGE_CHI2_6DOF_95 for r in ok]) * 100:.0f} % |")
    summary += cov_lines
    fig_path = RESULTS / f"{args.name}.png"
    RESULTS.mkdir(parents=True, exist_ok=True)
    figure(rows, fig_path)
    notes = "\n".join(agg + summary) + f"\n\n![diagnosis]({fig_path.name})\n"
    write_result(args.name, f"TUM fr1/rpy: why the refinement is rejected ({n} queries, split "
                 f"{args.split})", "\n".join(lines), notes)


if __name__ == "__main__":
    main()
