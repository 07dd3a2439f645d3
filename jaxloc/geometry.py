"""Camera geometry: pinhole cameras, SE(3) exp/log, projection and pose errors.

Conventions, stated once for the whole package:

* Camera axes are OpenCV's: x right, y down, z forward (the camera looks along +z).
* Pixel coordinates ``uv_pixels`` are (u, v) = (column, row); the centre of the top-left
  pixel is (0, 0).
* A pose ``T_a_b`` is a (4, 4) rigid transform that maps points in frame ``b`` to frame ``a``:
  ``x_a = T_a_b @ x_b``. The reference datasets store ``T_world_cam`` (camera-to-world).
* The SE(3) tangent is the 6-vector ``xi = (v, w)``: translation part first, rotation part
  (axis-angle) second -- the order jaxlie uses. ``se3_exp(xi)`` is the group exponential.

All functions are pure, accept ``numpy`` or ``jax`` arrays and broadcast over leading batch
dimensions where the docstring says ``...``.

Why not jaxlie (same tangent order): the refinement works on raw (4, 4) matrices inside
jitted, vmapped loops and relies on float32-safe series for the cancelling SE(3) terms up to
0.5 rad (``_SERIES_ANGLE``), pinned by tests at the angles where the closed forms lose
precision; jaxlie is not installed here, and wrapping every pose in its pytree would touch
every call site for the same four functions (exp, log, compose, invert).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, ArrayLike, Float

_EPS_SMALL_ANGLE = 1e-4  # below this rotation angle (rad) the Taylor branches are used
_SERIES_ANGLE = 0.5  # below this angle (rad) the cancelling SE(3) terms use their series


@struct.dataclass
class Camera:
    """Pinhole intrinsics of one image (OpenCV axes, no distortion).

    ``fx, fy, cx, cy`` are array leaves so that cameras of the same image size stack and vmap;
    ``width`` and ``height`` are static (they fix array shapes).
    """

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    fx: Float[ArrayLike, "..."]
    fy: Float[ArrayLike, "..."]
    cx: Float[ArrayLike, "..."]
    cy: Float[ArrayLike, "..."]
    width: int = struct.field(pytree_node=False)
    height: int = struct.field(pytree_node=False)

    @staticmethod
    def create(fx: float, fy: float, cx: float, cy: float, width: int, height: int) -> "Camera":
        return Camera(np.float32(fx), np.float32(fy), np.float32(cx), np.float32(cy),
                      int(width), int(height))

    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix (numpy, float64) for OpenCV."""
        return np.array([[float(self.fx), 0.0, float(self.cx)],
                         [0.0, float(self.fy), float(self.cy)],
                         [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Camera":
        """The same camera for an image resized to ``width`` x ``height``.

        Uses the pixel-centre convention: u' = (u + 0.5) * s - 0.5.
        """
        sx, sy = width / self.width, height / self.height
        return Camera.create(float(self.fx) * sx, float(self.fy) * sy,
                             (float(self.cx) + 0.5) * sx - 0.5, (float(self.cy) + 0.5) * sy - 0.5,
                             width, height)


def _skew(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1),
                      jnp.stack([z, o, -x], -1),
                      jnp.stack([-y, x, o], -1)], -2)


def so3_exp(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rodrigues: axis-angle ``w`` (rad) -> rotation matrix, smooth at w = 0."""
    w = jnp.asarray(w)
    theta2 = jnp.sum(w * w, -1)
    small = theta2 < _EPS_SMALL_ANGLE**2
    theta2_safe = jnp.where(small, 1.0, theta2)
    theta = jnp.sqrt(theta2_safe)
    a = jnp.where(small, 1.0 - theta2 / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta2 / 24.0, _one_minus_cos_over_t2(theta))
    W = _skew(w)
    eye = jnp.eye(3, dtype=W.dtype)
    return eye + a[..., None, None] * W + b[..., None, None] * (W @ W)


def so3_log(R: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    """Rotation matrix -> axis-angle (rad), numerically safe near 0 and pi.

    Uses the quaternion route (Shepperd's method picks the largest component), so the angle
    is accurate over the whole range [0, pi].
    """
    q = rotation_to_quaternion(R)  # wxyz, w >= 0
    w, xyz = q[..., 0], q[..., 1:]
    n2 = jnp.sum(xyz * xyz, -1)
    small = n2 < 1e-14  # |sin(theta / 2)| < 1e-7: Taylor branch, keeps gradients finite at 0
    n = jnp.sqrt(jnp.where(small, 1.0, n2))
    w_safe = jnp.where(small, w, 1.0)
    scale = jnp.where(small, 2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe**2)),
                      2.0 * jnp.arctan2(n, w) / n)
    return xyz * scale[..., None]


def rotation_to_quaternion(R: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 4"]:
    """Rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd)."""
    R = jnp.asarray(R)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cands = jnp.stack([
        jnp.stack([1 + tr, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                   R[..., 1, 0] - R[..., 0, 1]], -1),
        jnp.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                   R[..., 0, 2] + R[..., 2, 0]], -1),
        jnp.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22,
                   R[..., 1, 2] + R[..., 2, 1]], -1),
        jnp.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0],
                   R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
    ], -2)  # (..., 4, 4): row i is 4 q q_i
    diag = jnp.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    i = jnp.argmax(diag, -1)
    q = jnp.take_along_axis(cands, i[..., None, None], axis=-2)[..., 0, :]
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    return q * jnp.where(q[..., :1] < 0, -1.0, 1.0)


def quaternion_to_rotation(q_wxyz: Float[ArrayLike, "... 4"]) -> Float[Array, "... 3 3"]:
    """Unit quaternion (w, x, y, z) -> rotation matrix (normalises its input)."""
    q = jnp.asarray(q_wxyz)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack([
        jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _one_minus_cos_over_t2(t):
    """``(1 - cos t) / t^2`` as ``(sin(t/2) / (t/2))^2 / 2``: no cancellation (in float32,
    ``1 - cos t`` is 0 or 100 % off for t below ~3e-4 rad)."""
    s = jnp.sin(0.5 * t) / (0.5 * t)
    return 0.5 * s * s


def _so3_left_jacobian_terms(theta2):
    """``b = (1 - cos t) / t^2`` and ``c = (t - sin t) / t^3`` of the SO(3) left Jacobian.
    ``c`` by its series below ``_SERIES_ANGLE`` (``t - sin t`` loses every digit in float32 there),
    in closed form above."""
    small = theta2 < _EPS_SMALL_ANGLE**2
    t2 = jnp.where(small, 1.0, theta2)
    t = jnp.sqrt(t2)
    b = jnp.where(small, 0.5 - theta2 / 24.0, _one_minus_cos_over_t2(t))
    series = 1.0 / 6.0 - theta2 / 120.0 + theta2**2 / 5040.0 - theta2**3 / 362880.0
    c = jnp.where(theta2 < _SERIES_ANGLE**2, series, (t - jnp.sin(t)) / (t2 * t))
    return b, c


def se3_exp(xi: Float[ArrayLike, "... 6"]) -> Float[Array, "... 4 4"]:
    """Group exponential of the tangent ``xi = (v, w)`` (translation first)."""
    xi = jnp.asarray(xi)
    v, w = xi[..., :3], xi[..., 3:]
    R = so3_exp(w)
    b, c = _so3_left_jacobian_terms(jnp.sum(w * w, -1))
    W = _skew(w)
    V = jnp.eye(3, dtype=R.dtype) + b[..., None, None] * W + c[..., None, None] * (W @ W)
    t = jnp.einsum("...ij,...j->...i", V, v)
    return make_pose(R, t)


def se3_log(T: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 6"]:
    """Group logarithm: rigid (4, 4) transform -> tangent ``(v, w)``."""
    T = jnp.asarray(T)
    R, t = T[..., :3, :3], T[..., :3, 3]
    w = so3_log(R)
    theta2 = jnp.sum(w * w, -1)
    series = theta2 < _SERIES_ANGLE**2
    t2 = jnp.where(series, 1.0, theta2)
    th = jnp.sqrt(t2)
    # V^-1 = I - W/2 + d W^2 with d = (1 - (th/2) cot(th/2)) / th^2, by its series at small
    # angles (the closed form divides by 1 - cos th, which float32 rounds to 0 near 1e-4 rad)
    d = jnp.where(series,
                  1.0 / 12.0 + theta2 / 720.0 + theta2**2 / 30240.0 + theta2**3 / 1209600.0,
                  (1.0 - 0.5 * th / jnp.tan(0.5 * th)) / t2)
    W = _skew(w)
    Vinv = jnp.eye(3, dtype=T.dtype) - 0.5 * W + d[..., None, None] * (W @ W)
    v = jnp.einsum("...ij,...j->...i", Vinv, t)
    return jnp.concatenate([v, w], -1)


def make_pose(R: Float[ArrayLike, "... 3 3"], t: Float[ArrayLike, "... 3"]) -> Float[Array, "... 4 4"]:
    """Assemble a (4, 4) rigid transform from rotation ``R`` and translation ``t``."""
    R = jnp.asarray(R)
    t = jnp.asarray(t, dtype=R.dtype)
    top = jnp.concatenate([R, t[..., :, None]], -1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], dtype=R.dtype),
                              top.shape[:-2] + (1, 4))
    return jnp.concatenate([top, bottom], -2)


def invert_pose(T_a_b: Float[ArrayLike, "... 4 4"]) -> Float[Array, "... 4 4"]:
    """``T_b_a`` from ``T_a_b`` (exact rigid inverse)."""
    R, t = T_a_b[..., :3, :3], T_a_b[..., :3, 3]
    Rt = jnp.swapaxes(R, -1, -2)
    return make_pose(Rt, -jnp.einsum("...ij,...j->...i", Rt, t))


def transform_points(T_a_b: Float[ArrayLike, "4 4"], x_b: Float[ArrayLike, "n 3"]) -> Float[Array, "n 3"]:
    """Apply ``T_a_b`` to points ``x_b`` in frame b, giving them in frame a."""
    return x_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def project(camera: Camera, xyz_cam: Float[ArrayLike, "... 3"]) -> tuple[Float[Array, "... 2"], Float[ArrayLike, "..."]]:
    """Pinhole projection of camera-frame points -> (uv_pixels, depth z).

    Points with z <= 0 get a finite but meaningless uv; callers mask on the returned depth.
    """
    z = xyz_cam[..., 2]
    z_safe = jnp.where(jnp.abs(z) < 1e-9, 1e-9, z)
    u = camera.fx * xyz_cam[..., 0] / z_safe + camera.cx
    v = camera.fy * xyz_cam[..., 1] / z_safe + camera.cy
    return jnp.stack([u, v], -1), z


def unproject(camera: Camera, uv_pixels: Float[ArrayLike, "... 2"], depth: Float[ArrayLike, "..."]) -> Float[Array, "... 3"]:
    """Inverse of :func:`project`: pixel + depth z (not ray length) -> camera-frame point."""
    x = (uv_pixels[..., 0] - camera.cx) / camera.fx * depth
    y = (uv_pixels[..., 1] - camera.cy) / camera.fy * depth
    return jnp.stack([x, y, depth], -1)


def pixel_rays(camera: Camera, T_world_cam: Float[ArrayLike, "4 4"], uv_pixels: Float[ArrayLike, "n 2"]):
    """World-frame rays through pixels -> (origins (n, 3), unit directions (n, 3), z_per_t (n,)).

    ``z_per_t`` converts a distance t along the unit ray into camera depth z = t * z_per_t.
    """
    d_cam = unproject(camera, uv_pixels, jnp.ones(uv_pixels.shape[:-1], jnp.float32))
    norm = jnp.linalg.norm(d_cam, axis=-1)
    d_cam = d_cam / norm[..., None]
    d_world = d_cam @ T_world_cam[:3, :3].T
    o_world = jnp.broadcast_to(T_world_cam[:3, 3], d_world.shape)
    return o_world, d_world, 1.0 / norm


def rotation_error_deg(R_gt: Float[ArrayLike, "... 3 3"], R_est: Float[ArrayLike, "... 3 3"]) -> Float[Array, "..."]:
    """``arccos((trace(R_gt^T R_est) - 1) / 2)`` in degrees, safe near 0 and 180.

    Evaluated as ``2 atan2(|q_xyz|, |q_w|)`` of the relative rotation, which equals the arccos
    formula but keeps full precision at both ends of the range.
    """
    R_rel = jnp.swapaxes(jnp.asarray(R_gt), -1, -2) @ jnp.asarray(R_est)
    q = rotation_to_quaternion(R_rel)
    return jnp.degrees(2.0 * jnp.arctan2(jnp.linalg.norm(q[..., 1:], axis=-1), jnp.abs(q[..., 0])))


def pose_error(T_world_cam_gt: Float[ArrayLike, "... 4 4"], T_world_cam_est: Float[ArrayLike, "... 4 4"]):
    """(translation error of the camera centre in metres, rotation error in degrees)."""
    t_err = jnp.linalg.norm(T_world_cam_gt[..., :3, 3] - T_world_cam_est[..., :3, 3], axis=-1)
    return t_err, rotation_error_deg(T_world_cam_gt[..., :3, :3], T_world_cam_est[..., :3, :3])


def is_rigid(T: np.ndarray, tol: float = 1e-3) -> bool:
    """Whether a (4, 4) numpy matrix is a finite proper rigid transform to within ``tol``."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (np.allclose(R.T @ R, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol
            and np.allclose(T[3], [0, 0, 0, 1], atol=tol))


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Nearest rigid transform (SVD on the rotation block), float64 numpy."""
    T = np.array(T, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, T[:3, 3]
    return out


__all__ = [
    "Camera", "so3_exp", "so3_log", "se3_exp", "se3_log", "make_pose", "invert_pose",
    "transform_points", "project", "unproject", "pixel_rays", "rotation_error_deg", "pose_error",
    "rotation_to_quaternion", "quaternion_to_rotation", "is_rigid", "orthonormalize",
]
