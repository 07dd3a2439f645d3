"""Metrics and outputs of jaxloc.report against hand-computed values."""

import json

import numpy as np

from jaxloc import report
from jaxloc.geometry import quaternion_to_rotation, se3_exp


def _q(t, r, pt, pr, status="refined"):
    return {"t_err_m": t, "r_err_deg": r, "pnp_t_err_m": pt, "pnp_r_err_deg": pr, "status": status}


def test_summarise_counts_failures_as_misses():
    qs = [_q(0.01, 0.5, 0.03, 1.0), _q(0.04, 3.0, 0.06, 1.0), _q(0.2, 20.0, 0.2, 20.0), _q(None, None, None, None, "failed")]
    s = report.summarise(qs)
    assert s["num_queries"] == 4 and s["num_failed"] == 1
    assert s["recall_2cm_2deg"] == 0.25
    assert s["recall_5cm_5deg"] == 0.5
    assert s["recall_10cm_10deg"] == 0.5
    assert s["pnp_recall_5cm_5deg"] == 0.25
    # median of (0.01, 0.04, 0.2, inf) = (0.04 + 0.2) / 2
    assert abs(s["median_t_m"] - 0.12) < 1e-12
    json.dumps(s)  # JSON-serialisable


def test_median_all_failed_is_null():
    assert report.median([None, None]) is None
    assert report.median([]) is None


def test_poses_txt_is_world_to_camera(tmp_path):
    T_world_cam = np.asarray(se3_exp(np.array([0.3, -0.2, 1.0, 0.1, 0.5, -0.2])), dtype=np.float64)
    report.write_poses(tmp_path / "poses.txt", [("results/frame000001.jpg", T_world_cam)])
    name, *vals = (tmp_path / "poses.txt").read_text().split()
    q, t = np.array(vals[:4], float), np.array(vals[4:], float)
    T_cam_world = np.linalg.inv(T_world_cam)
    np.testing.assert_allclose(np.asarray(quaternion_to_rotation(q)), T_cam_world[:3, :3], atol=1e-7)
    np.testing.assert_allclose(t, T_cam_world[:3, 3], atol=1e-7)
    assert name == "results/frame000001.jpg" and q[0] >= 0


def test_plots_and_table(tmp_path):
    qs = [_q(0.01 * i, 0.1 * i, 0.02 * i, 0.2 * i) for i in range(1, 6)] + [_q(None, None, None, None)]
    report.plot_error_cdf(qs, tmp_path / "cdf.png")
    assert (tmp_path / "cdf.png").stat().st_size > 5000
    s = report.summarise(qs)
    s["s_per_query"] = 0.5
    md = report.markdown_table(s, "t")
    assert "| refined | 3.50 cm" in md  # median of 1..5 cm and inf -> 3.5 cm


def test_warned_queries_are_counted_and_listed():
    """num_warned counts the queries with a pose and a warning; summary.md lists them (at most
    MAX_LISTED_WARNINGS, then how many more)."""
    qs = [dict(_q(0.01, 0.5, 0.01, 0.5), name=f"q{i}", warnings=["low inlier count (30 of 300 "
                                                                   "matches, 20 needed)"])
          for i in range(report.MAX_LISTED_WARNINGS + 2)]
    qs += [dict(_q(0.01, 0.5, 0.01, 0.5), name="fine", warnings=[]),
           dict(_q(None, None, None, None, "pnp failed: no consensus"), name="lost",
                warnings=["x"])]
    s = report.summarise(qs)
    assert s["num_warned"] == report.MAX_LISTED_WARNINGS + 2 and s["num_failed"] == 1
    s.update(s_per_query=0.5, queries=qs)
    md = report.markdown_table(s, "t").splitlines()
    assert f"{len(qs)} queries, 1 failed, {report.MAX_LISTED_WARNINGS + 2} with warnings; " \
           "0.500 s per query after compilation" in md
    listed = [line for line in md if line.startswith("- ")]
    assert listed[0] == "- q0: low inlier count (30 of 300 matches, 20 needed)"
    assert listed[-1] == "- ... and 2 more (results.json)"
    assert len(listed) == report.MAX_LISTED_WARNINGS + 1
    assert report.summarise(qs[-2:])["num_warned"] == 0  # no warning, or no pose
    assert "Warnings:" not in report.markdown_table(dict(report.summarise(qs[-2:]),
                                                         s_per_query=0.5), "t")
