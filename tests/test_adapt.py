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


def _brute_distinctiveness(xyz, desc, source, pool, cand, r_co, r_far, ratio):
    desc = desc / np.linalg.norm(desc, axis=1, keepdims=True)
    out = []
    for i in cand:
        d3 = np.linalg.norm(xyz[pool] - xyz[i], axis=1)
        s = desc[pool] @ desc[i]
        co = (d3 <= r_co) & (source[pool] != source[i])
        far = d3 > r_far
        if not co.any():
            out.append(0.0)
            continue
        d_co = np.sqrt(max(2 - 2 * s[co].max(), 0.0))
        d_far = np.sqrt(max(2 - 2 * s[far].max(), 0.0)) if far.any() else np.inf
        out.append(float(d_co <= ratio * d_far))
    return np.array(out, np.float32)


def test_distinctiveness_labels_match_brute_force():
    """A tiny map: 3D sites, each re-detected in some of 4 references with a noisy copy of its
    descriptor; some sites are twins (the same descriptor at two places), some seen once. The
    labels equal a brute-force evaluation of the definition, and the twins and the untracked
    points are negatives."""
    from jaxloc.adapt import distinctiveness_labels

    rng = np.random.default_rng(3)
    n_sites, D = 60, 32
    site_xyz = rng.uniform(-2, 2, (n_sites, 3))
    site_desc = rng.normal(size=(n_sites, D))
    site_desc[50:55] = site_desc[40:45] + 0.05 * rng.normal(size=(5, D))  # twins of 40-44
    xyz, desc, source, site = [], [], [], []
    for s in range(n_sites):
        views = [0] if s >= 55 else rng.choice(4, rng.integers(2, 5), replace=False)
        for v in views:
            xyz.append(site_xyz[s] + 0.003 * rng.normal(size=3))
            desc.append(site_desc[s] + 0.2 * rng.normal(size=D))
            source.append(v)
            site.append(s)
    xyz, desc = np.array(xyz), np.array(desc, np.float32)
    source, site = np.array(source), np.array(site)
    pool = np.arange(len(xyz))
    cand = pool[::2]
    got = distinctiveness_labels(xyz, desc, source, pool, cand, 0.02, 0.1, top=len(pool))
    want = _brute_distinctiveness(xyz, desc, source, pool, cand, 0.02, 0.1, 0.8)
    np.testing.assert_array_equal(got, want)
    assert 0.2 < want.mean() < 1.0
    twins = np.isin(site[cand], np.r_[40:45, 50:55])
    assert want[twins].mean() < 0.5 * want[~twins & (site[cand] < 55)].mean()
    assert np.all(want[site[cand] >= 55] == 0)  # seen once: no track
    # with a short top list the foreign bound is an upper bound: labels can only be stricter
    short = distinctiveness_labels(xyz, desc, source, pool, cand, 0.02, 0.1, top=2)
    assert np.all(short <= got)
