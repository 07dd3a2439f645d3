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

from jaxloc import threads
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

DEFAULT_WARN_INLIER_FACTOR = 2.0
"""A pose with fewer than this many times the inliers needed is returned with a warning: the
failure bounds keep a margin of about 2x over a chance consensus, so a pose within 2x of them
could still be one (e.g. a query outside the mapped region whose random matches happen to
agree)."""
DEFAULT_WARN_STD_M = 0.05
DEFAULT_WARN_STD_DEG = 2.0
"""A pose whose predicted standard deviation (:func:`pose_covariance`) exceeds either bound is
returned with a warning: the inliers leave it poorly constrained (e.g. a plane seen at a
grazing angle, or all inliers in a small part of the image)."""
DEFAULT_TIGHT_BELOW_CORE_FRACTION = 0.5
"""The tight second RANSAC's pose (``solve_pnp(tight_threshold_px=)``) is weighed only when
the first is ambiguous: it failed, or fewer than this fraction of its wide-threshold inliers
lie within the polish core. A pose fitted to exact matches keeps most of its inliers in the
core (with Gaussian keypoint noise of sigma = core / 2 already 1 - e^-2 of them); the failure
the tight RANSAC exists for, a wide consensus gathered from near-miss matches, keeps few
there."""
MIN_NOISE_PX = 0.5
"""Floor on the keypoint noise that scales the covariance: no detector localises a keypoint
much better, and on noise-free data the fit's own residuals would predict zero uncertainty
for any geometry."""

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
        covariance: (6, 6) float64 of the pose (:func:`pose_covariance`) when ok, else None.
        warnings: why an ok pose may still be wrong (few inliers, poorly constrained); empty
            when there is no reason to doubt it.
        ambiguous: the wide RANSAC failed or kept few of its inliers in the polish core, so
            the tight RANSAC's pose was weighed against it (``solve_pnp(tight_threshold_px=)``);
            False without a tight RANSAC.
    """

    T_world_cam: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    status: Status
    detail: str = ""
    covariance: np.ndarray | None = None
    warnings: tuple[str, ...] = ()
    ambiguous: bool = False

    @property
    def ok(self) -> bool:
        return self.status is Status.OK

    @property
    def std_t_m(self) -> float | None:
        """Predicted standard deviation of the camera centre (m), None when failed."""
        return None if self.covariance is None else pose_std(self.covariance)[0]

    @property
    def std_r_deg(self) -> float | None:
        """Predicted standard deviation of the rotation angle (deg), None when failed."""
        return None if self.covariance is None else pose_std(self.covariance)[1]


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


def projection_jacobian(T_cam_world: np.ndarray, xyz_world: np.ndarray,
                        K: np.ndarray) -> np.ndarray:
    """(M, 2, 6) Jacobian of the projections ``pi(R M_i + t)`` (pixels) with respect to a left
    perturbation ``T_cam_world <- exp(delta) T_cam_world``, ``delta = (rho, phi)`` translation
    first (:mod:`jaxloc.geometry`): with ``p = R M_i + t``, ``dp/drho = I``,
    ``dp/dphi = -[p]_x`` and ``d(u, v)/dp = [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]``.
    """
    p = xyz_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    zero = np.zeros_like(z)
    d_uv_d_p = np.stack([np.stack([K[0, 0] / z, zero, -K[0, 0] * x / z**2], -1),
                         np.stack([zero, K[1, 1] / z, -K[1, 1] * y / z**2], -1)], 1)
    skew = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1),
                     np.stack([-y, x, zero], -1)], 1)  # [p]_x
    d_p_d_delta = np.concatenate([np.broadcast_to(np.eye(3), skew.shape), -skew], 2)
    return d_uv_d_p @ d_p_d_delta


def pose_covariance(T_cam_world: np.ndarray, uv_pixels: np.ndarray, xyz_world: np.ndarray,
                    K: np.ndarray, min_noise_px: float = MIN_NOISE_PX) -> np.ndarray:
    """(6, 6) Gauss-Newton covariance of a pose fitted to these (inlier) matches.

    ``Sigma = s^2 (J^T J)^-1`` with J the stacked :func:`projection_jacobian` (2M rows) and
    ``s`` the per-coordinate keypoint noise, estimated robustly from the residual norms
    (``median(r_i) / sqrt(2 ln 2)``, the median of a 2D Gaussian's norm; near-miss matches
    inside a wide inlier threshold do not inflate it), never below ``min_noise_px``. The
    tangent is the left perturbation of ``T_cam_world`` (translation first), i.e. a
    perturbation of ``T_world_cam`` in camera axes, so the trace of the translation block is
    the variance of the camera centre. All +inf when the matches do not fix the pose (fewer
    than 4, points behind the camera, or J^T J singular, e.g. collinear points).

    Keypoint errors are not independent: the matches in one part of the image share the map's
    error there (one misregistered surface, one badly exposed reference) and the query's
    (rolling shutter, blur). So the estimate is the larger, by camera-centre variance, of the
    one above and the block-clustered sandwich ``H^-1 M H^-1`` of the signed residuals of the
    inliers within 3 noise sigmas (:mod:`jaxloc.refine.covariance`, the same pixel blocks),
    which keeps whatever correlation lives within a block and reduces to the i.i.d. estimate
    where there is none.
    """
    if len(uv_pixels) < 4:
        return np.full((6, 6), np.inf)
    err, z = reprojection_errors(T_cam_world, uv_pixels, xyz_world, K)
    if np.any(z <= _MIN_DEPTH) or not np.all(np.isfinite(err)):
        return np.full((6, 6), np.inf)
    noise = max(float(np.median(err)) / np.sqrt(2 * np.log(2)), min_noise_px)
    J = projection_jacobian(T_cam_world, xyz_world, K)                        # (M, 2, 6)
    info_inv = _inverse_information(J.reshape(-1, 6))
    if info_inv is None:
        return np.full((6, 6), np.inf)
    iid = noise**2 * info_inv
    # the sandwich on the inliers' core (within 3 noise sigmas): a near-miss match inside a
    # wide RANSAC threshold is an outlier the polish did not fit, not correlated noise
    core = err <= _TRIM_SIGMAS * noise
    core_inv = _inverse_information(J[core].reshape(-1, 6)) if core.sum() >= 4 else None
    if core_inv is None:
        return iid
    sandwich = core_inv @ _block_meat(T_cam_world, uv_pixels[core], xyz_world[core], K,
                                      J[core]) @ core_inv
    return sandwich if np.trace(sandwich[:3, :3]) > np.trace(iid[:3, :3]) else iid


def _inverse_information(J: np.ndarray) -> np.ndarray | None:
    """``(J^T J)^-1`` of a stacked (2M, 6) Jacobian, None where it is singular."""
    info = J.T @ J
    scale = np.sqrt(np.maximum(np.diag(info), 1e-300))  # equilibrate metres against radians
    info_n = info / np.outer(scale, scale)
    if not np.all(np.isfinite(info_n)) or np.linalg.cond(info_n) > 1e12:
        return None
    return np.linalg.inv(info_n) / np.outer(scale, scale)


def _block_meat(T_cam_world, uv_pixels, xyz_world, K, J) -> np.ndarray:
    """``M = G / (G - 1) sum_b g_b g_b^T`` with ``g_b = sum_{i in b} J_i^T r_i`` over the
    pixel blocks of :data:`jaxloc.refine.covariance.BLOCK_PX` (G occupied blocks), ``r_i``
    the signed reprojection residuals and ``J`` their (M, 2, 6) Jacobian."""
    from jaxloc.refine.covariance import BLOCK_PX

    xyz_cam = xyz_world @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    proj = (xyz_cam @ np.asarray(K, np.float64).T)
    proj = proj[:, :2] / proj[:, 2:3]
    g = np.einsum("mki,mk->mi", J, uv_pixels - proj)                          # (M, 6)
    block = np.floor(np.asarray(uv_pixels) / BLOCK_PX).astype(np.int64)
    _, ids = np.unique(block[:, 0] + (1 << 20) * block[:, 1], return_inverse=True)
    gb = np.zeros((ids.max() + 1, 6))
    np.add.at(gb, ids.ravel(), g)
    G = len(gb)
    return gb.T @ gb * (G / max(G - 1, 1))


def pose_std(covariance: np.ndarray) -> tuple[float, float]:
    """(camera-centre std in m, rotation std in deg) of a (6, 6) pose covariance (translation
    first): the square roots of the traces of its two blocks."""
    cov = np.asarray(covariance, np.float64)
    t, r = np.trace(cov[:3, :3]), np.trace(cov[3:, 3:])
    return (float(np.sqrt(t)) if t >= 0 else np.inf,
            float(np.degrees(np.sqrt(r))) if r >= 0 else np.inf)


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
              tight_threshold_px: float | None = None,
              tight_below_core_fraction: float = DEFAULT_TIGHT_BELOW_CORE_FRACTION,
              warn_std_m: float = DEFAULT_WARN_STD_M,
              warn_std_deg: float = DEFAULT_WARN_STD_DEG) -> PnPResult:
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
        tight_below_core_fraction: the tight RANSAC's pose is weighed only when the first
            failed or keeps fewer than this fraction of its inliers within the polish core
            (:data:`DEFAULT_TIGHT_BELOW_CORE_FRACTION`, ``PnPResult.ambiguous``); > 1 = always
            when ``tight_threshold_px`` is given. The tight RANSAC runs on a thread beside
            the wide one either way, so that it costs no time where it is needed.
        warn_std_m, warn_std_deg: an ok pose whose predicted standard deviation
            (:func:`pose_covariance` of its inliers) exceeds either gets a warning.
    Returns:
        :class:`PnPResult`; an ok one with ``warnings`` when it has fewer than
        :data:`DEFAULT_WARN_INLIER_FACTOR` times the inliers needed or is poorly constrained.
        Correspondences with non-finite values are never inliers.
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

    two = tight_threshold_px is not None and tight_threshold_px < threshold_px
    ambiguous = False
    # the tight RANSAC starts beside the wide one, on another core, and is used only if the
    # wide one turns out ambiguous: the same result as running it after, in less time
    tight = threads.submit(hypothesis, float(tight_threshold_px)) if two else None
    T_cam_world, why = hypothesis(threshold_px)
    if two:
        n_core = 0 if T_cam_world is None else int(select(T_cam_world, core_px).sum())
        n_wide = 0 if T_cam_world is None else int(select(T_cam_world, threshold_px).sum())
        T_tight, _ = tight.result()
        ambiguous = T_cam_world is None or n_core < tight_below_core_fraction * n_wide
        if ambiguous:
            if T_tight is not None and (T_cam_world is None
                                        or select(T_tight, core_px).sum() > n_core):
                T_cam_world = T_tight
    if T_cam_world is None:
        return dataclasses.replace(_failed(m, *why), ambiguous=ambiguous)
    mask = select(T_cam_world, threshold_px)
    n_in = int(mask.sum())
    inliers = np.zeros(m, bool)
    inliers[np.flatnonzero(finite)[mask]] = True
    T_world_cam = orthonormalize(_invert(T_cam_world))
    need = max(int(min_inliers), int(np.ceil(min_inlier_ratio * m)), 4)
    if n_in < need:
        return PnPResult(T_world_cam, inliers, n_in, Status.PNP_NO_CONSENSUS,
                         f"{n_in} inliers of {m} < {need} needed", ambiguous=ambiguous)
    why = _degenerate(xyz_f[mask])
    if why is None and not is_rigid(T_world_cam):
        why = "pose is not rigid"
    if why is not None:
        return PnPResult(T_world_cam, inliers, n_in, Status.PNP_DEGENERATE, why,
                         ambiguous=ambiguous)
    cov = pose_covariance(T_cam_world, uv_f[mask], xyz_f[mask], K)
    return PnPResult(T_world_cam, inliers, n_in, Status.OK, covariance=cov,
                     warnings=_warnings(n_in, m, need, cov, warn_std_m, warn_std_deg),
                     ambiguous=ambiguous)


def _warnings(n_in: int, m: int, need: int, cov: np.ndarray, warn_std_m: float,
              warn_std_deg: float) -> tuple[str, ...]:
    """Why an ok pose may still be wrong (:class:`PnPResult` ``warnings``)."""
    out = []
    if n_in < DEFAULT_WARN_INLIER_FACTOR * need:
        out.append(f"low inlier count ({n_in} of {m} matches, {need} needed)")
    std_m, std_deg = pose_std(cov)
    if not (std_m <= warn_std_m and std_deg <= warn_std_deg):
        out.append(f"poorly constrained pose (predicted std {std_m * 100:.1f} cm, "
                   f"{std_deg:.2f} deg; warn above {warn_std_m * 100:g} cm, {warn_std_deg:g} deg)")
    return tuple(out)


__all__ = ["SOLVERS", "DEFAULT_SOLVER", "DEFAULT_MIN_INLIERS", "DEFAULT_MIN_INLIER_RATIO",
           "DEFAULT_WARN_INLIER_FACTOR", "DEFAULT_TIGHT_BELOW_CORE_FRACTION",
           "DEFAULT_WARN_STD_M", "DEFAULT_WARN_STD_DEG",
           "MIN_NOISE_PX", "PnPResult", "solve_pnp", "reprojection_errors",
           "projection_jacobian", "pose_covariance", "pose_std", "consistent_with_inliers"]
