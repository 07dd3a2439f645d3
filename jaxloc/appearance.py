"""Per-image appearance: an affine colour model (exposure and white balance) per image.

Image i sees a canonical colour ``c`` (the map's) as

    A_i(c) = exp(g_i) * c + b_i          (per channel: g_i log gain (3,), b_i bias (3,))

stored as ``theta_i = [g_i, b_i]`` (6,); ``theta = 0`` is the identity. The log gain keeps the
gain positive and makes a brighter and a darker image equally far from the identity.

Training learns one ``theta_i`` per reference image with the field. A patch field copies its
colour from each point's *source* image, so a texel is mapped to canonical by that image's
inverse (:func:`to_canonical`) before the blend and the blend to the ray's own image by its
affine (:func:`apply_affine`); a field that makes colour from an MLP needs only the second.
Both are invariant under ``A_i -> A_i o G`` for one affine ``G`` of all images (the canonical
colour is only defined up to it): :func:`gauge_fixed` removes that freedom by centring the log
gains and the biases over the images.

Localisation estimates a query's ``theta`` with its pose (:mod:`jaxloc.warp`, 6 + 6
parameters, as direct-alignment odometry does), started from :func:`moment_start`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

NUM_PARAMS = 6
"""Photometric parameters of one image: log gain (3,) then bias (3,)."""

_MIN_STD = 1e-3   # colour std below which a channel carries no contrast to match the gain on
_MAX_LOG_GAIN = 2.0  # |log gain| cap of the moment-matched start (a factor e^2 either way)


def identity(num_images: int = 0, dtype=jnp.float32) -> Float[Array, "... 6"]:
    """``theta = 0`` (the identity) of one image, or of ``num_images`` images (num_images, 6)."""
    shape = (NUM_PARAMS,) if num_images == 0 else (num_images, NUM_PARAMS)
    return jnp.zeros(shape, dtype)


def apply_affine(theta: Float[Array, "... 6"], rgb: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """``A(c) = exp(g) * c + b``: canonical colour -> the image's (``theta`` broadcasts)."""
    return jnp.exp(theta[..., :3]) * rgb + theta[..., 3:]


def to_canonical(theta: Float[Array, "... 6"], rgb: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """``A^-1(x) = exp(-g) * (x - b)``: the image's colour -> canonical."""
    return jnp.exp(-theta[..., :3]) * (rgb - theta[..., 3:])


def gauge_fixed(theta: Float[Array, "m 6"]) -> Float[Array, "m 6"]:
    """The per-image parameters with the common affine removed: log gains and biases centred
    over the images (mean gain 1 in the geometric sense, mean bias 0). Train the raw
    parameters and use these; a single image gets the identity."""
    return theta - jnp.mean(theta, axis=0, keepdims=True)


def regulariser(theta: Float[Array, "m 6"]) -> Float[Array, ""]:
    """Mean squared parameter over images and entries: a mild pull to the identity that keeps
    images the data barely constrain from drifting."""
    return jnp.mean(theta * theta)


def moment_start(rendered: Float[Array, "n 3"], observed: Float[Array, "n 3"],
                 mask: Bool[Array, "n"]) -> Float[Array, "6"]:
    """``theta`` that matches per channel the mean and standard deviation of ``rendered``
    (canonical) to those of ``observed`` over the masked pixels: ``exp(g) = std_obs /
    std_ren``, ``b = mean_obs - exp(g) mean_ren``. The moments of a colour sample barely
    depend on how well the two are aligned, so this is a good start even a few pixels off;
    a channel without contrast (or an empty mask) keeps gain 1."""
    w = mask.astype(rendered.dtype)[:, None]
    n = jnp.maximum(jnp.sum(w), 1.0)

    def moments(x):
        mean = jnp.sum(w * x, 0) / n
        return mean, jnp.sqrt(jnp.sum(w * (x - mean) ** 2, 0) / n)

    mean_r, std_r = moments(rendered)
    mean_o, std_o = moments(observed)
    contrast = (std_r > _MIN_STD) & (std_o > _MIN_STD)
    g = jnp.where(contrast, jnp.log(jnp.maximum(std_o, _MIN_STD) / jnp.maximum(std_r, _MIN_STD)),
                  0.0)
    g = jnp.clip(g, -_MAX_LOG_GAIN, _MAX_LOG_GAIN)
    b = jnp.where(jnp.sum(w) > 0, mean_o - jnp.exp(g) * mean_r, 0.0)
    return jnp.concatenate([g, b])


def affine_fit(rendered: Float[Array, "n 3"], observed: Float[Array, "n 3"],
               weight: Float[Array, "n"]) -> Float[Array, "6"]:
    """``theta`` of the per-channel weighted least-squares fit ``observed ~ gain * rendered +
    bias`` (the gain floored at ``exp(-_MAX_LOG_GAIN)``): the best affine at a fixed
    alignment, where :func:`moment_start` is the robust start before it."""
    w = weight[:, None]
    sw = jnp.maximum(jnp.sum(w), 1e-12)
    mean_r = jnp.sum(w * rendered, 0) / sw
    mean_o = jnp.sum(w * observed, 0) / sw
    cov = jnp.sum(w * (rendered - mean_r) * (observed - mean_o), 0)
    var = jnp.sum(w * (rendered - mean_r) ** 2, 0)
    gain = jnp.where(var > _MIN_STD ** 2 * sw, cov / jnp.maximum(var, 1e-30), 1.0)
    g = jnp.clip(jnp.log(jnp.maximum(gain, np.exp(-_MAX_LOG_GAIN))), -_MAX_LOG_GAIN,
                 _MAX_LOG_GAIN)
    return jnp.concatenate([g, mean_o - jnp.exp(g) * mean_r])


__all__ = ["NUM_PARAMS", "identity", "apply_affine", "to_canonical", "gauge_fixed",
           "regulariser", "moment_start", "affine_fit"]
