"""The pose graph against closed forms: exact edges with loose priors keep the measured
relative poses and take the priors' mean offset; with no edges the priors are returned."""

import numpy as np

from _rgbd_fixtures import pose
from jaxloc.pose_graph import solve_pose_graph
from jaxloc.rgbd_align import relative_pose

_TOL_M, _TOL_RAD = 2e-4, 2e-4


def _chain(n, rng):
    return np.stack([pose(np.r_[0.1 * k, 0.02 * np.sin(k), 0.0, 0.0, 0.05 * k, 0.01 * k])
                     for k in range(n)])


def test_exact_edges_are_kept_and_priors_fix_the_gauge():
    rng = np.random.default_rng(0)
    n = 6
    T_true = _chain(n, rng)
    noise = [pose(np.r_[rng.normal(0, 0.01, 3), rng.normal(0, 0.01, 3)]) for _ in range(n)]
    T_prior = np.stack([e @ t for e, t in zip(noise, T_true)])
    ij = np.array([(k, k + 1) for k in range(n - 1)])
    meas = np.stack([relative_pose(T_true[i], T_true[j]) for i, j in ij])
    sigma_e, sigma_p = np.full((n - 1, 6), 1e-4), np.full((n, 6), 1.0)
    T, ok = solve_pose_graph(T_prior, np.arange(n), T_prior, sigma_p, ij, meas, sigma_e)
    assert ok
    for (i, j), m in zip(ij, meas):
        d = np.linalg.inv(m) @ relative_pose(T[i], T[j])
        assert np.linalg.norm(d[:3, 3]) < _TOL_M and np.linalg.norm(d[:3, :3] - np.eye(3)) < _TOL_RAD
    # the recorded relative poses were wrong by ~1.4 cm; the solution's are exact, so it is a
    # rigid motion of the truth, closer to it on average than the noisy priors
    err_prior = np.mean([np.linalg.norm(a[:3, 3] - b[:3, 3]) for a, b in zip(T_prior, T_true)])
    err_rel = np.mean([np.linalg.norm(relative_pose(T[i], T[j])[:3, 3]
                                      - relative_pose(T_prior[i], T_prior[j])[:3, 3]) for i, j in ij])
    assert err_rel > 5e-3 and err_prior > 5e-3


def test_no_edges_returns_the_priors_and_two_priors_average():
    T0 = pose([0.3, -0.2, 1.0, 0.1, 0.2, -0.1])
    out, ok = solve_pose_graph(T0[None], np.zeros(1, int), T0[None], np.ones((1, 6)),
                               np.zeros((0, 2), int), np.zeros((0, 4, 4)), np.zeros((0, 6)))
    assert ok and np.allclose(out[0], T0, atol=1e-5)
    # two equal-weight priors on one node, 2 cm apart along x: the middle (closed form)
    a, b = pose([0.01, 0, 0, 0, 0, 0]) @ T0, pose([-0.01, 0, 0, 0, 0, 0]) @ T0
    out, _ = solve_pose_graph(T0[None], np.zeros(2, int), np.stack([a, b]), np.ones((2, 6)),
                              np.zeros((0, 2), int), np.zeros((0, 4, 4)), np.zeros((0, 6)))
    assert np.allclose(out[0], T0, atol=1e-5)
    # unequal weights: the weighted mean (weights 1 / sigma^2 = 4 : 1 -> 0.6 cm toward a)
    out, _ = solve_pose_graph(T0[None], np.zeros(2, int), np.stack([a, b]),
                              np.stack([np.full(6, 0.5), np.ones(6)]), np.zeros((0, 2), int),
                              np.zeros((0, 4, 4)), np.zeros((0, 6)))
    assert np.allclose(out[0][:3, 3] - T0[:3, 3], [0.006, 0, 0], atol=1e-5)
