"""R2D2 (Revaud et al., NeurIPS 2019) ported to flax: ``Quad_L2Net_ConfCFS`` and its extraction.

The network (naver/r2d2 ``nets/patchnet.py``) is a fully convolutional stack that never strides
(dilation doubles instead), so every output map has the input's resolution:

    x = conv_8(BN(conv_7(BN(conv_6(ReLU(BN(conv_5( ... ReLU(BN(conv_0(img_norm)))))))))))
    descriptors   = x / max(|x|_2, 1e-12)                      (128 channels)
    reliability   = softmax(clf(x^2))[1]                        (1x1 conv, 2 logits)
    repeatability = softplus(sal(x^2)) / (1 + softplus(sal(x^2)))  (1x1 conv, 1 logit)

with m = 4 (or 6 for the "big" model) and the layers of ``/work/shared/r2d2/README.md``; BN is
BatchNorm with running statistics and no affine part (eps 1e-5), folded into the conv before it
when the weights are imported (:func:`fold_batchnorm`), so the network runs convolutions, biases
and ReLUs only. The input is RGB in [0, 1] normalised with the ImageNet mean / std.

Its cost is the convolutions: about 1.04 M multiply-adds per pixel for m = 6, 0.48 M for m = 4
(sum over layers of k^2 c_in c_out), all at full resolution. XLA's CPU convolution (NHWC / HWIO)
runs them near its matmul rate; the rewrites that do not change that count (polyphase instead of
dilation, NCHW, OpenCV's DNN) were no faster, and Winograd transforms built from XLA ops spend
more in memory traffic than they save in multiplies.

Keypoints follow the original ``extract.py`` (:func:`extract_keypoints`): starting at scale s = 1,
the image is repeatedly shrunk by ``scale_f`` (each step resizes the *previous* level bilinearly, as
``torch.nn.functional.interpolate(mode='bilinear', align_corners=False)``, to round(H s) x round(W s));
a level is used while its long side lies within [min_size, max_size] and s within
[min_scale, max_scale]. On each level a pixel is a keypoint if its repeatability equals the 3x3 max
of the repeatability map and both repeatability and reliability are >= 0.7; its score is
reliability * repeatability, its position is rescaled to the original image (x W / w, y H / h),
its scale is 32 / s. The top-k by score are kept.

The network is jit-compiled once per input shape and runs on whatever JAX device is default (CPU
here). Weights are user-supplied: an original ``.pt`` (read without PyTorch by
:mod:`jaxloc.features.torch_checkpoint`) or an ``.npz`` of the same state dict.

CLI: ``python -m jaxloc.features.r2d2 IMAGE --weights W [--dense OUT.npz] [--keypoints OUT.npz]``.

One module though over 400 lines: the network, the weight import and the multi-scale
extraction are one port of one reference and are tested against its outputs together.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import re
from functools import partial
from pathlib import Path
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxloc.errors import JaxlocError
from jaxloc.features.base import Keypoints, check_rgb, check_uv

RGB_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
RGB_STD = np.array([0.229, 0.224, 0.225], np.float32)

# (torch ops index of the conv, output channels as a multiple of m (None = dim), kernel, dilation,
#  torch index of its BatchNorm or None, ReLU after?)
_LAYERS = (
    (0, 8, 3, 1, 1, True), (3, 8, 3, 1, 4, True), (6, 16, 3, 1, 7, True),
    (9, 16, 3, 2, 10, True), (12, 32, 3, 2, 13, True), (15, 32, 3, 4, 16, True),
    (18, 32, 2, 4, 19, False), (20, 32, 2, 8, 21, False), (22, None, 2, 16, None, False),
)


class Quad_L2Net_ConfCFS(nn.Module):  # noqa: N801 -- the original's name
    """R2D2's network with each BatchNorm folded into the conv before it (:func:`fold_batchnorm`).

    Input (B, H, W, 3) normalised RGB -> dict of (B, H, W, .) maps. Layout NHWC / HWIO, the one
    XLA's CPU convolution is fastest with; the dilations stay dilations (XLA's CPU convolution
    takes them in its stride, so a polyphase rewrite only adds copies).
    """

    mchan: int = 4
    dim: int = 128

    @nn.compact
    def __call__(self, x: jax.Array) -> dict[str, jax.Array]:
        for i, (_, mult, k, d, _, relu) in enumerate(_LAYERS):
            pad = ((k - 1) * d) // 2
            x = nn.Conv(self.dim if mult is None else mult * self.mchan, (k, k),
                        kernel_dilation=(d, d), padding=((pad, pad), (pad, pad)),
                        precision=jax.lax.Precision.HIGHEST, name=f"conv{i}")(x)
            if relu:
                x = nn.relu(x)
        x2 = x * x
        ureliability = nn.Conv(2, (1, 1), precision=jax.lax.Precision.HIGHEST, name="clf")(x2)
        urepeatability = nn.Conv(1, (1, 1), precision=jax.lax.Precision.HIGHEST, name="sal")(x2)
        s = jax.nn.softplus(urepeatability[..., 0])
        return {
            "descriptors": x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12),
            "reliability": jax.nn.softmax(ureliability, axis=-1)[..., 1],
            "repeatability": s / (1.0 + s),
        }


# --------------------------------------------------------------------------- weights

def load_state_dict(path: str | Path) -> tuple[dict[str, np.ndarray], str | None]:
    """(state dict with ``module.`` stripped, the checkpoint's ``net`` string or None).

    ``path`` is an original R2D2 ``.pt`` (dict with ``net`` and ``state_dict``) or an ``.npz`` of
    the state dict.
    """
    from jaxloc.features.torch_checkpoint import load_torch_checkpoint

    path = Path(path)
    if not path.is_file():
        raise JaxlocError(f"{path}: weights file not found; pass --weights PATH to an R2D2 "
                          "checkpoint (.pt) or an .npz of its state dict")
    net = None
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                sd = {k: np.asarray(z[k]) for k in z.files}
        except Exception as e:  # noqa: BLE001 -- numpy raises many types for bad files
            raise JaxlocError(f"{path}: cannot read as .npz ({type(e).__name__}); "
                              "pass an .npz of the R2D2 state dict") from None
    else:
        ck = load_torch_checkpoint(path)
        if isinstance(ck, dict) and "state_dict" in ck:
            net = ck.get("net") if isinstance(ck.get("net"), str) else None
            sd = ck["state_dict"]
        else:
            sd = ck
        if not isinstance(sd, dict):
            raise JaxlocError(f"{path}: checkpoint holds no state dict; not an R2D2 checkpoint")
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}
    return sd, net


BN_EPS = 1e-5
"""The original's BatchNorm epsilon (torch's default)."""


def fold_batchnorm(kernel_oihw: np.ndarray, bias: np.ndarray, mean: np.ndarray,
                   var: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """conv then BN (running statistics, no affine) as one conv: with s = 1 / sqrt(var + eps),
    BN(W * x + b) = (s W) * x + s (b - mean). Computed in float64, returned as float32."""
    scale = 1.0 / np.sqrt(np.asarray(var, np.float64) + BN_EPS)
    w = np.asarray(kernel_oihw, np.float64) * scale[:, None, None, None]
    b = (np.asarray(bias, np.float64) - np.asarray(mean, np.float64)) * scale
    return w.astype(np.float32), b.astype(np.float32)


def variables_from_state_dict(sd: dict[str, np.ndarray], where: str = "weights"):
    """torch state dict -> (flax variables of :class:`Quad_L2Net_ConfCFS`, mchan): BatchNorms
    folded into their convs, kernels OIHW -> HWIO."""
    try:
        c0 = int(sd["ops.0.weight"].shape[0])
        if c0 % 8:
            raise KeyError
        mchan = c0 // 8
        params = {}
        for i, (conv, mult, k, _, bn, _) in enumerate(_LAYERS):
            w = np.asarray(sd[f"ops.{conv}.weight"], np.float32)
            out = 128 if mult is None else mult * mchan
            if w.ndim != 4 or w.shape[0] != out or w.shape[2:] != (k, k):
                raise JaxlocError(f"{where}: ops.{conv}.weight has shape {w.shape}, expected "
                                  f"({out}, *, {k}, {k}); not a Quad_L2Net_ConfCFS checkpoint")
            b = np.asarray(sd[f"ops.{conv}.bias"], np.float32)
            if bn is not None:
                w, b = fold_batchnorm(w, b, sd[f"ops.{bn}.running_mean"],
                                      sd[f"ops.{bn}.running_var"])
            params[f"conv{i}"] = {"kernel": jnp.asarray(w.transpose(2, 3, 1, 0)),
                                  "bias": jnp.asarray(b)}
        for head, n in (("clf", 2), ("sal", 1)):
            w = np.asarray(sd[f"{head}.weight"], np.float32)
            if w.shape != (n, 128, 1, 1):
                raise JaxlocError(f"{where}: {head}.weight has shape {w.shape}, expected "
                                  f"({n}, 128, 1, 1); not a Quad_L2Net_ConfCFS checkpoint")
            params[head] = {"kernel": jnp.asarray(w.transpose(2, 3, 1, 0)),
                            "bias": jnp.asarray(np.asarray(sd[f"{head}.bias"], np.float32))}
    except (KeyError, ValueError) as e:
        raise JaxlocError(f"{where}: state dict lacks {e} (or has odd shapes); not a "
                          "Quad_L2Net_ConfCFS (R2D2) checkpoint") from None
    return {"params": params}, mchan


def unfolded_forward(sd: dict[str, np.ndarray], img_norm: jax.Array) -> dict[str, jax.Array]:
    """The original's op order, BN unfolded: (H, W, 3) normalised image -> the dense maps of
    :class:`Quad_L2Net_ConfCFS`. The slow reference that tests and benchmarks set the folded
    network against; ``sd`` as from :func:`load_state_dict`."""
    y = img_norm[None]
    for conv, _, k, d, bn, relu in _LAYERS:
        pad = ((k - 1) * d) // 2
        y = jax.lax.conv_general_dilated(
            y, jnp.asarray(sd[f"ops.{conv}.weight"], jnp.float32), (1, 1), [(pad, pad)] * 2,
            rhs_dilation=(d, d), dimension_numbers=("NHWC", "OIHW", "NHWC"),
            precision=jax.lax.Precision.HIGHEST) + jnp.asarray(sd[f"ops.{conv}.bias"], jnp.float32)
        if bn is not None:
            y = ((y - jnp.asarray(sd[f"ops.{bn}.running_mean"], jnp.float32))
                 / jnp.sqrt(jnp.asarray(sd[f"ops.{bn}.running_var"], jnp.float32) + BN_EPS))
        if relu:
            y = jax.nn.relu(y)
    x = y[0]
    x2 = x * x
    head = {h: (jnp.asarray(sd[f"{h}.weight"][:, :, 0, 0], jnp.float32),
                jnp.asarray(sd[f"{h}.bias"], jnp.float32)) for h in ("clf", "sal")}
    logits = jnp.einsum("hwc,kc->hwk", x2, head["clf"][0],
                        precision=jax.lax.Precision.HIGHEST) + head["clf"][1]
    s = jax.nn.softplus(jnp.einsum("hwc,c->hw", x2, head["sal"][0][0],
                                   precision=jax.lax.Precision.HIGHEST) + head["sal"][1][0])
    return {"descriptors": x / jnp.maximum(jnp.linalg.norm(x, axis=-1, keepdims=True), 1e-12),
            "reliability": jax.nn.softmax(logits, axis=-1)[..., 1],
            "repeatability": s / (1.0 + s)}


# --------------------------------------------------------------------------- preprocessing

def normalise_rgb(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB in [0, 1] -> (H, W, 3) float32 ImageNet-normalised (torchvision Normalize)."""
    return ((np.asarray(rgb, np.float32) - RGB_MEAN) / RGB_STD).astype(np.float32)


def _linear_taps(in_size: int, out_size: int):
    """torch bilinear (align_corners=False, no antialias) source taps and weights along one axis."""
    scale = np.float32(in_size) / np.float32(out_size)
    src = scale * (np.arange(out_size, dtype=np.float32) + np.float32(0.5)) - np.float32(0.5)
    src = np.maximum(src, np.float32(0.0))
    i0 = np.minimum(src.astype(np.int64), in_size - 1)
    lam1 = (src - i0.astype(np.float32)).astype(np.float32)
    i1 = np.where(i0 < in_size - 1, i0 + 1, i0)
    return i0, i1, (np.float32(1.0) - lam1).astype(np.float32), lam1


def resize_bilinear(img: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, C) -> (height, width, C) as ``F.interpolate(mode='bilinear', align_corners=False)``."""
    h0, h1, wh0, wh1 = _linear_taps(img.shape[0], height)
    w0, w1, ww0, ww1 = _linear_taps(img.shape[1], width)
    rows = img[h0] * wh0[:, None, None] + img[h1] * wh1[:, None, None]
    return (rows[:, w0] * ww0[None, :, None] + rows[:, w1] * ww1[None, :, None]).astype(np.float32)


# --------------------------------------------------------------------------- extraction

@dataclasses.dataclass(frozen=True)
class R2D2Config:
    """Extraction settings; the defaults are the original ``extract.py``'s."""

    top_k: int = 5000
    """Keypoints kept (by score)."""
    scale_f: float = 2 ** 0.25
    """Factor between pyramid levels."""
    min_size: int = 256
    """Smallest long side of a level."""
    max_size: int = 1024
    """Largest long side of a level."""
    min_scale: float = 0.0
    """Smallest scale s of a level."""
    max_scale: float = 1.0
    """Largest scale s of a level (<= 1)."""
    reliability_thr: float = 0.7
    """Keypoints need reliability >= this."""
    repeatability_thr: float = 0.7
    """Keypoints need repeatability >= this."""


QUERY_CONFIG = R2D2Config(top_k=800, scale_f=5.0, max_size=2000)
"""PNeRFLoc's settings (``--scale-f 5 --max-size 2000 --top-k 800``): one scale, top 800."""


@partial(jax.jit, static_argnames=("mchan", "rel_thr", "rep_thr"))
def _forward(variables, img_norm, mchan: int, rel_thr: float, rep_thr: float):
    """(H, W, 3) normalised image -> dense maps (H, W, .) and the NMS keypoint mask (H, W)."""
    out = Quad_L2Net_ConfCFS(mchan=mchan).apply(variables, img_norm[None])
    out = {k: v[0] for k, v in out.items()}
    rep, rel = out["repeatability"], out["reliability"]
    local_max = jax.lax.reduce_window(rep, -jnp.inf, jax.lax.max, (3, 3), (1, 1),
                                      ((1, 1), (1, 1)))
    out["maxima"] = (rep == local_max) & (rep >= rep_thr) & (rel >= rel_thr)
    return out


def extract_keypoints(variables, mchan: int, img_norm: np.ndarray, config: R2D2Config,
                      full_res_out: dict | None = None):
    """Multi-scale R2D2 keypoints of one image, as the original ``extract_multiscale``.

    Args:
        variables, mchan: from :func:`variables_from_state_dict`.
        img_norm: (H, W, 3) float32 normalised image (:func:`normalise_rgb`).
        config: scales, thresholds, top-k.
        full_res_out: the network's output on ``img_norm`` itself (with the same thresholds), if
            already computed; reused for the s = 1 level.
    Returns:
        xys (N, 3) float32 (x, y, scale), descriptors (N, 128) float32, scores (N,) float32, in
        ascending score order (the original's storage order), N <= config.top_k.
    """
    if config.max_scale > 1:
        raise JaxlocError(f"r2d2: max_scale is {config.max_scale}; it must be <= 1")
    if config.scale_f <= 1:
        raise JaxlocError(f"r2d2: scale_f is {config.scale_f}; it must be > 1")
    h, w = img_norm.shape[:2]
    s, level = 1.0, np.asarray(img_norm, np.float32)
    xs, ys, ss, cs, qs, ds = [], [], [], [], [], []
    while s + 0.001 >= max(config.min_scale, config.min_size / max(h, w)):
        if s - 0.001 <= min(config.max_scale, config.max_size / max(h, w)):
            nh, nw = level.shape[:2]
            if s == 1.0 and full_res_out is not None:
                out = full_res_out
            else:
                out = _forward(variables, jnp.asarray(level), mchan, config.reliability_thr,
                               config.repeatability_thr)
            y, x = np.nonzero(np.asarray(out["maxima"]))
            cs.append(np.asarray(out["reliability"])[y, x])
            qs.append(np.asarray(out["repeatability"])[y, x])
            ds.append(np.asarray(out["descriptors"][jnp.asarray(y), jnp.asarray(x)]))
            xs.append(x.astype(np.float32) * np.float32(w) / np.float32(nw))
            ys.append(y.astype(np.float32) * np.float32(h) / np.float32(nh))
            ss.append(np.full(len(x), 32.0 / s, np.float32))
        s /= config.scale_f
        if not s + 0.001 >= max(config.min_scale, config.min_size / max(h, w)):
            break
        nh, nw = round(h * s), round(w * s)
        if nh < 1 or nw < 1:
            break
        level = resize_bilinear(level, nh, nw)
    if not xs:
        return (np.zeros((0, 3), np.float32), np.zeros((0, 128), np.float32),
                np.zeros((0,), np.float32))
    xys = np.stack([np.concatenate(xs), np.concatenate(ys), np.concatenate(ss)], -1)
    scores = (np.concatenate(cs) * np.concatenate(qs)).astype(np.float32)
    desc = np.concatenate(ds).astype(np.float32)
    idx = scores.argsort()[-config.top_k or None:] if config.top_k > 0 else scores.argsort()[:0]
    return xys[idx].astype(np.float32), desc[idx], scores[idx]


def _bilinear_sample(maps: jax.Array, uv: jax.Array) -> jax.Array:
    """(H, W, C) maps sampled at (M, 2) pixels (u = column, v = row, centres at integers),
    clamped to the border -> (M, C)."""
    h, w = maps.shape[:2]
    u = jnp.clip(uv[:, 0], 0.0, w - 1.0)
    v = jnp.clip(uv[:, 1], 0.0, h - 1.0)
    u0 = jnp.clip(jnp.floor(u), 0, w - 2 if w > 1 else 0).astype(jnp.int32)
    v0 = jnp.clip(jnp.floor(v), 0, h - 2 if h > 1 else 0).astype(jnp.int32)
    u1, v1 = jnp.minimum(u0 + 1, w - 1), jnp.minimum(v0 + 1, h - 1)
    fu, fv = (u - u0)[:, None], (v - v0)[:, None]
    return ((1 - fv) * ((1 - fu) * maps[v0, u0] + fu * maps[v0, u1])
            + fv * ((1 - fu) * maps[v1, u0] + fu * maps[v1, u1]))


@jax.jit
def _sample_descriptors(desc_map, uv):
    d = _bilinear_sample(desc_map, uv)
    return d / jnp.maximum(jnp.linalg.norm(d, axis=-1, keepdims=True), 1e-12)


class R2D2Extractor:
    """R2D2 behind the :class:`~jaxloc.features.base.Extractor` interface.

    ``detect`` runs :func:`extract_keypoints` with ``config`` (default: PNeRFLoc's single-scale
    query settings) and ``top_k = max_keypoints``; ``describe`` bilinearly samples the single-scale
    dense descriptor map at the pixels and re-normalises. The last image's dense maps are cached,
    so ``detect`` then ``describe`` on the same image runs the network once (single-entry cache:
    detecting in many images and then describing them runs it twice per image).
    """

    name = "r2d2"
    dim = 128

    def __init__(self, variables: Any, mchan: int, config: R2D2Config = QUERY_CONFIG):
        self.variables, self.mchan, self.config = variables, int(mchan), config
        self._cache: tuple[bytes, dict] | None = None

    @classmethod
    def from_checkpoint(cls, path: str | Path, config: R2D2Config = QUERY_CONFIG) -> "R2D2Extractor":
        sd, net = load_state_dict(path)
        variables, mchan = variables_from_state_dict(sd, str(path))
        if net is not None:
            m = re.search(r"mchan\s*=\s*(\d+)", net)
            if not net.startswith("Quad_L2Net_ConfCFS") or int(m.group(1) if m else 4) != mchan:
                raise JaxlocError(f"{path}: checkpoint network is {net!r}; only "
                                  "Quad_L2Net_ConfCFS (R2D2 WASF models) is supported")
        return cls(variables, mchan, config)

    def dense(self, rgb: np.ndarray) -> dict[str, jax.Array]:
        """Single-scale maps at the image's resolution (jax arrays): descriptors (H, W, 128),
        reliability (H, W), repeatability (H, W), maxima (H, W) bool (the NMS keypoint mask)."""
        rgb = check_rgb(rgb, "r2d2")
        key = hashlib.blake2b(np.ascontiguousarray(rgb).tobytes(), digest_size=16).digest()
        key += repr((rgb.shape, self.config.reliability_thr, self.config.repeatability_thr)).encode()
        if self._cache is None or self._cache[0] != key:
            out = _forward(self.variables, jnp.asarray(normalise_rgb(rgb)), self.mchan,
                           self.config.reliability_thr, self.config.repeatability_thr)
            self._cache = (key, out)
        return self._cache[1]

    def detect(self, rgb: np.ndarray, max_keypoints: int) -> Keypoints:
        rgb = check_rgb(rgb, "r2d2.detect")
        cfg = dataclasses.replace(self.config, top_k=int(max_keypoints))
        if max_keypoints <= 0:
            return Keypoints(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32),
                             np.zeros((0,), np.float32))
        xys, desc, scores = extract_keypoints(self.variables, self.mchan, normalise_rgb(rgb), cfg,
                                              full_res_out=self.dense(rgb))
        order = slice(None, None, -1)  # strongest first
        return Keypoints(np.ascontiguousarray(xys[order, :2]), np.ascontiguousarray(desc[order]),
                         np.ascontiguousarray(scores[order]))

    def describe(self, rgb: np.ndarray, uv: np.ndarray) -> np.ndarray:
        uv = check_uv(uv, "r2d2.describe")
        if uv.shape[0] == 0:
            return np.zeros((0, 128), np.float32)
        maps = self.dense(rgb)
        return np.asarray(_sample_descriptors(maps["descriptors"], jnp.asarray(uv)))


# --------------------------------------------------------------------------- CLI

def _parser() -> argparse.ArgumentParser:
    from jaxloc.cli import (above_one_float, nonneg_float, positive_float, positive_int,
                            unit_float)  # CLI plumbing, only for the CLI

    d = R2D2Config()
    p = argparse.ArgumentParser(prog="python -m jaxloc.features.r2d2",
                                description="R2D2 features of one image (a port of naver/r2d2).")
    p.add_argument("image", help="image file (converted to RGB)")
    p.add_argument("--weights", required=True, help="R2D2 checkpoint: original .pt or .npz")
    p.add_argument("--dense", metavar="OUT.npz", help="write single-scale maps at the image's "
                   "resolution: descriptors (H,W,128), reliability (H,W), repeatability (H,W)")
    p.add_argument("--keypoints", metavar="OUT.npz", help="write keypoints (N,3: x,y,scale), "
                   "descriptors, scores (ascending), imsize (W,H), as the original extract.py")
    p.add_argument("--top-k", type=positive_int, default=d.top_k)
    p.add_argument("--scale-f", type=above_one_float, default=d.scale_f)
    p.add_argument("--min-size", type=positive_int, default=d.min_size)
    p.add_argument("--max-size", type=positive_int, default=d.max_size)
    p.add_argument("--min-scale", type=nonneg_float, default=d.min_scale)
    p.add_argument("--max-scale", type=positive_float, default=d.max_scale)
    p.add_argument("--reliability-thr", type=unit_float, default=d.reliability_thr)
    p.add_argument("--repeatability-thr", type=unit_float, default=d.repeatability_thr)
    p.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    return p


def _check_output_file(path: Path, flag: str) -> Path:
    """Fail before any work when ``path`` cannot be written as a file (the exact path is
    written: no ``.npz`` is appended)."""
    from jaxloc.io import prepare_out_dir

    if path.is_dir():
        raise JaxlocError(f"{path}: {flag} names an existing folder; give a file path such as "
                          f"{path / 'out.npz'}")
    prepare_out_dir(path.parent, f"{flag}'s folder")
    return path


def _main(argv: Sequence[str] | None) -> int:
    from jaxloc.data.types import read_image_rgb
    from jaxloc.io import atomic_savez

    args = _parser().parse_args(argv)
    if not args.dense and not args.keypoints:
        raise JaxlocError("r2d2: nothing to do; pass --dense OUT.npz and/or --keypoints OUT.npz")
    dense = args.dense and _check_output_file(Path(args.dense), "--dense")
    kps_path = args.keypoints and _check_output_file(Path(args.keypoints), "--keypoints")
    if dense and kps_path and dense.resolve() == kps_path.resolve():
        raise JaxlocError(f"{dense}: --dense and --keypoints name the same file; give two paths")
    if args.min_size > args.max_size or args.min_scale > args.max_scale:
        raise JaxlocError(f"r2d2: --min-size/--min-scale ({args.min_size}, {args.min_scale}) "
                          f"exceed --max-size/--max-scale ({args.max_size}, {args.max_scale})")
    rgb = read_image_rgb(Path(args.image))
    cfg = R2D2Config(top_k=args.top_k, scale_f=args.scale_f, min_size=args.min_size,
                     max_size=args.max_size, min_scale=args.min_scale, max_scale=args.max_scale,
                     reliability_thr=args.reliability_thr,
                     repeatability_thr=args.repeatability_thr)
    ext = R2D2Extractor.from_checkpoint(args.weights, cfg)
    if dense:
        out = ext.dense(rgb)
        atomic_savez(dense, descriptors=np.asarray(out["descriptors"]),
                     reliability=np.asarray(out["reliability"]),
                     repeatability=np.asarray(out["repeatability"]))
        print(f"wrote {dense}")
    if kps_path:
        xys, desc, scores = extract_keypoints(ext.variables, ext.mchan, normalise_rgb(rgb), cfg,
                                              full_res_out=ext.dense(rgb) if dense else None)
        atomic_savez(kps_path, imsize=np.array([rgb.shape[1], rgb.shape[0]]), keypoints=xys,
                     descriptors=desc, scores=scores)
        print(f"wrote {kps_path} ({len(scores)} keypoints)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    from jaxloc.cli import main_guard

    return main_guard(_main)(argv)


if __name__ == "__main__":
    raise SystemExit(main())
