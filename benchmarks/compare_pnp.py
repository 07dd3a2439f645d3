"""Compare RANSAC-PnP solvers on synthetic 2D-3D sets (accuracy and speed).

    python -m benchmarks.compare_pnp [--trials 5] [--solvers a,b,...]

Each case: the default synthetic camera (600 x 340, f = 300), M correspondences of which a
fraction are outliers (a random map point paired with a random pixel), inlier pixels with
Gaussian noise of sigma px; the pipeline is :func:`jaxloc.pnp.solve_pnp` with the paper's
settings (20k iterations, 12 px) and the LM polish. Reports per solver and case the median
translation / rotation error, the success rate (< 5 cm and < 1 deg, status ok) and the median
time per solve; ``(raw)`` rows skip jaxloc's LM polish (the solver's own output, which for
poselib / pycolmap / USAC already includes their local optimisation). ``poselib`` and
``pycolmap`` are skipped when not installed.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from jaxloc.geometry import Camera, pose_error
from jaxloc.pnp import SOLVERS, solve_pnp

CAMERA = Camera.create(300.0, 300.0, 299.5, 169.5, 600, 340)


def random_pose(rng: np.random.Generator) -> np.ndarray:
    """A random T_world_cam: camera within 1 m of the origin looking roughly along +z."""
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def synthetic_matches(rng: np.random.Generator, m: int, outlier_ratio: float, noise_px: float,
                      camera: Camera = CAMERA):
    """(uv (M,2), xyz_world (M,3), T_world_cam (4,4), is_inlier (M,)) for one query."""
    T_world_cam = random_pose(rng)
    uv_true = rng.uniform([0, 0], [camera.width - 1, camera.height - 1], (m, 2))
    z = rng.uniform(1.0, 6.0, m)
    xyz_cam = np.stack([(uv_true[:, 0] - float(camera.cx)) / float(camera.fx) * z,
                        (uv_true[:, 1] - float(camera.cy)) / float(camera.fy) * z, z], 1)
    xyz_world = xyz_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    uv = uv_true + rng.normal(scale=noise_px, size=uv_true.shape)
    n_out = int(round(outlier_ratio * m))
    out = rng.permutation(m)[:n_out]
    uv[out] = rng.uniform([0, 0], [camera.width - 1, camera.height - 1], (n_out, 2))
    is_inlier = np.ones(m, bool)
    is_inlier[out] = False
    return uv, xyz_world, T_world_cam, is_inlier


def available(solver: str) -> bool:
    try:
        if solver == "poselib":
            import poselib  # noqa: F401
        if solver == "pycolmap":
            import pycolmap  # noqa: F401
    except ImportError:
        return False
    return True


def compare(solvers, cases, trials: int, seed: int = 0):
    """One row per (case, solver, polish). Solvers take turns on each problem, so load changes
    on a shared machine hit them alike; times are medians over the trials."""
    rows = []
    variants = [(s, p) for s in solvers for p in (True, False)]
    for m, outlier_ratio, noise in cases:
        rng = np.random.default_rng(seed)
        problems = [synthetic_matches(rng, m, outlier_ratio, noise) for _ in range(trials)]
        stats = {v: ([], [], [], 0) for v in variants}
        for uv, xyz, T_gt, _ in problems:
            for solver, polish in variants:
                t0 = time.perf_counter()
                res = solve_pnp(uv, xyz, CAMERA, solver=solver, polish=polish)
                dt = time.perf_counter() - t0
                te, re = (float(x) for x in pose_error(T_gt, res.T_world_cam))
                t_err, r_err, times, ok = stats[(solver, polish)]
                t_err.append(te if res.ok else np.inf)
                r_err.append(re if res.ok else np.inf)
                times.append(dt)
                good = res.ok and te < 0.05 and re < 1.0
                stats[(solver, polish)] = (t_err, r_err, times, ok + good)
        for (solver, polish), (t_err, r_err, times, ok) in stats.items():
            r = dict(solver=solver + ("" if polish else " (raw)"), m=m, outliers=outlier_ratio,
                     noise=noise, t_err_cm=100 * float(np.median(t_err)),
                     r_err_deg=float(np.median(r_err)), success=ok / trials,
                     ms=1000 * float(np.median(times)))
            rows.append(r)
            print(f"| {r['solver']:20s} | {m:5d} | {outlier_ratio:.0%} | {noise:.1f} | "
                  f"{r['t_err_cm']:8.3f} | {r['r_err_deg']:7.4f} | {r['success']:4.0%} | "
                  f"{r['ms']:8.1f} |", flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--solvers", default=",".join(SOLVERS))
    ap.add_argument("--sizes", default="100,300,1000")
    ap.add_argument("--outliers", default="0.5,0.8")
    ap.add_argument("--noise", default="0.5,1.0")
    args = ap.parse_args()
    solvers = [s for s in args.solvers.split(",") if available(s)]
    cases = [(int(m), float(o), float(n)) for m in args.sizes.split(",")
             for o in args.outliers.split(",") for n in args.noise.split(",")]
    print("| solver | M | outliers | noise px | median t err cm | median R err deg | "
          "success (<5cm,<1deg) | median ms |")
    print("|---|---|---|---|---|---|---|---|")
    compare(solvers, cases, args.trials)


if __name__ == "__main__":
    main()
