"""The warping residual of PNeRFLoc's rendering-based refinement (paper Sec. 3.3, Eq. 10-11).

A set of pixels ``p_i`` was rendered once at the initial camera pose, giving colours ``c_i`` and
camera-z depths ``d_i``; back-projected, they are the points ``x_i`` in the *initial* camera frame.
For a pose update ``delta`` (SE(3) tangent, translation first) the camera moves as

    T_cam_world = se3_exp(delta) @ T_cam_world_init        (left perturbation of T_cam_world)

so the point seen by the new camera is ``x'_i = se3_exp(delta) @ x_i`` and the warp is
``W(p_i) = pi(x'_i)`` (Eq. 11). The residual of pixel i is (Eq. 10, squared in the LM form)

    r_i(delta) = sqrt(w_i) * m_i(delta) * (I_q(W(p_i)) - c_i)          in R^3

with ``I_q`` the query image sampled bilinearly, ``w_i`` the pixel's fixed weight (blank-depth
mask times an optional robust weight) and ``m_i`` = 1 when ``W(p_i)`` lies inside the image and in
front of the camera, else 0 (masked, not dropped: shapes stay fixed).

With the query's photometric parameters (:mod:`jaxloc.appearance`) the unknowns are
``[delta, theta]`` (6 + 6: pose tangent, then log gain and bias per channel, as in
direct-alignment odometry) and the rendered colour is mapped to the query's exposure first:

    r_i(delta, theta) = sqrt(w_i) * m_i(delta) * (I_q(W(p_i)) - A_theta(c_i)),
    A_theta(c) = exp(g) * c + b.

Every function here takes either a (6,) ``delta`` or a (12,) ``[delta, theta]`` (a static
shape, so each is its own compiled code).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero
from flax import struct
from jaxtyping import Array, Bool, Float, Int

from jaxloc.appearance import NUM_PARAMS, apply_affine
from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, project, se3_exp, unproject

_MIN_WARPED_Z = 1e-6  # a warped point must lie this far in front of the camera (metres)


def _corners(image: Float[Array, "h w c"], u0: Int[Array, "..."], v0: Int[Array, "..."]):
    """The 2x2 texels ``I(v0,u0), I(v0,u0+1), I(v0+1,u0), I(v0+1,u0+1)`` (each (..., C)).

    Two contiguous ``2C``-float windows of the flat image per point (row ``v0`` and row
    ``v0 + 1``, columns ``u0, u0 + 1``): as fast as one gather from a pre-packed (h, w, 4, C)
    copy, without building that copy (which costs more than an LM step).
    Needs ``0 <= u0 <= w - 2`` and ``0 <= v0 <= h - 2``.
    """
    h, w, c = image.shape
    flat = image.reshape(h * w * c)
    start = ((v0 * w + u0) * c).reshape(-1)
    window = jax.vmap(lambda i: jax.lax.dynamic_slice(flat, (i,), (2 * c,)))
    top = window(start).reshape(u0.shape + (2, c))
    bottom = window(start + w * c).reshape(u0.shape + (2, c))
    return top[..., 0, :], top[..., 1, :], bottom[..., 0, :], bottom[..., 1, :]


def _bilinear(image, uv_pixels, with_grad: bool):
    """Values (and d/du, d/dv) of the bilinear interpolant of an image, clamped positions."""
    h, w = image.shape[0], image.shape[1]
    u = jnp.clip(uv_pixels[..., 0], 0.0, w - 1.0)
    v = jnp.clip(uv_pixels[..., 1], 0.0, h - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0, max(w - 2, 0)).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor(v), 0, max(h - 2, 0)).astype(jnp.int32)
    a = (u - u0)[..., None]
    b = (v - v0)[..., None]
    i00, i01, i10, i11 = _corners(image, u0, v0)
    top = i00 + (i01 - i00) * a
    bottom = i10 + (i11 - i10) * a
    value = top + (bottom - top) * b
    if not with_grad:
        return value
    d_du = (i01 - i00) * (1 - b) + (i11 - i10) * b
    d_dv = bottom - top
    # clamped coordinates do not move the sample (the caller masks them anyway)
    d_du = jnp.where(((uv_pixels[..., 0] >= 0) & (uv_pixels[..., 0] <= w - 1))[..., None], d_du, 0)
    d_dv = jnp.where(((uv_pixels[..., 1] >= 0) & (uv_pixels[..., 1] <= h - 1))[..., None], d_dv, 0)
    return value, d_du, d_dv


@jax.custom_jvp
def _bilinear_value(image, uv_pixels):
    return _bilinear(image, uv_pixels, False)


@functools.partial(_bilinear_value.defjvp, symbolic_zeros=True)
def _bilinear_value_jvp(primals, tangents):
    # One pass gives the value and the image gradient at the sample (the same four texels), so
    # a forward-mode Jacobian costs no extra gathers per tangent direction.
    image, uv_pixels = primals
    d_image, d_uv = tangents
    value, d_du, d_dv = _bilinear(image, uv_pixels, True)
    tangent = jnp.zeros_like(value)
    if not isinstance(d_uv, SymbolicZero):
        tangent = tangent + d_du * d_uv[..., :1] + d_dv * d_uv[..., 1:]
    if not isinstance(d_image, SymbolicZero):
        tangent = tangent + _bilinear_value(d_image, uv_pixels)  # linear in the image
    return value, tangent


def _inside(shape, uv_pixels):
    h, w = shape[0], shape[1]
    u, v = uv_pixels[..., 0], uv_pixels[..., 1]
    return (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)


def bilinear_sample(image: Float[Array, "h w c"], uv_pixels: Float[Array, "n 2"]
                    ) -> tuple[Float[Array, "n c"], Bool[Array, "n"]]:
    """Bilinear lookup of ``image`` (at least 2x2) at sub-pixel ``uv_pixels`` -> (values, inside).

    Pixel centres are at integer (u, v) (see :mod:`jaxloc.geometry`). ``inside`` is True where
    ``0 <= u <= W-1`` and ``0 <= v <= H-1``; outside it the value is the clamped border sample
    (finite, with zero gradient), and callers mask it. Differentiable in ``image`` and ``uv``
    (custom JVP: the interpolant's exact derivative inside each cell).
    """
    return _bilinear_value(image, uv_pixels), _inside(image.shape, uv_pixels)


@struct.dataclass
class WarpProblem:
    """Everything the warping residual needs; a pytree (vmaps over queries).

    Attributes:
        query_rgb: (H, W, 3) query image I_q (possibly blurred and halved, for a pyramid
            level).
        camera: intrinsics shared by the rendering and the query.
        xyz_cam: (N, 3) rendered pixels back-projected into the initial camera frame.
        rgb_rendered: (N, 3) rendered colours c_i.
        weight: (N,) fixed per-pixel weights w_i >= 0 (blank-depth mask x robust weight).
        photometric_start: (6,) the query's photometric parameters where the solve started,
            the centre of their prior (:func:`jaxloc.refine.lm.reduced_terms`); None when
            only the pose is solved for.
    """

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    query_rgb: Float[Array, "h w 3"]
    camera: Camera
    xyz_cam: Float[Array, "n 3"]
    rgb_rendered: Float[Array, "n 3"]
    weight: Float[Array, "n"]
    photometric_start: Float[Array, "6"] | None = None


def make_problem(query_rgb, camera: Camera, uv_pixels: Float[Array, "n 2"],
                 rgb_rendered: Float[Array, "n 3"], depth_z: Float[Array, "n"],
                 weight: Float[Array, "n"], photometric_start=None) -> WarpProblem:
    """Back-project the rendered pixels (camera-z depth) and bundle the problem."""
    return WarpProblem(query_rgb, camera, unproject(camera, uv_pixels, depth_z), rgb_rendered,
                       weight, photometric_start)


def first_pixels(problem: WarpProblem, n: int) -> WarpProblem:
    """The problem on its first ``n`` pixels (a random subset when the pixels are a random
    draw)."""
    return problem.replace(xyz_cam=problem.xyz_cam[:n], rgb_rendered=problem.rgb_rendered[:n],
                           weight=problem.weight[:n])


def warp(delta: Float[Array, "p"], problem: WarpProblem
         ) -> tuple[Float[Array, "n 2"], Bool[Array, "n"]]:
    """Eq. 11: warped pixels W(p_i) in the query, and whether each lies in front of the camera."""
    T_new_init = se3_exp(delta[:6])
    xyz_new = problem.xyz_cam @ T_new_init[:3, :3].T + T_new_init[:3, 3]
    uv, z = project(problem.camera, xyz_new)
    return uv, z > _MIN_WARPED_Z


def _valid(problem: WarpProblem, inside: Bool[Array, "n"], in_front: Bool[Array, "n"]
           ) -> Bool[Array, "n"]:
    """m_i: warped inside the image, in front of the camera, and with a positive weight."""
    return inside & in_front & (problem.weight > 0)


def predicted(delta: Float[Array, "p"], rgb_rendered: Float[Array, "n 3"]) -> Float[Array, "n 3"]:
    """The rendered colours in the query's exposure: ``c_i``, or ``A_theta(c_i)`` when
    ``delta`` carries the photometric parameters ``theta = delta[6:]``."""
    if delta.shape[0] == 6:
        return rgb_rendered
    if delta.shape[0] != 6 + NUM_PARAMS:
        raise JaxlocError(f"warp: delta has {delta.shape[0]} entries; use 6 (pose) or 12 "
                         "(pose, then log gain and bias per channel)")
    return apply_affine(delta[6:], rgb_rendered)


def residual_and_mask(delta: Float[Array, "p"], problem: WarpProblem
                      ) -> tuple[Float[Array, "n 3"], Bool[Array, "n"]]:
    """Unweighted colour residual ``I_q(W(p_i)) - A_theta(c_i)`` and the validity mask m_i."""
    uv, in_front = warp(delta, problem)
    sampled, inside = bilinear_sample(problem.query_rgb, uv)
    valid = _valid(problem, inside, in_front)
    r = jnp.where(valid[:, None], sampled - predicted(delta, problem.rgb_rendered), 0.0)
    return r, valid


def residual(delta: Float[Array, "p"], problem: WarpProblem) -> Float[Array, "n 3"]:
    """The weighted warping residual ``r_i(delta)`` (optimistix ``fn(y, args)`` shape)."""
    r, _ = residual_and_mask(delta, problem)
    return r * jnp.sqrt(problem.weight)[:, None]


def residual_and_jacobian(delta: Float[Array, "p"], problem: WarpProblem
                          ) -> tuple[Float[Array, "3 n"], Float[Array, "p 3 n"], Bool[Array, "n"]]:
    """:func:`residual` and its exact Jacobian d r / d delta in one pass, channel-first, with
    the validity mask m_i: ``r[c, i]`` is ``residual(delta, problem)[i, c]`` and
    ``J[k, c, i] = d r[c, i] / d delta_k``.

    The chain ``r(delta) = sqrt(w) m (I_q(pi(T(delta) x)) - c)`` written out per pixel: the pose
    derivative ``dT/d delta`` is a (4, 4, 6) forward-mode Jacobian of :func:`se3_exp` (tiny),
    the projection's is the pinhole closed form, and the image's is the bilinear interpolant's
    own derivative at the sample (the four texels the value reads). Pixels are the last axis so
    that every operation is a vectorised loop over them (XLA CPU runs (n, 3, 6)-shaped
    arithmetic several times slower). Costs about 1.5 residual evaluations, where
    ``jax.jacfwd(residual)`` pushes 6 tangents through the whole chain.

    With the photometric parameters (a (12,) ``delta``) the rows 6..11 are
    ``d r_c / d g_c = -scale exp(g_c) c_c`` and ``d r_c / d b_c = -scale`` (channel c only).
    """
    pose = delta[:6]
    T = se3_exp(pose)
    dT = jax.jacfwd(se3_exp)(pose)                                    # (4, 4, 6)
    x = problem.xyz_cam.T                                             # (3, n)
    xyz_new = T[:3, :3] @ x + T[:3, 3:]                               # (3, n)
    # d x'_a / d delta_k = sum_j dR[a, j, k] x_j + dt[a, k]: (3, 6, n)
    dx = sum(dT[:3, j, :, None] * x[j] for j in range(3)) + dT[:3, 3, :, None]
    uv, z = project(problem.camera, xyz_new.T)
    value, d_du, d_dv = (v.T for v in _bilinear(problem.query_rgb, uv, True))  # (3, n) each
    valid = _valid(problem, _inside(problem.query_rgb.shape, uv), z > _MIN_WARPED_Z)
    scale = jnp.where(valid, jnp.sqrt(problem.weight), 0.0)           # (n,)
    z_safe = jnp.where(jnp.abs(z) < 1e-9, 1e-9, z)
    inv_z = 1.0 / z_safe
    gu = d_du * (problem.camera.fx * inv_z * scale)                   # d r / d x'  (3, n)
    gv = d_dv * (problem.camera.fy * inv_z * scale)
    gz = -(gu * (xyz_new[0] * inv_z) + gv * (xyz_new[1] * inv_z))
    r = (value - predicted(delta, problem.rgb_rendered).T) * scale
    J = gu[None] * dx[0][:, None] + gv[None] * dx[1][:, None] + gz[None] * dx[2][:, None]
    if delta.shape[0] > 6:
        eye = jnp.eye(3, dtype=r.dtype)[:, :, None]                  # (channel k, channel c)
        d_gain = -(jnp.exp(delta[6:9])[:, None] * problem.rgb_rendered.T * scale)  # (3, n)
        J = jnp.concatenate([J, eye * d_gain[None], eye * -scale], 0)
    return r, J, valid


__all__ = ["WarpProblem", "bilinear_sample", "make_problem", "warp", "predicted", "residual",
           "residual_and_mask", "residual_and_jacobian", "first_pixels"]

