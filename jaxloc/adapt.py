"""Scene-specific feature adaptation and the learned point score (Sec. 3.2).

:class:`Adaptation` is the paper's 4-layer MLP: (scene-agnostic descriptor f_i, encoded position
p_i) -> (scene-specific neural feature used by the field, score logit). The score
S_i = sigmoid(logit) in [0, 1] is trained with a BCE on *cross-view matchability* labels
(:func:`matchability_labels`): a point from reference k is matched by nearest descriptor against
the keypoints of another reference j that sees it (projection + depth test); the test succeeds
when that keypoint lies within ``label_px`` pixels of the point's projection. The label is the
fraction of successful tests, so S estimates how often the point yields a correct match, and
keeping S >= S_t (0.7 in the paper) removes points that cause wrong matches.
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import flax.linen as nn
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from jaxloc.field import positional_encoding
from jaxloc.geometry import Camera

_DEPTH_TEST_REL = 0.03   # visibility: |z_proj - depth_j| <= 3 % z + 2 cm
_DEPTH_TEST_ABS = 0.02
_POS_FREQS = 6           # encoding of the scene-normalised point position


class Adaptation(nn.Module):
    """4 Dense layers (3 hidden, LeakyReLU) -> (feature (..., feature_dim), score logit (...))."""

    feature_dim: int
    width: int

    @nn.compact
    def __call__(self, descriptor: Float[ArrayLike, "... d"], xyz_unit: Float[ArrayLike, "... 3"]):
        h = jnp.concatenate([descriptor, positional_encoding(xyz_unit, _POS_FREQS)], -1)
        for _ in range(3):
            h = nn.leaky_relu(nn.Dense(self.width)(h))
        out = nn.Dense(self.feature_dim + 1)(h)
        return out[..., :-1], out[..., -1]


def bce_with_logits(logit: Float[Array, "n"], label: Float[ArrayLike, "n"]) -> Float[Array, ""]:
    """Mean binary cross-entropy for soft labels in [0, 1] (numerically stable)."""
    return jnp.mean(jnp.maximum(logit, 0) - logit * label + jnp.log1p(jnp.exp(-jnp.abs(logit))))


def roc_auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve (Mann-Whitney U with average ranks); nan if one class is empty."""
    from scipy.stats import rankdata

    score, positive = np.asarray(score, np.float64), np.asarray(positive, bool)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    r = rankdata(score)
    return float((r[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def matchability_labels(xyz_world: np.ndarray, descriptors: np.ndarray, source: np.ndarray,
                        keypoints: Sequence, depths: Sequence[np.ndarray],
                        cameras: Sequence[Camera], T_world_cams: Sequence[np.ndarray],
                        candidates: np.ndarray, n_views: int = 3, label_px: float = 4.0,
                        seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Cross-view matchability of the points ``candidates`` (indices into the cloud).

    For each candidate point, up to ``n_views`` other reference frames j (random order) in which
    it projects inside the image and passes the depth test against depth_j are tested: nearest
    descriptor (max cosine) among keypoints[j].descriptors; success iff that keypoint is within
    ``label_px`` of the projection.

    Returns:
        idx (L,) int64 points with at least one test, label (L,) float32 success fraction.
    """
    rng = np.random.default_rng(seed)
    cand = np.asarray(candidates, np.int64)
    xyz = xyz_world[cand].astype(np.float64)
    desc = descriptors[cand].astype(np.float32)
    src = source[cand]
    tests = np.zeros(len(cand), np.int32)
    hits = np.zeros(len(cand), np.int32)
    for j in rng.permutation(len(keypoints)):
        kp = keypoints[j]
        if kp is None or len(kp.uv) == 0:
            continue
        todo = np.nonzero((tests < n_views) & (src != j))[0]
        if todo.size == 0:
            break
        T_cam_world = np.linalg.inv(np.asarray(T_world_cams[j], np.float64))
        pc = xyz[todo] @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        cam = cameras[j]
        z = pc[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        u = float(cam.fx) * pc[:, 0] / zs + float(cam.cx)
        v = float(cam.fy) * pc[:, 1] / zs + float(cam.cy)
        H, W = depths[j].shape
        ok = (z > 1e-6) & (u >= 0) & (u <= W - 1) & (v >= 0) & (v <= H - 1)
        ui = np.clip(np.round(u).astype(np.int64), 0, W - 1)
        vi = np.clip(np.round(v).astype(np.int64), 0, H - 1)
        dj = depths[j][vi, ui].astype(np.float64)
        ok &= (dj > 0) & (np.abs(dj - z) <= _DEPTH_TEST_REL * z + _DEPTH_TEST_ABS)
        sel = todo[ok]
        if sel.size == 0:
            continue
        kd = np.asarray(kp.descriptors, np.float32)
        nn_idx = np.argmax(desc[sel] @ kd.T, -1)
        err = np.hypot(kp.uv[nn_idx, 0] - u[ok], kp.uv[nn_idx, 1] - v[ok])
        tests[sel] += 1
        hits[sel] += (err <= label_px)
    has = tests > 0
    return cand[has], (hits[has] / tests[has]).astype(np.float32)



def _top_similar(query: np.ndarray, pool: np.ndarray, top: int, chunk: int = 512):
    """(values, indices) of the ``top`` largest ``query @ pool.T`` per row, descending."""
    import jax

    top = min(top, len(pool))
    f = jax.jit(lambda q, p: jax.lax.top_k(q @ p.T, top))
    pool_j = jnp.asarray(pool, jnp.float32)
    vals, idx = np.empty((len(query), top), np.float32), np.empty((len(query), top), np.int64)
    for s in range(0, len(query), chunk):
        q = np.zeros((chunk, query.shape[1]), np.float32)  # one shape: one compile
        n = min(chunk, len(query) - s)
        q[:n] = query[s:s + n]
        v, i = jax.device_get(f(jnp.asarray(q), pool_j))
        vals[s:s + n], idx[s:s + n] = v[:n], i[:n]
    return vals, idx


def distinctiveness_labels(xyz_world: np.ndarray, descriptors: np.ndarray, source: np.ndarray,
                           pool: np.ndarray, candidates: np.ndarray, colocated_m: float,
                           foreign_m: float, ratio: float = 0.8,
                           top: int = 16) -> np.ndarray:
    """Repeatable and distinctive in the map: (L,) float32 in {0, 1} for ``candidates``.

    A map keypoint point i is labelled 1 when another reference re-detected it (a point of the
    ``pool`` from another source within ``colocated_m`` of it: the point has a track) and the
    best of those re-detections passes Lowe's ratio test against the rest of the map:
    ``d(i, best co-located) <= ratio * d(i, best foreign)``, descriptor distance
    ``d = sqrt(2 - 2 cos)``, foreign = pool points farther than ``foreign_m`` (points in
    between, neighbouring keypoints of the same structure, are neither). A query keypoint on
    i is then as likely to match i's track as the re-detection was, and a point with no track
    or with a near-twin elsewhere in the map is what a wrong match comes from.

    The best foreign similarity is looked up among the ``top`` most similar pool points; when
    all of them are co-located or in between, the ``top``-th similarity bounds it from above,
    which can only make the test stricter.
    """
    from scipy.spatial import cKDTree

    pool = np.asarray(pool, np.int64)
    cand = np.asarray(candidates, np.int64)
    xyz = np.asarray(xyz_world, np.float64)
    desc = np.asarray(descriptors, np.float32)
    desc = desc / np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    vals, pos = _top_similar(desc[cand], desc[pool], top)
    dist = np.linalg.norm(xyz[pool[pos]] - xyz[cand][:, None], axis=2)
    foreign = dist > foreign_m
    first = np.where(foreign.any(1), np.argmax(foreign, 1), vals.shape[1] - 1)
    s_foreign = vals[np.arange(len(cand)), first]
    tree = cKDTree(xyz[pool])
    s_co = np.full(len(cand), -np.inf)
    for n, (i, near) in enumerate(zip(cand, tree.query_ball_point(xyz[cand], colocated_m))):
        near = pool[np.asarray(near, np.int64)]
        near = near[source[near] != source[i]]
        if near.size:
            s_co[n] = float(np.max(desc[near] @ desc[i]))
    d_co = np.sqrt(np.maximum(2.0 - 2.0 * s_co, 0.0))
    d_for = np.sqrt(np.maximum(2.0 - 2.0 * s_foreign.astype(np.float64), 0.0))
    return (np.isfinite(s_co) & (d_co <= ratio * d_for)).astype(np.float32)
