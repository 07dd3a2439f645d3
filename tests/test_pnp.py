"""PnP-RANSAC: known-pose recovery, failure statuses, determinism, frame convention."""

import numpy as np
import pytest

from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera
from jaxloc.pnp import DEFAULT_MIN_INLIERS, SOLVERS, reprojection_errors, solve_pnp
from jaxloc.status import Status

CAMERA = Camera.create(300.0, 300.0, 299.5, 169.5, 600, 340)
_EXACT_M = 1e-6       # noise-free inliers: translation error (m)
_EXACT_DEG = 1e-5     # and rotation error (deg)
_NOISY_M = 0.02       # 1 px noise, 1-6 m depths, >= 200 inliers
_NOISY_DEG = 0.2


def pose_error(T_gt, T_est):
    """(camera-centre distance m, rotation angle deg) in float64 numpy."""
    from scipy.spatial.transform import Rotation
    t = np.linalg.norm(T_gt[:3, 3] - T_est[:3, 3])
    return t, np.degrees(Rotation.from_matrix(T_gt[:3, :3].T @ T_est[:3, :3]).magnitude())


def _pose(rng):
    from scipy.spatial.transform import Rotation
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def _matches(seed, m=400, outlier_ratio=0.5, noise_px=0.0):
    """Known-pose 2D-3D set: inliers project to uv (+ noise); outliers get random pixels."""
    rng = np.random.default_rng(seed)
    T_world_cam = _pose(rng)
    uv = rng.uniform([0, 0], [599, 339], (m, 2))
    z = rng.uniform(1.0, 6.0, m)
    xyz_cam = np.stack([(uv[:, 0] - 299.5) / 300 * z, (uv[:, 1] - 169.5) / 300 * z, z], 1)
    xyz_world = xyz_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    uv = uv + rng.normal(scale=noise_px, size=uv.shape) if noise_px else uv
    out = rng.permutation(m)[:int(outlier_ratio * m)]
    uv[out] = rng.uniform([0, 0], [599, 339], (len(out), 2))
    inlier = np.ones(m, bool)
    inlier[out] = False
    return uv, xyz_world, T_world_cam, inlier


def test_noise_free_half_outliers_exact():
    uv, xyz, T_gt, inlier = _matches(0)
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.status is Status.OK and res.status == "ok" and res.detail == ""
    assert res.warnings == () and res.covariance.shape == (6, 6)
    t_err, r_err = (float(x) for x in pose_error(T_gt, res.T_world_cam))
    assert t_err < _EXACT_M and r_err < _EXACT_DEG
    assert res.T_world_cam.dtype == np.float64 and res.T_world_cam.shape == (4, 4)
    assert np.all(res.inliers[inlier])  # every true inlier found
    # outliers are kept only where they land within 12 px by chance: check that directly
    err, _ = reprojection_errors(np.linalg.inv(T_gt), uv, xyz, CAMERA.K())
    np.testing.assert_array_equal(res.inliers, err < 12.0)
    assert res.num_inliers == res.inliers.sum()


@pytest.mark.parametrize("outlier_ratio", [0.5, 0.8])
def test_noisy_recovery(outlier_ratio):
    uv, xyz, T_gt, inlier = _matches(1, m=1000, outlier_ratio=outlier_ratio, noise_px=1.0)
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.ok
    t_err, r_err = (float(x) for x in pose_error(T_gt, res.T_world_cam))
    assert t_err < _NOISY_M and r_err < _NOISY_DEG
    assert res.inliers[inlier].mean() > 0.99


@pytest.mark.parametrize("solver", SOLVERS)
def test_every_solver_recovers_pose(solver):
    if solver in ("poselib", "pycolmap"):
        pytest.importorskip(solver)
    uv, xyz, T_gt, _ = _matches(2, m=300, outlier_ratio=0.5, noise_px=0.5)
    res = solve_pnp(uv, xyz, CAMERA, solver=solver)
    assert res.ok, res.status
    t_err, r_err = (float(x) for x in pose_error(T_gt, res.T_world_cam))
    assert t_err < _NOISY_M and r_err < _NOISY_DEG


def test_world_cam_convention():
    """T_world_cam maps camera to world: projecting xyz with its inverse gives the uv."""
    uv, xyz, T_gt, inlier = _matches(3, outlier_ratio=0.0)
    res = solve_pnp(uv, xyz, CAMERA)
    xyz_cam = (xyz - res.T_world_cam[:3, 3]) @ res.T_world_cam[:3, :3]
    uv_proj = xyz_cam[:, :2] / xyz_cam[:, 2:] * 300.0 + [299.5, 169.5]
    np.testing.assert_allclose(uv_proj, uv, atol=1e-6)


def test_too_few_matches_fail():
    uv, xyz, _, _ = _matches(4, m=3, outlier_ratio=0.0)
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.status is Status.PNP_TOO_FEW_MATCHES and res.status.failed
    assert res.num_inliers == 0 and res.inliers.shape == (3,)
    res = solve_pnp(uv[:0], xyz[:0], CAMERA)
    assert res.status is Status.PNP_TOO_FEW_MATCHES


def test_all_outliers_fail():
    rng = np.random.default_rng(5)
    m = 1000
    uv = rng.uniform([0, 0], [599, 339], (m, 2))
    xyz = rng.uniform([-3, -3, 1], [3, 3, 6], (m, 3))
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.status is Status.PNP_NO_CONSENSUS, (res.status, res.detail)
    assert res.num_inliers < DEFAULT_MIN_INLIERS


def test_non_finite_inputs():
    uv, xyz, T_gt, _ = _matches(6)
    res = solve_pnp(np.full_like(uv, np.nan), xyz, CAMERA)
    assert res.status is Status.PNP_TOO_FEW_MATCHES and "non-finite" in res.detail
    uv2, xyz2 = uv.copy(), xyz.copy()
    uv2[:5] = np.nan
    xyz2[5:10, 1] = np.inf
    res = solve_pnp(uv2, xyz2, CAMERA)  # a few bad rows: they are dropped, never inliers
    assert res.ok and not res.inliers[:10].any()
    assert float(pose_error(T_gt, res.T_world_cam)[0]) < _EXACT_M
    bad_cam = Camera.create(np.nan, 300.0, 299.5, 169.5, 600, 340)
    assert solve_pnp(uv, xyz, bad_cam).status is Status.PNP_BAD_CAMERA


def test_planar_scene():
    """All points on one (tilted) wall: P3P handles planar scenes; not flagged degenerate."""
    rng = np.random.default_rng(9)
    T_gt = _pose(rng)
    uv = rng.uniform([0, 0], [599, 339], (300, 2))
    xn, yn = (uv[:, 0] - 299.5) / 300, (uv[:, 1] - 169.5) / 300
    z = 3.0 / (1.0 - 0.3 * xn)  # the plane z = 3 + 0.3 x in the camera frame
    xyz = np.stack([xn * z, yn * z, z], 1) @ T_gt[:3, :3].T + T_gt[:3, 3]
    uv[:150] = rng.uniform([0, 0], [599, 339], (150, 2))
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.ok
    t_err, r_err = pose_error(T_gt, res.T_world_cam)
    assert t_err < _EXACT_M and r_err < _EXACT_DEG


def test_degenerate_collinear_points_fail():
    rng = np.random.default_rng(7)
    s = rng.uniform(0, 1, 50)
    xyz = np.stack([s, 0.5 * s, 2 + s], 1)
    uv = xyz[:, :2] / xyz[:, 2:] * 300 + [299.5, 169.5]
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.status is Status.PNP_DEGENERATE and "collinear" in res.detail, res.detail


@pytest.mark.parametrize("solver", ["usac-magsac", "opencv-p3p"])
def test_deterministic(solver):
    """Same inputs and seed -> bit-identical pose, whatever OpenCV's thread count."""
    import cv2

    uv, xyz, _, _ = _matches(8, m=500, outlier_ratio=0.8, noise_px=1.0)
    a = solve_pnp(uv, xyz, CAMERA, seed=3, solver=solver)
    threads = cv2.getNumThreads()
    try:
        cv2.setNumThreads(1)
        b = solve_pnp(uv, xyz, CAMERA, seed=3, solver=solver)
    finally:
        cv2.setNumThreads(threads)
    np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
    np.testing.assert_array_equal(a.inliers, b.inliers)


def test_bad_shapes_raise():
    with pytest.raises(JaxlocError):
        solve_pnp(np.zeros((5, 3)), np.zeros((5, 3)), CAMERA)
    with pytest.raises(JaxlocError):
        solve_pnp(np.zeros((5, 2)), np.zeros((5, 3)), CAMERA, solver="nope")


def test_consistency_test_accepts_noise_level_moves_and_rejects_large_ones():
    """The likelihood-ratio test against the inliers: a pose within the PnP noise passes,
    a pose moved by several noise-sigmas of the 2D-3D evidence fails."""
    from jaxloc.geometry import Camera, se3_exp
    from jaxloc.pnp import consistent_with_inliers, solve_pnp

    rng = np.random.default_rng(7)
    cam = Camera.create(300.0, 300.0, 299.5, 169.5, 600, 340)
    T_world_cam = np.asarray(se3_exp(np.array([0.1, -0.2, 0.3, 0.05, -0.1, 0.02])), np.float64)
    xyz_cam = np.c_[rng.uniform(-1.5, 1.5, 300), rng.uniform(-0.8, 0.8, 300), rng.uniform(1.5, 4, 300)]
    xyz_world = xyz_cam @ T_world_cam[:3, :3].T + T_world_cam[:3, 3]
    uv = xyz_cam[:, :2] / xyz_cam[:, 2:] * 300.0 + [299.5, 169.5] + rng.normal(0, 0.5, (300, 2))
    res = solve_pnp(uv, xyz_world, cam)
    assert res.ok
    ok, stat = consistent_with_inliers(T_world_cam, res.T_world_cam, uv, xyz_world, cam)
    assert ok and stat >= 0  # the true pose is compatible with its own noisy evidence
    moved = res.T_world_cam.copy()
    moved[:3, 3] += [0.01, 0.0, 0.0]  # 1 cm at 1.5-4 m = ~1 px on every point, >> 0.5 px noise
    ok, stat = consistent_with_inliers(moved, res.T_world_cam, uv, xyz_world, cam)
    assert not ok and stat > 100


def test_tight_threshold_prefers_the_pose_with_exact_matches():
    """A wrong pose (30 cm off) with 250 near-miss matches (2-6 px) wins the 12 px consensus
    over the true pose's 100 exact ones; the tight second RANSAC finds the true pose, which has
    more matches within the 2 px core."""
    rng = np.random.default_rng(13)
    T_gt = _pose(rng)
    T_wrong = T_gt.copy()
    T_wrong[:3, 3] += [0.3, -0.1, 0.2]
    blocks = []
    for T, n, lo, hi in [(T_gt, 100, 0.0, 0.3), (T_wrong, 250, 2.0, 6.0)]:
        uv = rng.uniform([20, 20], [579, 319], (n, 2))
        z = rng.uniform(2.0, 5.0, n)
        xyz_cam = np.stack([(uv[:, 0] - 299.5) / 300 * z, (uv[:, 1] - 169.5) / 300 * z, z], 1)
        ang = rng.uniform(0, 2 * np.pi, n)
        off = rng.uniform(lo, hi, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
        blocks.append((uv + off, xyz_cam @ T[:3, :3].T + T[:3, 3]))
    uv = np.concatenate([b[0] for b in blocks] + [rng.uniform([0, 0], [599, 339], (300, 2))])
    xyz = np.concatenate([b[1] for b in blocks] + [rng.uniform([-3, -3, 1], [3, 3, 6], (300, 3))])
    wide = solve_pnp(uv, xyz, CAMERA)
    assert float(pose_error(T_gt, wide.T_world_cam)[0]) > 0.1  # the failure mode
    res = solve_pnp(uv, xyz, CAMERA, tight_threshold_px=4.0)
    assert res.ok and res.ambiguous    # few of the wrong pose's inliers in the core
    t_err, r_err = (float(x) for x in pose_error(T_gt, res.T_world_cam))
    assert t_err < _NOISY_M and r_err < _NOISY_DEG
    # on clean data the tight RANSAC changes nothing
    uv, xyz, T_gt, _ = _matches(1, m=1000, outlier_ratio=0.5, noise_px=1.0)
    a, b = solve_pnp(uv, xyz, CAMERA), solve_pnp(uv, xyz, CAMERA, tight_threshold_px=4.0)
    assert float(pose_error(a.T_world_cam, b.T_world_cam)[0]) < 1e-3



def _count_ransacs(monkeypatch):
    import jaxloc.pnp as pnp

    calls, real = [], pnp._run_ransac
    monkeypatch.setattr(pnp, "_run_ransac", lambda *a: calls.append(a[5]) or real(*a))
    return calls


@pytest.mark.parametrize("outlier_ratio", [0.0, 0.7])
def test_unambiguous_pose_equals_the_wide_ransacs(monkeypatch, outlier_ratio):
    """Clean matches (1 px noise), with or without outliers: the first pose keeps most of its
    inliers in the 2 px core, so it is not ambiguous and the tight RANSAC's pose is not
    weighed: the pose is the wide RANSAC's alone (same inliers, same pose to float precision),
    and the one the always-weigh path returns too."""
    uv, xyz, T_gt, _ = _matches(2, m=800, outlier_ratio=outlier_ratio, noise_px=1.0)
    calls = _count_ransacs(monkeypatch)
    one = solve_pnp(uv, xyz, CAMERA, tight_threshold_px=4.0)
    assert sorted(calls) == [4.0, 12.0] and not one.ambiguous   # both ran, side by side
    wide = solve_pnp(uv, xyz, CAMERA)
    two = solve_pnp(uv, xyz, CAMERA, tight_threshold_px=4.0, tight_below_core_fraction=np.inf)
    assert two.ambiguous and wide.ok and one.ok and two.ok
    for other in (wide, two):
        np.testing.assert_array_equal(one.inliers, other.inliers)
        np.testing.assert_allclose(one.T_world_cam, other.T_world_cam, atol=1e-9)
    t_err, r_err = (float(x) for x in pose_error(T_gt, one.T_world_cam))
    assert t_err < _NOISY_M and r_err < _NOISY_DEG


def test_projection_jacobian_matches_finite_differences():
    """d pi(exp(delta) T_cam_world M) / d delta at 0 (translation first) against central
    differences of a perturbation built with scipy's rotation vector."""
    from scipy.spatial.transform import Rotation

    from jaxloc.pnp import projection_jacobian

    uv, xyz, T_world_cam, _ = _matches(11, m=20, outlier_ratio=0.0)
    T_cam_world = np.linalg.inv(T_world_cam)
    K = CAMERA.K()

    def project(delta):
        E = np.eye(4)
        E[:3, :3] = Rotation.from_rotvec(delta[3:]).as_matrix()
        E[:3, 3] = delta[:3]
        p = xyz @ (E @ T_cam_world)[:3, :3].T + (E @ T_cam_world)[:3, 3]
        return np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2],
                         K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], 1)

    h = 1e-6
    fd = np.stack([(project(h * e) - project(-h * e)) / (2 * h) for e in np.eye(6)], -1)
    np.testing.assert_allclose(projection_jacobian(T_cam_world, xyz, K), fd, rtol=1e-5, atol=1e-4)


def _exact_projections(seed: int, m: int):
    """A known pose and m points: (xyz_world, T_world_cam, T_cam_world, K, its OpenCV rvec,
    the points' exact projections uv (m, 2))."""
    import cv2

    _, xyz, T_world_cam, _ = _matches(seed, m=m, outlier_ratio=0.0)
    T_cam_world = np.linalg.inv(T_world_cam)
    K = CAMERA.K()
    rvec0 = cv2.Rodrigues(T_cam_world[:3, :3])[0]
    uv0 = cv2.projectPoints(xyz, rvec0, T_cam_world[:3, 3], K, None)[0].reshape(-1, 2)
    return xyz, T_world_cam, T_cam_world, K, rvec0, uv0


def test_pose_covariance_predicts_the_least_squares_spread():
    """Monte Carlo: plain least-squares poses (LM from the true pose) on 1 px noise scatter as
    the Gauss-Newton covariance predicts (camera centre and rotation angle, RMS)."""
    import cv2

    from jaxloc.pnp import pose_covariance, pose_std

    rng = np.random.default_rng(12)
    xyz, T_world_cam, T_cam_world, K, rvec0, uv0 = _exact_projections(12, 60)
    d_t, d_r, predicted = [], [], []
    for _ in range(200):
        uv = uv0 + rng.normal(size=uv0.shape)
        rvec, tvec = cv2.solvePnPRefineLM(xyz, uv, K, None, rvec0.copy(),
                                          T_cam_world[:3, 3].reshape(3, 1).copy())
        R = cv2.Rodrigues(rvec)[0]
        d_t.append(np.linalg.norm(-R.T @ tvec.ravel() - T_world_cam[:3, 3]))
        d_r.append(np.degrees(np.linalg.norm(cv2.Rodrigues(R @ T_cam_world[:3, :3].T)[0])))
        T_fit = np.eye(4)
        T_fit[:3, :3], T_fit[:3, 3] = R, tvec.ravel()
        predicted.append(pose_std(pose_covariance(T_fit, uv, xyz, K, min_noise_px=0.0)))
    std_m, std_deg = np.mean(predicted, 0)
    assert np.sqrt(np.mean(np.square(d_t))) == pytest.approx(std_m, rel=0.15)
    assert np.sqrt(np.mean(np.square(d_r))) == pytest.approx(std_deg, rel=0.15)


def test_pose_covariance_predicts_the_spread_under_block_correlated_noise():
    """Monte Carlo: keypoint noise shared by the matches of each 32 px block (a map error
    moving neighbours together) scatters least-squares poses far beyond the i.i.d. estimate;
    the block sandwich predicts the scatter (camera centre, RMS)."""
    import cv2

    from jaxloc.pnp import pose_covariance, pose_std, projection_jacobian
    from jaxloc.refine.covariance import BLOCK_PX

    rng = np.random.default_rng(13)
    xyz, T_world_cam, T_cam_world, K, rvec0, uv0 = _exact_projections(13, 3000)
    b = np.floor(uv0 / BLOCK_PX).astype(int)
    _, block = np.unique(b[:, 0] + 1000 * b[:, 1], return_inverse=True)
    J = projection_jacobian(T_cam_world, xyz, K).reshape(-1, 6)
    d_t, predicted, iid = [], [], []
    for _ in range(150):
        uv = uv0 + rng.normal(size=(block.max() + 1, 2))[block] + 0.2 * rng.normal(size=uv0.shape)
        rvec, tvec = cv2.solvePnPRefineLM(xyz, uv, K, None, rvec0.copy(),
                                          T_cam_world[:3, 3].reshape(3, 1).copy())
        R = cv2.Rodrigues(rvec)[0]
        d_t.append(np.linalg.norm(-R.T @ tvec.ravel() - T_world_cam[:3, 3]))
        T_fit = np.eye(4)
        T_fit[:3, :3], T_fit[:3, 3] = R, tvec.ravel()
        predicted.append(pose_std(pose_covariance(T_fit, uv, xyz, K, min_noise_px=0.0))[0])
        r = np.linalg.norm(uv - cv2.projectPoints(xyz, rvec, tvec, K, None)[0].reshape(-1, 2), axis=1)
        noise = np.median(r) / np.sqrt(2 * np.log(2))
        iid.append(np.sqrt(np.trace(noise**2 * np.linalg.inv(J.T @ J)[:3, :3])))
    rms = np.sqrt(np.mean(np.square(d_t)))
    assert np.mean(iid) < 0.5 * rms
    assert 0.6 * rms < np.mean(predicted) < 1.6 * rms


def test_pose_covariance_ignores_near_miss_matches():
    """Near-miss matches inside a wide RANSAC threshold (10 px off, 5 % of them) are outliers
    the polish does not fit: they leave the covariance as it is without them (the sandwich
    only sums the inliers' core); summed in, they would inflate it several times."""
    from jaxloc.pnp import pose_covariance, pose_std

    rng = np.random.default_rng(14)
    xyz, _, T_cam_world, K, _, uv0 = _exact_projections(13, 3000)
    uv = uv0 + 0.5 * rng.normal(size=uv0.shape)
    near_miss = uv.copy()
    near_miss[:150] += 10.0 * _unit_vectors(rng, 150)
    clean = pose_std(pose_covariance(T_cam_world, uv, xyz, K, min_noise_px=0.0))[0]
    with_near = pose_std(pose_covariance(T_cam_world, near_miss, xyz, K, min_noise_px=0.0))[0]
    assert clean <= with_near < 1.3 * clean


def _unit_vectors(rng, n):
    v = rng.normal(size=(n, 2))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def test_pose_covariance_is_infinite_without_a_unique_pose():
    from jaxloc.pnp import pose_covariance, pose_std

    s = np.linspace(0, 1, 30)
    xyz = np.stack([s, 0.5 * s, 2 + s], 1)  # collinear: rotation about the line is free
    uv = xyz[:, :2] / xyz[:, 2:] * 300 + [299.5, 169.5]
    assert pose_std(pose_covariance(np.eye(4), uv, xyz, CAMERA.K())) == (np.inf, np.inf)
    assert np.all(np.isinf(pose_covariance(np.eye(4), uv[:3], xyz[:3], CAMERA.K())))
    assert pose_std(np.full((6, 6), np.nan)) == (np.inf, np.inf)
