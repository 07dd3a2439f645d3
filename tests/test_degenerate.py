"""Degenerate queries end in a reasoned status, never a NaN pose, never a doubtful pose without
a warning (#20): random matches (a query outside the mapped region), one plane seen frontally
(must localise) or through a small patch (poorly constrained), a textureless image, and a
refinement whose output is NaN.

PnP-level cases use synthetic 2D-3D sets; the ``Localiser.localise`` cases run the real
matching and PnP on a stand-in map (random descriptors at known 3D points) with the
refinement replaced by a stub, so nothing is rendered or compiled."""

import json
import types

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from jaxloc import match, pnp
from jaxloc.eval import EvalConfig, Localiser
from jaxloc.features.base import Keypoints
from jaxloc.geometry import Camera
from jaxloc.pnp import DEFAULT_MIN_INLIERS, solve_pnp
from jaxloc.refine import STATUS_REFINED, STATUS_SOLVER_FAILED, RefineResult
from jaxloc.status import Status

CAMERA = Camera.create(300.0, 300.0, 299.5, 169.5, 600, 340)
_FRONTAL_M = 0.02      # frontal textured wall, 1 px noise, 150 inliers at 3 m
_FRONTAL_DEG = 0.2


def _T_world_cam():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix()
    T[:3, 3] = [0.3, -0.2, 0.5]
    return T


def _plane_matches(seed, m=300, tilt_deg=0.0, noise_px=1.0, box=((0, 0), (599, 339)),
                   outlier_ratio=0.0):
    """Matches on the plane through (0, 0, 3 m) (camera frame) tilted about the camera x axis by
    ``tilt_deg`` (0 = frontal), keypoints uniform in the pixel ``box``."""
    rng = np.random.default_rng(seed)
    th = np.radians(tilt_deg)
    n = np.array([0.0, np.sin(th), -np.cos(th)])
    uv = rng.uniform(box[0], box[1], (m, 2))
    rays = np.stack([(uv[:, 0] - 299.5) / 300, (uv[:, 1] - 169.5) / 300, np.ones(m)], 1)
    t = (n @ [0.0, 0.0, 3.0]) / (rays @ n)
    keep = (t > 0) & (t < 50)
    T = _T_world_cam()
    xyz_world = (rays * t[:, None]) @ T[:3, :3].T + T[:3, 3]
    uv = uv + rng.normal(scale=noise_px, size=uv.shape)
    out = rng.permutation(m)[:int(outlier_ratio * m)]
    uv[out] = rng.uniform([0, 0], [599, 339], (len(out), 2))
    return uv[keep], xyz_world[keep], T


def _errors(T_gt, T_est):
    t = float(np.linalg.norm(T_gt[:3, 3] - T_est[:3, 3]))
    return t, float(np.degrees(Rotation.from_matrix(T_gt[:3, :3].T @ T_est[:3, :3]).magnitude()))


# ----------------------------------------------------------------------------- PnP level

@pytest.mark.parametrize("m", [100, 300, 1000])
def test_random_matches_outside_the_map_fail(m):
    """Matches to random map points (a query outside the mapped region): no consensus."""
    rng = np.random.default_rng(m)
    res = solve_pnp(rng.uniform([0, 0], [599, 339], (m, 2)), rng.uniform(-3, 3, (m, 3)), CAMERA)
    assert res.status is Status.PNP_NO_CONSENSUS
    assert res.detail == f"{res.num_inliers} inliers of {m} < {DEFAULT_MIN_INLIERS} needed"
    assert res.covariance is None and res.warnings == ()


def test_few_inliers_among_random_matches_warn():
    """30 exact matches in 300 (the rest random): a pose, but one a chance consensus is not far
    from (< 2x the 20 inliers needed), so it comes with a warning."""
    rng = np.random.default_rng(4)
    uv, xyz, T = _plane_matches(4, m=30, tilt_deg=30.0, noise_px=0.0)
    uv = np.concatenate([uv, rng.uniform([0, 0], [599, 339], (270, 2))])
    xyz = np.concatenate([xyz, rng.uniform(-3, 3, (270, 3))])
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.status is Status.OK
    assert 30 <= res.num_inliers < 40
    assert res.warnings == (f"low inlier count ({res.num_inliers} of 300 matches, 20 needed)",)
    t_err, r_err = _errors(T, res.T_world_cam)
    assert t_err < 1e-3 and r_err < 1e-2  # the warning is about the odds, this pose is right


def test_frontal_textured_wall_localises_without_warning():
    """All points on one plane, seen frontally, half outliers: well posed; no warning."""
    uv, xyz, T = _plane_matches(0, outlier_ratio=0.5)
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.status is Status.OK and res.warnings == ()
    t_err, r_err = _errors(T, res.T_world_cam)
    assert t_err < _FRONTAL_M and r_err < _FRONTAL_DEG
    assert res.std_t_m < pnp.DEFAULT_WARN_STD_M / 5 and res.std_r_deg < pnp.DEFAULT_WARN_STD_DEG / 5


def test_grazing_plane_over_the_whole_image_is_well_posed():
    """A plane at 85 deg to the view still spans a range of depths across the image: the
    covariance says the pose is constrained, and it is."""
    uv, xyz, T = _plane_matches(1, tilt_deg=85.0)
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.status is Status.OK and res.warnings == ()
    t_err, r_err = _errors(T, res.T_world_cam)
    assert t_err < _FRONTAL_M and r_err < _FRONTAL_DEG


@pytest.mark.parametrize("case", ["small patch", "thin strip"])
def test_poorly_constrained_plane_warns(case):
    """All inliers on a small patch of a wall (weak perspective: distance and tilt trade off)
    or on a thin strip (nearly collinear, which ``_degenerate`` lets through): an ok pose with
    a 'poorly constrained' warning, and its error is within a few predicted sigmas."""
    if case == "small patch":
        uv, xyz, T = _plane_matches(2, box=((280, 150), (320, 190)))
    else:
        uv, xyz, T = _plane_matches(2, box=((0, 168), (599, 171)))
    res = solve_pnp(uv, xyz, CAMERA)
    assert res.status is Status.OK
    std_m, std_deg = res.std_t_m, res.std_r_deg
    assert std_m > pnp.DEFAULT_WARN_STD_M
    assert res.warnings == (f"poorly constrained pose (predicted std {std_m * 100:.1f} cm, "
                            f"{std_deg:.2f} deg; warn above 5 cm, 2 deg)",)
    t_err, _ = _errors(T, res.T_world_cam)
    assert t_err < 4 * std_m


def test_warning_bounds_are_parameters():
    uv, xyz, _ = _plane_matches(2, box=((280, 150), (320, 190)))
    assert solve_pnp(uv, xyz, CAMERA, warn_std_m=10.0, warn_std_deg=90.0).warnings == ()


# ----------------------------------------------------------------------------- Localiser level

class _FixedExtractor:
    """Stand-in extractor: returns the keypoints it was given, whatever the image."""

    def __init__(self, uv, descriptors):
        self.kps = Keypoints(np.asarray(uv, np.float32), np.asarray(descriptors, np.float32),
                             np.ones(len(uv), np.float32))

    def detect(self, rgb, max_keypoints):
        return self.kps


def _unit_rows(rng, n, d=16):
    x = rng.normal(size=(n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _map_points():
    """400 map points in front of the query camera at ``_T_world_cam()``:
    (uv (400, 2) their exact projections, xyz_world (400, 3), descriptors (400, 16))."""
    rng = np.random.default_rng(0)
    T = _T_world_cam()
    uv = rng.uniform([10, 10], [589, 329], (400, 2))
    z = rng.uniform(1.5, 5.0, 400)
    xyz_cam = np.stack([(uv[:, 0] - 299.5) / 300 * z, (uv[:, 1] - 169.5) / 300 * z, z], 1)
    return uv, xyz_cam @ T[:3, :3].T + T[:3, 3], _unit_rows(rng, 400)


def _localiser(extractor, refine_result=None, refine=True):
    """A Localiser over :func:`_map_points` (no neural map); the refinement, when on, is a stub
    that returns ``refine_result``."""
    _, xyz, desc = _map_points()
    loc = object.__new__(Localiser)
    loc.config = EvalConfig(refine=refine)
    loc.extractor, loc._match, loc._pnp = extractor, match, pnp
    loc._refine = types.SimpleNamespace(render_reference=lambda *a, **k: None,
                                        refine_pose=lambda *a, **k: refine_result)
    loc.map_xyz, loc.match_map = xyz, match.prepare_map(desc)
    loc.refine_config = types.SimpleNamespace(num_pixels=4096)
    loc.render_fn = loc.key = None
    return loc


def _exact_localiser(refine_result=None, refine=True):
    """Query keypoints = the exact projections of the map points, with their descriptors."""
    uv, _, desc = _map_points()
    return _localiser(_FixedExtractor(uv, desc), refine_result, refine)


def _frame():
    rgb = np.full((340, 600, 3), 0.5, np.float32)
    return types.SimpleNamespace(name="q0", camera=CAMERA, rgb=lambda: rgb)


def _refine_result(T, status, cov):
    return RefineResult(T_world_cam=np.asarray(T, np.float32), status=np.int32(status),
                        cost_initial=np.float32(0.01), cost_final=np.float32(np.nan),
                        num_valid=np.int32(3000), covariance=np.asarray(cov, np.float32),
                        num_steps=np.int32(5))


def _assert_clean_record(rec, *poses):
    json.dumps(rec, allow_nan=False)  # no NaN or inf anywhere in the record
    for T in poses:
        assert T is not None and np.all(np.isfinite(T))


def test_flat_grey_query_fails_with_the_keypoint_count():
    """A textureless view (flat grey) through the real SIFT: no keypoints, so no matching and
    no PnP; the status says why."""
    from jaxloc.features import get_extractor

    loc = _localiser(get_extractor("sift"))
    rec, T_pnp, T_ref, times = Localiser.localise(loc, _frame())
    assert rec["status"] == Status.PNP_TOO_FEW_MATCHES == "pnp failed: too few matches"
    assert rec["status_detail"] == "0 keypoints in the image, need at least 4 (a textureless view?)"
    assert (rec["num_keypoints"], rec["num_matches"], rec["inliers"]) == (0, 0, 0)
    assert rec["warnings"] == []
    assert T_pnp is None and T_ref is None and set(times) == {"features", "matching", "pnp",
                                                              "render", "refine"}
    json.dumps(rec, allow_nan=False)


def test_keypoints_without_usable_descriptors_fail_with_both_counts():
    """Keypoints whose descriptors are blank (a flat patch): no valid match; the detail gives
    the match and keypoint counts."""
    loc = _localiser(_FixedExtractor(_map_points()[0][:10], np.zeros((10, 16))))
    rec, T_pnp, T_ref, _ = Localiser.localise(loc, _frame())
    assert rec["status"] == Status.PNP_TOO_FEW_MATCHES
    assert rec["status_detail"] == "0 finite correspondences of 0 (need at least 4); 10 keypoints"
    assert T_pnp is None and T_ref is None


def test_query_outside_the_mapped_region_fails():
    """Query descriptors unrelated to the map's (another place): matches are random, PnP finds
    no consensus, no pose."""
    rng = np.random.default_rng(5)
    loc = _localiser(_FixedExtractor(rng.uniform([0, 0], [599, 339], (300, 2)),
                                     _unit_rows(rng, 300)))
    rec, T_pnp, T_ref, _ = Localiser.localise(loc, _frame())
    assert rec["status"] == Status.PNP_NO_CONSENSUS and rec["num_matches"] == 300
    assert rec["status_detail"] == f"{rec['inliers']} inliers of 300 < 20 needed"
    assert T_pnp is None and T_ref is None and rec["warnings"] == []


def test_pnp_only_record_has_no_warnings_and_the_pnp_std():
    loc, T = _exact_localiser(refine=False), _T_world_cam()
    rec, T_pnp, T_ref, _ = Localiser.localise(loc, _frame())
    assert rec["status"] == Status.PNP_ONLY and rec["inliers"] == 400 and rec["warnings"] == []
    # exact matches: the noise floor scales the information at the true pose
    uv, xyz, _ = _map_points()
    std = pnp.pose_std(pnp.pose_covariance(np.linalg.inv(T), uv, xyz, CAMERA.K()))
    assert (rec["pnp_std_t_m"], rec["pnp_std_r_deg"]) == pytest.approx(std, rel=1e-3)
    assert _errors(T, T_pnp)[0] < 1e-4 and T_ref is T_pnp
    _assert_clean_record(rec, T_pnp, T_ref)


@pytest.mark.parametrize("case", ["nan pose", "nan covariance", "solver failed"])
def test_nan_refinement_falls_back_to_the_pnp_pose(case):
    """A refinement that returns NaN (pose or covariance), even under a 'refined' status, ends
    as a fallback to the finite PnP pose, with the reason; no NaN in the record."""
    nan4, nan6 = np.full((4, 4), np.nan), np.full((6, 6), np.nan)
    out = {"nan pose": _refine_result(nan4, STATUS_REFINED, np.eye(6) * 1e-6),
           "nan covariance": _refine_result(_T_world_cam(), STATUS_REFINED, nan6),
           "solver failed": _refine_result(_T_world_cam(), STATUS_SOLVER_FAILED, nan6)}[case]
    loc, T = _exact_localiser(out), _T_world_cam()
    rec, T_pnp, T_ref, _ = Localiser.localise(loc, _frame())
    assert rec["status"] == Status.FALLBACK_SOLVER_FAILED == "fallback: solver failed"
    assert rec["status_detail"] == {
        "nan pose": "refined pose is not a finite rigid transform",
        "nan covariance": "refined pose's covariance is not finite",
        "solver failed": "the solver reported an error or a non-finite pose"}[case]
    assert T_ref is T_pnp and _errors(T, T_ref)[0] < 1e-4
    assert rec["cost_final"] is None and rec["cost_initial"] == pytest.approx(0.01)
    if case != "nan pose":
        assert rec["pose_std_t_m"] is None and rec["pose_std_r_deg"] is None
    _assert_clean_record(rec, T_pnp, T_ref)


def test_a_non_rigid_refined_pose_falls_back():
    T_bad = _T_world_cam()
    T_bad[:3, :3] *= 1.1  # a scaled rotation block: finite, not rigid
    loc = _exact_localiser(_refine_result(T_bad, STATUS_REFINED, np.eye(6) * 1e-6))
    rec, T_pnp, T_ref, _ = Localiser.localise(loc, _frame())
    assert rec["status"] == Status.FALLBACK_SOLVER_FAILED and T_ref is T_pnp
    assert rec["status_detail"] == "refined pose is not a finite rigid transform"


def test_a_refined_pose_far_from_the_inliers_falls_back_with_the_statistic():
    T_far = _T_world_cam()
    T_far[:3, 3] += [0.05, 0.0, 0.0]
    loc = _exact_localiser(_refine_result(T_far, STATUS_REFINED, np.eye(6) * 1e-6))
    rec, T_pnp, T_ref, _ = Localiser.localise(loc, _frame())
    assert rec["status"] == Status.FALLBACK_INCONSISTENT and T_ref is T_pnp
    assert rec["status_detail"] == (f"statistic {rec['consistency_stat']:.1f} > 16.81 "
                                    "(chi-square, 6 dof, 99 %)")
