"""Reference pose alignment (TrainConfig.refine_ref_poses) on the exactly rendered corner:
recorded poses with an injected error become consistent with the images again, a held-out
frame is placed against fixed neighbours, and the stage's cache is reused."""

import dataclasses

import numpy as np

from _rgbd_fixtures import CAMERA, pose, render
from jaxloc.rgbd_align import AlignConfig, relative_pose
from jaxloc import ref_poses

_CONFIG = AlignConfig(pixel_step=1, blur_sigmas=(0.0,), max_steps=100)
_TRUE = [pose([0.03 * k, -0.01 * k, 0.02 * k, 0.01 * k, -0.02 * k, 0.005 * k]) for k in range(4)]
_ERRORS = [pose([0.008, -0.006, 0.0, 0.004, 0.0, -0.006]), pose([0.0] * 6),
           pose([-0.007, 0.0, 0.006, 0.0, 0.008, 0.0]), pose([0.0, 0.008, 0.0, -0.006, 0.0, 0.0])]
_RECORDED = [e @ t for e, t in zip(_ERRORS, _TRUE)]


def _rel_err_m(T, i, j):
    return float(np.linalg.norm(relative_pose(T[i], T[j])[:3, 3]
                                - relative_pose(_TRUE[i], _TRUE[j])[:3, 3]))


def _frames():
    return [(*render(t), CAMERA) for t in _TRUE]


def test_training_poses_regain_the_true_relative_poses():
    out, summary = ref_poses.align_training_poses(_frames(), _RECORDED, _CONFIG)
    assert summary["edges"] == 3 and summary["converged"]
    # each edge's alignment leaves a few millimetres along the direction that the photometric
    # term barely sees (a sideways shift against a turn, at 3 m) and that the masking of
    # points leaving the image biases; the injected centimetre is still mostly removed
    for i in range(3):
        before = _rel_err_m(_RECORDED, i, i + 1)
        after = _rel_err_m(out, i, i + 1)
        assert before > 8e-3 and after < before / 2.5, (i, before, after)


def test_held_out_frame_against_fixed_neighbours():
    fr = _frames()
    T = ref_poses.align_to_fixed(fr[1], _ERRORS[0] @ _TRUE[1],
                                 [(fr[0], _TRUE[0]), (fr[2], _TRUE[2])], _CONFIG)
    before = np.linalg.norm((_ERRORS[0] @ _TRUE[1])[:3, 3] - _TRUE[1][:3, 3])
    assert np.linalg.norm(T[:3, 3] - _TRUE[1][:3, 3]) < before / 2.5
    # no neighbour that aligns: the recorded pose is kept
    far = pose([5.0, 0, 0, 0, 0, 0])
    T = ref_poses.align_to_fixed(fr[1], _TRUE[1], [(fr[0], far)], _CONFIG)
    assert np.array_equal(T, _TRUE[1])


@dataclasses.dataclass
class _Refs:  # the fields of jaxloc.train.References that the stage reads
    rgbs: list
    depths: list
    cameras: list
    T_world_cams: list
    holdout: list
    identity: dict


def test_stage_is_cached(tmp_path, monkeypatch):
    fr = _frames()
    refs = _Refs([f[0] for f in fr], [f[1] for f in fr], [CAMERA] * 4, _RECORDED, [], {"id": 1})
    T1, _, s1 = ref_poses.aligned_poses(refs, [0, 1, 2, 3], [], tmp_path, config=_CONFIG)
    assert (tmp_path / ref_poses.REF_POSES_FILE).is_file()
    monkeypatch.setattr(ref_poses, "align_training_poses", lambda *a, **k: 1 / 0)
    T2, _, s2 = ref_poses.aligned_poses(refs, [0, 1, 2, 3], [], tmp_path, config=_CONFIG)
    assert np.array_equal(np.stack(T1), np.stack(T2)) and s1 == s2


def test_correction_summary_rotation_on_float32_poses():
    # recorded poses arrive as float32 rotations, orthonormal to ~1e-7 only; arccos of the
    # trace turns that into errors of ~2e-4 deg at the sub-degree moves this stage makes (it
    # fails here), the quaternion route of geometry.rotation_error_deg does not
    rng = np.random.default_rng(3)
    for deg in (0.02, 0.35, 3.0):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        T_before = pose(rng.normal(size=6)).astype(np.float32).astype(np.float64)
        T_after = T_before @ pose(np.r_[0.0, 0.0, 0.0, np.radians(deg) * axis])
        s = ref_poses.correction_summary(T_before[None], T_after[None])
        assert abs(s["rotate_deg_max"] - deg) < 2e-5, (deg, s["rotate_deg_max"])
