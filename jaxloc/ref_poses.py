"""Reference poses made consistent with the images before the map is built
(``TrainConfig.refine_ref_poses``).

A recording's poses (motion capture, SLAM) are good globally but off by a few millimetres and
a fraction of a degree from frame to frame (calibration, clock offset, interpolation); a map
built by back-projecting each reference with its own pose then disagrees with itself, and
every view it renders is blurred by that disagreement. This stage:

1. measures the relative pose of every training reference to the next ``EDGE_HOPS`` ones in
   scene order by direct RGB-D alignment (:func:`jaxloc.rgbd_align.align_pair`, started at
   the recorded relative pose); a pair that does not converge, or whose alignment moved the
   recorded relative pose by more than :data:`MAX_CORRECTION_M` / :data:`MAX_CORRECTION_DEG`
   (a wrong basin, too little overlap), is dropped;
2. solves the pose graph (:func:`jaxloc.pose_graph.solve_pose_graph`) of those edges
   (``EDGE_SIGMA``) with the recorded poses as priors (``PRIOR_SIGMA``, loose): the relative
   poses follow the images, the whole follows the recording (same frame, same scale);
3. places each held-out frame the same way against its training neighbours, whose poses are
   then fixed: its image never moves a training pose, so the held-out frames still feed
   nothing of the map. Its aligned pose gives ``psnr_holdout_aligned`` (the map rendered at
   the held-out pose that agrees with the references, the NeRF--/BARF evaluation protocol);
   ``psnr_holdout`` stays at the recorded pose.

Cached in ``RUN/ref_poses.npz`` with the references' identity and the alignment settings, so
a rerun resumes past it.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from jaxloc.geometry import rotation_error_deg
from jaxloc.io import atomic_savez
from jaxloc.pose_graph import solve_pose_graph
from jaxloc.provenance import accept_cache
from jaxloc.rgbd_align import AlignConfig, align_pair, relative_pose

REF_POSES_FILE = "ref_poses.npz"
EDGE_HOPS = 1
"""Each training reference is aligned to the next this many (more: redundant edges, slower)."""
EDGE_SIGMA = np.array([0.002] * 3 + [0.002] * 3)
"""Std (m, rad) of a direct-alignment relative pose."""
PRIOR_SIGMA = np.array([0.02] * 3 + [0.02] * 3)
"""Std (m, rad) of a recorded pose, loose: it fixes the gauge and the slow part."""
MAX_CORRECTION_M = 0.10
MAX_CORRECTION_DEG = 10.0


def measure_edge(a, b, T_world_a, T_world_b, config: AlignConfig):
    """``T_b_a`` aligned from frames ``a``, ``b`` = (rgb float [0, 1], depth, camera), or None
    (not converged, or moved beyond the plausibility bound)."""
    T0 = relative_pose(T_world_a, T_world_b)
    al = align_pair(a[0], a[1], b[0], b[1], a[2], T0, config)
    if not al.ok:
        return None
    d = np.linalg.inv(T0) @ al.T_b_a
    if (np.linalg.norm(d[:3, 3]) > MAX_CORRECTION_M
            or float(rotation_error_deg(T0[:3, :3], al.T_b_a[:3, :3])) > MAX_CORRECTION_DEG):
        return None
    return al.T_b_a


def align_training_poses(frames, T_world_cams, config: AlignConfig = AlignConfig(),
                         hops: int = EDGE_HOPS) -> tuple[np.ndarray, dict]:
    """Poses (n, 4, 4) of the training ``frames`` (scene order; each (rgb, depth, camera))
    after the pose graph of steps 1-2, and a summary."""
    T = np.stack([np.asarray(t, np.float64) for t in T_world_cams])
    n = len(T)
    ij, meas, tried = [], [], 0
    for i in range(n):
        for j in range(i + 1, min(i + hops, n - 1) + 1):
            tried += 1
            m = measure_edge(frames[i], frames[j], T[i], T[j], config)
            if m is not None:
                ij.append((i, j))
                meas.append(m)
    if not ij:
        return T, {"edges": 0, "edges_tried": tried, "converged": True}
    out, ok = solve_pose_graph(T, np.arange(n), T, np.tile(PRIOR_SIGMA, (n, 1)), np.array(ij),
                               np.stack(meas), np.tile(EDGE_SIGMA, (len(ij), 1)))
    return out, {"edges": len(ij), "edges_tried": tried, "converged": ok,
                 **correction_summary(T, out)}


def align_to_fixed(frame, T_world_init, neighbours, config: AlignConfig = AlignConfig()
                   ) -> np.ndarray:
    """Pose of ``frame`` (rgb, depth, camera) against ``neighbours`` ((rgb, depth, camera),
    T_world fixed) by step 3; the recorded pose where no neighbour aligns."""
    T0 = np.asarray(T_world_init, np.float64)
    targets, sigmas = [T0], [PRIOR_SIGMA]
    for nb, T_world_nb in neighbours:
        m = measure_edge(frame, nb, T0, T_world_nb, config)
        if m is not None:
            targets.append(np.asarray(T_world_nb, np.float64) @ m)
            sigmas.append(EDGE_SIGMA)
    if len(targets) == 1:
        return T0
    out, _ = solve_pose_graph(T0[None], np.zeros(len(targets), int), np.stack(targets),
                              np.stack(sigmas), np.zeros((0, 2), int), np.zeros((0, 4, 4)),
                              np.zeros((0, 6)))
    return out[0]


def correction_summary(T_before: np.ndarray, T_after: np.ndarray) -> dict:
    """Median and max moves of the camera centres (m) and rotations (deg)."""
    dt = np.linalg.norm(T_before[:, :3, 3] - T_after[:, :3, 3], axis=1)
    dr = np.asarray(rotation_error_deg(T_before[:, :3, :3], T_after[:, :3, :3]), np.float64)
    return {"move_m_median": float(np.median(dt)), "move_m_max": float(dt.max()),
            "rotate_deg_median": float(np.median(dr)), "rotate_deg_max": float(dr.max())}


def _as_float(rgb: np.ndarray) -> np.ndarray:
    return rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb


def aligned_poses(refs, train_idx, holdout_idx, out_dir: Path, *, rebuild: bool = False,
                  config: AlignConfig = AlignConfig()) -> tuple[list, list, dict]:
    """(training poses, held-out poses, summary) for :class:`jaxloc.train.References`
    ``refs`` whose frames have scene indices ``train_idx`` / ``holdout_idx``; cached in
    ``out_dir/ref_poses.npz``."""
    path = Path(out_dir) / REF_POSES_FILE
    provenance = {"scene": refs.identity, "train_idx": [int(i) for i in train_idx],
                  "holdout_idx": [int(i) for i in holdout_idx],
                  "align": dataclasses.asdict(config), "hops": EDGE_HOPS,
                  "edge_sigma": EDGE_SIGMA.tolist(), "prior_sigma": PRIOR_SIGMA.tolist()}
    if path.is_file():
        with np.load(path) as z:
            recorded = json.loads(z["provenance"].tobytes())
            if accept_cache(path, "reference pose cache", recorded, provenance, rebuild):
                return list(z["train"]), list(z["holdout"]), json.loads(z["summary"].tobytes())
    frames = [(_as_float(r), d, c) for r, d, c in zip(refs.rgbs, refs.depths, refs.cameras)]
    print(f"refine_ref_poses: aligning {len(frames)} training references "
          f"({EDGE_HOPS} neighbours each)", file=sys.stderr)
    T_train, summary = align_training_poses(frames, refs.T_world_cams, config)
    T_hold = []
    for f, h in zip(refs.holdout, holdout_idx):
        before = [k for k, i in enumerate(train_idx) if i < h][-1:]
        after = [k for k, i in enumerate(train_idx) if i > h][:1]
        d = np.asarray(f.depth(), np.float32)
        nbs = [(frames[k], T_train[k]) for k in before + after]
        T_hold.append(align_to_fixed((f.rgb(), np.where(np.isfinite(d), d, 0), f.camera),
                                     f.T_world_cam, nbs, config))
    T_hold_arr = np.stack(T_hold) if T_hold else np.zeros((0, 4, 4))
    if T_hold:
        rec = np.stack([np.asarray(f.T_world_cam, np.float64) for f in refs.holdout])
        summary["holdout"] = correction_summary(rec, T_hold_arr)
    atomic_savez(path, train=T_train, holdout=T_hold_arr,
                 summary=np.frombuffer(json.dumps(summary).encode(), np.uint8),
                 provenance=np.frombuffer(json.dumps(provenance).encode(), np.uint8))
    return list(T_train), list(T_hold_arr), summary
