"""Synthetic scene generation speed (target: the default scene in <= 90 s on 2 cores).

Reported (default size 600 x 340, seed 0, one process; numpy + embree, no JAX):

* ``synthetic_setup_s``: textures, room mesh, trajectory and query-pose search (serial).
* ``synthetic_frame_s``: median time to render and encode one frame (4 colour samples + the
  depth ray per pixel, JPEG + PNG write).
* ``synthetic_frame_cpu_s``: the same in CPU seconds (less inflated on a shared machine).
* ``synthetic_rays_per_s``: rays cast and shaded per second inside a frame.
* ``synthetic_cast_rays_per_s``: embree first-hit casting alone (one full-frame batch).
* ``synthetic_generate_estimate_s``: setup + (200 + 60) frames x frame time / min(2, CPUs),
  i.e. the full default ``generate`` on a 2-core machine with one rendering process per core.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

from jaxloc.data import synthetic


def run(quick: bool) -> dict[str, float]:
    width, height, n_refs, n_queries = 600, 340, 200, 60
    t0 = time.perf_counter()
    spec, caster = synthetic.build_scene(0, width, height, n_refs, n_queries)
    setup_s = time.perf_counter() - t0

    origins, dirs = synthetic.camera_rays(spec.camera, spec.refs_T[0], slice(0, height))
    caster.cast(origins, dirs)  # warm-up
    t0 = time.perf_counter()
    caster.cast(origins, dirs)
    cast_rays_per_s = len(dirs) / (time.perf_counter() - t0)

    frames, frames_cpu = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(2 if quick else 6):
            t0, c0 = time.perf_counter(), time.process_time()
            rgb, depth = synthetic.render_frame(spec.world, caster, spec.camera,
                                                spec.refs_T[(37 * i) % n_refs])
            synthetic._write_frame(Path(tmp), i, rgb, depth)
            frames.append(time.perf_counter() - t0)
            frames_cpu.append(time.process_time() - c0)
    frame_s = statistics.median(frames)
    rays = width * height * (len(synthetic._RGSS_OFFSETS) + 1)
    cores = min(2, os.cpu_count() or 1)
    return {
        "synthetic_setup_s": setup_s,
        "synthetic_frame_s": frame_s,
        "synthetic_frame_cpu_s": statistics.median(frames_cpu),
        "synthetic_rays_per_s": rays / frame_s,
        "synthetic_cast_rays_per_s": cast_rays_per_s,
        "synthetic_generate_estimate_s": setup_s + (n_refs + n_queries) * frame_s / cores,
    }


if __name__ == "__main__":
    for k, v in run(quick=True).items():
        print(f"{k}: {v:.4g}")
