"""The pipeline with its parts on threads against the same pipeline on one thread.

    python -m benchmarks.compare_threads [--scene tum|synthetic] [--queries 14]

One :class:`jaxloc.eval.Localiser` (the default ``EvalConfig``, retrieval on) localises each
query twice, the order alternating per query so that a changing load falls on both alike:
once as the package runs it (render-once in :func:`jaxloc.refine.solve.render_parts` parts,
the matching's rows in :func:`jaxloc.match.row_parts` parts, the tight RANSAC beside the wide
one, :mod:`jaxloc.threads`), and once with each of those forced to one part and the pool's
work run in the calling thread. Prints the mean seconds per stage of each and the largest
difference between the two runs' refined poses (0: the parts give the same result). Maps:
the TUM recording's (``bench_e2e.tum_map``) or the default synthetic scene's, cached.
"""

from __future__ import annotations

import argparse
from concurrent.futures import Future

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scene", choices=("tum", "synthetic"), default="tum")
    p.add_argument("--queries", type=int, default=14, help="timed queries (after a warm-up one)")
    args = p.parse_args(argv)

    from benchmarks import bench_e2e
    from jaxloc import match, threads
    from jaxloc.eval import STAGES, EvalConfig, Localiser, cached_map
    from jaxloc.features import get_extractor
    from jaxloc.refine import solve
    from jaxloc.retrieval import load_or_build_index

    ex = get_extractor("sift")
    if args.scene == "tum":
        scene, nmap, run_dir = bench_e2e.tum_map(ex)
    else:
        from jaxloc.data import load_scene

        scene = load_scene("synthetic")
        nmap, run_dir = cached_map("synthetic", scene, ex)
    loc = Localiser(nmap, ex, EvalConfig(), retrieval_index=load_or_build_index(run_dir, nmap))
    loc.compile_matching()

    def inline(fn, *a):  # the pool's work on the calling thread
        done = Future()
        done.set_result(fn(*a))
        return done

    real = (solve.render_parts, match.row_parts, threads.submit)

    def use(threaded: bool) -> None:
        solve.render_parts, match.row_parts, threads.submit = (
            real if threaded else (lambda n: 1, lambda n: 1, inline))

    queries = list(scene.queries)[:args.queries + 1]
    for threaded in (False, True):
        use(threaded)
        loc.localise(queries[0])  # compile each variant's shapes
    stages = {v: {k: [] for k in STAGES} for v in (False, True)}
    poses = {False: [], True: []}
    try:
        for i, f in enumerate(queries[1:]):
            for threaded in ((False, True) if i % 2 else (True, False)):
                use(threaded)
                _, _, T, times = loc.localise(f)
                poses[threaded].append(T)
                for k in STAGES:
                    stages[threaded][k].append(times.get(k, 0.0))
    finally:
        use(True)
    for threaded, name in ((False, "one thread"), (True, "threads")):
        mean = {k: float(np.mean(v)) for k, v in stages[threaded].items()}
        print(f"{name:10s} total {sum(mean.values()):.4f} s  "
              + "  ".join(f"{k} {v:.4f}" for k, v in mean.items()))
    diffs = [np.abs(a - b).max() for a, b in zip(poses[False], poses[True])
             if a is not None and b is not None]
    print(f"largest refined-pose difference: {max(diffs, default=0.0):.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
