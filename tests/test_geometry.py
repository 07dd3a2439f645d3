"""Property tests for jaxloc.geometry: group axioms, projection round trips, Jacobians."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from jaxloc import geometry as g

EXP_LOG_TOL = 1e-9  # float64 round trip tolerance
PROJ_TOL = 1e-6  # pixels, float64
FD_TOL = 1e-6  # finite differences vs autodiff, float64


@pytest.fixture(autouse=True, scope="module")
def _x64():
    jax.config.update("jax_enable_x64", True)
    yield
    jax.config.update("jax_enable_x64", False)


finite = st.floats(-3.0, 3.0, allow_nan=False, width=64)
tangent = arrays(np.float64, (6,), elements=finite)
small = arrays(np.float64, (6,), elements=st.floats(-1e-6, 1e-6, width=64))


def _angle_limited(xi, max_angle=np.pi - 1e-3):
    xi = np.array(xi)
    th = np.linalg.norm(xi[3:])
    if th > max_angle:
        xi[3:] *= max_angle / th
    return xi


@settings(max_examples=60, deadline=None)
@given(tangent)
def test_exp_log_roundtrip_random(xi):
    xi = _angle_limited(xi)
    T = g.se3_exp(xi)
    np.testing.assert_allclose(g.se3_log(T), xi, atol=EXP_LOG_TOL * 1e3)
    np.testing.assert_allclose(g.se3_exp(g.se3_log(T)), T, atol=EXP_LOG_TOL)


@settings(max_examples=60, deadline=None)
@given(small)
def test_exp_log_roundtrip_near_identity(xi):
    T = g.se3_exp(xi)
    np.testing.assert_allclose(g.se3_log(T), xi, atol=1e-15 + 1e-9 * np.abs(xi).max())
    np.testing.assert_allclose(g.se3_exp(g.se3_log(T)), T, atol=EXP_LOG_TOL)


F32_TOL = 1e-6  # float32 exp/log vs a float64 reference, per unit of |xi| (eps 6e-8 x ~10 ops)


def _se3_exp_series(xi):
    """float64 reference: the matrix exponential of the twist by its power series."""
    v, w = xi[:3], xi[3:]
    X = np.zeros((4, 4))
    X[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    X[:3, 3] = v
    T, term = np.eye(4), np.eye(4)
    for k in range(1, 40):
        term = term @ X / k
        T = T + term
    return T


@pytest.mark.parametrize("angle", [1e-5, 1e-4, 2e-4, 3e-4, 1e-3, 3e-3, 1e-2, 0.1, 0.45, 0.55, 1.0, 2.5])
def test_float32_exp_log_accurate_at_small_angles(angle):
    # Refinement deltas are 1e-4 - 1e-2 rad. The closed forms divide by 1 - cos(theta), which
    # float32 rounds to 0 (or 100 % off) near 3e-4 rad: se3_log gave NaN or 0.3 mm errors there.
    rng = np.random.default_rng(int(angle * 1e6))
    for scale in (1e-3, 0.1, 1.0):
        w = rng.normal(size=3)
        v = rng.normal(size=3)
        xi = np.r_[v / np.linalg.norm(v) * scale, w / np.linalg.norm(w) * angle]
        T_ref = _se3_exp_series(xi)
        tol = F32_TOL * max(1.0, np.abs(xi).max())
        T32 = np.asarray(g.se3_exp(jnp.asarray(xi, jnp.float32)))
        assert T32.dtype == np.float32
        np.testing.assert_allclose(T32, T_ref, atol=tol)
        log32 = np.asarray(g.se3_log(jnp.asarray(T_ref, jnp.float32)))
        assert np.all(np.isfinite(log32))
        np.testing.assert_allclose(log32, xi, atol=tol)


def test_exp_is_rigid_and_batched():
    xi = np.random.default_rng(0).normal(size=(4, 3, 6))
    T = np.asarray(g.se3_exp(xi))
    assert T.shape == (4, 3, 4, 4)
    R = T[..., :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_log_near_pi():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    for ang in [np.pi - 1e-7, np.pi - 1e-4, np.pi]:
        w = np.asarray(g.so3_log(g.so3_exp(axis * ang)))
        assert abs(np.linalg.norm(w) - ang) < 1e-6
        np.testing.assert_allclose(np.abs(w / np.linalg.norm(w)), np.abs(axis), atol=1e-6)


def test_inverse_and_compose():
    rng = np.random.default_rng(1)
    T = np.asarray(g.se3_exp(rng.normal(size=6)))
    np.testing.assert_allclose(np.asarray(g.invert_pose(T)) @ T, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(np.asarray(g.invert_pose(T)), np.linalg.inv(T), atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.floats(0, 599, width=64), st.floats(0, 339, width=64), st.floats(0.05, 50.0, width=64))
def test_project_unproject_roundtrip(u, v, z):
    cam = g.Camera.create(300.0, 310.0, 299.5, 169.5, 600, 340)
    cam = g.Camera(np.float64(cam.fx), np.float64(cam.fy), np.float64(cam.cx), np.float64(cam.cy),
                   cam.width, cam.height)
    uv = np.array([u, v])
    xyz = g.unproject(cam, uv, np.float64(z))
    uv2, z2 = g.project(cam, xyz)
    np.testing.assert_allclose(uv2, uv, atol=PROJ_TOL)
    assert abs(float(z2) - z) < 1e-12


def test_project_jacobian_vs_finite_differences():
    cam = g.Camera(np.float64(300.0), np.float64(300.0), np.float64(299.5), np.float64(169.5), 600, 340)
    x = np.array([0.3, -0.2, 2.0])
    J = np.asarray(jax.jacfwd(lambda p: g.project(cam, p)[0])(x))
    eps = 1e-6
    Jfd = np.stack([(np.asarray(g.project(cam, x + eps * e)[0]) - np.asarray(g.project(cam, x - eps * e)[0])) / (2 * eps)
                    for e in np.eye(3)], 1)
    np.testing.assert_allclose(J, Jfd, atol=FD_TOL * 1e3, rtol=1e-6)
    # closed form d(u)/d(x) = fx / z
    assert abs(J[0, 0] - 300.0 / 2.0) < 1e-9


def test_exp_jacobian_at_zero_is_generator():
    """d/dxi (exp(xi) p) at xi = 0 equals [I, -[p]x] (translation-first tangent)."""
    p = np.array([0.4, -1.0, 2.5])
    J = np.asarray(jax.jacfwd(lambda xi: g.transform_points(g.se3_exp(xi), p[None])[0])(np.zeros(6)))
    px = np.array([[0, -p[2], p[1]], [p[2], 0, -p[0]], [-p[1], p[0], 0]])
    np.testing.assert_allclose(J, np.concatenate([np.eye(3), -px], 1), atol=1e-12)


def test_exp_gradients_finite_at_zero():
    grad = jax.grad(lambda xi: jnp.sum(g.se3_exp(xi)))(jnp.zeros(6))
    assert np.all(np.isfinite(np.asarray(grad)))
    grad = jax.grad(lambda xi: jnp.sum(g.se3_log(g.se3_exp(xi))))(jnp.zeros(6))
    assert np.all(np.isfinite(np.asarray(grad)))


@pytest.mark.parametrize("deg", [0.0, 1e-5, 0.01, 1.0, 90.0, 179.0, 179.9999, 180.0])
def test_rotation_error_matches_arccos_and_is_safe(deg):
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    R_gt = np.asarray(g.so3_exp(np.array([0.2, 0.1, -0.3])))
    R = R_gt @ np.asarray(g.so3_exp(axis * np.radians(deg)))
    err = float(g.rotation_error_deg(R_gt, R))
    assert abs(err - deg) < 1e-6
    if 1.0 <= deg <= 179.0:  # where arccos is well conditioned, it agrees with the stated formula
        ref = np.degrees(np.arccos(np.clip((np.trace(R_gt.T @ R) - 1) / 2, -1, 1)))
        assert abs(err - ref) < 1e-8


def test_pose_error_translation():
    T1 = np.eye(4)
    T2 = np.eye(4)
    T2[:3, 3] = [0.03, 0.04, 0.0]
    t, r = g.pose_error(T1, T2)
    assert abs(float(t) - 0.05) < 1e-12 and float(r) == 0.0


def test_quaternion_roundtrip():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(10, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    np.testing.assert_allclose(g.rotation_to_quaternion(g.quaternion_to_rotation(q)), q, atol=1e-12)


def test_camera_scaled_replica_half():
    cam = g.Camera.create(600, 600, 599.5, 339.5, 1200, 680).scaled(600, 340)
    assert (float(cam.fx), float(cam.cx), float(cam.cy)) == (300.0, 299.5, 169.5)


def test_rigidity_check():
    T = np.eye(4)
    assert g.is_rigid(T)
    T[0, 0] = 2.0
    assert not g.is_rigid(T)
    T = np.eye(4)
    T[1, 2] = np.nan
    assert not g.is_rigid(T)
    np.testing.assert_allclose(g.orthonormalize(np.asarray(g.se3_exp(np.ones(6))) * 1.0001 + 0.0)[:3, :3].T
                               @ g.orthonormalize(np.asarray(g.se3_exp(np.ones(6))) * 1.0001)[:3, :3], np.eye(3), atol=1e-12)
