"""Dataset readers and their registry.

``load_scene(dataset, data_dir, scene, ...)`` returns a :class:`Scene` of lazily-read
:class:`Frame` s for any of :data:`DATASETS`:

* ``"replica"`` -- NICE-SLAM/iMAP sequences or PNeRFLoc's export (:mod:`jaxloc.data.replica`)
* ``"7scenes"`` -- Microsoft 7-Scenes, depth registered to colour (:mod:`jaxloc.data.sevenscenes`)
* ``"cambridge"`` -- Cambridge Landmarks, depth from ``--depth-dir`` (:mod:`jaxloc.data.cambridge`)
* ``"tum"`` -- TUM RGB-D sequences, undistorted, poses interpolated (:mod:`jaxloc.data.tum`)
* ``"synthetic"`` -- a generated Replica-layout scene cached per seed

``data_dir`` is the dataset root and ``scene`` a scene folder in it; when ``data_dir`` is a
scene folder itself ``scene`` may be omitted.
"""

from __future__ import annotations

from typing import Callable, Optional

from jaxloc.data._synthetic_cache import (cache_root, load_synthetic, map_cache_dir,
                                          synthetic_scene_dir)
from jaxloc.data.cambridge import load_cambridge
from jaxloc.data.replica import load_replica
from jaxloc.data.sevenscenes import load_7scenes
from jaxloc.data.tum import load_tum
from jaxloc.data.types import Frame, Scene, read_depth_png, read_image_rgb
from jaxloc.errors import JaxlocError

DATASETS: dict[str, Callable[..., Scene]] = {
    "replica": load_replica,
    "7scenes": load_7scenes,
    "cambridge": load_cambridge,
    "tum": load_tum,
    "synthetic": load_synthetic,
}


def load_scene(dataset: str, data_dir=None, scene: Optional[str] = None,
               ref_step: Optional[int] = None, query_step: Optional[int] = None,
               depth_dir=None, seed: int = 0, split: Optional[str] = None) -> Scene:
    """Read ``scene`` of ``dataset`` (a key of :data:`DATASETS`) from ``data_dir``.

    ``ref_step`` / ``query_step`` keep every n-th reference / query frame (``None``: the
    dataset's default); ``depth_dir`` is for Cambridge only, ``seed`` for synthetic only,
    ``split`` (which frames map and which are queries) for TUM only.
    """
    if dataset not in DATASETS:
        raise JaxlocError(f"unknown dataset {dataset!r}; expected one of {', '.join(DATASETS)}")
    if depth_dir is not None and dataset != "cambridge":
        raise JaxlocError(f"--depth-dir is only used by the cambridge dataset, not {dataset!r}")
    if split is not None and dataset != "tum":
        raise JaxlocError(f"--split is only used by the tum dataset, not {dataset!r} (its "
                          "references and queries come from the dataset's own split)")
    steps = dict(ref_step=ref_step, query_step=query_step)
    if dataset == "cambridge":
        return load_cambridge(data_dir, scene, depth_dir=depth_dir, **steps)
    if dataset == "synthetic":
        return load_synthetic(data_dir, scene, seed=seed, **steps)
    if dataset == "tum":
        return load_tum(data_dir, scene, split=split, **steps)
    return DATASETS[dataset](data_dir, scene, **steps)


def selection_summary(scene: Scene) -> str:
    """One line: how many references and queries ``scene`` uses, and which flags change that."""
    md = scene.metadata
    how = md.get("selection") or ", ".join(
        f"{n} step {md[k]}" for n, k in (("ref", "ref_step"), ("query", "query_step")) if k in md)
    flags = ("--split, " if "split" in md else "") + "--ref-step, --query-step"
    return (f"{md.get('dataset', scene.name)}: {len(scene.references)} references, "
            f"{len(scene.queries)} queries ({how + '; ' if how else ''}{flags} change this)")


__all__ = ["DATASETS", "load_scene", "selection_summary", "Frame", "Scene", "read_image_rgb", "read_depth_png",
           "load_replica", "load_7scenes", "load_cambridge", "load_tum", "load_synthetic",
           "synthetic_scene_dir", "cache_root", "map_cache_dir"]
