"""What every experiment script needs: a trained map per scene (cached), and a results file
that records the command and the machine that produced it."""

from __future__ import annotations

import platform
import shlex
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> str:
    import os

    import jax

    cpu = platform.processor()
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, jax {jax.__version__} ({jax.default_backend()})"


def scene_and_map(dataset: str = "synthetic", seed: int = 0, data_dir=None, scene=None,
                  preset: str = "cpu", features: str = "sift", weights=None, **scene_options):
    """(scene, extractor, map, run folder): the map is trained once into the cache and reused."""
    from jaxloc.data import load_scene
    from jaxloc.eval import cached_map
    from jaxloc.features import get_extractor

    sc = load_scene(dataset, data_dir=data_dir, scene=scene, seed=seed, **scene_options)
    ex = get_extractor(features, weights)
    nmap, run = cached_map(dataset, sc, ex, seed, features, preset)
    return sc, ex, nmap, run


def write_result(name: str, title: str, table: str, notes: str = "") -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.md"
    cmd = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    path.write_text(f"# {title}\n\n{table}\n{notes}\n\nProduced by `{cmd}` on {machine()}, "
                    f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}.\n")
    print(path.read_text())
    return path


def fmt_cm(v) -> str:
    return "fail" if v is None else f"{v * 100:.2f}"


def fmt_deg(v) -> str:
    return "fail" if v is None else f"{v:.3f}"
