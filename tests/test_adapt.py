"""Adaptation module and learned score: AUC / BCE against closed forms, a separable toy label is
learned (AUC > 0.9), cross-view matchability labels on a plane scene."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxloc.adapt import Adaptation, bce_with_logits, matchability_labels, roc_auc
from jaxloc.pointcloud import build_point_cloud
from jaxloc.configs import PointCloudConfig

from _map_fixtures import PatchExtractor, plane_scene


def test_roc_auc_matches_brute_force():
    rng = np.random.default_rng(0)
    s = rng.normal(size=300)
    y = rng.uniform(size=300) < 0.4
    pos, neg = s[y], s[~y]
    brute = np.mean((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None]))
    np.testing.assert_allclose(roc_auc(s, y), brute, atol=1e-12)
    assert roc_auc(np.r_[1.0, 2.0], np.r_[False, True]) == 1.0
    assert np.isnan(roc_auc(s, np.ones(300, bool)))


def test_bce_closed_form():
    logit = jnp.asarray([-15.0, -1.0, 0.0, 2.0, 12.0])
    y = jnp.asarray([0.0, 1.0, 0.5, 0.25, 1.0])
    p = 1 / (1 + np.exp(-np.asarray(logit, np.float64)))
    want = -np.mean(np.asarray(y) * np.log(p) + (1 - np.asarray(y)) * np.log1p(-p))
    np.testing.assert_allclose(float(bce_with_logits(logit, y)), want, rtol=1e-5)


def test_score_learns_separable_toy_label():
    rng = np.random.default_rng(1)
    n, D = 2000, 16
    desc = rng.normal(size=(n, D)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    xyz = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    label = (3.0 * desc[:, 0] + xyz[:, 1] > 0).astype(np.float32)  # uses both inputs
    model = Adaptation(feature_dim=4, width=32)
    params = model.init(jax.random.PRNGKey(0), desc[:1], xyz[:1])
    opt = optax.adam(3e-3)
    state = opt.init(params)
    tr, te = slice(0, 1500), slice(1500, None)

    @jax.jit
    def step(params, state):
        loss, g = jax.value_and_grad(
            lambda p: bce_with_logits(model.apply(p, desc[tr], xyz[tr])[1], label[tr]))(params)
        u, state = opt.update(g, state)
        return optax.apply_updates(params, u), state, loss

    for _ in range(400):
        params, state, loss = step(params, state)
    feat, logit = model.apply(params, desc[te], xyz[te])
    assert feat.shape == (500, 4)
    score = np.asarray(jax.nn.sigmoid(logit))
    assert np.all((score >= 0) & (score <= 1))
    assert roc_auc(score, label[te] > 0.5) > 0.9


def test_matchability_labels_on_plane():
    scene = plane_scene(6)
    refs = scene.references
    ex = PatchExtractor()
    rgbs = [f.rgb() for f in refs]
    depths = [f.depth() for f in refs]
    kps = [ex.detect(r, 60) for r in rgbs]
    cloud = build_point_cloud(rgbs, depths, [f.camera for f in refs], [f.T_world_cam for f in refs],
                              ex, PointCloudConfig(voxel_size=0.06, pixel_stride=1,
                                                   keypoints_per_frame=60), keypoints=kps)
    cand = np.arange(cloud.num_points)
    args = (kps, depths, [f.camera for f in refs], [f.T_world_cam for f in refs], cand)
    idx, lab = matchability_labels(cloud.xyz_world, cloud.descriptors, cloud.source, *args,
                                   n_views=2, label_px=2.0)
    assert len(idx) > 0.5 * cloud.num_points
    assert np.all((lab >= 0) & (lab <= 1))
    # keypoint points (the same detector ran in the other views) match far more often
    kp = cloud.is_keypoint[idx]
    assert lab[kp].mean() > lab[~kp].mean() + 0.2
    # destroyed descriptors -> (almost) no correct matches
    rng = np.random.default_rng(0)
    shuffled = cloud.descriptors[rng.permutation(cloud.num_points)]
    _, lab_bad = matchability_labels(cloud.xyz_world, shuffled, cloud.source, *args,
                                     n_views=2, label_px=2.0)
    assert lab_bad.mean() < 0.5 * lab.mean()
