"""Initial pose from 2D-3D matches: PnP in a RANSAC loop, then a non-linear polish (Sec. 3.3).

The pose minimises the reprojection error of the matches (Eq. 8-9),

    r_i = || p_i - pi(R M(i) + t) ||_2,      E(R, t) = sum_i r_i,

inside RANSAC (the paper: 20k iterations; the released code: 12 px threshold), followed by a
Levenberg-Marquardt polish on the inliers (``cv2.solvePnPRefineLM``, trimmed to the inliers'
core, see :func:`_polish`), one re-selection of the inliers at the same threshold with the
polished pose, and a final polish on that set.

Solvers (``solver=``), all well-kept libraries; see ``benchmarks/compare_pnp.py`` for the
measured comparison that picked :data:`DEFAULT_SOLVER`:

* ``"opencv-p3p" | "opencv-epnp" | "opencv-sqpnp"``: classic ``cv2.solvePnPRansac`` with that
  minimal solver; deterministic through ``cv2.setRNGSeed(seed)``.
* ``"usac-magsac" | "usac-accurate"``: OpenCV's USAC presets (``flags=cv2.USAC_MAGSAC``,
  ``cv2.USAC_ACCURATE``; USAC seeds its own generator, so it is deterministic too).
* ``"poselib"``, ``"pycolmap"``: LO-RANSAC of PoseLib / COLMAP (optional packages).

OpenCV returns ``rvec, tvec`` of ``T_cam_world``; :class:`PnPResult` holds ``T_world_cam``.
Every data-dependent failure (too few matches, no consensus, non-finite data, degenerate pose)
is a result with a ``PNP_*`` :class:`jaxloc.status.Status` and a ``detail`` string, never an
exception, so a localisation run goes on.
"""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np

from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, is_rigid, orthonormalize
from jaxloc.status import Status

SOLVERS = ("opencv-p3p", "opencv-epnp", "opencv-sqpnp", "usac-magsac", "usac-accurate",
           "poselib", "pycolmap")
DEFAULT_SOLVER = "usac-magsac"
"""Picked by ``python -m benchmarks.compare_pnp`` (match counts, outlier ratios and noise
levels crossed; its output has the figures): after the polish every solver reaches the same
pose, so the choice is on time. Classic RANSAC with 5-point samples (EPnP, SQPnP) runs all
its iterations at high outlier ratios; USAC-MAGSAC is as accurate as the fastest, has the best
worst case and needs no package beyond OpenCV."""

DEFAULT_MIN_INLIERS = 20
DEFAULT_MIN_INLIER_RATIO = 0.01
"""A pose needs ``max(min_inliers, ceil(min_inlier_ratio * M))`` inliers. At a 12 px threshold
a wrong pose keeps its sample points plus the wrong matches that land near their projection
by chance, and RANSAC maximises that count: on pure-outlier sets the best consensus grows as
a few points plus a small fraction of M. The two bounds keep a margin of about 2x over it,
while a genuine pose from many matches, even with few correct ones, clears them."""

_LM_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 50, 1e-12)
_MIN_DEPTH = 1e-6  # points at or behind the camera centre are never inliers
_TRIM_ROUNDS = 3  # trimmed LM rounds per polish
_TRIM_SIGMAS = 3.0  # the polish fits inliers with r < 3 sigma (robust noise estimate) ...
_TRIM_FLOOR_PX = 0.1  # ... but never cuts below 0.1 px (noise-free data: sigma ~ 0)
_MIN_CORE = 6  # fewer core points -> fit all inliers


@dataclasses.dataclass(frozen=True)
class PnPResult:
    """Outcome of :func:`solve_pnp` for one query.

    Attributes:
        T_world_cam: (4, 4) float64 camera-to-world pose; when failed, the rejected pose
            if there was one, else the identity.
        inliers: (M,) bool, inliers of the returned pose at the threshold.
        num_inliers: ``inliers.sum()``.
        status: ``Status.OK`` or one of the ``Status.PNP_*`` failures.
        detail: what exactly failed (e.g. the inlier count against the count needed); "" when
            ok.
    """

    T_world_cam: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    status: Status
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status is Status.OK


def _failed(m: int, status: Status, detail: str) -> PnPResult:
    return PnPResult(np.eye(4), np.zeros(m, bool), 0, status, detail)


def _pose_from_cv(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """OpenCV (rvec, tvec) of T_cam_world -> (4, 4) float64 T_cam_world."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3))[0]
    T[:3, 3] = np.asarray(tvec, np.float64).reshape(3)
    return T


def _cv_from_pose(T_cam_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return cv2.Rodrigues(T_cam_world[:3, :3])[0], T_cam_world[:3, 3].reshape(3, 1).copy()


def _invert(T: np.ndarray) -> np.ndarray:
    """Rigid inverse in float64 numpy (geometry.invert_pose is jnp: float32 without x64)."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def reprojection_errors(T_cam_world: np.ndarray, uv_pixels: np.ndarray, xyz_world: np.ndarray,
                        K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel residuals r_i of Eq. 8 and camera depths z_i, float64.

    Args:
        T_cam_world: (4, 4) world-to-camera pose.
        uv_pixels: (M, 2) observed keypoints.
        xyz_world: (M, 3) matched map points.
        K: (3, 3) intrinsics.
    Returns:
        (errors (M,), depth_z (M,)); errors are +inf where depth_z <= 0.
    """
    xyz_cam = xyz_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    z = xyz_cam[:, 2]
    zs = np.where(z > _MIN_DEPTH, z, 1.0)
    uv = np.stack([K[0, 0] * xyz_cam[:, 0] / zs + K[0, 2],
                   K[1, 1] * xyz_cam[:, 1] / zs + K[1, 2]], 1)
    err = np.linalg.norm(uv - uv_pixels, axis=1)
    return np.where(z > _MIN_DEPTH, err, np.inf), z


# ----------------------------------------------------------------------------- RANSAC back-ends
# Each returns T_cam_world (4, 4) float64 and an (M,) bool inlier mask, or None (no model).

def _ransac_opencv(uv, xyz, K, flag, iterations, threshold_px, confidence, seed):
    cv2.setRNGSeed(seed)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        xyz, uv, K, None, iterationsCount=iterations, reprojectionError=threshold_px,
        confidence=confidence, flags=flag)
    if not ok or inl is None:
        return None
    mask = np.zeros(len(uv), bool)
    mask[np.asarray(inl).reshape(-1)] = True
    return _pose_from_cv(rvec, tvec), mask


def _ransac_usac(uv, xyz, K, method, iterations, threshold_px, confidence, seed):
    # The preset flags (cv2.USAC_MAGSAC: MAGSAC++ scoring + sigma-consensus LO;
    # cv2.USAC_ACCURATE: MSAC + graph-cut LO) go through the same cv2.solvePnPRansac call.
    # USAC seeds its own generator (state 0), so it is deterministic without the seed;
    # cv2.setRNGSeed is still set for its polishers.
    flag = {"magsac": cv2.USAC_MAGSAC, "accurate": cv2.USAC_ACCURATE}[method]
    return _ransac_opencv(uv, xyz, K, flag, iterations, threshold_px, confidence, seed)


def _camera_dims(K):
    return int(round(2 * K[0, 2] + 1)), int(round(2 * K[1, 2] + 1))


def _ransac_poselib(uv, xyz, K, iterations, threshold_px, confidence, seed):
    try:
        import poselib
    except ImportError as e:  # optional dependency
        raise JaxlocError("pnp: solver 'poselib' needs `pip install poselib`; or use "
                          f"solver='{DEFAULT_SOLVER}'") from e
    w, h = _camera_dims(K)
    cam = {"model": "PINHOLE", "width": w, "height": h,
           "params": [K[0, 0], K[1, 1], K[0, 2], K[1, 2]]}
    ransac = {"max_iterations": iterations, "min_iterations": min(100, iterations),
              "success_prob": confidence, "max_reproj_error": threshold_px, "seed": seed}
    pose, info = poselib.estimate_absolute_pose(uv, xyz, cam, ransac, {})
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = pose.R, pose.t
    return T, np.asarray(info["inliers"], bool)


def _ransac_pycolmap(uv, xyz, K, iterations, threshold_px, confidence, seed):
    try:
        import pycolmap
    except ImportError as e:
        raise JaxlocError("pnp: solver 'pycolmap' needs `pip install pycolmap`; or use "
                          f"solver='{DEFAULT_SOLVER}'") from e
    w, h = _camera_dims(K)
    cam = pycolmap.Camera(model="PINHOLE", width=w, height=h,
                          params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
    opts = pycolmap.AbsolutePoseEstimationOptions()
    opts.ransac.max_error = threshold_px
    opts.ransac.max_num_trials = iterations
    opts.ransac.min_num_trials = min(100, iterations)
    opts.ransac.min_inlier_ratio = 0.01
    opts.ransac.confidence = confidence
    opts.ransac.random_seed = seed
    out = pycolmap.estimate_and_refine_absolute_pose(uv, xyz, cam, opts)
    if out is None:
        return None
    T = np.eye(4)
    T[:3, :4] = out["cam_from_world"].matrix()
    return T, np.asarray(out["inlier_mask"], bool)


def _run_ransac(solver, uv, xyz, K, iterations, threshold_px, confidence, seed):
    if solver.startswith("opencv-"):
        flag = {"opencv-p3p": cv2.SOLVEPNP_P3P, "opencv-epnp": cv2.SOLVEPNP_EPNP,
                "opencv-sqpnp": cv2.SOLVEPNP_SQPNP}[solver]
        return _ransac_opencv(uv, xyz, K, flag, iterations, threshold_px, confidence, seed)
    if solver.startswith("usac-"):
        return _ransac_usac(uv, xyz, K, solver[5:], iterations, threshold_px, confidence, seed)
    if solver == "poselib":
        return _ransac_poselib(uv, xyz, K, iterations, threshold_px, confidence, seed)
    return _ransac_pycolmap(uv, xyz, K, iterations, threshold_px, confidence, seed)


# ----------------------------------------------------------------------------- polish
def _refine_lm(T_cam_world, uv, xyz, K, mask):
    """cv2.solvePnPRefineLM on the masked matches (least squares on Eq. 8)."""
    rvec, tvec = _cv_from_pose(T_cam_world)
    rvec, tvec = cv2.solvePnPRefineLM(xyz[mask], uv[mask], K, None, rvec, tvec, _LM_CRITERIA)
    T = _pose_from_cv(rvec, tvec)
    return T if np.all(np.isfinite(T)) else T_cam_world


def _polish(T_cam_world, uv, xyz, K, mask, rounds: int = _TRIM_ROUNDS,
            max_core_px: float = np.inf):
    """Trimmed LM polish on the inliers ``mask``.

    A 12 px threshold lets wrong matches that land near their projection by chance into the
    inlier set, and plain least squares on them biases the pose (mm-level on exact data). So
    each round fits only the inliers' core, ``r_i < max(3 sigma, floor)`` with the robust
    noise estimate ``sigma = 1.4826 median_inliers(r_i)`` (MAD), capped at ``max_core_px``,
    then recomputes the residuals. The cap matters when many near-miss matches (a neighbouring
    keypoint, a point across a depth edge) sit at 2-12 px: they inflate the MAD, and without
    the cap the polish fits them (synthetic scene, 7 queries: median 1.0 cm uncapped, 0.8 cm
    at 4 px, 0.4 cm at 2 px).
    """
    for _ in range(rounds):
        err, _ = reprojection_errors(T_cam_world, uv, xyz, K)
        sigma = 1.4826 * float(np.median(err[mask]))
        core = mask & (err < min(max(_TRIM_SIGMAS * sigma, _TRIM_FLOOR_PX), max_core_px))
        if core.sum() < _MIN_CORE:
            core = mask
        T_cam_world = _refine_lm(T_cam_world, uv, xyz, K, core)
    return T_cam_world


CONSISTENCY_CHI2_6DOF_99 = 16.81
"""99 % quantile of the chi-square distribution with 6 degrees of freedom."""


def consistent_with_inliers(T_world_cam_candidate: np.ndarray, T_world_cam_pnp: np.ndarray,
                            uv_pixels: np.ndarray, xyz_world: np.ndarray, camera: Camera,
                            chi2: float = CONSISTENCY_CHI2_6DOF_99,
                            core_px: float | None = None) -> tuple[bool, float]:
    """Likelihood-ratio test of a candidate pose against the PnP inliers' evidence.

    With the PnP pose the least-squares fit of the M inlier reprojections, noise variance
    ``s2 = SSE_pnp / (M - 6)``, a pose is compatible at the chosen confidence when
    ``(SSE_candidate - SSE_pnp) / s2 <= chi2`` (6 degrees of freedom). A refined pose that
    moves further than the 2D-3D evidence allows is rejected. ``core_px`` restricts the test
    to the inliers within that error at the PnP pose (the set the polish fitted, see
    :func:`solve_pnp`), so near-miss matches do not inflate ``s2``.

    Returns (compatible, statistic).
    """
    uv = np.asarray(uv_pixels, np.float64)
    xyz = np.asarray(xyz_world, np.float64)
    m = len(uv)
    if m < 7:
        return True, 0.0  # too little evidence to object
    K = camera.K()
    e_pnp, _ = reprojection_errors(_invert(np.asarray(T_world_cam_pnp, np.float64)), uv, xyz, K)
    e_new, _ = reprojection_errors(_invert(np.asarray(T_world_cam_candidate, np.float64)), uv, xyz, K)
    if core_px is not None:
        core = e_pnp < core_px
        if core.sum() < 7:
            return True, 0.0
        e_pnp, e_new, m = e_pnp[core], e_new[core], int(core.sum())
    sse_pnp = float(np.sum(np.minimum(e_pnp, 1e6) ** 2))
    sse_new = float(np.sum(np.minimum(e_new, 1e6) ** 2))
    s2 = max(sse_pnp / (m - 6), 1e-12)
    stat = (sse_new - sse_pnp) / s2
    return bool(stat <= chi2), float(stat)


def _degenerate(xyz_inliers: np.ndarray) -> str | None:
    """Reason the inlier structure cannot fix a pose (all points (nearly) on one line)."""
    c = xyz_inliers - xyz_inliers.mean(0)
    s = np.linalg.svd(c, compute_uv=False)
    if s[0] <= 0 or s[1] < 1e-6 * s[0]:
        return "inlier 3D points are collinear"
    return None


def solve_pnp(uv_pixels: np.ndarray, xyz_world: np.ndarray, camera: Camera,
              iterations: int = 20000, threshold_px: float = 12.0, *,
              solver: str = DEFAULT_SOLVER, min_inliers: int = DEFAULT_MIN_INLIERS,
              min_inlier_ratio: float = DEFAULT_MIN_INLIER_RATIO,
              confidence: float = 0.9999, polish: bool = True,
              polish_threshold_px: float | None = None, seed: int = 0,
              tight_threshold_px: float | None = None) -> PnPResult:
    """Camera pose from 2D-3D matches: RANSAC PnP + LM polish (Sec. 3.3, Eq. 8-9).

    Args:
        uv_pixels: (M, 2) query keypoints (u = column, v = row).
        xyz_world: (M, 3) matched map points in world coordinates.
        camera: query intrinsics (no distortion).
        iterations: maximum RANSAC iterations (the paper: 20k); RANSAC stops earlier once
            ``confidence`` is reached.
        threshold_px: inlier threshold on r_i in pixels (the released code: 12).
        solver: one of :data:`SOLVERS`.
        min_inliers, min_inlier_ratio: fewer inliers than ``max(min_inliers,
            ceil(min_inlier_ratio * M))`` -> ``Status.PNP_NO_CONSENSUS`` (see
            :data:`DEFAULT_MIN_INLIER_RATIO` for the reasoning).
        confidence: RANSAC success probability for early stopping.
        polish: run the LM polish + inlier re-selection.
        polish_threshold_px: the polish fits only inliers with r_i below this (default
            ``threshold_px / 6``, i.e. 2 px for the paper's 12 px): the wide RANSAC threshold
            finds the consensus, the tight one keeps near-miss matches out of the final fit.
        seed: RANSAC random seed (same inputs + seed -> same result).
        tight_threshold_px: optional second RANSAC at this tighter threshold (e.g. 4 px).
            Both hypotheses are polished and the one with more keypoints inside the polish
            core (``polish_threshold_px``, 2 px by default) is kept; its inliers are still
            taken at ``threshold_px``. A wide threshold lets near-miss and wrong matches (a
            twin of a repeated texture, a neighbouring keypoint) vote, so a wrong pose can
            gather the larger 12 px consensus while the true pose has more matches that are
            really exact; on clean data both agree, and
            where correct matches are noisier than the tight threshold its RANSAC finds the
            smaller core and the wide one is kept. None = one RANSAC (the paper's).
    Returns:
        :class:`PnPResult`. Correspondences with non-finite values are never inliers.
    """
    if solver not in SOLVERS:
        raise JaxlocError(f"pnp: unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
    uv = np.asarray(uv_pixels, np.float64)
    xyz = np.asarray(xyz_world, np.float64)
    if uv.ndim != 2 or uv.shape[1] != 2 or xyz.shape != (uv.shape[0], 3):
        raise JaxlocError(f"pnp: expected uv_pixels (M, 2) and xyz_world (M, 3), got {uv.shape} "
                          f"and {xyz.shape}; pass one 3D point per keypoint")
    m = uv.shape[0]
    K = camera.K()
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        return _failed(m, Status.PNP_BAD_CAMERA, "camera intrinsics are not finite and positive")
    finite = np.isfinite(uv).all(1) & np.isfinite(xyz).all(1)
    n_finite = int(finite.sum())
    if n_finite < 4:
        why = "non-finite" if n_finite < m else "need at least 4"
        return _failed(m, Status.PNP_TOO_FEW_MATCHES,
                       f"{n_finite} finite correspondences of {m} ({why})")
    uv_f = np.ascontiguousarray(uv[finite])
    xyz_f = np.ascontiguousarray(xyz[finite])
    core_px = threshold_px / 6.0 if polish_threshold_px is None else float(polish_threshold_px)

    def select(T, thr):  # inliers of T at thr
        err, _ = reprojection_errors(T, uv_f, xyz_f, K)
        return err < thr

    def hypothesis(thr):  # RANSAC at thr + polish -> (T_cam_world, None) or (None, failure)
        try:
            found = _run_ransac(solver, uv_f, xyz_f, K, int(iterations), float(thr),
                                float(confidence), int(seed))
        except (cv2.error, RuntimeError, ValueError) as e:  # solvers reject degenerate inputs
            msg = (str(e).strip().splitlines() or [type(e).__name__])[-1][:120]
            return None, (Status.PNP_SOLVER_ERROR, msg)
        if found is None:
            return None, (Status.PNP_NO_CONSENSUS, "RANSAC found no model")
        T, mask = found
        if not np.all(np.isfinite(T)):
            return None, (Status.PNP_DEGENERATE, "non-finite pose")
        if polish and mask.sum() >= 4:
            T = _polish(T, uv_f, xyz_f, K, mask, max_core_px=core_px)
            reselected = select(T, thr)
            if reselected.sum() >= 4 and not np.array_equal(reselected, mask):
                T = _polish(T, uv_f, xyz_f, K, reselected, max_core_px=core_px)
        return T, None

    T_cam_world, why = hypothesis(threshold_px)
    if tight_threshold_px is not None and tight_threshold_px < threshold_px:
        T_tight, _ = hypothesis(float(tight_threshold_px))
        if T_tight is not None and (T_cam_world is None or select(T_tight, core_px).sum()
                                    > select(T_cam_world, core_px).sum()):
            T_cam_world = T_tight
    if T_cam_world is None:
        return _failed(m, *why)
    mask = select(T_cam_world, threshold_px)
    n_in = int(mask.sum())
    inliers = np.zeros(m, bool)
    inliers[np.flatnonzero(finite)[mask]] = True
    T_world_cam = orthonormalize(_invert(T_cam_world))
    need = max(int(min_inliers), int(np.ceil(min_inlier_ratio * m)), 4)
    if n_in < need:
        return PnPResult(T_world_cam, inliers, n_in, Status.PNP_NO_CONSENSUS,
                         f"{n_in} inliers of {m} < {need} needed")
    why = _degenerate(xyz_f[mask])
    if why is None and not is_rigid(T_world_cam):
        why = "pose is not rigid"
    if why is not None:
        return PnPResult(T_world_cam, inliers, n_in, Status.PNP_DEGENERATE, why)
    return PnPResult(T_world_cam, inliers, n_in, Status.OK)


__all__ = ["SOLVERS", "DEFAULT_SOLVER", "DEFAULT_MIN_INLIERS", "DEFAULT_MIN_INLIER_RATIO",
           "PnPResult", "solve_pnp",
           "reprojection_errors"]
