"""Query-image operations of the refinement: pixel sampling, Gaussian blur and the pyramid."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from jaxloc.geometry import Camera
from jaxloc.refine.config import RefineConfig

_GRADIENT_FLOOR = 0.05  # gradient sampling: density ~ |grad| + this times its mean
_PYRAMID_HALVE_ABOVE = 1.9  # halve the level's resolution while the blur left exceeds this (px)


def gaussian_blur(image: Float[Array, "h w c"], sigma: float) -> Float[Array, "h w c"]:
    """Separable Gaussian blur (edge-replicated), ``sigma`` in pixels; identity for sigma <= 0.

    The kernel is the sampled Gaussian truncated at ``round(3 sigma)`` pixels (at least 1) and
    normalised to sum 1."""
    if sigma <= 0:
        return image
    radius = max(1, int(3.0 * sigma + 0.5))
    x = jnp.arange(-radius, radius + 1, dtype=image.dtype)
    k = jnp.exp(-0.5 * (x / sigma) ** 2)
    k = k / jnp.sum(k)
    pad = jnp.pad(image, ((radius, radius), (radius, radius), (0, 0)), mode="edge")
    h, w = image.shape[0], image.shape[1]
    rows = sum(k[i] * pad[:, i:i + w] for i in range(2 * radius + 1))
    return sum(k[i] * rows[i:i + h] for i in range(2 * radius + 1))


def sample_pixels(query_rgb: Float[Array, "h w 3"], config: RefineConfig, key
                  ) -> Float[Array, "n 2"]:
    """N sub-pixel positions (u, v) inside the margin; see ``RefineConfig.sampling``.

    Continuous, not integer: at an integer position a bilinear read returns the raw texel,
    half a pixel away it averages four. Had the pixels sat on integers, the warping cost at
    ``delta = 0`` would read the sharp query exactly while any other ``delta`` reads it
    smoothed, and the rendering (smoother than a photograph) then matches every pose but the
    start better: the cost would have a spike at the start pose and the solve would leave it
    in a random direction."""
    h, w = query_rgb.shape[0], query_rgb.shape[1]
    m, n = config.margin_px, config.num_pixels
    if config.sampling == "uniform":
        ku, kv = jax.random.split(key)
        u = jax.random.uniform(ku, (n,), query_rgb.dtype, m, w - 1 - m)
        v = jax.random.uniform(kv, (n,), query_rgb.dtype, m, h - 1 - m)
    else:
        grey = gaussian_blur(jnp.mean(query_rgb, -1, keepdims=True), 1.0)[..., 0]
        gx = jnp.zeros_like(grey).at[:, 1:-1].set(0.5 * (grey[:, 2:] - grey[:, :-2]))
        gy = jnp.zeros_like(grey).at[1:-1].set(0.5 * (grey[2:] - grey[:-2]))
        g = jnp.sqrt(gx**2 + gy**2)[m:h - m, m:w - m]
        g = g + _GRADIENT_FLOOR * jnp.mean(g) + 1e-12  # keep flat regions reachable
        # inverse-CDF draw (categorical() would build an (N, pixels) Gumbel array)
        cdf = jnp.cumsum(g.ravel())
        idx = jnp.searchsorted(cdf, jax.random.uniform(key, (n,), cdf.dtype) * cdf[-1])
        idx = jnp.minimum(idx, cdf.shape[0] - 1)
        wc = w - 2 * m
        u, v = idx % wc + m, idx // wc + m
        # a uniform position inside the drawn pixel's cell
        jitter = jax.random.uniform(jax.random.fold_in(key, 1), (2, n), query_rgb.dtype,
                                    -0.5, 0.5)
        u = jnp.clip(u + jitter[0], m, w - 1 - m)
        v = jnp.clip(v + jitter[1], m, h - 1 - m)
    return jnp.stack([u, v], -1).astype(query_rgb.dtype)


def half_resolution(image: Float[Array, "h w 3"], camera: Camera
                    ) -> tuple[Float[Array, "h2 w2 3"], Camera]:
    """2x2 block average (odd last row/column dropped) and its camera: the new pixel ``i``
    averages old pixels ``2i, 2i+1``, so ``u' = (u + 0.5) / 2 - 0.5`` (pixel centres)."""
    h, w = image.shape[0] // 2, image.shape[1] // 2
    im = image[:2 * h, :2 * w]
    # strided slices, not reshape(h, 2, w, 2, c).mean: XLA CPU runs them much faster
    half = 0.25 * ((im[0::2, 0::2] + im[1::2, 0::2]) + (im[0::2, 1::2] + im[1::2, 1::2]))
    cam = Camera(camera.fx * 0.5, camera.fy * 0.5, (camera.cx + 0.5) * 0.5 - 0.5,
                 (camera.cy + 0.5) * 0.5 - 0.5, w, h)
    return half, cam


def pyramid_level(query_rgb: Float[Array, "h w 3"], camera: Camera, sigma: float
                  ) -> tuple[Float[Array, "hl wl 3"], Camera]:
    """The query blurred by ``sigma`` pixels, with its camera, built at the coarsest
    resolution that keeps about a pixel of the blur: each halving (2x2 average, variance 0.25
    px^2) leaves ``sqrt(sigma^2 - 0.25) / 2`` new pixels of blur to apply. A wide blur at full
    resolution would cost more than a robust LM step."""
    image, cam = query_rgb, camera
    while sigma > _PYRAMID_HALVE_ABOVE and min(image.shape[0], image.shape[1]) >= 16:
        image, cam = half_resolution(image, cam)
        sigma = float(np.sqrt(sigma**2 - 0.25)) / 2
    return gaussian_blur(image, sigma), cam


__all__ = ["gaussian_blur", "sample_pixels", "half_resolution", "pyramid_level"]
