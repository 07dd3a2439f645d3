"""Where a cache or a map came from: the identity of a scene's references and of a feature
extractor, recorded by every file that depends on them and compared when the file is reused.

A scene's references are identified by **content**, not by path: the sha256 of each reference's
colour and depth file bytes (or of the decoded arrays when a frame has no file), its pose and
the intrinsics. The same references copied to another folder, or read with other queries, keep
their identity; one changed pixel, pose or focal length changes it.

The readers build each frame's loaders as ``functools.partial(reader, path, *settings)``
(:mod:`jaxloc.data`); the file bytes are hashed with the reader's name and its plain settings
(depth scale, undistortion key), so the same file read another way is another reference.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

import numpy as np

_SCENE_KEYS = ("num_references", "content_sha256", "poses_sha256", "intrinsics")
"""The identity fields compared; ``dataset``, ``scene`` and ``root`` only describe it."""
_POSE_DECIMALS = 9


def _update_loader(h, load) -> None:
    """Feed one loader into ``h``: its file's bytes and settings, else its decoded array."""
    if load is None:
        h.update(b"none")
        return
    first = load.args[0] if isinstance(load, functools.partial) and load.args else None
    if isinstance(first, (str, os.PathLike)) and Path(first).is_file():
        path = Path(first)
        name = getattr(load.func, "__qualname__", type(load.func).__name__)
        settings = [_plain(a) for a in load.args[1:]]
        h.update(json.dumps([name, settings, _plain(load.keywords)]).encode())
        h.update(path.read_bytes())
        return
    a = np.ascontiguousarray(load())
    h.update(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.tobytes())


def _plain(v):
    """A JSON-able, process-independent stand-in for a loader setting (never a memory
    address: an object without plain fields is named by its type)."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    if isinstance(v, (np.integer, np.floating)):
        return v.item()
    if isinstance(v, (tuple, list)):
        return [_plain(x) for x in v]
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in sorted(v.items())}
    if isinstance(v, Path):
        return v.name
    if all(hasattr(v, k) for k in ("fx", "fy", "cx", "cy", "width", "height")):  # a Camera
        return _camera(v)
    return type(v).__name__


def _camera(cam) -> list:
    return [float(cam.fx), float(cam.fy), float(cam.cx), float(cam.cy), int(cam.width),
            int(cam.height)]


def reference_identity(scene) -> dict:
    """The JSON-able identity of ``scene``'s references (see the module docstring):
    ``dataset``, ``scene``, ``root`` (informational), ``num_references``, ``content_sha256``,
    ``poses_sha256`` and the distinct ``intrinsics`` ([fx, fy, cx, cy, width, height]).
    :meth:`jaxloc.data.types.Scene.reference_identity` caches it per scene."""
    content, poses, cams = hashlib.sha256(), hashlib.sha256(), []
    for f in scene.references:
        _update_loader(content, f.load_rgb)
        _update_loader(content, f.load_depth)
        poses.update(np.round(np.asarray(f.T_world_cam, np.float64), _POSE_DECIMALS).tobytes())
        cam = _camera(f.camera)
        poses.update(json.dumps(cam).encode())
        if cam not in cams:
            cams.append(cam)
    return {"dataset": scene.metadata.get("dataset", scene.name), "scene": scene.name,
            "root": str(scene.root), "num_references": len(scene.references),
            "content_sha256": content.hexdigest(), "poses_sha256": poses.hexdigest(),
            "intrinsics": cams}


def same_references(a: dict | None, b: dict | None) -> bool:
    """Whether two :func:`reference_identity` dicts name the same references (by content)."""
    return a is not None and b is not None and all(a.get(k) == b.get(k) for k in _SCENE_KEYS)


def describe_references(identity: dict) -> str:
    """``"<dataset> scene <name> at <root> (<n> references, digest abc123...)"``."""
    return (f"{identity.get('dataset')} scene {identity.get('scene')} at {identity.get('root')} "
            f"({identity.get('num_references')} references, digest "
            f"{str(identity.get('content_sha256'))[:12]}...)")


def extractor_identity(extractor) -> dict:
    """``{"name": ..., "weights_sha256": ...}`` of a feature extractor; the weights digest
    (over its ``variables`` arrays, for learned extractors such as R2D2) is None without
    weights. An extractor with a ``descriptor_id`` (SIFT: how its descriptors are computed)
    adds it as ``"descriptor"``, so a cache built with other descriptors is stale."""
    import jax

    weights = getattr(extractor, "variables", None)
    digest = None
    if weights is not None:
        h = hashlib.sha256()
        for leaf in jax.tree_util.tree_leaves(weights):
            a = np.ascontiguousarray(np.asarray(leaf))
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        digest = h.hexdigest()
    out = {"name": str(getattr(extractor, "name", type(extractor).__name__)),
           "weights_sha256": digest}
    descriptor = getattr(extractor, "descriptor_id", None)
    if descriptor is not None:  # only where set: other extractors' caches still match
        out["descriptor"] = str(descriptor)
    return out


def _flat(d, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def differences(recorded: dict | None, current: dict) -> list[str]:
    """Which parts of a recorded provenance ``{"scene", "features", "config"}`` differ from
    ``current``: e.g. ``["scene", "config (lr_mlp, field.width)"]``; ``["record"]`` when
    nothing was recorded (a file of an older jaxloc)."""
    if not recorded:
        return ["record"]
    out = []
    if "scene" in current and not same_references(recorded.get("scene"), current["scene"]):
        out.append("scene")
    if "features" in current and recorded.get("features") != current["features"]:
        out.append("features")
    if "config" in current:
        a, b = _flat(recorded.get("config") or {}), _flat(current["config"])
        keys = sorted(k for k in a.keys() | b.keys() if a.get(k) != b.get(k))
        if keys:
            shown = ", ".join(keys[:4]) + (", ..." if len(keys) > 4 else "")
            out.append(f"config ({shown})")
    return out


def mismatch_message(path: Path, what: str, diffs: list[str], recorded: dict | None,
                     fix: str) -> str:
    """One line: ``"<path>: <what> was built from another scene, config (x); <fix>"``."""
    if diffs == ["record"]:
        return (f"{path}: {what} records no scene, features or config (written by an older "
                f"jaxloc), so it may belong to another scene; {fix}")
    detail = ""
    if "scene" in diffs and recorded and recorded.get("scene"):
        detail = f" (it was built from the {describe_references(recorded['scene'])})"
    if "features" in diffs and recorded and recorded.get("features"):
        detail += f" (built with {recorded['features'].get('name')} features)"
    return f"{path}: {what} was built from another {', '.join(diffs)}{detail}; {fix}"


def accept_cache(path: Path, what: str, recorded: dict | None, current: dict,
                 rebuild: bool) -> bool:
    """Whether the cache file ``path`` (recording ``recorded``) may be reused for ``current``.

    On a difference (or no record): with ``rebuild`` the file is deleted, a line says why, and
    False is returned (the caller rebuilds it); else a one-line :class:`JaxlocError` names the
    file, what differs and the fix.
    """
    from jaxloc.errors import JaxlocError

    diffs = differences(recorded, json.loads(json.dumps(current)))
    if not diffs:
        return True
    if rebuild:
        print(mismatch_message(path, what, diffs, recorded, "rebuilding it"))
        path.unlink()
        return False
    raise JaxlocError(mismatch_message(path, what, diffs, recorded,
                                       "delete it to rebuild, or choose another --out"))
