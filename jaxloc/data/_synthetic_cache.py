"""The ``synthetic`` dataset: a generated Replica-layout scene, cached once per seed.

``load_synthetic()`` reads ``(<$JAXLOC_CACHE> or ~/.cache/jaxloc)/synthetic-seed{seed}``; when it
is absent it is generated with :func:`jaxloc.data.synthetic.generate` into a temporary folder
beside it and renamed into place, so a killed generation never leaves a half-written cache (a
stale ``.synthetic-seed*-tmp*`` folder may remain; it is never read and can be deleted). With
``data_dir`` given, that folder is read with the Replica reader instead (e.g. the output of
``python -m jaxloc.data.synthetic OUT``).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Optional

from jaxloc.data.replica import load_replica
from jaxloc.data.types import Scene
from jaxloc.errors import JaxlocError
from jaxloc.io import prepare_out_dir


GENERATOR_VERSION = "2"
"""Bumped whenever the generator's output changes (2: the texture set and layout of the
current generator; caches written as "1" may hold an older scene). A cached scene of another
version is regenerated, and the cached maps of that seed are dropped with it."""


def cache_root() -> Path:
    """``$JAXLOC_CACHE`` when set, else ``~/.cache/jaxloc``."""
    env = os.environ.get("JAXLOC_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "jaxloc"


def map_cache_dir(dataset: str, scene_name: str, seed, features: str, preset: str) -> Path:
    """Cache folder of a map trained on a cached scene (the one place that names it; ``"*"``
    parts make a glob pattern)."""
    return cache_root() / "maps" / f"{dataset}-{scene_name}-seed{seed}-{features}-{preset}"


def synthetic_scene_dir(seed: int = 0) -> Path:
    """The cached synthetic scene of ``seed``, generated (atomically) on first use."""
    final = cache_root() / f"synthetic-seed{int(seed)}"
    if final.is_dir():
        if _cached_version(final) == GENERATOR_VERSION:
            return final
        print(f"{final} was written by another generator version; regenerating it")
        maps = map_cache_dir("synthetic", "*", int(seed), "*", "*")
        for stale in [final, *maps.parent.glob(maps.name)]:
            shutil.rmtree(stale, ignore_errors=True)
    from jaxloc.data import synthetic  # lazy: generation pulls in heavier dependencies

    prepare_out_dir(final.parent, "the cache folder ($JAXLOC_CACHE)")
    tmp = Path(tempfile.mkdtemp(prefix=f".synthetic-seed{int(seed)}-tmp", dir=final.parent))
    try:
        out = Path(synthetic.generate(tmp / "scene", seed=int(seed)))
        try:
            os.rename(out, final)
        except OSError:
            if not final.is_dir():  # not a concurrent generation that won the race
                raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(tmp, ignore_errors=True)
    return final


def _cached_version(scene_dir: Path):
    try:
        return json.loads((scene_dir / "scene.json").read_text()).get("generator_version")
    except (OSError, ValueError):
        return None


def load_synthetic(data_dir=None, scene: Optional[str] = None, seed: int = 0,
                   ref_step: Optional[int] = None, query_step: Optional[int] = None) -> Scene:
    """The synthetic scene (Replica NICE-SLAM layout), from ``data_dir`` or the seed's cache."""
    cached = data_dir is None
    if cached:
        if scene is not None:
            raise JaxlocError(f"--scene {scene!r} needs --data-dir for dataset 'synthetic' (the "
                              "cached scene is selected by --seed)")
        data_dir = synthetic_scene_dir(seed)
    s = load_replica(data_dir, scene=scene, ref_step=ref_step, query_step=query_step,
                     dataset="synthetic")
    s.metadata["seed"] = int(seed) if cached else None
    s.metadata["cached"] = cached
    s.metadata["depth_source"] = "rendered by jaxloc.data.synthetic (exact)"
    return s
