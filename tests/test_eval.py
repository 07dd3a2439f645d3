"""End to end: generate a tiny synthetic scene, train a map, localise, check the outputs.

Marked slow (about two minutes on 2 cores); CI runs it. Also: resumption from per-query
records, one-line CLI errors.
"""

import dataclasses
import json

import numpy as np
import pytest

from jaxloc import eval as jeval
from jaxloc.configs import get_preset
from jaxloc.data import load_scene
from jaxloc.data.synthetic import generate
from jaxloc.features import get_extractor
from jaxloc.train import train_map

RESULT_KEYS = {"median_t_m", "median_r_deg", "recall_2cm_2deg", "recall_5cm_5deg",
               "recall_10cm_10deg", "pnp_median_t_m", "pnp_median_r_deg", "pnp_recall_5cm_5deg",
               "num_queries", "num_failed", "s_per_query", "s_per_query_stages", "queries"}
QUERY_KEYS = {"name", "t_err_m", "r_err_deg", "pnp_t_err_m", "pnp_r_err_deg", "inliers", "status"}


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("e2e")
    # 224x128, 32 references, 50 steps: the same checks as at 320x180 / 64 / 80 (recall 0.8
    # against the 0.6 floor, refined median 1.2 mm against PnP's 25 mm), a fifth less CPU
    generate(root / "scene", seed=3, width=224, height=128, num_references=32, num_queries=5,
             progress=False)
    scene = load_scene("replica", data_dir=root / "scene")
    ex = get_extractor("sift")
    cfg = dataclasses.replace(get_preset("cpu"), steps=50)
    nmap = train_map(scene, cfg, root / "map", ex, progress=False)
    out = root / "eval"
    results = jeval.evaluate(scene, nmap, ex, out, jeval.EvalConfig(score_threshold=0.0),
                             progress=False)
    return root, scene, nmap, ex, out, results


@pytest.mark.slow
def test_end_to_end_outputs_and_accuracy(tiny_run):
    root, scene, _, _, out, results = tiny_run
    on_disk = json.loads((out / "results.json").read_text())
    assert RESULT_KEYS <= set(on_disk)
    assert set(on_disk["s_per_query_stages"]) == set(jeval.STAGES)
    assert on_disk["num_queries"] == 5 and len(on_disk["queries"]) == 5
    assert all(QUERY_KEYS <= set(q) for q in on_disk["queries"])
    for name in ("poses.txt", "summary.md", "error_cdf.png", "strips.png", "viewer.html"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    # a tiny, briefly trained map still localises most queries coarsely ...
    assert on_disk["recall_10cm_10deg"] >= 0.6
    # ... and the refinement does not make the median worse than PnP alone
    assert on_disk["median_t_m"] <= on_disk["pnp_median_t_m"] * 1.05
    lines = (out / "poses.txt").read_text().splitlines()
    assert len(lines) == 5 - on_disk["num_failed"]
    name, *vals = lines[0].split()
    assert name == scene.queries[0].name and len(vals) == 7


@pytest.mark.slow
def test_resume_recomputes_only_missing_queries(tiny_run):
    root, scene, nmap, ex, out, results = tiny_run
    rec = out / "queries" / "00002.json"
    before = {p.name: p.stat().st_mtime_ns for p in (out / "queries").glob("*.json")}
    rec.unlink()
    again = jeval.evaluate(scene, nmap, ex, out, jeval.EvalConfig(score_threshold=0.0), progress=False)
    after = {p.name: p.stat().st_mtime_ns for p in (out / "queries").glob("*.json")}
    assert set(after) == set(before)
    changed = {k for k in after if after[k] != before[k]}
    assert changed == {"00002.json"}
    assert again["num_queries"] == results["num_queries"]
    # records of another configuration (or map) are never mixed in: one-line error instead
    with pytest.raises(jeval.JaxlocError, match="different run .another eval config.") as e:
        jeval.evaluate(scene, nmap, ex, out, jeval.EvalConfig(score_threshold=0.0, max_keypoints=512),
                       progress=False)
    assert "\n" not in str(e.value) and "new --out" in str(e.value)


@pytest.mark.slow
def test_one_bad_query_does_not_end_the_run(tiny_run, tmp_path):
    root, scene, nmap, ex, _, _ = tiny_run
    bad = dataclasses.replace(scene.queries[1], load_rgb=lambda: np.zeros((3, 3, 3), np.float32))
    scene2 = dataclasses.replace(scene, queries=(scene.queries[0], bad))
    res = jeval.evaluate(scene2, nmap, ex, tmp_path / "ev", jeval.EvalConfig(score_threshold=0.0),
                         progress=False)
    assert res["num_queries"] == 2 and res["num_failed"] >= 1
    assert res["queries"][1]["status"] == "error"  # jaxloc.status.Status.ERROR
    assert "colour image is (3, 3, 3)" in res["queries"][1]["status_detail"]


# The CLI's entry point in this process (``python -m jaxloc.eval`` runs ``main()``): a subprocess
# would import jax again for each test; tests/test_resume.py runs the real command.
def test_cli_missing_data_dir_is_one_line(tmp_path, capsys):
    rc = jeval.main(["--dataset", "replica", "--data-dir", str(tmp_path / "nope"), "--out",
                     str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error:") and "nope" in err[0]


def test_cli_help_lists_the_dataset_flag(capsys):
    with pytest.raises(SystemExit) as e:
        jeval.main(["--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "--dataset" in out and "--map" in out


def test_covariance_calibration_is_the_mahalanobis_distance_of_a_known_offset():
    """T_cam_world_gt = exp(eps) T_cam_world_est: d2 = eps^T Sigma^-1 eps in closed form for a
    diagonal covariance, and the camera-centre std is the root of the translation trace."""
    from jaxloc.eval import covariance_calibration
    from jaxloc.geometry import se3_exp

    T_gt = np.asarray(se3_exp(np.array([0.3, -0.1, 0.2, 0.1, 0.2, -0.3])), np.float64)
    eps = np.array([0.01, -0.02, 0.005, 0.003, -0.001, 0.002])
    T_est = T_gt @ np.asarray(se3_exp(eps), np.float64)
    var = np.array([1e-4, 4e-4, 1e-4, 1e-5, 1e-5, 4e-6])
    std_t, d2 = covariance_calibration(T_gt, T_est, np.diag(var))
    np.testing.assert_allclose(d2, np.sum(eps**2 / var), rtol=1e-6)
    np.testing.assert_allclose(std_t, np.sqrt(var[:3].sum()), rtol=1e-9)
    assert covariance_calibration(T_gt, T_est, None) is None


def test_covariance_figures_rank_correlation_and_coverage():
    from jaxloc.eval import COVERAGE_CHI2_6DOF_95, covariance_figures

    recs = [{"t_err_m": e, "covariance_std_t_m": s, "covariance_d2": d}
            for e, s, d in ((0.01, 0.02, 3.0), (0.02, 0.03, 20.0), (0.03, 0.05, 1.0),
                            (0.04, 0.04, COVERAGE_CHI2_6DOF_95 + 1))]
    got = covariance_figures(recs + [{"t_err_m": None}])
    np.testing.assert_allclose(got["covariance_rank_corr"], 0.8)   # ranks (1,2,4,3) vs (1,2,3,4)
    assert got["covariance_coverage_95"] == 0.5
    assert covariance_figures(recs[:2])["covariance_rank_corr"] is None
