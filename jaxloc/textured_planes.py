"""An analytic scene of textured rectangles with a render_fn of the refinement's signature.

Used by the refinement tests and benchmark as a stand-in for the neural map: rays (OpenCV
camera, :func:`jaxloc.geometry.pixel_rays`) are intersected in closed form with each rectangle,
the nearest hit wins, and its colour is a bilinear lookup in the rectangle's texture. Colour and
depth are differentiable with respect to ``T_world_cam`` (piecewise: the winning rectangle is a
discrete choice). A ray that hits nothing returns colour 0 and depth 0 ("blank").
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jaxtyping import Array, Float

from jaxloc.geometry import Camera, pixel_rays
from jaxloc.warp import bilinear_sample


@struct.dataclass
class TexturedPlanes:
    """P rectangles ``corner + s * size_u * axis_u + q * size_v * axis_v`` for s, q in [0, 1].

    Attributes:
        corner_world: (P, 3); axis_u_world, axis_v_world: (P, 3) orthonormal in-plane axes;
        size: (P, 2) metres along (axis_u, axis_v); textures: (P, Ht, Wt, 3) in [0, 1], texel
        (0, 0) at the corner, u along axis_u.
    """

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    corner_world: Float[Array, "p 3"]
    axis_u_world: Float[Array, "p 3"]
    axis_v_world: Float[Array, "p 3"]
    size: Float[Array, "p 2"]
    textures: Float[Array, "p ht wt 3"]


def render(planes: TexturedPlanes, camera: Camera, T_world_cam: Float[Array, "4 4"],
           uv_pixels: Float[Array, "n 2"]) -> tuple[Float[Array, "n 3"], Float[Array, "n"]]:
    """Colour and camera-z depth at ``uv_pixels`` (the neural map's ``render_pixels`` signature)."""
    o, d, z_per_t = pixel_rays(camera, T_world_cam, uv_pixels)
    normal = jnp.cross(planes.axis_u_world, planes.axis_v_world)            # (P, 3)
    denom = d @ normal.T                                                    # (N, P)
    safe = jnp.abs(denom) > 1e-9
    denom = jnp.where(safe, denom, 1.0)
    t = jnp.sum((planes.corner_world - o[:, None, :]) * normal, -1) / denom  # (N, P)
    hit = o[:, None, :] + t[..., None] * d[:, None, :] - planes.corner_world  # (N, P, 3)
    s = jnp.sum(hit * planes.axis_u_world, -1) / planes.size[:, 0]
    q = jnp.sum(hit * planes.axis_v_world, -1) / planes.size[:, 1]
    ok = safe & (t > 1e-6) & (s >= 0) & (s <= 1) & (q >= 0) & (q <= 1)
    t_ok = jnp.where(ok, t, jnp.inf)
    best = jnp.argmin(t_ok, -1)                                             # (N,)
    any_hit = jnp.isfinite(jnp.min(t_ok, -1))
    ht, wt = planes.textures.shape[1], planes.textures.shape[2]

    def lookup(tex, s_p, q_p):
        return bilinear_sample(tex, jnp.stack([s_p * (wt - 1), q_p * (ht - 1)], -1))[0]

    colours = jax.vmap(lookup, in_axes=(0, 1, 1), out_axes=1)(planes.textures, s, q)  # (N, P, 3)
    onehot = jax.nn.one_hot(best, t.shape[1], dtype=colours.dtype)
    rgb = jnp.einsum("np,npc->nc", onehot, colours)
    t_best = jnp.sum(onehot * jnp.where(ok, t, 0.0), -1)
    rgb = jnp.where(any_hit[:, None], rgb, 0.0)
    depth_z = jnp.where(any_hit, t_best * z_per_t, 0.0)
    return rgb, depth_z


def render_image(planes: TexturedPlanes, camera: Camera, T_world_cam) -> tuple[np.ndarray, np.ndarray]:
    """Dense (H, W, 3) colour and (H, W) depth (numpy), e.g. a query image at its true pose."""
    vv, uu = np.mgrid[0:camera.height, 0:camera.width]
    uv = np.stack([uu.ravel(), vv.ravel()], -1).astype(np.float32)
    rgb, depth = jax.jit(render)(planes, camera, jnp.asarray(T_world_cam, jnp.float32), uv)
    return (np.asarray(rgb).reshape(camera.height, camera.width, 3),
            np.asarray(depth).reshape(camera.height, camera.width))


def render_fn(planes: TexturedPlanes):
    """``render_fn(camera, T_world_cam, uv) -> (rgb, depth_z)`` with the planes as pytree leaves."""
    return jax.tree_util.Partial(render, planes)


@functools.lru_cache(maxsize=None)
def _texture(name: str, size: int, blur: float) -> np.ndarray:
    import skimage.data
    from skimage.filters import gaussian
    from skimage.transform import resize
    img = getattr(skimage.data, name)()
    if img.ndim == 2:
        img = np.stack([img] * 3, -1)
    img = img[..., :3].astype(np.float32) / (255.0 if img.dtype == np.uint8 else 1.0)
    img = resize(img, (size, size), anti_aliasing=True)
    if blur > 0:
        img = gaussian(img, sigma=blur, channel_axis=-1)
    return img.astype(np.float32)


_BOX_TEXTURES = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry")


def textured_box(texture_size: int = 256, blur: float = 1.0, half_width: float = 1.5,
                 half_height: float = 1.0, depth: float = 3.0, behind: float = 1.0) -> TexturedPlanes:
    """A room seen from near the origin looking along +z: back wall, floor, ceiling, two walls.

    World axes follow a camera at the identity pose (x right, y down, z forward); each surface
    carries a different skimage photograph, resized to ``texture_size`` and blurred by ``blur``
    texels (against aliasing).
    """
    W, H, D, B = half_width, half_height, depth, behind
    # corner, axis_u, axis_v, size
    specs = [
        ((-W, -H, D), (1, 0, 0), (0, 1, 0), (2 * W, 2 * H)),        # back wall z = D
        ((-W, H, -B), (1, 0, 0), (0, 0, 1), (2 * W, D + B)),        # floor y = +H
        ((-W, -H, -B), (1, 0, 0), (0, 0, 1), (2 * W, D + B)),       # ceiling y = -H
        ((-W, -H, -B), (0, 0, 1), (0, 1, 0), (D + B, 2 * H)),       # left wall x = -W
        ((W, -H, -B), (0, 0, 1), (0, 1, 0), (D + B, 2 * H)),        # right wall x = +W
    ]
    tex = np.stack([_texture(n, texture_size, blur) for n in _BOX_TEXTURES])
    f = lambda i: jnp.asarray(np.array([s[i] for s in specs], np.float32))
    return TexturedPlanes(f(0), f(1), f(2), f(3), jnp.asarray(tex))


def textured_plane(z: float = 2.0, half_size: float = 2.0, texture: str = "astronaut",
                   texture_size: int = 256, blur: float = 1.0) -> TexturedPlanes:
    """One fronto-parallel textured square at world depth ``z`` (facing the identity camera)."""
    tex = _texture(texture, texture_size, blur)[None]
    return TexturedPlanes(jnp.array([[-half_size, -half_size, z]], jnp.float32),
                          jnp.array([[1.0, 0.0, 0.0]], jnp.float32),
                          jnp.array([[0.0, 1.0, 0.0]], jnp.float32),
                          jnp.array([[2 * half_size, 2 * half_size]], jnp.float32),
                          jnp.asarray(tex))


__all__ = ["TexturedPlanes", "render", "render_image", "render_fn", "textured_box",
           "textured_plane"]
