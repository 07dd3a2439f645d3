"""Direct RGB-D alignment of two frames, and the reprojection agreement it is measured by.

Frame ``a`` has colour ``I_a`` and sensor depth ``D_a``; its pixels ``p`` back-project to
``x_a = unproject(p, D_a(p))``. For the relative pose ``T_b_a = se3_exp(xi) @ T_b_a0`` (left
perturbation, tangent translation first, :mod:`jaxloc.geometry`) each point lands at
``x_b = T_b_a x_a`` and pixel ``u = pi(x_b)`` of frame ``b``. Per point there are four
residuals, the colour one against ``b``'s exposure mapped by a gain and bias
``(g, c)`` shared by the channels (auto-exposure changes between frames):

    r_rgb   = (I_a(p) - (exp(g) I_b(u) + c)) / colour_scale                (3,)
    r_depth = (D_b(u) - z(x_b)) / (depth_scale * z(x_b))                   (1,)

(the depth term is the point-to-plane-free "projective ICP" of dense RGB-D odometry, its scale
growing with depth as a structured-light sensor's noise does). Each is passed through
Cauchy's loss, ``r -> r sqrt(log(1 + r^2) / r^2)``, so that the sum of squares optimistix's
Levenberg-Marquardt minimises is ``sum log(1 + r^2)``: occlusions, specularities and moving
pixels are down-weighted. A point is masked (residuals 0) where ``u`` leaves the image, ``b``
has no depth at one of the four bilinear corners, or ``|D_b(u) - z| > max_depth_jump * z``
(occluded or disoccluded). The solve runs coarse to fine over Gaussian-blurred copies of the
colour images (``blur_sigmas``), which widens the basin of the photometric term.

:func:`reprojection_psnr` is the agreement measure: ``a``'s colour against ``b``'s at the same
surface points (``a``'s depth, a relative pose), no map, no exposure correction.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from jaxloc.geometry import Camera, project, se3_exp
from jaxloc.refine.config import RefineConfig
from jaxloc.refine.robust import robust_s2
from jaxloc.warp import bilinear_sample

NUM_PARAMS = 8
"""6 pose tangent + log gain + bias."""
_CAUCHY = RefineConfig(robust_loss="cauchy")
"""Selects Cauchy's loss in :func:`jaxloc.refine.robust.robust_s2` (it reads nothing else)."""


@dataclasses.dataclass(frozen=True)
class AlignConfig:
    """Direct RGB-D alignment of a frame pair (:func:`align_pair`)."""

    pixel_step: int = 4
    """Use every n-th pixel of frame ``a`` (both directions)."""
    colour_scale: float = 0.05
    """Colour residual (0-1 units) at which Cauchy's loss starts to flatten."""
    depth_scale: float = 0.02
    """Depth residual, as a fraction of the depth, at which Cauchy's loss starts to flatten."""
    max_depth_jump: float = 0.1
    """A point whose depth disagrees with ``b``'s sensor depth by more than this fraction is
    taken as occluded and masked."""
    blur_sigmas: tuple[float, ...] = (4.0, 1.0)
    """Gaussian blur (pixels) of the colour images per level, coarse to fine; 0 = none."""
    max_steps: int = 40
    """Levenberg-Marquardt steps per level."""
    min_points: int = 200
    """Fewer valid points than this: the pair is not aligned (too little overlap)."""


def sample_points(rgb: np.ndarray, depth: np.ndarray, camera: Camera, step: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(uv (n, 2), xyz_cam (n, 3), rgb (n, 3)) of every ``step``-th pixel with depth."""
    v, u = np.mgrid[0:depth.shape[0]:step, 0:depth.shape[1]:step]
    u, v = u.ravel(), v.ravel()
    z = depth[v, u].astype(np.float64)
    ok = z > 0
    u, v, z = u[ok], v[ok], z[ok]
    xyz = np.stack([(u - float(camera.cx)) / float(camera.fx) * z,
                    (v - float(camera.cy)) / float(camera.fy) * z, z], -1)
    uv = np.stack([u, v], -1).astype(np.float64)
    return uv, xyz, rgb[v, u].astype(np.float64)


def points_at(rgb: np.ndarray, depth: np.ndarray, camera: Camera, uv_pixels: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(uv (n, 2), xyz_cam (n, 3), rgb (n, 3)) of the sub-pixel positions ``uv_pixels`` whose
    nearest pixel has depth: the point at that depth on the ray through the position, and the
    colour sampled bilinearly there."""
    from jaxloc.pointcloud import sample_bilinear

    uv = np.asarray(uv_pixels, np.float64)
    ui = np.clip(np.round(uv[:, 0]).astype(int), 0, depth.shape[1] - 1)
    vi = np.clip(np.round(uv[:, 1]).astype(int), 0, depth.shape[0] - 1)
    z = depth[vi, ui].astype(np.float64)
    uv = uv[z > 0]
    z = z[z > 0]
    xyz = np.stack([(uv[:, 0] - float(camera.cx)) / float(camera.fx) * z,
                    (uv[:, 1] - float(camera.cy)) / float(camera.fy) * z, z], -1)
    return uv, xyz, sample_bilinear(rgb, uv).astype(np.float64)


def warped(params: Float[Array, "8"], args) -> tuple[Float[Array, "n 4"], Float[Array, "n"]]:
    """Unrobustified scaled residuals (n, 4) and the validity mask (n,) as 0/1 floats."""
    xyz_a, rgb_a, image_b, depth_b, T_b_a0, camera, scales = args
    T = se3_exp(params[:6]) @ T_b_a0
    x_b = xyz_a @ T[:3, :3].T + T[:3, 3]
    uv, z = project(camera, x_b)
    col, inside = bilinear_sample(image_b, uv)
    dep, _ = bilinear_sample(depth_b, uv)
    has, _ = bilinear_sample((depth_b > 0).astype(depth_b.dtype), uv)
    colour_scale, depth_scale, max_jump = scales[0], scales[1], scales[2]
    zs = jnp.maximum(z, 1e-3)
    dz = dep[:, 0] - z
    ok = inside & (z > 1e-3) & (has[:, 0] > 0.999) & (jnp.abs(dz) < max_jump * zs)
    r_rgb = (rgb_a - (jnp.exp(params[6]) * col + params[7])) / colour_scale
    r_d = dz / (depth_scale * zs)
    r = jnp.concatenate([r_rgb, r_d[:, None]], -1)
    m = ok.astype(r.dtype)
    return r * m[:, None], m


def robust_residual(params: Float[Array, "8"], args) -> Float[Array, "n 4"]:
    """The residual optimistix minimises (Cauchy-robustified, masked): each scalar residual
    ``r`` scaled by ``sqrt(s2(r^2))``, :func:`jaxloc.refine.robust.robust_s2` at unit scale."""
    r = warped(params, args)[0]
    s2, _ = robust_s2(jnp.ravel(r * r), _CAUCHY)
    return r * jnp.sqrt(s2).reshape(r.shape)


@functools.partial(jax.jit, static_argnames=("max_steps",))
def _solve(params0, args, max_steps: int):
    solver = optx.LevenbergMarquardt(rtol=1e-6, atol=1e-6)
    sol = optx.least_squares(robust_residual, solver, params0, args=args, max_steps=max_steps,
                             throw=False)
    ok = ((sol.result == optx.RESULTS.successful)
          | (sol.result == optx.RESULTS.nonlinear_max_steps_reached))
    return sol.value, ok


def _blur(image: np.ndarray, sigma: float) -> np.ndarray:
    if sigma <= 0:
        return image
    from scipy.ndimage import gaussian_filter

    return gaussian_filter(image, sigma=(sigma, sigma, 0), mode="nearest")


@dataclasses.dataclass(frozen=True)
class PairAlignment:
    """Result of :func:`align_pair`."""

    T_b_a: np.ndarray
    """Aligned relative pose (4, 4)."""
    ok: bool
    """The solve converged on enough points at every level; otherwise ``T_b_a`` is the start."""
    num_points: int
    """Valid points at the start pose (finest level)."""


def align_pair(rgb_a: np.ndarray, depth_a: np.ndarray, rgb_b: np.ndarray, depth_b: np.ndarray,
               camera: Camera, T_b_a0: np.ndarray, config: AlignConfig = AlignConfig()
               ) -> PairAlignment:
    """Relative pose of frame ``a`` in frame ``b`` by direct RGB-D alignment, from ``T_b_a0``."""
    T_b_a0 = np.asarray(T_b_a0, np.float64)
    cam = Camera(*jnp.asarray([float(camera.fx), float(camera.fy), float(camera.cx),
                               float(camera.cy)], jnp.float32), camera.width, camera.height)
    scales = jnp.asarray([config.colour_scale, config.depth_scale, config.max_depth_jump],
                         jnp.float32)
    d_b = jnp.asarray(depth_b[..., None], jnp.float32)
    T0 = jnp.asarray(T_b_a0, jnp.float32)
    params = jnp.zeros(NUM_PARAMS, jnp.float32)
    n_valid = 0
    for sigma in config.blur_sigmas:
        _, xyz, col_a = sample_points(_blur(rgb_a, sigma), depth_a, camera, config.pixel_step)
        # padded to the full grid (z = 0 is masked) so that every pair shares one compilation
        n_grid = (-(-depth_a.shape[0] // config.pixel_step)) * (-(-depth_a.shape[1] // config.pixel_step))
        xyz = np.concatenate([xyz, np.zeros((n_grid - len(xyz), 3))])
        col_a = np.concatenate([col_a, np.zeros((n_grid - len(col_a), 3))])
        args = (jnp.asarray(xyz, jnp.float32), jnp.asarray(col_a, jnp.float32),
                jnp.asarray(_blur(rgb_b, sigma), jnp.float32), d_b, T0, cam, scales)
        n_valid = int(jnp.sum(warped(params, args)[1]))
        if n_valid < config.min_points:
            return PairAlignment(T_b_a0, False, n_valid)
        new, ok = _solve(params, args, config.max_steps)
        if not bool(ok) or not bool(jnp.all(jnp.isfinite(new))):
            return PairAlignment(T_b_a0, False, n_valid)
        params = new
    T = np.asarray(se3_exp(params[:6]), np.float64) @ T_b_a0
    return PairAlignment(T, True, n_valid)


def reprojection_psnr(rgb_a: np.ndarray, depth_a: np.ndarray, rgb_b: np.ndarray, camera: Camera,
                      T_b_a: np.ndarray, step: int = 4, min_points: int = 10,
                      fit_exposure: bool = False, uv_a: np.ndarray | None = None
                      ) -> float | None:
    """PSNR (dB) of ``a``'s colour at its depth pixels against ``b``'s at the same surface
    points under ``T_b_a``; None when fewer than ``min_points`` land inside ``b``. With
    ``fit_exposure``, after mapping ``b``'s colour by the least-squares gain and bias.

    The pixels are every ``step``-th one (:func:`sample_points`), or the sub-pixel positions
    ``uv_a`` (n, 2) of ``a`` where given (:func:`points_at`)."""
    _, xyz, col_a = (sample_points(rgb_a, depth_a, camera, step) if uv_a is None
                     else points_at(rgb_a, depth_a, camera, uv_a))
    T = np.asarray(T_b_a, np.float64)
    x_b = xyz @ T[:3, :3].T + T[:3, 3]
    z = x_b[:, 2]
    zs = np.where(np.abs(z) < 1e-6, 1e-6, z)
    uv = np.stack([float(camera.fx) * x_b[:, 0] / zs + float(camera.cx),
                   float(camera.fy) * x_b[:, 1] / zs + float(camera.cy)], -1)
    h, w = rgb_b.shape[:2]
    ok = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    if ok.sum() < min_points:
        return None
    from jaxloc.pointcloud import sample_bilinear

    col_b = sample_bilinear(rgb_b, uv[ok]).astype(np.float64)
    if fit_exposure:
        X = np.stack([col_b.ravel(), np.ones(col_b.size)], -1)
        g, c = np.linalg.lstsq(X, col_a[ok].ravel(), rcond=None)[0]
        col_b = g * col_b + c
    return float(-10 * np.log10(max(float(np.mean((col_a[ok] - col_b) ** 2)), 1e-12)))


def relative_pose(T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """``T_b_a = T_world_b^-1 T_world_a``."""
    return np.linalg.inv(np.asarray(T_world_b, np.float64)) @ np.asarray(T_world_a, np.float64)
