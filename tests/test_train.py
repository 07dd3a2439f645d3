"""Training: a tiny run lowers the held-out loss and moves every parameter group that gets a
gradient, resumes from its checkpoint with its whole log, checkpoints on time as well as on
steps, bad input fails in one line, non-finite steps are skipped
and persistent ones abort; the CLI's flags are range-checked."""

import dataclasses
import json

import numpy as np
import pytest

from jaxloc.configs import FieldConfig, PointCloudConfig, TrainConfig, get_preset
from jaxloc.errors import JaxlocError
from jaxloc.neural_map import load_map
from jaxloc.train import (CHECKPOINT_FILE, TRAIN_JSON, build_cloud, load_checkpoint,
                          load_references, sampling_for, split_references, train_map)
from jaxloc.train_state import init_state, ray_data

from _map_fixtures import PatchExtractor, assert_heldout_loss_ratios, plane_scene

TINY = TrainConfig(
    name="tiny",
    points=PointCloudConfig(voxel_size=0.06, pixel_stride=1, keypoints_per_frame=40),
    field=FieldConfig(width=16, adapt_width=16, feature_dim=8, n_samples=6, near=0.5, far=4.0,
                      candidate_step_voxels=0.5),
    steps=80, rays_per_step=256, lr_mlp=5e-3, lr_points=2e-2, holdout_every=3,
    holdout_pixels=400, checkpoint_every=40, label_points=1500, score_batch=128)


# resumed_run (tests/conftest.py, one per session): TINY trained 0, then 40, then 80 steps.


def test_training_writes_map(resumed_run):
    out, untrained, first, second, nmap = resumed_run
    assert untrained["steps"] == 0
    assert second["psnr_holdout"] > untrained["psnr_holdout"]
    assert second["psnr_holdout"] > 22.0
    assert second["depth_abs_err_holdout_median"] < 0.03   # m, plane at 2 m, 6 cm voxels
    for key in ("psnr_holdout", "seconds", "steps", "num_points"):
        assert key in second
    assert second["num_points"] == nmap.num_points
    assert (out / "map.npz").stat().st_size == second["map_bytes"] < 100e6
    back = load_map(out)
    assert back.num_points == nmap.num_points
    s = np.asarray(back.scores)
    assert np.all((s >= 0) & (s <= 1)) and s.std() > 0.01  # learned, not constant


# Held-out loss of the trained state as a fraction of the initial state's (same rays). The patch
# field already copies the texture, so the photometric term moves least; a no-op optimiser
# leaves every ratio at 1.
_MAX_LOSS_RATIO = {"loss": 0.5, "mse": 0.97, "depth_l1": 0.6, "bce": 0.5}
_MIN_REL_CHANGE = {"field": 0.1, "adapt": 0.1, "points/confidence": 0.01}


def test_training_lowers_heldout_loss_and_moves_every_group(resumed_run):
    import jax
    import jax.numpy as jnp

    out, *_ = resumed_run
    scene = plane_scene(9)
    refs = load_references(scene, TINY)
    cloud, labels = build_cloud(refs, TINY, out, PatchExtractor())   # the run's cached cloud
    sampling = sampling_for(cloud, refs, TINY)
    initial = init_state(cloud, TINY, jax.random.PRNGKey(TINY.seed))
    trained = load_checkpoint(out / CHECKPOINT_FILE, initial)
    assert trained.step == TINY.steps
    assert_heldout_loss_ratios(TINY, sampling, cloud, labels, refs.holdout, initial.params,
                               trained.params, _MAX_LOSS_RATIO)

    def rel_change(a, b):
        d = sum(float(jnp.sum((x - y) ** 2)) for x, y in zip(jax.tree_util.tree_leaves(a),
                                                               jax.tree_util.tree_leaves(b)))
        n = sum(float(jnp.sum(x ** 2)) for x in jax.tree_util.tree_leaves(a))
        return (d / n) ** 0.5

    p0, p1 = initial.params, trained.params
    for group, least in _MIN_REL_CHANGE.items():
        a, b = p0, p1
        for part in group.split("/"):
            a, b = a[part], b[part]
        assert rel_change(a, b) > least, group
    # with source patches (TINY's patch_half > 0) the colour comes from the patch texels, so
    # the points' constant colours are not parameters (tests/test_field.py: every parameter
    # gets gradient)
    assert TINY.points.patch_half > 0 and "colour" not in p1["points"]


def test_cli_rejects_out_of_range_steps(capsys):
    from jaxloc.train import _parser

    with pytest.raises(SystemExit):
        _parser().parse_args(["--out", "run", "--steps", "-5"])
    assert "--steps" in capsys.readouterr().err
    assert _parser().parse_args(["--out", "run"]).steps is None    # the preset's step count
    assert _parser().parse_args(["--out", "run", "--steps", "0"]).steps == 0


def test_resume_continues_step_count_and_keeps_the_log(resumed_run):
    _, untrained, first, second, _ = resumed_run
    assert first["steps"] == 40 and second["steps"] == 80
    assert untrained["sessions"] == [] and untrained["history"] == []
    assert [h["step"] for h in first["history"]] == [1, 40]   # logged step, then the stop
    assert [h["step"] for h in second["history"]] == [1, 40, 51, 80]
    assert second["history"][:2] == first["history"]   # the records before the resume, as kept
    assert [(s["start_step"], s["end_step"]) for s in second["sessions"]] == [(0, 40), (40, 80)]
    assert second["resumed_from_steps"] == [40]
    assert second["sessions"][0] == first["sessions"][0]
    assert second["seconds_steps"] == pytest.approx(
        sum(s["seconds_steps"] for s in second["sessions"]), rel=1e-12)
    assert second["seconds_steps"] > first["seconds_steps"] > 0


def _fit_checkpoint_steps(out, config, clock):
    """Steps at which :func:`fit` calls its checkpoint function in a 20-step fit on the
    run's cached cloud, with ``clock`` as its time source."""
    import jax

    from jaxloc.train import fit

    refs = load_references(plane_scene(9), config)
    cloud, labels = build_cloud(refs, config, out, PatchExtractor())
    data = ray_data(cloud, refs.rgbs, refs.depths, refs.cameras, refs.T_world_cams,
                    labels.idx, labels.value)
    key = jax.random.PRNGKey(config.seed)
    saved = []
    state, _ = fit(init_state(cloud, config, key), data, sampling_for(cloud, refs, config),
                   config, key, checkpoint_fn=lambda st: saved.append(st), progress=False,
                   clock=clock)
    assert state.step == config.steps == saved[-1].step
    return [st.step for st in saved], state


def test_checkpoint_on_time(resumed_run):
    import itertools

    out, *_ = resumed_run
    cfg = dataclasses.replace(TINY, steps=20, rays_per_step=64, checkpoint_every=1000,
                              checkpoint_seconds=5.0)
    # a clock that moves 10 s per reading: every step ends >= 5 s after the last checkpoint
    steps, state = _fit_checkpoint_steps(out, cfg, itertools.count(0.0, 10.0).__next__)
    assert steps == list(range(1, 21))
    assert [h[0] for h in state.history] == [1, 20] and state.sessions[0][:2] == (0, 20)
    # the same clock, a longer interval: only the final checkpoint
    cfg_long = dataclasses.replace(cfg, checkpoint_seconds=1e9)
    steps, _ = _fit_checkpoint_steps(out, cfg_long, itertools.count(0.0, 10.0).__next__)
    assert steps == [20]


def test_cli_checkpoint_seconds():
    from jaxloc.config_cli import config_from_args
    from jaxloc.train import _CLI_FIELDS, _parser

    args = _parser().parse_args(["--out", "run", "--checkpoint-seconds", "0.25"])
    assert config_from_args(TINY, args, _CLI_FIELDS).checkpoint_seconds == 0.25
    with pytest.raises(SystemExit):
        _parser().parse_args(["--out", "run", "--checkpoint-seconds", "0"])


def test_split_references():
    tr, ho = split_references(40, 20)
    assert ho == [10, 30] and len(tr) == 38
    tr, ho = split_references(2, 20)
    assert ho == [] and tr == [0, 1]
    tr, ho = split_references(6, 20)
    assert ho == [3] and tr == [0, 1, 2, 4, 5]


def test_presets():
    cpu, paper = get_preset("cpu"), get_preset("paper")
    assert paper.field.k == 8 and paper.field.n_samples == 24 and paper.field.width == 256
    assert paper.rays_per_step == 3136 and cpu.name == "cpu"
    with pytest.raises(JaxlocError, match="unknown preset"):
        get_preset("gpu9000")


def test_bad_inputs_one_line(tmp_path):
    one = plane_scene(1)
    with pytest.raises(JaxlocError, match="at least 2") as e:
        train_map(one, TINY, tmp_path / "a", PatchExtractor(), progress=False)
    assert "\n" not in str(e.value)
    with pytest.raises(JaxlocError, match="no valid depth"):
        train_map(plane_scene(4, depth_ok=False), TINY, tmp_path / "b", PatchExtractor(),
                  progress=False)


def test_truncated_checkpoint_one_line(resumed_run, tmp_path):
    out, *_ = resumed_run
    import shutil

    run = tmp_path / "copy"
    shutil.copytree(out, run)
    data = (run / CHECKPOINT_FILE).read_bytes()
    (run / CHECKPOINT_FILE).write_bytes(data[: len(data) // 3])
    cfg = dataclasses.replace(TINY, steps=120)
    with pytest.raises(JaxlocError, match="checkpoint is truncated") as e:
        train_map(plane_scene(9), cfg, run, PatchExtractor(), progress=False)
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_persistent_nan_aborts(tmp_path):
    cfg = dataclasses.replace(TINY, lr_mlp=float("nan"), max_bad_steps=5, steps=40)
    with pytest.raises(JaxlocError, match="non-finite") as e:
        train_map(plane_scene(6), cfg, tmp_path, PatchExtractor(), progress=False)
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_cli_on_generated_replica_layout(tmp_path, capsys):
    from jaxloc.data.synthetic import generate
    from jaxloc.train import main

    scene_dir = generate(tmp_path / "scene", seed=3, width=80, height=48, num_references=6,
                         num_queries=1)
    rc = main(["--dataset", "replica", "--data-dir", str(scene_dir), "--out",
               str(tmp_path / "run"), "--steps", "3"])
    assert rc == 0
    report = json.loads((tmp_path / "run" / TRAIN_JSON).read_text())
    assert report["steps"] == 3 and np.isfinite(report["psnr_holdout"])
    assert "psnr_holdout" in capsys.readouterr().out


def test_distinctive_score_labels_on_keypoint_points(tmp_path):
    """score_label="distinctive": the labelled points are keypoint points and their labels are
    distinctiveness_labels of the cloud (the same call); the default's cache is not reused."""
    import dataclasses

    from jaxloc.adapt import distinctiveness_labels

    cfg = dataclasses.replace(TINY, score_label="distinctive")
    refs = load_references(plane_scene(9), cfg)
    cloud, labels = build_cloud(refs, cfg, tmp_path, PatchExtractor())
    kp = np.flatnonzero(cloud.is_keypoint)
    assert np.isin(labels.idx, kp).all() and len(labels.idx) == min(cfg.label_points, len(kp))
    want = distinctiveness_labels(cloud.xyz_world, cloud.descriptors, cloud.source, kp,
                                  labels.idx, cloud.voxel_size, 5 * cloud.voxel_size)
    np.testing.assert_array_equal(labels.value, want)
    with pytest.raises(JaxlocError):  # another label kind: the cache is stale, one-line error
        build_cloud(refs, TINY, tmp_path, PatchExtractor())
    with pytest.raises(JaxlocError, match="score_label"):
        build_cloud(refs, dataclasses.replace(TINY, score_label="x"), tmp_path / "b",
                    PatchExtractor())


def test_training_writes_the_retrieval_index(resumed_run):
    from jaxloc.retrieval import load_index

    out, *_, nmap = resumed_run
    index = load_index(out)
    kp = np.flatnonzero(np.asarray(nmap.is_keypoint))
    np.testing.assert_array_equal(np.sort(index.point_index), kp)
    assert index.num_refs == 6 and index.ref_vectors.shape[1] == len(index.words)


def test_refine_ref_poses_keys_the_caches_only_when_on():
    """Caches written before the setting existed still match with it off; on, both the cloud
    and the checkpoint record it (a cloud built on other poses is not reused)."""
    from jaxloc.train import checkpoint_provenance, cloud_provenance

    ex, ident = PatchExtractor(), {"id": 1}
    on = dataclasses.replace(TINY, refine_ref_poses=True)
    for prov in (cloud_provenance, checkpoint_provenance):
        assert "refine_ref_poses" not in json.dumps(prov(ident, ex, TINY))
        assert prov(ident, ex, on)["config"]["refine_ref_poses"] is True
