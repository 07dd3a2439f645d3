"""``python -m benchmarks [--quick] [--json OUT.json] [--only NAME ...]``: every speed target.

Each benchmark module ``benchmarks/bench_<stage>.py`` exposes ``run(quick: bool) -> dict``;
this harness runs them in one process (so ratios compare variants on the same machine state),
prints one table and writes the merged JSON with a ``machine`` record. A benchmark that fails
is reported (``<name>_error``) and makes the exit status non-zero, but the others still run.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
import traceback

BENCHES = ("synthetic", "neighbours", "train", "structure", "refine", "pipeline", "scale",
           "throughput", "e2e", "render", "r2d2")
"""In this order: ``render`` times the render-once step on the maps ``e2e`` caches."""
FULL_ONLY = ("scale",)
"""Left out of ``--quick`` unless named in ``--only``: each of their sizes builds, saves and
reloads a tiled map in its own subprocess, minutes even at quick sizes."""

TARGETS = {  # key: (comparison, bound, source issue)
    "synthetic_generate_estimate_s": ("<=", 90.0, "#2"),
    "neighbour_queries_per_s": (">=", 1e6, "#3"),
    "train_seconds_to_28db": ("<=", 300.0, "#3"),
    "structure_s_per_query": ("<=", 0.3, "#4"),
    "render_once_s_vga": ("<=", 0.06, "#18"),
    # quick mode's stand-ins for #5 on the textured box (the issue states its targets on the
    # default scene, below). Not its photometric ratio: the box renders by a texture lookup,
    # 1/50 of a map's cost, which flatters the re-rendering baseline (~60-80x there).
    "refine_lm_s": ("<=", 0.1, "#5 box"),
    "lm_vs_adam_speedup": (">=", 10.0, "#5 box"),
    # full mode: the default synthetic scene's map, from the real pipeline's PnP poses
    "scene_refine_lm_s": ("<=", 0.1, "#5"),
    "scene_lm_vs_adam_speedup": (">=", 10.0, "#5"),
    "scene_lm_vs_photometric_speedup": (">=", 100.0, "#5"),
    "scene_lm_t_reduction": (">=", 3.0, "#5"),
    "end_to_end_s_per_query_vga": ("<=", 0.3, "#18"),
    "end_to_end_s_per_query_synthetic": ("<=", 0.25, "#18"),
    "sift_ours_s_vga": ("<=", 0.04, "#18"),
    "r2d2_s_per_image": ("<=", 1.5, "#18"),
}


def machine() -> dict:
    import jax

    cpu = platform.processor() or ""
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "jax": jax.__version__,
            "backend": jax.default_backend(), "python": platform.python_version(),
            "platform": platform.platform()}


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small sizes, a few minutes in all (CI)")
    p.add_argument("--json", default=None, help="write the merged results here")
    p.add_argument("--only", nargs="*", choices=BENCHES, default=None, help="run only these")
    p.add_argument("--e2e-queries", type=int, default=None,
                   help="timed queries per scene of the e2e benchmark [default: 10 with --quick, "
                        "else 20]")
    args = p.parse_args(argv)
    results: dict = {"machine": machine(), "quick": args.quick}
    failed = False
    names = args.only or [b for b in BENCHES if not (args.quick and b in FULL_ONLY)]
    for name in names:
        t0 = time.perf_counter()
        try:
            mod = importlib.import_module(f"benchmarks.bench_{name}")
        except ModuleNotFoundError as e:
            print(f"[{name}] not available: {e}", file=sys.stderr)
            continue
        try:
            extra = {"queries": args.e2e_queries} if name == "e2e" and args.e2e_queries else {}
            out = mod.run(quick=args.quick, **extra)
            results.update(out)
            print(f"[{name}] {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        except Exception as e:  # noqa: BLE001 - report and continue with the other benchmarks
            traceback.print_exc()
            results[f"{name}_error"] = f"{type(e).__name__}: {e}"
            failed = True
    print("\n| key | value | target |\n|---|---|---|")
    for k, v in results.items():
        if k in ("machine", "quick"):
            continue
        tgt = TARGETS.get(k)
        mark = ""
        if tgt and isinstance(v, (int, float)):
            ok = v >= tgt[1] if tgt[0] == ">=" else v <= tgt[1]
            mark = f"{tgt[0]} {tgt[1]:g} ({tgt[2]}) {'met' if ok else 'MISSED'}"
        print(f"| {k} | {_fmt(v)} | {mark} |")
    m = results["machine"]
    print(f"\nmachine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['backend']})"
          f"{' [quick mode]' if args.quick else ''}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1, default=float)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
