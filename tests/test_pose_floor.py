"""Tests of the map's error floor under a pose's covariance (jaxloc.pose_floor)."""

import dataclasses
import json
import types

import numpy as np
import pytest

from jaxloc.eval import COVERAGE_CHI2_6DOF_95
from jaxloc.geometry import se3_exp
from jaxloc.pnp import pose_std
from jaxloc.errors import JaxlocError
from jaxloc.pose_floor import (PoseFloor, excess_variance, floor_from_records, read_floor,
                               tangent_error)
from jaxloc.status import Status

_MC_COVERAGE_TOL = 0.02  # 3 binomial stds of a 95 % share over the 4000 test draws, rounded up


def _unit(rng, k):
    v = rng.normal(size=(k, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


_FLOOR = PoseFloor(pnp=(1e-6, 2e-5), refined=(3e-7, 4e-6), num_pnp=9, num_refined=4)


def test_read_floor_round_trip(tmp_path):
    path = tmp_path / "pose_floor.json"
    path.write_text(json.dumps(_FLOOR.to_json()))
    got = read_floor(path)
    assert got == _FLOOR and got.to_json() == _FLOOR.to_json()


@pytest.mark.parametrize("text", [
    "", '{"pnp": [1e-06, 2e-0', "[1, 2]", '"floor"',
    json.dumps({k: v for k, v in _FLOOR.to_json().items() if k != "refined"}),
    json.dumps({**_FLOOR.to_json(), "pnp": [1e-6]}),
    json.dumps({**_FLOOR.to_json(), "refined": [-1e-6, 0.0]}),
    json.dumps({**_FLOOR.to_json(), "pnp": ["a", 0.0]}),
    json.dumps({**_FLOOR.to_json(), "num_pnp": "nine"}),
], ids=["empty", "cut-off", "list", "string", "no-refined", "short", "negative", "text",
        "count"])
def test_unreadable_floor_is_one_line_naming_the_file(tmp_path, text):
    path = tmp_path / "pose_floor.json"
    path.write_text(text)
    with pytest.raises(JaxlocError) as e:
        read_floor(path)
    msg = str(e.value)
    assert "\n" not in msg and str(path) in msg and "delete it to recalibrate" in msg


def test_excess_variance_closed_form():
    """Errors of norm a with a predicted variance trace b^2: the floor is (a^2 - b^2) / 3 per
    axis, for either block; none where the prediction already exceeds the error."""
    rng = np.random.default_rng(0)
    k, a_t, b_t, a_r, b_r = 7, 0.012, 0.005, 0.02, 0.03
    eps = np.concatenate([a_t * _unit(rng, k), a_r * _unit(rng, k)], 1)
    cov = np.broadcast_to(np.diag([b_t**2 / 3] * 3 + [b_r**2 / 3] * 3), (k, 6, 6))
    var_t, var_r = excess_variance(eps, cov)
    np.testing.assert_allclose(var_t, (a_t**2 - b_t**2) / 3, rtol=1e-12)
    assert var_r == 0.0
    assert excess_variance(np.zeros((0, 6)), np.zeros((0, 6, 6))) == (0.0, 0.0)


def test_floor_adds_in_quadrature():
    """The floored covariance's camera-centre std is sqrt(std^2 + 3 s_t^2)."""
    cov = np.diag([1e-6, 4e-6, 9e-6, 1e-4, 1e-4, 1e-4])
    floor = PoseFloor(pnp=(2e-5, 3e-5), refined=(1e-6, 1e-6), num_pnp=3, num_refined=0)
    std_t = pose_std(floor.add_to(cov, refined=False))[0]
    np.testing.assert_allclose(std_t, np.sqrt(14e-6 + 3 * 2e-5), rtol=1e-12)
    np.testing.assert_allclose(floor.add_to(cov, refined=True)[3, 3], 1e-4 + 1e-6, rtol=1e-12)
    assert PoseFloor.from_json(floor.to_json()) == floor
    # read back from its file it gives the same dict: eval resumes a run only on an equal identity
    import json
    assert json.loads(json.dumps(floor.to_json())) == floor.to_json()


def _random_covariances(rng, k):
    """Anisotropic 6x6 covariances whose scale spans a decade (queries differ in how well
    their matches constrain them)."""
    A = rng.normal(size=(k, 6, 6)) * np.array([1e-3] * 3 + [2e-3] * 3)[:, None]
    return (A @ A.transpose(0, 2, 1)) * rng.uniform(0.1, 1.0, (k, 1, 1))


def _draws(rng, covs, s_t, s_r):
    e = np.stack([rng.multivariate_normal(np.zeros(6), c) for c in covs])
    m = rng.normal(size=(len(covs), 6)) * np.array([s_t] * 3 + [s_r] * 3)
    return e + m


def test_floor_restores_the_95_coverage_of_a_known_map_error():
    """Monte Carlo: each query's error is its measurement noise (its covariance) plus a map
    error of known per-axis std. The floor estimated on held-out draws recovers that std, and
    the floored 95 % ellipsoids hold the truth for 95 % of new draws; unfloored, far fewer."""
    rng = np.random.default_rng(1)
    s_t, s_r = 4e-3, 3e-3
    held_covs = _random_covariances(rng, 400)
    var_t, var_r = excess_variance(_draws(rng, held_covs, s_t, s_r), held_covs)
    np.testing.assert_allclose(np.sqrt([var_t, var_r]), [s_t, s_r], rtol=0.1)
    floor = PoseFloor(pnp=(var_t, var_r), refined=(var_t, var_r), num_pnp=400, num_refined=400)

    covs = _random_covariances(rng, 4000)
    eps = _draws(rng, covs, s_t, s_r)

    def coverage(cov_of):
        d2 = [e @ np.linalg.solve(cov_of(c), e) for e, c in zip(eps, covs)]
        return np.mean(np.array(d2) <= COVERAGE_CHI2_6DOF_95)

    assert abs(coverage(lambda c: floor.add_to(c, refined=False)) - 0.95) < _MC_COVERAGE_TOL
    assert coverage(lambda c: c) < 0.6


def test_floor_from_records_per_source():
    """Held-out records: the PnP floor from every PnP pose, the refined one from the kept
    refinements only, the PnP floor for refined poses when none was kept."""
    rng = np.random.default_rng(2)
    T_world_cam_gt = np.asarray(se3_exp(np.array([0.3, -0.1, 2.0, 0.2, 0.5, -0.3])), np.float64)
    frames = [types.SimpleNamespace(T_world_cam=T_world_cam_gt)] * 4

    def est(eps):  # T_cam_world_gt = exp(eps) T_cam_world_est
        return T_world_cam_gt @ np.asarray(se3_exp(eps), np.float64)

    eps_pnp = np.concatenate([0.01 * _unit(rng, 4), 0.004 * _unit(rng, 4)], 1)
    eps_ref = np.concatenate([0.002 * _unit(rng, 4), 0.001 * _unit(rng, 4)], 1)
    for e in eps_pnp:
        np.testing.assert_allclose(tangent_error(T_world_cam_gt, est(e)), e, atol=1e-9)
    zero = np.zeros((6, 6)).tolist()
    statuses = [Status.REFINED, Status.REFINED, Status.FALLBACK_INCONSISTENT, Status.PNP_ONLY]
    records = [{"status": s.value, "T_world_cam_pnp": est(ep), "covariance_pnp": zero,
                "T_world_cam": est(er) if s is Status.REFINED else est(ep), "covariance": zero}
               for s, ep, er in zip(statuses, eps_pnp, eps_ref)]
    floor = floor_from_records(records, frames)
    np.testing.assert_allclose(floor.pnp, [0.01**2 / 3, 0.004**2 / 3], rtol=1e-6)
    np.testing.assert_allclose(floor.refined, [0.002**2 / 3, 0.001**2 / 3], rtol=1e-6)
    assert (floor.num_pnp, floor.num_refined) == (4, 2)
    for r in records:
        r["status"] = Status.FALLBACK_INCONSISTENT.value
    assert floor_from_records(records, frames).refined == floor.pnp



def test_localiser_reports_the_floored_covariance_of_the_returned_pose():
    """A Localiser with a floor: the returned pose's covariance (PnP's with refinement off,
    the refinement's where it is kept, PnP's where it falls back) is the measured one plus
    the floor of its source; ``covariance_pnp`` stays as measured."""
    from test_degenerate import _T_world_cam, _exact_localiser, _frame, _refine_result

    from jaxloc.eval import Localiser
    from jaxloc.refine import STATUS_REFINED

    floor = PoseFloor(pnp=(1e-4, 2e-4), refined=(1e-6, 2e-6), num_pnp=3, num_refined=1)
    cov_refined = np.eye(6) * 1e-7
    T_far = _T_world_cam()
    T_far[:3, 3] += [0.05, 0.0, 0.0]  # inconsistent with the inliers: falls back to PnP
    for refine, out, want_refined in (
            (False, None, False),
            (True, _refine_result(_T_world_cam(), STATUS_REFINED, cov_refined), True),
            (True, _refine_result(T_far, STATUS_REFINED, cov_refined), False)):
        loc = _exact_localiser(out, refine=refine)
        loc.pose_floor = floor
        if want_refined:  # the float32 stub pose is a hair off the exact matches' own
            loc.config = dataclasses.replace(loc.config, check_consistency=False)
        rec, *_ = Localiser.localise(loc, _frame())
        assert (rec["status"] == Status.REFINED) == want_refined
        measured = cov_refined if want_refined else np.array(rec["covariance_pnp"])
        np.testing.assert_allclose(rec["covariance"], floor.add_to(measured, want_refined),
                                   rtol=1e-6, atol=1e-12)


def test_localise_without_leaves_out_the_given_points_only_for_that_call():
    """Leave one out: the frame is matched against the map without the given rows, by PnP
    alone; the Localiser's map and configuration are as before afterwards."""
    from test_degenerate import _exact_localiser, _frame, _map_points

    from jaxloc.eval import Localiser

    _, _, desc = _map_points()
    loc = _exact_localiser(refine=True)
    loc.keep, loc.map_desc, loc.retrieval = np.arange(len(desc)), desc, None
    full, config = loc.match_map, loc.config
    rec, T_pnp, T_ref, _ = Localiser.localise_without(loc, _frame(), np.arange(150))
    # the left-out points' keypoints match elsewhere at random: a chance inlier or two at most
    assert len(desc) - 150 <= rec["inliers"] <= len(desc) - 150 + 3
    rec_all, *_ = Localiser.localise_without(loc, _frame(), np.arange(0))
    assert rec_all["inliers"] == len(desc)
    assert rec["status"] == Status.PNP_ONLY and T_ref is T_pnp
    assert loc.match_map is full and loc.config is config


def test_calibrate_leaves_each_reference_own_matchable_rows_out(tmp_path):
    """calibrate on a run with held-out frames and a retrieval index: every held-out frame is
    localised by the whole pipeline, and each left-out training reference is matched without
    exactly its own keypoint points' rows of the prepared map (points the score filter
    dropped, row -1, are not rows); the floor counts every frame."""
    from jaxloc.pose_floor import calibrate
    from jaxloc.retrieval import RetrievalIndex, save_index

    names = [f"f{i}" for i in range(6)]
    frames = [types.SimpleNamespace(name=n, T_world_cam=np.eye(4)) for n in names]
    scene = types.SimpleNamespace(references=frames)
    (tmp_path / "train.json").write_text(json.dumps({"holdout_frames": ["f1", "f4"]}))
    point_index = np.arange(40, dtype=np.int64)  # 10 keypoint points per training reference
    point_ref = np.repeat(np.arange(4), 10).astype(np.int32)
    save_index(RetrievalIndex(words=np.eye(4, 8, dtype=np.float32),
                              idf=np.ones(4, np.float32),
                              ref_vectors=np.eye(4, dtype=np.float32),
                              point_index=point_index, point_ref=point_ref), tmp_path)
    keep = np.setdiff1d(np.arange(45), np.arange(0, 45, 3))  # every third point filtered out
    row_of_point = np.full(45, -1, np.int64)
    row_of_point[keep] = np.arange(len(keep))

    def rec():
        return {"T_world_cam_pnp": np.eye(4), "covariance_pnp": np.eye(6) * 1e-6,
                "status": "pnp_only"}

    left_out = []
    loc = types.SimpleNamespace(
        batch_size=1, keep=keep,
        localise_batch=lambda batch: [(rec(), np.eye(4), np.eye(4), None) for _ in batch],
        localise_without=lambda frame, rows: (left_out.append((frame.name, np.asarray(rows)))
                                              or (rec(), np.eye(4), np.eye(4), None)))
    floor = calibrate(loc, tmp_path, scene, max_leave_one_out=4)
    train = [n for n in names if n not in ("f1", "f4")]
    assert [n for n, _ in left_out] == train
    for j, (_, rows) in enumerate(left_out):
        want = row_of_point[10 * j:10 * (j + 1)]
        np.testing.assert_array_equal(np.sort(rows), np.sort(want[want >= 0]))
    assert floor.num_pnp == 2 + 4 and floor.pnp == (0.0, 0.0)


def test_a_later_run_of_the_same_configuration_reads_the_floor_kept_with_the_map(
        tmp_path, monkeypatch):
    """eval's floor: calibrated once per scene, map and configuration (the run identity) and
    kept in the map's folder; a later run with a fresh --out reads it, another configuration
    calibrates its own, and a kept file that does not read is calibrated again."""
    from jaxloc import eval as jeval
    from jaxloc import pose_floor

    calls = []
    monkeypatch.setattr(pose_floor, "calibrate",
                        lambda loc, run_dir, scene: calls.append(run_dir) or _FLOOR)
    map_dir = tmp_path / "map"
    map_dir.mkdir()
    ident = {"map_digest": "abc", "eval_config": {"retrieval_k": None}}
    outs = [tmp_path / f"out{i}" for i in range(4)]
    for o in outs:
        o.mkdir()
    loc = object.__new__(jeval.Localiser)  # calibrate is stubbed: never used
    assert jeval._pose_floor(loc, map_dir, None, outs[0], ident) == _FLOOR
    assert jeval._pose_floor(loc, map_dir, None, outs[1], dict(ident)) == _FLOOR
    assert len(calls) == 1
    assert read_floor(outs[1] / pose_floor.FLOOR_JSON) == _FLOOR
    (kept,) = (map_dir / "pose_floor").iterdir()
    other = dict(ident, eval_config={"retrieval_k": 0})
    assert jeval._pose_floor(loc, map_dir, None, outs[2], other) == _FLOOR
    assert len(calls) == 2 and len(list((map_dir / "pose_floor").iterdir())) == 2
    kept.write_text('{"pnp": [1e-06')  # cut off
    assert jeval._pose_floor(loc, map_dir, None, outs[3], ident) == _FLOOR
    assert len(calls) == 3 and read_floor(kept) == _FLOOR
