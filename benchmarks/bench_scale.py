"""Cost growth with map size (#19): peak memory and seconds per query for maps of 0.4, 1 and
5 million points (quick mode: 0.1 and 0.2 million).

A map of N points is the cached default-scene map (seed 0) tiled along x into a building:
copy c is the room shifted by c (room length + a wall), the dense (field) points of all copies
first and then their keypoint points, cut to N points in the map's own dense / keypoint
proportion. The copies' keypoint descriptors get noise (cosine ~0.7 to the original), so the
original room still wins the matches and PnP sees the real geometry while the matcher pays
for every copy. The field is the trained one (no retraining: the figures are memory and
seconds, not PSNR).

Each size runs in two subprocesses, so that each peak RSS (``ru_maxrss``) belongs to one
stage: ``make`` tiles the map, builds its neighbour grid and writes it
(:func:`jaxloc.neural_map.save_map`), and its retrieval index (:func:`tile_index`: each copy
of a reference is a reference of its own); ``use`` loads it (:func:`jaxloc.neural_map.load_map`,
which reads the stored grid), prepares
the :class:`jaxloc.eval.Localiser` with the index and the default retrieval, as the CLI
does, and localises the default scene's first queries (the first
compiles; the seconds are the median over the others); ``train`` tiles the map's training
cloud the same way and runs a few training steps and the bake on it. ``base_rss_gb`` is the
peak before the map is touched (the scene and the extractor), which small maps stay under.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

_QUICK_SIZES = (100_000, 200_000)
_FULL_SIZES = (400_000, 1_000_000, 5_000_000)
_QUERIES = 4            # the first compiles; the median is over the rest
_COPY_NOISE = 1.0       # descriptor noise (norm relative to the unit row) of the copies
_TRAIN_STEPS = 4        # memory and seconds per step, not PSNR: the field is not retrained
_CHILD_TIMEOUT_S = 3000


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6   # kB on Linux


def _scene():
    from jaxloc.data import load_scene
    from jaxloc.features import get_extractor

    return load_scene("synthetic"), get_extractor("sift")


def _layout(n_f: int, n_all: int, n_points: int, xyz: np.ndarray):
    """(points wanted of each kind, copies, x shift per copy) to reach ``n_points``."""
    want_f = int(round(n_points * n_f / n_all))
    want_k = n_points - want_f
    copies = max(-(-want_f // n_f), -(-want_k // max(n_all - n_f, 1)))
    step = float(xyz[:, 0].max() - xyz[:, 0].min()) + 0.2   # a wall between the copies
    return want_f, want_k, copies, step


def _tiled(per_copy: list, n_f: int, want_f: int, want_k: int) -> np.ndarray:
    """Dense rows of every copy, then keypoint rows of every copy (a field-point array, of
    ``n_f`` rows, has dense rows only), cut to ``want_f`` + ``want_k``."""
    dense = np.concatenate([a[:n_f] for a in per_copy])[:want_f]
    if len(per_copy[0]) == n_f:
        return dense
    return np.concatenate([dense, np.concatenate([a[n_f:] for a in per_copy])[:want_k]])


def _noisy_copies(desc: np.ndarray, copies: int, rows: slice, seed: int = 0) -> list:
    """``desc`` and ``copies - 1`` copies whose ``rows`` get unit-row noise (see above)."""
    rng = np.random.default_rng(seed)
    out = [desc]
    for _ in range(copies - 1):
        d = desc.copy()
        part = d[rows] + rng.normal(size=d[rows].shape).astype(np.float32) * np.float32(
            _COPY_NOISE / np.sqrt(d.shape[1]))
        d[rows] = part / np.linalg.norm(part, axis=1, keepdims=True)
        out.append(d)
    return out


def tile_map(nmap, n_points: int):
    """The trained map tiled into copies along x and cut to ``n_points`` (module docstring);
    arrays stay numpy (``save_map`` reads them as they are)."""
    n_f, p = nmap.num_field_points, nmap.num_points
    xyz = np.asarray(nmap.xyz_world)
    want_f, want_k, copies, step = _layout(n_f, p, n_points, xyz)

    def tile(a):
        return _tiled([np.asarray(a)] * copies, n_f, want_f, want_k)

    from jaxloc.neighbours import build_grid

    desc = _noisy_copies(np.asarray(nmap.descriptors), copies, slice(None))  # keypoints only
    xyz = _tiled([xyz + np.float32([c * step, 0, 0]) for c in range(copies)], n_f, want_f,
                 want_k)
    g = nmap.grid
    return nmap.replace(
        xyz_world=xyz, grid=build_grid(xyz[:want_f], g.radius, g.k, cell_size=g.cell_size),
        descriptors=np.concatenate(desc)[:want_k], scores=tile(nmap.scores),
        is_keypoint=np.r_[np.zeros(want_f, bool), np.ones(want_k, bool)],
        **{k: tile(getattr(nmap, k)) for k in ("features", "rgb", "patch", "patch_A",
                                               "normal", "patch_mask", "confidence")})


def tile_index(nmap, big, source: np.ndarray, n_points: int):
    """The retrieval index of the tiled map ``big`` (:func:`tile_map` of ``nmap``), as the
    CLI uses one: copy ``c`` of reference ``r`` (of ``R``) is reference ``c * R + r``, each
    point's source follows its copy (``source``: the cached run's, one per point of ``nmap``)."""
    from jaxloc.retrieval import index_from_map

    n_f, p = nmap.num_field_points, nmap.num_points
    want_f, want_k, copies, _ = _layout(n_f, p, n_points, np.asarray(nmap.xyz_world))
    refs = int(source.max()) + 1
    tiled = _tiled([source + c * refs for c in range(copies)], n_f, want_f, want_k)
    return index_from_map(big, tiled)


def _tiled_into(a: np.ndarray, n_f: int, want_f: int, want_k: int, copies: int,
                transform=None) -> np.ndarray:
    """:func:`_tiled` of ``copies`` copies of ``a`` written into one preallocated array (no list
    of whole copies: the training cloud's descriptors are its largest array), copy ``c``'s
    rows passed through ``transform(c, rows)`` where given."""
    out = np.empty((want_f + want_k,) + a.shape[1:], a.dtype)
    for first, part, want in ((0, a[:n_f], want_f), (want_f, a[n_f:], want_k)):
        for c in range(copies):
            lo = first + c * len(part)
            n = min(len(part), first + want - lo)
            if n <= 0:
                break
            out[lo:lo + n] = part[:n] if transform is None else transform(c, part[:n])
    return out


def tile_cloud(cloud, labels, n_points: int):
    """The training point cloud tiled like :func:`tile_map` (every copy's descriptors get
    noise), and its score labels re-indexed into the first copy."""
    import dataclasses

    from jaxloc.train import ScoreLabels

    p = cloud.num_points
    n_f = int((~cloud.is_keypoint).sum())
    want_f, want_k, copies, step = _layout(n_f, p, n_points, cloud.xyz_world)
    rng = np.random.default_rng(0)

    def noisy(c, d):
        if c == 0:
            return d
        d = d + rng.normal(size=d.shape).astype(np.float32) * np.float32(
            _COPY_NOISE / np.sqrt(d.shape[1]))
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    transforms = {"xyz_world": lambda c, x: x + np.float32([c * step, 0, 0]),
                  "descriptors": noisy}
    fields = {f.name: _tiled_into(getattr(cloud, f.name), n_f, want_f, want_k, copies,
                                  transforms.get(f.name))
              for f in dataclasses.fields(cloud) if f.name != "voxel_size"}
    idx = np.asarray(labels.idx)
    idx = np.where(idx < n_f, idx, idx - n_f + want_f)
    keep = idx < n_points
    return (dataclasses.replace(cloud, **fields),
            ScoreLabels(idx[keep], np.asarray(labels.value)[keep]))


def _make(n_points: int, out: Path) -> dict:
    from jaxloc.eval import cached_map
    from jaxloc.neural_map import save_map
    from jaxloc.retrieval import save_index

    scene, ex = _scene()
    nmap, run_dir = cached_map("synthetic", scene, ex)
    t0 = time.perf_counter()
    big = tile_map(nmap, n_points)
    path = save_map(big, out)
    make_s = time.perf_counter() - t0
    with np.load(run_dir / "points.npz") as z:
        source = z["source"]
    t0 = time.perf_counter()
    save_index(tile_index(nmap, big, source, n_points), out)
    return {"make_s": make_s, "index_s": time.perf_counter() - t0,
            "make_peak_rss_gb": _peak_rss_gb(),
            "map_file_gb": path.stat().st_size / 1e9, "field_points": big.num_field_points}


def _train(n_points: int, out: Path) -> dict:
    """A few training steps and the bake on the tiled training cloud (the cached map's
    ``points.npz``): peak memory of training at this size and seconds per step (median
    after the first, which compiles)."""
    import dataclasses

    import jax

    from jaxloc.configs import get_preset
    from jaxloc.eval import cached_map
    from jaxloc.pointcloud import PointCloud
    from jaxloc.train import ScoreLabels, bake, load_references, ray_data, sampling_for
    from jaxloc.train_state import init_state, make_train_step

    scene, ex = _scene()
    _, run_dir = cached_map("synthetic", scene, ex)
    config = dataclasses.replace(get_preset("cpu"), steps=_TRAIN_STEPS)
    refs = load_references(scene, config)
    cloud = PointCloud.load(run_dir / "points.npz")
    with np.load(run_dir / "points.npz") as z:
        labels = ScoreLabels(z["label_idx"], z["label"])
    base_rss = _peak_rss_gb()
    t0 = time.perf_counter()
    cloud, labels = tile_cloud(cloud, labels, n_points)
    sampling = sampling_for(cloud, refs, config)
    grid_s = time.perf_counter() - t0
    data = ray_data(cloud, refs.rgbs, refs.depths, refs.cameras, refs.T_world_cams,
                    labels.idx, labels.value)
    key = jax.random.PRNGKey(0)
    state = init_state(cloud, config, key)
    step = make_train_step(config, sampling)
    params, opt = state.params, state.opt_state
    seconds = []
    for i in range(_TRAIN_STEPS):   # the first compiles
        t0 = time.perf_counter()
        params, opt, loss, _, _ = step(params, opt, data, sampling.grid, jax.random.fold_in(key, i))
        jax.block_until_ready(loss)
        seconds.append(time.perf_counter() - t0)
    first_s, step_s = seconds[0], float(np.median(seconds[1:]))
    state = state.replace(params=params, opt_state=opt)
    t0 = time.perf_counter()
    nmap = bake(state, cloud, sampling, config, "sift")
    jax.block_until_ready(nmap.features)
    return {"points": cloud.num_points, "train_base_rss_gb": base_rss,
            "train_tile_and_grid_s": grid_s, "train_first_step_s": first_s,
            "train_step_s": step_s, "bake_s": time.perf_counter() - t0,
            "train_peak_rss_gb": _peak_rss_gb()}


def _use(n_points: int, out: Path) -> dict:
    from jaxloc.eval import EvalConfig, Localiser
    from jaxloc.retrieval import load_index
    from jaxloc.neural_map import load_map

    scene, ex = _scene()
    base_rss = _peak_rss_gb()
    t0 = time.perf_counter()
    nmap = load_map(out)
    load_s = time.perf_counter() - t0
    load_rss = _peak_rss_gb()
    t0 = time.perf_counter()
    loc = Localiser(nmap, ex, EvalConfig(), retrieval_index=load_index(out))  # as the CLI
    prepare_s = time.perf_counter() - t0
    times, statuses, cand = [], [], []
    for frame in list(scene.queries)[:_QUERIES]:
        t0 = time.perf_counter()
        rec, _, _, stage = loc.localise(frame)
        times.append({**stage, "total": time.perf_counter() - t0})
        statuses.append(rec["status"])
        cand.append(rec.get("num_candidates", 0))
    med = {k: float(np.median([t[k] for t in times[1:]])) for k in times[0]}
    return {"points": nmap.num_points, "base_rss_gb": base_rss, "load_s": load_s,
            "load_peak_rss_gb": load_rss, "localiser_prepare_s": prepare_s,
            "peak_rss_gb": _peak_rss_gb(), "matching_s": med["matching"],
            "match_points": float(np.median(cand)),
            "render_s": med["render"], "refine_s": med["refine"], "pnp_s": med["pnp"],
            "s_per_query": med["total"], "statuses": statuses}


def _child(stage: str, n_points: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "benchmarks.bench_scale", stage, str(n_points), str(out)]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=_CHILD_TIMEOUT_S,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"})
    if res.returncode != 0:
        raise RuntimeError(f"bench_scale {stage} {n_points}: exit {res.returncode}: "
                           f"{res.stderr.strip().splitlines()[-1:] }")
    return json.loads(res.stdout.strip().splitlines()[-1])


def run(quick: bool) -> dict:
    results, rows = {}, []   # the first make child trains the cached map if it is absent
    for n in _QUICK_SIZES if quick else _FULL_SIZES:
        with tempfile.TemporaryDirectory(prefix="jaxloc-scale-") as tmp:
            made = _child("make", n, Path(tmp))
            used = _child("use", n, Path(tmp))
        trained = _child("train", n, Path(tmp))
        row = {**made, **used, **trained, "points": n}
        rows.append(row)
        tag = f"{n / 1e6:g}M"
        results[f"scale_{tag}_peak_rss_gb"] = row["peak_rss_gb"]
        results[f"scale_{tag}_s_per_query"] = row["s_per_query"]
        results[f"scale_{tag}_matching_s"] = row["matching_s"]
        results[f"scale_{tag}_render_s"] = row["render_s"]
        results[f"scale_{tag}_load_s"] = row["load_s"]
        results[f"scale_{tag}_train_peak_rss_gb"] = row["train_peak_rss_gb"]
        results[f"scale_{tag}_train_step_s"] = row["train_step_s"]
        print(json.dumps(row), file=sys.stderr)
    results["scale_rows"] = rows
    return results


if __name__ == "__main__":
    stage, n, out = sys.argv[1], int(sys.argv[2]), Path(sys.argv[3])
    print(json.dumps({"make": _make, "use": _use, "train": _train}[stage](n, out)))
