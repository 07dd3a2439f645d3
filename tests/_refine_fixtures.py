"""Shared inputs of the refinement's unit tests: a random warping problem."""

import jax.numpy as jnp
import numpy as np

from jaxloc.geometry import Camera
from jaxloc.refine.image import gaussian_blur
from jaxloc.warp import make_problem


def random_problem(n=300, seed=2, v_range=(15, 57)):
    """A warping problem on a blurred random image, with pixels partly outside the image (and
    rows in ``v_range``) and random weights (some zero)."""
    rng = np.random.default_rng(seed)
    camera = Camera.create(80.0, 80.0, 47.5, 35.5, 96, 72)
    image = gaussian_blur(jnp.asarray(rng.random((72, 96, 3))), 2.0)
    uv = jnp.asarray(np.stack([rng.uniform(-5, 100, n), rng.uniform(*v_range, n)], -1))
    weight = jnp.asarray((rng.random(n) > 0.1) * rng.uniform(0.5, 2.0, n))
    return make_problem(image, camera, uv, jnp.asarray(rng.random((n, 3))),
                        jnp.asarray(rng.uniform(1.0, 3.0, n)), weight)
