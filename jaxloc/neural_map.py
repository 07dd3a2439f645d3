"""The trained map: the :class:`NeuralMap` pytree and its storage (:func:`save_map`,
:func:`load_map`).

The map holds every point of the neural point cloud (dense depth points first, then the
back-projected reference keypoints): positions, scene-agnostic descriptors of the keypoint
points only (the ones matched; the field points' descriptors only feed the adaptation module
during training, so the map does not keep them), learned scores S (Sec. 3.2), and the precomputed per-point
quantities the radiance field needs (scene-specific neural feature from the adaptation module,
colour, confidence, normal, source-image patch with its own-surface mask). Only the dense
points (the first ``num_field_points``) carry the radiance field and sit in the neighbour grid;
keypoint points exist for matching. :func:`jaxloc.render.render_pixels` renders it.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct
from jaxtyping import Array, ArrayLike, Bool, Float, UInt8, UInt32

from jaxloc.configs import FieldConfig
from jaxloc.errors import JaxlocError
from jaxloc.io import atomic_savez
from jaxloc.neighbours import GRID_ARRAYS, HashGrid, build_grid, grid_from_state, grid_state

MAP_FILE = "map.npz"
# 2: per-point patches; 3: normals, patch masks, int8 keypoint descriptors; 4: no colour
# gradients (a version 3 file's ``rgb_grad`` is ignored: the patch colour model never read it);
# 5: a checksum and the provenance (references and features it was trained with); later
# version 5 files also store the neighbour grid (``grid_*`` arrays, ``meta["grid"]``), which
# a file without them rebuilds. A change to the grid's layout needs a new version.
_MAP_VERSION = 5
_READABLE_VERSIONS = (3, 4, 5)
_CHECKSUM = "checksum"
_warned_legacy: set[str] = set()
_GRID_PREFIX = "grid_"
_MAP_ARRAYS = ("xyz_world", "descriptors_q", "descriptors_scale", "scores", "is_keypoint",
               "features", "rgb", "patch", "patch_A", "normal", "patch_mask", "confidence",
               "field_params", "meta")


@struct.dataclass
class NeuralMap:
    """A trained neural point map. Arrays are leaves; sizes and settings are static.

    Attributes:
        xyz_world: (P, 3) float32 point positions.
        descriptors: (K, D) float32 scene-agnostic descriptors (L2-normalised rows) of the K
            keypoint points, the ones matched, in the order of their point indices: row j is
            point ``flatnonzero(is_keypoint)[j]`` (:func:`keypoint_rows`). The field points'
            descriptors only fed the adaptation module, whose output is ``features``.
        scores: (P,) float32 learned matchability score S in [0, 1].
        is_keypoint: (P,) bool, True for back-projected reference keypoints.
        features: (P_f, F) float32 scene-specific neural features of the field points.
        rgb: (P_f, 3) float32 point colours in [0, 1]: learned, the pointnerf field's colour
            input (``field_config.kind``); the patch field's colour model without patches
            (``patch_half == 0``); else the source pixels' colours (the viewer's point colours).
        patch: (P_f, n, n, 3) uint8 source-image patches (n = 2 patch_half + 1).
        patch_A: (P_f, 2, 3) float32 patch coordinates per metre (see
            :func:`jaxloc.field.point_colours`).
        patch_mask: (P_f, w) uint32 bits of the patch texels on the point's own surface.
        normal: (P_f, 3) float32 unit surface normals (the patches' tangent planes).
        confidence: (P_f,) float32 learned confidence gamma in [0, 1].
        grid: neighbour grid over the P_f field points.
        field_params: flax parameters of :class:`jaxloc.field.PointField`.
        field_config: kind and sizes of the field (static).
        voxel_size, near, far, n_candidates: sampling settings (static).
        extractor: name of the feature extractor of ``descriptors`` (static).
        patch_half: h of the patches; 0 = no patches, each point has the constant colour
            ``rgb`` (static).
        provenance: JSON of ``{"scene": reference identity, "features": extractor identity}``
            (:mod:`jaxloc.provenance`) of the training run; ``""`` when unknown (a map of an
            older jaxloc, or one built in memory) (static; a string so that it hashes).
    """

    __no_type_check__ = True  # a pytree: JAX unflattens it through __init__ with any leaves

    xyz_world: Float[Array, "p 3"]
    descriptors: Float[Array, "k d"]
    scores: Float[Array, "p"]
    is_keypoint: Bool[Array, "p"]
    features: Float[Array, "pf f"]
    rgb: Float[Array, "pf 3"]
    patch: UInt8[Array, "pf n n 3"]
    patch_A: Float[Array, "pf 2 3"]
    patch_mask: UInt32[Array, "pf w"]
    normal: Float[Array, "pf 3"]
    confidence: Float[Array, "pf"]
    grid: HashGrid
    field_params: dict
    field_config: FieldConfig = struct.field(pytree_node=False)
    voxel_size: float = struct.field(pytree_node=False)
    near: float = struct.field(pytree_node=False)
    far: float = struct.field(pytree_node=False)
    n_candidates: int = struct.field(pytree_node=False)
    extractor: str = struct.field(pytree_node=False, default="sift")
    patch_half: int = struct.field(pytree_node=False, default=0)
    provenance: str = struct.field(pytree_node=False, default="")

    @property
    def num_points(self) -> int:
        return int(self.xyz_world.shape[0])

    @property
    def num_field_points(self) -> int:
        return int(self.features.shape[0])


def keypoint_rows(is_keypoint: ArrayLike, points: ArrayLike) -> np.ndarray:
    """Rows of :attr:`NeuralMap.descriptors` of the keypoint points ``points`` (point
    indices, each with ``is_keypoint`` True): their ranks among the keypoint points. Either
    may be a device array (a map fresh from training) or a numpy one (a loaded map)."""
    return np.searchsorted(np.flatnonzero(np.asarray(is_keypoint)), np.asarray(points))


# ----------------------------------------------------------------------------- persistence

def _checksum(arrays) -> np.ndarray:
    """sha256 over every array but the checksum (name, dtype, shape, bytes; sorted by name),
    as the uint8 bytes of its hex digest."""
    import hashlib

    h = hashlib.sha256()
    for name in sorted(k for k in arrays if k != _CHECKSUM):
        a = arrays[name]
        a = np.ascontiguousarray(a() if callable(a) else a)
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.reshape(-1).view(np.uint8))   # the bytes in place: no copy of a big array
        del a   # a memory-mapped member: its pages leave the process once hashed
    return np.frombuffer(h.hexdigest().encode(), np.uint8)


def _npz_members(path: Path) -> dict:
    """name -> zero-argument function returning that array of the ``.npz`` at ``path``,
    memory-mapped read-only (``np.memmap``) where the member is stored uncompressed, as
    ``np.savez`` writes it; read whole otherwise (compressed, object or empty arrays).

    Each call maps afresh and nothing keeps a mapping, so a caller that drops an array
    before asking for the next holds one member's pages at a time, not the file's. The zip
    CRC-32 is not checked on a mapped member: :func:`load_map` maps only maps that carry
    their own sha256 checksum, which covers every byte.
    """
    import zipfile

    members = {}
    with zipfile.ZipFile(path) as zf, open(path, "rb") as f:
        for info in zf.infolist():
            name = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
            spec = None
            if info.compress_type == zipfile.ZIP_STORED:
                f.seek(info.header_offset)
                local = f.read(30)
                if local[:4] != b"PK\x03\x04":
                    raise ValueError(f"bad local header of {info.filename}")
                start = (info.header_offset + 30 + int.from_bytes(local[26:28], "little")
                         + int.from_bytes(local[28:30], "little"))
                f.seek(start)
                header = {(1, 0): np.lib.format.read_array_header_1_0,
                          (2, 0): np.lib.format.read_array_header_2_0}.get(
                    np.lib.format.read_magic(f))
                shape, fortran, dtype = header(f) if header else ((0,), False, np.dtype(object))
                if not dtype.hasobject and int(np.prod(shape)) > 0:
                    spec = (f.tell(), shape, "F" if fortran else "C", dtype)
                    if spec[0] + int(np.prod(shape)) * dtype.itemsize > start + info.file_size:
                        raise ValueError(f"member {info.filename} is truncated")

            def read(name=name, spec=spec):
                if spec is None:
                    with np.load(path, allow_pickle=False) as z:
                        return z[name]
                offset, shape, order, dtype = spec
                return np.memmap(path, dtype, "r", offset, shape, order)
            members[name] = read
    return members


def save_map(nmap: NeuralMap, run_dir: Path) -> Path:
    """Write ``run_dir/map.npz`` atomically: descriptors of the keypoint points only (the field
    points' descriptors only fed the adaptation module, whose output ``features`` is stored) as
    int8 rows with a scale, features and the other per-point floats as float16; the map's
    provenance in the metadata and a sha256 ``checksum`` of all the other arrays."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = {"version": _MAP_VERSION, "field_config": dataclasses.asdict(nmap.field_config),
            "voxel_size": nmap.voxel_size, "near": nmap.near, "far": nmap.far,
            "n_candidates": nmap.n_candidates, "extractor": nmap.extractor,
            "patch_half": nmap.patch_half,
            "provenance": json.loads(nmap.provenance) if nmap.provenance else None,
            "radius": nmap.grid.radius, "cell_size": nmap.grid.cell_size, "k": nmap.grid.k}
    grid_arrays, meta["grid"] = grid_state(nmap.grid)
    params = serialization.msgpack_serialize(
        jax.tree_util.tree_map(np.asarray, serialization.to_state_dict(nmap.field_params)))
    n_kp, n_desc = int(np.count_nonzero(nmap.is_keypoint)), int(nmap.descriptors.shape[0])
    if n_kp != n_desc:
        raise JaxlocError(f"{run_dir}: the map has {n_kp} keypoint points but {n_desc} "
                          "descriptor rows; give descriptors of the keypoint points only")
    if nmap.grid.num_points != nmap.num_field_points:
        raise JaxlocError(f"{run_dir}: the neighbour grid holds {nmap.grid.num_points} points "
                          f"but the map has {nmap.num_field_points} field points; build the grid "
                          "over the field points (neighbours.build_grid)")
    arrays = dict(
        xyz_world=np.asarray(nmap.xyz_world, np.float32),
        **quantise_descriptors(np.asarray(nmap.descriptors, np.float32)),
        scores=np.asarray(nmap.scores, np.float16),
        is_keypoint=np.asarray(nmap.is_keypoint, bool),
        features=np.asarray(nmap.features, np.float16),
        rgb=np.asarray(nmap.rgb, np.float16),
        patch=np.asarray(nmap.patch, np.uint8),
        patch_A=np.asarray(nmap.patch_A, np.float16),
        normal=np.asarray(nmap.normal, np.float16),
        patch_mask=np.asarray(nmap.patch_mask, np.uint32),
        confidence=np.asarray(nmap.confidence, np.float16),
        field_params=np.frombuffer(params, np.uint8),
        meta=np.frombuffer(json.dumps(meta).encode(), np.uint8),
        **{_GRID_PREFIX + k: v for k, v in grid_arrays.items()})
    arrays[_CHECKSUM] = _checksum(arrays)
    path = run_dir / MAP_FILE
    atomic_savez(path, **arrays)
    return path


def quantise_descriptors(desc: np.ndarray) -> dict:
    """(P, D) float rows -> int8 ``descriptors_q`` = round(127 d / max|d|) and float16
    ``descriptors_scale`` = max|d| / 127 per row: a quarter of float32's bytes. Each component
    moves by at most max|d| / 254, so on a unit row the cosine to any unit vector moves by at
    most about sqrt(D) max|d| / 127 (after re-normalisation; tested)."""
    m = np.max(np.abs(desc), axis=1, keepdims=True)
    m = np.where(m > 0, m, 1.0)
    q = np.clip(np.rint(desc / m * 127.0), -127, 127).astype(np.int8)
    return {"descriptors_q": q, "descriptors_scale": (m[:, 0] / 127.0).astype(np.float16)}


def dequantise_descriptors(q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Inverse of :func:`quantise_descriptors`, rows re-normalised to unit length (zero rows
    stay zero)."""
    d = q.astype(np.float32) * scale.astype(np.float32)[:, None]
    n = np.linalg.norm(d, axis=1, keepdims=True)
    return (d / np.where(n > 0, n, 1.0)).astype(np.float32)


class _StaleMap(Exception):
    """A map file that this version cannot read (the message says why)."""


class _CorruptMap(Exception):
    """A map file whose arrays do not match its checksum."""


def load_map(run_dir: Path, *, mmap: bool = True) -> NeuralMap:
    """Read ``run_dir/map.npz`` (or a path to the file); one-line error when missing, corrupt
    or not matching its checksum. A map of version 3 or 4 (no checksum, no provenance) loads
    with a one-line warning, once per file.

    With ``mmap`` (the default) a map with a checksum is read member by member from a
    memory map (:func:`_npz_members`): hashing and conversion hold one member's pages at a
    time instead of the whole file, which matters for maps of millions of points; the result
    equals ``mmap=False`` bit for bit. Maps without a checksum are always read whole (the zip
    CRC-32 is then their only check). The neighbour grid is read from the file (mapped like
    the rest); a file written before the map stored it rebuilds it (:func:`build_grid`)."""
    path = Path(run_dir)
    if path.is_dir():
        path = path / MAP_FILE
    if not path.is_file():
        raise JaxlocError(f"{path}: map file not found; train one with python -m jaxloc.train "
                          "--out RUN")
    try:
        with np.load(path, allow_pickle=False) as z:
            meta0 = json.loads(z["meta"].tobytes().decode())
            version = meta0.get("version")
            if version not in _READABLE_VERSIONS:
                raise _StaleMap(f"map version {version} is not one of {_READABLE_VERSIONS} "
                                "(written by an older jaxloc)")
            if version == 3 and "rgb_grad" in z.files and np.any(z["rgb_grad"] != 0):
                raise _StaleMap("map of the first-order colour model (version 3 with colour "
                                "gradients), which this jaxloc no longer renders")
            mapped = mmap and _CHECKSUM in z.files
            every = _npz_members(path) if mapped else {k: z[k] for k in z.files}
            if meta0.get("field_config", {}).get("colour_residual") is False:
                raise _StaleMap("map of the non-residual colour mode that preceded the pointnerf "
                                "field, which this jaxloc no longer renders")
        if _CHECKSUM in every:
            stored = every[_CHECKSUM]
            if not np.array_equal(stored() if mapped else stored, _checksum(every)):
                raise _CorruptMap()
        elif version >= 5:
            raise _CorruptMap()
        a = {k: every[k] for k in _MAP_ARRAYS + tuple(k for k in every
                                                      if k.startswith(_GRID_PREFIX))}
        if not mapped:
            a = {k: (lambda v=v: v) for k, v in a.items()}
        meta = json.loads(a["meta"]().tobytes().decode())
        params = serialization.msgpack_restore(a["field_params"]().tobytes())
        is_kp = np.asarray(a["is_keypoint"](), bool)
        desc = dequantise_descriptors(a["descriptors_q"](), a["descriptors_scale"]())
    except _StaleMap as e:
        raise JaxlocError(f"{path}: {e}; retrain with python -m jaxloc.train") from None
    except Exception as e:  # zip, numpy, json and msgpack errors of a truncated/corrupt file
        if isinstance(e, _CorruptMap) or "CRC" in str(e):  # ours, or the zip member's CRC-32
            raise JaxlocError(f"{path}: map is corrupt (checksum mismatch); retrain or restore "
                              "it") from None
        raise JaxlocError(f"{path}: map file is truncated or corrupt ({type(e).__name__}); "
                          "retrain with python -m jaxloc.train") from None
    if meta["version"] < 5 and str(path) not in _warned_legacy:
        _warned_legacy.add(str(path))
        print(f"warning: {path}: map of version {meta['version']} (an older jaxloc) has no "
              "checksum and no record of its scene, so neither corruption nor a map of another "
              "scene can be detected; retrain to add them", file=sys.stderr)
    # before field kinds a map recorded colour_residual (always True by now: a patch field)
    cfg = FieldConfig(**{k: v for k, v in meta["field_config"].items() if k != "colour_residual"})
    xyz = np.array(a["xyz_world"](), np.float32)
    n_f = a["features"]().shape[0]
    if "grid" in meta and all(_GRID_PREFIX + n in a for n in GRID_ARRAYS):  # stored: no rebuild
        grid = grid_from_state(xyz[:n_f], lambda name: a[_GRID_PREFIX + name](), meta["grid"])
    else:
        grid = build_grid(xyz[:n_f], meta["radius"], meta["k"], cell_size=meta["cell_size"])

    def device(name, dtype=None):  # one member at a time: mapped pages dropped after the copy
        return jnp.array(a[name](), dtype)

    return NeuralMap(
        xyz_world=jnp.asarray(xyz), descriptors=jnp.asarray(desc),
        scores=device("scores", jnp.float32), is_keypoint=jnp.asarray(is_kp),
        features=device("features", jnp.float32), rgb=device("rgb", jnp.float32),
        patch=device("patch"), patch_A=device("patch_A", jnp.float32),
        normal=device("normal", jnp.float32), patch_mask=device("patch_mask"),
        patch_half=int(meta.get("patch_half", 0)),
        confidence=device("confidence", jnp.float32), grid=grid,
        field_params=jax.tree_util.tree_map(jnp.asarray, params), field_config=cfg,
        voxel_size=float(meta["voxel_size"]), near=float(meta["near"]), far=float(meta["far"]),
        n_candidates=int(meta["n_candidates"]), extractor=str(meta["extractor"]),
        provenance=json.dumps(meta["provenance"]) if meta.get("provenance") else "")
