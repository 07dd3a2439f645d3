"""Localisation throughput (queries per second, after compilation) on 1 and 2 devices with
batches of 1, 8 and 32 queries: ``throughput_d{D}_b{B}_qps`` and the ratio of each to the
unbatched one-device run, ``throughput_d{D}_b{B}_speedup``.

Each configuration runs in its own subprocess, with ``XLA_FLAGS=
--xla_force_host_platform_device_count=D`` (it must be set before jax is imported), on the
default synthetic scene and its cached map (:func:`jaxloc.eval.cached_map`; quick mode: the
first queries, batches 1 and 8). The one-device batch-1 run is the unbatched path.

What the figure means on a CPU: forced host devices are not extra hardware, they split the
same cores. On a machine with few cores the 2-device figure measures the sharding's overhead
(and the thread pool's overlap of PnP with other work), not a speed-up; on accelerators, or
a host with cores to spare per device, the same code spreads the batch over real devices.
What lies outside the timed loop is reported apart, ``throughput_d{D}_b{B}_compile_s``:
loading the map, the warm-up batch (compilation) and writing the outputs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

CONFIGS = ((1, 1), (1, 8), (1, 32), (2, 1), (2, 8), (2, 32))
QUICK_CONFIGS = ((1, 1), (1, 8), (2, 8))


def _child(devices: int, batch: int, num_queries: int) -> dict:
    import tempfile

    from jaxloc import distributed
    from jaxloc.data import load_scene
    from jaxloc.eval import EvalConfig, cached_map, evaluate
    from jaxloc.features import get_extractor

    ex = get_extractor("sift")
    scene = load_scene("synthetic")
    nmap, _ = cached_map("synthetic", scene, ex)
    mesh = distributed.local_mesh(devices)
    t0 = time.perf_counter()
    r = evaluate(scene, nmap, ex, Path(tempfile.mkdtemp(prefix="jaxloc-qps-")),
                 EvalConfig(num_strips=0), progress=False, max_queries=num_queries,
                 mesh=None if devices == batch == 1 else mesh, batch_size=batch)
    wall = time.perf_counter() - t0
    n = r["num_queries"]
    return {"qps": r["queries_per_s"], "compile_s": wall - n / r["queries_per_s"],
            "median_t_m": r["median_t_m"], "num_queries": n}


def run(quick: bool) -> dict:
    num_queries = 16 if quick else 64
    out: dict = {"throughput_num_queries": num_queries}
    for devices, batch in QUICK_CONFIGS if quick else CONFIGS:
        env = {**os.environ, "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"}
        proc = subprocess.run([sys.executable, "-m", "benchmarks.bench_throughput", "--child",
                               str(devices), str(batch), str(num_queries)],
                              env=env, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"throughput d{devices} b{batch}: {proc.stderr[-2000:]}")
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        key = f"throughput_d{devices}_b{batch}"
        out[f"{key}_qps"], out[f"{key}_compile_s"] = r["qps"], r["compile_s"]
        out[f"{key}_median_t_m"] = r["median_t_m"]
    base = out["throughput_d1_b1_qps"]
    for k in [k for k in out if k.endswith("_qps")]:
        out[k.replace("_qps", "_speedup")] = out[k] / base
    return out


if __name__ == "__main__":
    if sys.argv[1:2] == ["--child"]:
        print(json.dumps(_child(*map(int, sys.argv[2:5]))))
    else:
        print(json.dumps(run("--quick" in sys.argv), indent=1))
    os._exit(0)
