"""``python -m jaxloc.eval``: localise every query of a scene and report how well it went.

Pipeline per query (paper Sec. 3.3): keypoints + descriptors -> score-filtered 2D-3D matching
against the map -> PnP-RANSAC (initial pose) -> rendering-based refinement (render once, warp,
Levenberg-Marquardt). Outputs in ``--out DIR``:

* ``results.json``: aggregate metrics, per-stage timings, and per-query records;
* ``poses.txt``: hloc/ACE convention (``name qw qx qy qz tx ty tz``, world-to-camera);
* ``summary.md`` (also printed), ``error_cdf.png``, ``strips.png``, ``viewer.html``;
* ``queries/NNNNN.json``: one record per query, written as soon as it is done, so an
  interrupted run resumes where it stopped.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from jaxloc.cli import (add_scene_args, main_guard, nonneg_float, nonneg_int, positive_float,
                        positive_int, scene_from_args, unit_float)
from jaxloc.data import map_cache_dir
from jaxloc.errors import JaxlocError
from jaxloc.io import atomic_write_json as _write_json  # unique temp name, fsync, NaN -> null
from jaxloc.status import Status

STAGES = ("features", "matching", "pnp", "render", "refine")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Settings of the localisation run (defaults follow the paper where it gives them)."""

    score_threshold: float = 0.0
    """S_t: only map points with learned score S >= S_t are matched (the paper: 0.7 for its
    score). Ours is a calibrated probability of a correct cross-view match; on the synthetic
    scene every S_t > 0 costs recall (``experiments/results/score_threshold.md``), so the
    default passes every keypoint point, and retrieval (``retrieval_k``) bounds what is
    matched."""
    max_keypoints: int = 1024
    """Query keypoints kept by the extractor."""
    ransac_iterations: int = 20000
    """PnP-RANSAC iterations (paper: 20k)."""
    ransac_threshold_px: float = 12.0
    """PnP-RANSAC inlier threshold in pixels (paper: 12)."""
    ransac_tight_threshold_px: float | None = 4.0
    """A second PnP-RANSAC at this tighter threshold when the first is ambiguous (few of its
    inliers within the polish core, :data:`jaxloc.pnp.DEFAULT_TIGHT_BELOW_CORE_FRACTION`);
    the pose with more keypoints within the polish core (threshold / 6 = 2 px) is kept (``jaxloc.pnp.solve_pnp(tight_threshold_px=)``).
    With repeated textures the 12 px consensus can favour a wrong pose (a twin location, or one
    fitted to near-miss matches) that has fewer exact matches; the second RANSAC recovers
    those queries for a small extra PnP time (README). None (CLI: 0) = off."""
    refine: bool = True
    """Run the rendering-based refinement after PnP."""
    check_consistency: bool = True
    """Keep a refined pose only if the PnP inliers still support it (likelihood-ratio test at
    99 %, :func:`jaxloc.pnp.consistent_with_inliers`); else the PnP pose, status
    ``Status.FALLBACK_INCONSISTENT``. The rendering-based refinement cannot beat
    the rendering's own accuracy; this keeps it from undoing a better-constrained PnP pose."""
    retrieval_k: int | None = None
    """Match only the keypoint points of the ``k`` references most similar to the query by bag
    of visual words (:mod:`jaxloc.retrieval`, hloc's top-k retrieval), so that matching
    touches a bounded share of the map. None (the default): ``k`` from the map's number of
    references, :func:`jaxloc.retrieval.default_k`; 0: match the whole (score-filtered) map.
    Needs the map's retrieval index (``RUN/retrieval.npz``); without one, the whole map."""
    num_strips: int = 3
    """Queries shown in strips.png (query | render at PnP | render at refined)."""


@dataclasses.dataclass
class _Query:
    """One query between the stages of :meth:`Localiser.localise_batch` (scratch state);
    ``result`` is set once the query is done (failed, PnP only, or refined)."""

    frame: object
    record: dict
    times: dict
    rgb: np.ndarray | None = None
    kps: object = None
    uv_m: np.ndarray | None = None
    xyz_m: np.ndarray | None = None
    pnp: object = None
    T_pnp: np.ndarray | None = None
    result: tuple | None = None
    candidates: object = None
    """The :class:`jaxloc.match.MatchMap` this query is matched against; None: the
    Localiser's (the whole map, or the query's retrieved references)."""
    refine: bool = True
    """False: stop after PnP whatever the configuration says."""

    def fail(self, status: Status, detail: str) -> None:
        self.times.update({k: self.times.get(k, 0.0) for k in STAGES})
        self.record["status"], self.record["status_detail"] = status.value, detail
        self.result = (self.record, None, None, self.times)


class Localiser:
    """Holds the map, the extractor and the compiled stages; ``localise(frame)`` does one
    query, ``localise_batch(frames)`` several at once.

    Without a ``mesh`` each query is matched and refined alone (``refine_pose``). With a
    :func:`jaxloc.distributed.local_mesh`, a batch of ``batch_size`` queries (rounded up to a
    multiple of the mesh's devices, the last batch padded) is matched and refined in one
    compiled call each, the vmapped stage jitted with the batch split over the devices along
    the query axis (:func:`jaxloc.distributed.shard_over_axis`); the batch's PnP runs on a
    thread pool (OpenCV releases the GIL). Every query samples its pixels with
    the same key in both modes, so a query's result does not depend on its batch or device.
    """

    mesh = None
    batch_size = 1
    retrieval = None
    retrieval_k = 0
    """References retrieved per query (0: retrieval off, the whole map is matched)."""
    pose_floor = None
    """The map's own error (:class:`jaxloc.pose_floor.PoseFloor`), added to the covariance of
    each returned pose; None: the covariances as measured."""

    def __init__(self, nmap, extractor, config: EvalConfig, refine_config=None, mesh=None,
                 batch_size: int = 1, retrieval_index=None):
        import jax

        from jaxloc import distributed, match, pnp, refine, render
        from jaxloc.neural_map import keypoint_rows

        self.nmap, self.extractor, self.config = nmap, extractor, config
        self._match, self._pnp, self._refine = match, pnp, refine
        scores = np.asarray(nmap.scores)
        keep = match.filter_by_score(scores, config.score_threshold)
        keep = keep[np.asarray(nmap.is_keypoint)[keep]]  # the map's matchable points
        if len(keep) < 4:
            raise JaxlocError(f"only {len(keep)} map points have score >= {config.score_threshold}; "
                              "lower --score-threshold")
        self.keep = np.asarray(keep)
        self.map_desc = np.asarray(nmap.descriptors)[
            keypoint_rows(nmap.is_keypoint, self.keep)].astype(np.float32)
        self.map_xyz = np.asarray(nmap.xyz_world)[self.keep].astype(np.float64)
        self.match_map = match.prepare_map(self.map_desc)  # normalised, padded, uploaded once
        k = config.retrieval_k
        self.retrieval = None if k == 0 else retrieval_index
        if k and retrieval_index is None:
            print("warning: --retrieval-k given but the map has no retrieval index; matching "
                  "the whole map")
        if self.retrieval is not None:
            from jaxloc.retrieval import default_k, reference_rows

            refs = self.retrieval.num_refs
            self.retrieval_k = min(default_k(refs) if k is None else int(k), refs)
            # the score-filtered keypoint points of each reference, as rows of map_desc
            self._ref_rows = reference_rows(self.retrieval, self.keep)
            # the most candidates k references can hold: one padded shape, one compile
            per_ref = np.sort([len(r) for r in self._ref_rows])[::-1]
            self._retrieved_rows = int(per_ref[:self.retrieval_k].sum())
        self.refine_config = refine_config or refine.RefineConfig()
        self.render_fn = jax.tree_util.Partial(render.render_pixels, nmap)
        self.key = jax.random.PRNGKey(0)
        self.mesh = mesh
        self.batch_size = 1 if mesh is None else distributed.batch_size_for(batch_size, mesh)
        if mesh is not None:
            from concurrent.futures import ThreadPoolExecutor

            rcfg = self.refine_config

            def refine_rows(render_fn, camera, rgbs, T_inits, keys):
                return refine.refine_batch(render_fn, rgbs, camera, T_inits, rcfg, keys=keys)

            self._match_sharded = distributed.shard_over_axis(match.batch_kernel(), mesh, 1)
            self._refine_sharded = distributed.shard_over_axis(refine_rows, mesh, 2)
            self._pool = ThreadPoolExecutor(max(self.batch_size, 1))

    def localise(self, frame) -> tuple[dict, np.ndarray | None, np.ndarray | None, dict]:
        """-> (record, T_world_cam_pnp or None, T_world_cam_refined or None, stage seconds).

        Every outcome is a :class:`jaxloc.status.Status`; each failure and fallback has a
        ``status_detail`` saying why. A returned pose is always a finite rigid transform.
        ``warnings`` lists why a returned pose may still be wrong (few PnP inliers, a poorly
        constrained PnP pose: :func:`jaxloc.pnp.solve_pnp`); empty when none.
        """
        return self.localise_batch([frame])[0]

    def compile_matching(self) -> None:
        """Compile the matching of every query bucket up to the keypoint cap
        (:func:`jaxloc.match.query_bucket`): a run's first query compiles only its own
        bucket, and a later query of another bucket would otherwise compile inside its timed
        matching. Without a mesh the kernels are lowered and compiled, not run
        (:func:`jaxloc.match.compile_kernel`), against the candidates' shape (the whole map,
        or one query's retrieved points, padded to one shape); the retrieval is padded to
        the cap and has one shape already. With a mesh, stand-in queries of map descriptors
        run through the batched path."""
        from types import SimpleNamespace

        b, cap = self._match.QUERY_BUCKET, self._match.query_bucket(self.config.max_keypoints)
        stand_in = np.resize(self.map_desc, (cap, self.map_desc.shape[1]))
        if self.mesh is None:
            candidates = self._candidates(stand_in)  # runs once: its shape, not its rows
            while b <= cap:
                self._match.compile_kernel(candidates, b)
                b *= 2
            return
        while b <= cap:
            kps = SimpleNamespace(uv=np.zeros((b, 2), np.float32), descriptors=stand_in[:b])
            self._match_all([_Query(None, {}, {}, kps=kps) for _ in range(self.batch_size)])
            b *= 2

    def matches(self, frame) -> tuple[np.ndarray, np.ndarray]:
        """The 2D-3D matches :meth:`localise` solves PnP from: ``(uv (M, 2) query pixels,
        xyz_world (M, 3) map points)``, float64, after the same detection, retrieval and
        matching. Raises :class:`JaxlocError` where the query fails before PnP (an
        unreadable image, too few keypoints), with the reason."""
        q = self._detect(frame)
        if q.result is None:
            self._match_all([q])
        if q.uv_m is None:
            raise JaxlocError(f"{frame.name}: {q.record.get('status_detail', 'no matches')}")
        return q.uv_m, q.xyz_m

    def localise_without(self, frame, rows: np.ndarray) -> tuple:
        """:meth:`localise` by PnP alone (no refinement, no retrieval) against the map without
        the matchable points ``rows`` (rows of ``map_desc``): a reference localised as if its
        own points were not in the map (leave one out, :mod:`jaxloc.pose_floor`)."""
        mask = np.ones(len(self.keep), bool)
        mask[rows] = False
        query = self._guarded(self._detect, frame)
        query.candidates = self._match.select_rows(self.match_map, np.flatnonzero(mask),
                                                   min_rows=len(self.keep))  # one shape
        query.refine = False
        return self._localise_queries([query])[0]

    def localise_batch(self, frames) -> list[tuple]:
        """:meth:`localise` of each frame (at most ``batch_size``); a query that fails or
        raises gets its status (``Status.ERROR`` with the exception for the latter) and the
        others go on."""
        if len(frames) > self.batch_size:
            raise JaxlocError(f"Localiser.localise_batch: {len(frames)} frames exceed the batch "
                              f"of {self.batch_size}; pass at most that many")
        return self._localise_queries([self._guarded(self._detect, f) for f in frames])

    def _localise_queries(self, queries: list[_Query]) -> list[tuple]:
        """Matching, PnP and refinement of detected queries (:meth:`localise_batch`)."""
        self._guarded_stage(self._match_all, [q for q in queries if q.result is None])
        pending = [q for q in queries if q.result is None]
        if self.mesh is None:
            for q in pending:
                self._guarded(self._solve_pnp, q)
        else:
            list(self._pool.map(lambda q: self._guarded(self._solve_pnp, q), pending))
        pending = [q for q in queries if q.result is None]
        self._guarded_stage(self._refine_all, pending)
        return [q.result for q in queries]

    def _guarded(self, stage, arg):
        """``stage(arg)`` (a frame -> new :class:`_Query`, or a query); an exception fails
        that query alone."""
        q = arg if isinstance(arg, _Query) else _Query(arg, {"name": arg.name, "inliers": 0,
                                                              "warnings": []}, {})
        try:
            out = stage(arg)
            return q if out is None else out
        except Exception as e:  # noqa: BLE001 - one bad query never ends the run
            q.fail(Status.ERROR, str(e))
            return q

    def _guarded_stage(self, stage, queries: list[_Query]) -> None:
        """A batched stage over ``queries``; if it raises, each query again alone."""
        if not queries:
            return
        try:
            stage(queries)
        except Exception:  # noqa: BLE001 - find the query that raised
            for q in queries:
                if q.result is None:
                    self._guarded(lambda q: stage([q]), q)

    def _detect(self, frame) -> _Query:
        """Read the image and detect keypoints; a textureless or unreadable view is done."""
        q = _Query(frame, {"name": frame.name, "inliers": 0, "warnings": []}, {})
        t0 = time.perf_counter()
        try:
            q.rgb = frame.rgb()
        except JaxlocError as e:  # one unreadable query fails alone
            q.fail(Status.ERROR, str(e))
            return q
        q.kps = self.extractor.detect(q.rgb, self.config.max_keypoints)
        q.times["features"] = time.perf_counter() - t0
        n = int(len(q.kps.uv))
        q.record.update(num_keypoints=n, num_matches=0)
        if n < 4:  # a textureless view (a blank wall): nothing to match
            q.fail(Status.PNP_TOO_FEW_MATCHES,
                   f"{n} keypoints in the image, need at least 4 (a textureless view?)")
        return q

    def _match_all(self, queries: list[_Query]) -> None:
        """2D-3D matches of each query: each against its own candidates (the whole map, its
        retrieved references' points, or ``q.candidates``), or, with a mesh and several
        queries against the whole map, all in one sharded kernel call. Either way the query
        rows are padded to their bucket (:func:`jaxloc.match.query_bucket`, a batch to its
        largest query's), so a few compiled shapes serve every keypoint count up to the cap
        and a small query is not padded to the cap."""
        t0 = time.perf_counter()
        own = self.retrieval is not None or any(q.candidates is not None for q in queries)
        if own or self.mesh is None or len(queries) == 1 and self.batch_size == 1:
            cands = [self._candidates(q.kps.descriptors) if q.candidates is None
                     else q.candidates for q in queries]
            found = [self._match.match_descriptors(q.kps.descriptors, c)
                     for q, c in zip(queries, cands)]
            n_cand = [int(c.num_points) for c in cands]
        else:
            rows = self._match.query_bucket(max(len(q.kps.descriptors) for q in queries))
            found = self._match.match_batch([q.kps.descriptors for q in queries], self.match_map,
                                            rows, self.batch_size, self._match_sharded)
            n_cand = [int(self.match_map.num_points)] * len(queries)
        seconds = (time.perf_counter() - t0) / len(queries)
        for q, (idx, _, valid), n in zip(queries, found, n_cand):
            idx, valid = np.asarray(idx), np.asarray(valid)
            q.times["matching"] = seconds
            q.uv_m, q.xyz_m = q.kps.uv[valid].astype(np.float64), self.map_xyz[idx[valid]]
            q.record["num_matches"] = int(valid.sum())
            q.record["num_candidates"] = n

    def _solve_pnp(self, q: _Query) -> None:
        """PnP-RANSAC; a failure is done, and so is the query when refinement is off."""
        from jaxloc.geometry import is_rigid

        cfg = self.config
        t0 = time.perf_counter()
        res = self._pnp.solve_pnp(q.uv_m, q.xyz_m, q.frame.camera,
                                  iterations=cfg.ransac_iterations,
                                  threshold_px=cfg.ransac_threshold_px,
                                  tight_threshold_px=cfg.ransac_tight_threshold_px)
        q.times["pnp"] = time.perf_counter() - t0
        q.record["inliers"] = int(res.num_inliers)
        T_pnp = np.asarray(res.T_world_cam, dtype=np.float64)
        if res.ok and not is_rigid(T_pnp):  # never from solve_pnp; the last guard on poses
            res = dataclasses.replace(res, status=Status.PNP_DEGENERATE,
                                      detail="the PnP pose is not a finite rigid transform")
        if not res.ok:
            detail = res.detail
            if res.status is Status.PNP_TOO_FEW_MATCHES:
                detail += f"; {len(q.kps.uv)} keypoints"
            q.fail(res.status, detail)
            return
        q.pnp, q.T_pnp = res, T_pnp
        q.record["warnings"] = list(res.warnings)
        q.record["pnp_std_t_m"], q.record["pnp_std_r_deg"] = (_finite_or_none(res.std_t_m),
                                                              _finite_or_none(res.std_r_deg))
        q.record["status"] = Status.PNP_ONLY.value
        if res.covariance is not None and np.all(np.isfinite(res.covariance)):
            q.record["covariance_pnp"] = np.asarray(res.covariance, np.float64).tolist()
        if not (cfg.refine and q.refine):
            if self.pose_floor is not None and "covariance_pnp" in q.record:
                q.record["covariance"] = self.pose_floor.add_to(res.covariance, False).tolist()
            else:
                q.record["covariance"] = q.record.get("covariance_pnp")
            q.times.update(render=0.0, refine=0.0)
            q.result = (q.record, T_pnp, T_pnp, q.times)

    def _refine_all(self, queries: list[_Query]) -> None:
        """Rendering-based refinement of the PnP poses: each query alone without a mesh; with
        one, the queries of each camera in one sharded call (padded to the static batch; its
        render-once step is inside, so the batch's time is all ``refine``)."""
        import jax

        if self.mesh is None:
            for q in queries:
                t0 = time.perf_counter()
                rendered = jax.block_until_ready(self._refine.render_reference(
                    self.render_fn, q.rgb, q.frame.camera, q.T_pnp, self.refine_config,
                    self.key))
                q.times["render"] = time.perf_counter() - t0
                t0 = time.perf_counter()
                out = jax.block_until_ready(self._refine.refine_pose(
                    self.render_fn, q.rgb, q.frame.camera, q.T_pnp, self.refine_config,
                    self.key, rendered=rendered))
                q.times["refine"] = time.perf_counter() - t0
                self._accept(q, out)
            return
        from jaxloc.distributed import pad_batch

        groups: dict = {}
        for q in queries:  # one compiled call per camera (its size and intrinsics)
            c = q.frame.camera
            groups.setdefault((c.width, c.height, float(c.fx), float(c.fy), float(c.cx),
                               float(c.cy)), []).append(q)
        for group in groups.values():
            t0 = time.perf_counter()
            dtype = np.float64 if jax.config.jax_enable_x64 else np.float32
            rgbs = pad_batch([np.asarray(q.rgb, dtype) for q in group], self.batch_size)
            T_inits = pad_batch([q.T_pnp.astype(dtype) for q in group], self.batch_size)
            keys = np.broadcast_to(np.asarray(self.key), (self.batch_size,) + self.key.shape)
            out = jax.device_get(self._refine_sharded(self.render_fn, group[0].frame.camera,
                                                      rgbs, T_inits, keys))
            seconds = (time.perf_counter() - t0) / len(group)
            for b, q in enumerate(group):
                q.times.update(render=0.0, refine=seconds)
                self._accept(q, jax.tree_util.tree_map(lambda x: x[b], out))

    def _accept(self, q: _Query, out) -> None:
        """The refined pose's gate (rigid, finite covariance, consistent with the PnP inliers)
        and the query's record; the query is done."""
        from jaxloc.geometry import is_rigid

        cfg, record, res, T_pnp = self.config, q.record, q.pnp, q.T_pnp
        uv_m, xyz_m, frame = q.uv_m, q.xyz_m, q.frame
        T_cand = np.asarray(out.T_world_cam, dtype=np.float64)
        cov = np.asarray(out.covariance, dtype=np.float64)
        status, detail = out.status_names(), ""
        if status is Status.REFINED and not is_rigid(T_cand):
            status = Status.FALLBACK_SOLVER_FAILED
            detail = "refined pose is not a finite rigid transform"
        elif status is Status.REFINED and not np.all(np.isfinite(cov)):
            status = Status.FALLBACK_SOLVER_FAILED
            detail = "refined pose's covariance is not finite"
        elif status is Status.REFINED and cfg.check_consistency:
            inl = np.asarray(res.inliers)
            ok, stat = self._pnp.consistent_with_inliers(
                T_cand, T_pnp, uv_m[inl], xyz_m[inl], frame.camera,
                core_px=cfg.ransac_threshold_px / 6.0)
            record["consistency_stat"] = _finite_or_none(stat)
            if not ok:
                status = Status.FALLBACK_INCONSISTENT
                detail = (f"statistic {stat:.1f} > {self._pnp.CONSISTENCY_CHI2_6DOF_99} "
                          "(chi-square, 6 dof, 99 %)")
        elif status is Status.FALLBACK_TOO_FEW_VALID:
            detail = (f"{int(out.num_valid)} of {self.refine_config.num_pixels} sampled pixels "
                      "valid at the refined pose")
        elif status is Status.FALLBACK_COST_INCREASED:
            detail = f"cost {float(out.cost_initial):.4g} -> {float(out.cost_final):.4g}"
        elif status is Status.FALLBACK_SOLVER_FAILED:
            detail = "the solver reported an error or a non-finite pose"
        record["status"] = status.value
        if detail:
            record["status_detail"] = detail
        record["num_valid_pixels"] = int(out.num_valid)
        record["cost_initial"] = _finite_or_none(out.cost_initial)
        record["cost_final"] = _finite_or_none(out.cost_final)
        std_m, std_deg = self._pnp.pose_std(cov)
        record["pose_std_t_m"], record["pose_std_r_deg"] = (_finite_or_none(std_m),
                                                            _finite_or_none(std_deg))
        # the covariance of the pose returned: the refinement's, or PnP's where it fell back
        returned = cov if status is Status.REFINED else res.covariance
        if returned is not None and self.pose_floor is not None:
            returned = self.pose_floor.add_to(returned, status is Status.REFINED)
        if returned is not None and np.all(np.isfinite(returned)):
            record["covariance"] = np.asarray(returned, np.float64).tolist()
        q.result = (record, T_pnp, (T_cand if status is Status.REFINED else T_pnp), q.times)


    def _candidates(self, query_desc: np.ndarray):
        """The prepared map to match against: all of it, or the keypoint points of the
        query's top-k references (:mod:`jaxloc.retrieval`) among the score-filtered ones
        (the references' rows of ``map_desc``, listed once per map in ``__init__``)."""
        if self.retrieval is None:
            return self.match_map
        from jaxloc.retrieval import retrieve

        # padded to the keypoint cap: one compiled retrieval for every query size (its cost
        # is small next to the matching's, which is bucketed)
        refs = retrieve(self.retrieval, query_desc, self.retrieval_k,
                        min_rows=self.config.max_keypoints)
        rows = np.sort(np.concatenate([self._ref_rows[r] for r in refs])) if len(refs) \
            else np.zeros(0, np.int64)
        if len(rows) < 4:  # nothing retrieved passes the score filter: the whole map
            return self.match_map
        return self._match.select_rows(self.match_map, rows, min_rows=self._retrieved_rows)


def _finite_or_none(x) -> float | None:
    """A record's float: None (JSON null) where it is not finite, never NaN in results.json."""
    x = float(x)
    return x if np.isfinite(x) else None


def _errors(T_gt, T_est):
    from jaxloc.geometry import pose_error

    if T_est is None:
        return None, None
    t, r = pose_error(np.asarray(T_gt, np.float64), np.asarray(T_est, np.float64))
    return float(t), float(r)


COVERAGE_CHI2_6DOF_95 = 12.592
"""95 % quantile of the chi-square distribution with 6 degrees of freedom."""


def covariance_calibration(T_gt, T_est, covariance) -> tuple[float, float] | None:
    """(predicted camera-centre std in m, squared Mahalanobis distance of the truth) of a pose
    ``T_est`` with its (6, 6) covariance (left perturbation of ``T_cam_world``, translation
    first, :mod:`jaxloc.refine.covariance`): with ``T_cam_world_gt = exp(eps) T_cam_world_est``,
    ``d2 = eps^T Sigma^-1 eps``; the truth lies in the 95 % ellipsoid when ``d2`` is at most
    :data:`COVERAGE_CHI2_6DOF_95`. None without a covariance or ground truth."""
    from jaxloc.pnp import pose_std
    from jaxloc.pose_floor import tangent_error

    if T_gt is None or T_est is None or covariance is None:
        return None
    cov = np.asarray(covariance, np.float64)
    eps = tangent_error(T_gt, T_est)
    try:
        d2 = float(eps @ np.linalg.solve(cov, eps))
    except np.linalg.LinAlgError:
        return None
    return pose_std(cov)[0], d2


def covariance_figures(records: Sequence[dict]) -> dict:
    """``covariance_rank_corr`` (Spearman rank correlation between the predicted camera-centre
    std and the actual translation error) and ``covariance_coverage_95`` (share of queries whose
    truth lies in the 95 % ellipsoid) over the records that have both; None with fewer than 3."""
    from scipy.stats import spearmanr

    rows = [r for r in records if r.get("covariance_d2") is not None
            and r.get("covariance_std_t_m") is not None and r.get("t_err_m") is not None]
    if len(rows) < 3:
        return {"covariance_rank_corr": None, "covariance_coverage_95": None}
    sig = np.array([r["covariance_std_t_m"] for r in rows])
    err = np.array([r["t_err_m"] for r in rows])
    rho = spearmanr(sig, err).statistic
    return {"covariance_rank_corr": _finite_or_none(rho),
            "covariance_coverage_95": float(np.mean([r["covariance_d2"] <= COVERAGE_CHI2_6DOF_95
                                                     for r in rows]))}


def cached_map(dataset: str, scene, extractor, seed: int = 0, features: str = "sift",
               preset: str = "cpu", config=None):
    """(map, run folder): the cached map of this scene, trained into the cache on first use.

    The one place that names the cache entry, shared by the CLI, experiments and benchmarks.
    ``config``: the training settings (default: ``preset``'s; with ``config`` given,
    ``preset`` only names the entry). A cached map is reused only when its ``train.json``
    records these settings (:func:`jaxloc.provenance.differences`, less
    :data:`MAP_NEUTRAL_SETTINGS`), its references and
    its features; otherwise it is retrained, saying why.
    """
    from jaxloc import neural_map, train
    from jaxloc.configs import get_preset
    from jaxloc.provenance import differences

    config = get_preset(preset) if config is None else config
    run = map_cache_dir(dataset, scene.name, seed, features, preset)
    if (run / "train.json").is_file():
        try:
            recorded = json.loads((run / "train.json").read_text()).get("config") or {}
            changed = differences({"config": _map_settings(recorded)},
                                  {"config": _map_settings(dataclasses.asdict(config))})
            if changed:  # a setting the record lacks (an older jaxloc's) counts as changed
                raise JaxlocError(f"trained with other settings: {changed[0]}")
            nmap = neural_map.load_map(run)
            check_map_fits(nmap, scene, extractor, f"the cached map {run}")
            print(f"reusing the cached map {run}")
            return nmap, run
        except (JaxlocError, ValueError) as e:  # a cache is disposable: an old, broken or
            print(f"the cached map is unusable ({e}); retraining it")  # other scene's entry
            shutil.rmtree(run)                                         # is retrained
    print(f"no --map given: training one into {run} (reused next time)")
    return train.train_map(scene, config, run, extractor, rebuild_stale=True), run


MAP_NEUTRAL_SETTINGS = ("name", "checkpoint_every", "checkpoint_seconds")
"""TrainConfig fields that do not change the map a run produces (:func:`cached_map`)."""


def _map_settings(config: dict) -> dict:
    """A TrainConfig as recorded in ``train.json`` (JSON types), less
    :data:`MAP_NEUTRAL_SETTINGS`."""
    return {k: v for k, v in json.loads(json.dumps(config)).items()
            if k not in MAP_NEUTRAL_SETTINGS}


def check_map_fits(nmap, scene, extractor, name: str = "the map") -> None:
    """One-line error unless map ``name`` was built with ``extractor``'s features (name and
    weights) and trained on ``scene``'s references (by content: the same references in another
    folder, or other queries, are fine). A map that records no references (an older jaxloc's:
    :func:`jaxloc.neural_map.load_map` warned) is only checked for its extractor's name."""
    from jaxloc.provenance import describe_references, extractor_identity, same_references

    features = extractor_identity(extractor)
    built, here = nmap.extractor, features["name"]
    if built != here:
        raise JaxlocError(f"{name} was built with {built} features, not {here}; use "
                          f"--features {built} or train a map with --features {here}")
    if not nmap.provenance:
        return
    recorded = json.loads(nmap.provenance)
    weights = (recorded.get("features") or {}).get("weights_sha256")
    if weights and features["weights_sha256"] and weights != features["weights_sha256"]:
        raise JaxlocError(f"{name} was built with other {here} weights (digest {weights[:12]}...) "
                          f"than --weights (digest {features['weights_sha256'][:12]}...); pass "
                          "the weights it was trained with or retrain")
    trained_on, this = recorded.get("scene"), scene.reference_identity()
    if trained_on and not same_references(trained_on, this):
        raise JaxlocError(f"{name} was trained on the {describe_references(trained_on)}, not on "
                          f"the {describe_references(this)}; pass the map trained on this scene "
                          "or retrain")


def obtain_map(args, scene, extractor):
    """Load ``--map RUN`` (refused when trained on other references or features: see
    :func:`check_map_fits`); else reuse (or train) the cached map for this scene."""
    from jaxloc import neural_map

    if args.map:
        nmap = neural_map.load_map(Path(args.map))
        check_map_fits(nmap, scene, extractor, f"map {args.map}")
        return nmap
    return cached_map(args.dataset, scene, extractor, args.seed, args.features, args.preset)[0]


def render_image(nmap, camera, T_world_cam, scale: float = 0.5) -> np.ndarray:
    """Full image rendered at a reduced resolution (for the strips figure)."""
    from jaxloc.render import render_pixels_chunked

    cam = camera.scaled(max(int(camera.width * scale), 1), max(int(camera.height * scale), 1))
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    uv = np.stack([u.ravel(), v.ravel()], -1).astype(np.float32)
    rgb, _ = render_pixels_chunked(nmap, cam, np.asarray(T_world_cam, np.float32), uv)
    return rgb.reshape(cam.height, cam.width, 3)


RUN_JSON = "run.json"  # in DIR/queries: what produced the per-query records there


def _run_identity(scene, nmap, extractor, config: EvalConfig, refine_config) -> dict:
    """What the per-query records depend on: the scene, the map (a digest of a subsample of
    its arrays), the features (and their weights, for a learned extractor) and both
    configurations."""
    import hashlib

    from jaxloc.provenance import extractor_identity

    digest = hashlib.sha1()
    for a in (nmap.xyz_world, nmap.scores, nmap.features):
        a = np.asarray(a)
        digest.update(str(a.shape).encode())
        digest.update(np.ascontiguousarray(a[:: max(1, len(a) // 4096)]).tobytes())
    identity = {
        "scene": str(scene.root), "scene_name": scene.name, "map_digest": digest.hexdigest(),
        "features": type(extractor).__name__, "eval_config": dataclasses.asdict(config),
        "refine_config": dataclasses.asdict(refine_config)}
    weights = extractor_identity(extractor)["weights_sha256"]
    if weights:  # only then: the records of earlier (SIFT) runs stay resumable
        identity["features_weights"] = weights
    return json.loads(json.dumps(identity, default=str))


def _check_resumable(qdir: Path, identity: dict) -> None:
    """Resume only records made by the same scene, map and configuration (else one-line error);
    a fresh folder gets the identity written."""
    path = qdir / RUN_JSON
    has_records = any(qdir.glob("[0-9]*.json"))
    if path.is_file():
        try:
            previous = json.loads(path.read_text())
        except json.JSONDecodeError:
            previous = None
    else:
        previous = None if has_records else identity
    if previous != identity:
        if previous is None:
            what = "no record of what produced them"
        else:
            keys = sorted(k for k in identity if previous.get(k) != identity[k])
            what = "another " + ", ".join(keys).replace("_", " ")
        raise JaxlocError(f"{qdir.parent}: holds query results from a different run ({what}); "
                          f"pass a new --out, or delete {qdir} to start over")
    if not path.is_file():
        _write_json(path, identity)


def evaluate(scene, nmap, extractor, out_dir: Path, config: EvalConfig, refine_config=None,
             max_queries: int | None = None, progress: bool = True, mesh=None,
             batch_size: int = 1, retrieval_index=None, map_dir=None) -> dict:
    """Localise the scene's queries (resuming from ``out_dir/queries``) and write all outputs;
    a map of other references or features is refused first (:func:`check_map_fits`).

    ``mesh`` (:func:`jaxloc.distributed.local_mesh`) and ``batch_size``: localise that many
    queries at once, split over the mesh's devices (:class:`Localiser`). In a run of several
    processes (:func:`jaxloc.distributed.initialize`) each localises its share of the queries
    (:func:`jaxloc.distributed.process_share`) into its own ``out_dir``; process 0 gathers
    every record and writes the outputs, the others return the same results and write
    only their records.

    ``map_dir``: the map's run folder; given, each returned pose's covariance gets the map's
    own error added, calibrated on its references (:mod:`jaxloc.pose_floor`, kept in
    ``out_dir/pose_floor.json`` and, for later runs of the same configuration, in
    ``map_dir/pose_floor/``)."""
    import jax
    from tqdm import tqdm

    from jaxloc import distributed, report, viewer

    out_dir = Path(out_dir)
    qdir = out_dir / "queries"
    qdir.mkdir(parents=True, exist_ok=True)
    queries = list(scene.queries)[:max_queries]
    if not queries:
        raise JaxlocError(f"{scene.root}: the scene has no query frames")
    check_map_fits(nmap, scene, extractor)
    loc = Localiser(nmap, extractor, config, refine_config, mesh=mesh, batch_size=batch_size,
                    retrieval_index=retrieval_index)
    identity = _run_identity(scene, nmap, extractor, config, loc.refine_config)
    if map_dir is not None:
        loc.pose_floor = _pose_floor(loc, Path(map_dir), scene, out_dir, identity)
    if loc.pose_floor is not None:
        identity["pose_floor"] = loc.pose_floor.to_json()
    _check_resumable(qdir, identity)
    mine = distributed.process_share(len(queries))
    records = _read_records(qdir, queries, mine)
    todo = [i for i in mine if i not in records]
    if records:
        print(f"resuming: {len(records)} of {len(mine)} queries already localised")
    batches = distributed.chunks(todo, loc.batch_size)
    first_stages = {}  # the warm-up's stage seconds: compile + run, reported apart
    if batches:  # warm-up: compile every stage once, so timings exclude compilation
        try:
            first_stages = loc.localise_batch([queries[i] for i in batches[0]])[0][3]
            loc.compile_matching()  # the other keypoint buckets
        except Exception:  # noqa: BLE001 - the timed pass records the failure
            pass
    bar = tqdm(total=len(todo), desc="localising", unit="query", disable=not progress)
    t_loop = time.perf_counter()
    for batch in batches:
        t0 = time.perf_counter()
        try:
            done = loc.localise_batch([queries[i] for i in batch])
        except Exception as e:  # noqa: BLE001 - one bad batch never ends the run
            done = [({"name": queries[i].name, "inliers": 0, "status": Status.ERROR.value,
                      "status_detail": str(e)}, None, None, {k: 0.0 for k in STAGES})
                    for i in batch]
        seconds = (time.perf_counter() - t0) / len(batch)
        for i, (rec, T_pnp, T_ref, times) in zip(batch, done):
            frame = queries[i]
            rec["seconds"] = seconds
            rec["stage_seconds"] = times
            if loc.batch_size > 1:
                rec["batch_size"] = loc.batch_size
            rec["pnp_t_err_m"], rec["pnp_r_err_deg"] = _errors(frame.T_world_cam, T_pnp)
            rec["t_err_m"], rec["r_err_deg"] = _errors(frame.T_world_cam, T_ref)
            rec["T_world_cam_pnp"] = None if T_pnp is None else np.asarray(T_pnp).tolist()
            rec["T_world_cam"] = None if T_ref is None else np.asarray(T_ref).tolist()
            cal = covariance_calibration(frame.T_world_cam, T_ref, rec.get("covariance"))
            rec["covariance_std_t_m"], rec["covariance_d2"] = (
                (None, None) if cal is None else tuple(map(_finite_or_none, cal)))
            _write_json(qdir / f"{i:05d}.json", rec)
            records[i] = rec
            if rec["t_err_m"] is not None:
                bar.set_postfix(t_cm=f"{rec['t_err_m'] * 100:.2f}", r_deg=f"{rec['r_err_deg']:.2f}")
        bar.update(len(batch))
    bar.close()
    loop_s = time.perf_counter() - t_loop
    records = distributed.gather_records(records)
    if jax.process_index() == 0:
        for i, rec in records.items():  # the other processes' records, for a resumed run
            if i not in mine:
                _write_json(qdir / f"{i:05d}.json", rec)
    missing = [i for i in range(len(queries)) if i not in records]
    if missing:
        raise JaxlocError(f"{out_dir}: no record of {len(missing)} queries (first: "
                          f"{queries[missing[0]].name}); rerun with the same processes")
    ordered = [records[i] for i in range(len(queries))]
    results = report.summarise(ordered)
    timed = [r for r in ordered if "stage_seconds" in r]
    results["s_per_query"] = float(np.mean([r["seconds"] for r in timed])) if timed else None
    results["s_per_query_stages"] = {k: float(np.mean([r["stage_seconds"].get(k, 0.0) for r in timed]))
                                     for k in STAGES} if timed else {}
    results.update(covariance_figures(ordered))
    results["pose_floor"] = None if loc.pose_floor is None else loc.pose_floor.to_json()
    results["queries_per_s"] = len(todo) / loop_s if todo and jax.process_count() == 1 else None
    results["devices"] = 1 if mesh is None else int(mesh.devices.size)
    results["processes"] = jax.process_count()
    results["batch_size"] = loc.batch_size
    results["first_query_stage_seconds"] = {k: float(v) for k, v in first_stages.items()}
    results["score_threshold"] = config.score_threshold
    results["num_map_points"] = int(len(np.asarray(nmap.scores)))
    results["num_matched_points"] = int(len(loc.keep))
    results["queries"] = [{k: r.get(k) for k in ("name", "t_err_m", "r_err_deg", "pnp_t_err_m",
                                                   "pnp_r_err_deg", "inliers", "status",
                                                   "status_detail", "warnings",
                                                   "pnp_std_t_m", "pnp_std_r_deg",
                                                   "pose_std_t_m", "pose_std_r_deg",
                                                   "covariance_std_t_m", "covariance_d2")}
                          for r in ordered]
    results["scene"] = {"name": scene.name, "root": str(scene.root), **scene.metadata}
    if jax.process_index() != 0:
        return results
    _write_json(out_dir / "results.json", results)
    report.write_poses(out_dir / "poses.txt", [(r["name"], np.array(r["T_world_cam"]))
                                               for r in ordered if r.get("T_world_cam")])
    md = report.markdown_table(results, f"{scene.name}: {len(ordered)} queries")
    (out_dir / "summary.md").write_text(md)
    report.plot_error_cdf(ordered, out_dir / "error_cdf.png")
    strips = []
    for i, r in enumerate(ordered):
        if len(strips) >= config.num_strips:
            break
        if r.get("T_world_cam") and r.get("T_world_cam_pnp"):
            f = queries[i]
            img = f.rgb()[::2, ::2]
            strips.append((Path(f.name).stem, img, render_image(nmap, f.camera, r["T_world_cam_pnp"]),
                           render_image(nmap, f.camera, r["T_world_cam"])))
    report.plot_strips(strips, out_dir / "strips.png")
    n_field = nmap.num_field_points  # field points carry colours; keypoint points do not
    viewer.write_viewer(out_dir / "viewer.html", np.asarray(nmap.xyz_world)[:n_field],
                        np.asarray(nmap.rgb),
                        [{"T_world_cam_gt": f.T_world_cam,
                          "T_world_cam_est": None if r.get("T_world_cam") is None else np.array(r["T_world_cam"]),
                          "t_err_m": r.get("t_err_m")} for f, r in zip(queries, ordered)],
                        title=f"{scene.name} ({len(ordered)} queries)")
    return results


def _pose_floor(loc: Localiser, map_dir: Path, scene, out_dir: Path, identity: dict):
    """The floor of ``out_dir/pose_floor.json``; else the one an earlier run calibrated with
    the same scene, map and configurations (``identity``, :func:`_run_identity`), kept in the
    map's folder (``MAP/pose_floor/<digest>.json``); else calibrated on the map's references
    (:func:`jaxloc.pose_floor.calibrate`) and written to both. None for a map with no held-out
    references."""
    import hashlib

    from jaxloc import pose_floor

    path = out_dir / pose_floor.FLOOR_JSON
    if path.is_file():
        return pose_floor.read_floor(path)
    key = hashlib.sha1(json.dumps(identity, sort_keys=True).encode()).hexdigest()[:16]
    kept = map_dir / "pose_floor" / f"{key}.json"
    if kept.is_file():
        try:
            floor = pose_floor.read_floor(kept)
        except JaxlocError as e:  # nothing was made with it yet: calibrate again
            print(f"warning: {e}; calibrating again")
        else:
            _write_json(path, floor.to_json())
            print(f"map's own error: the floor in {kept} (this map and configuration)")
            return floor
    floor = pose_floor.calibrate(loc, map_dir, scene)
    if floor is None:
        return None
    _write_json(path, floor.to_json())
    try:  # a read-only map folder only costs the next run the calibration
        kept.parent.mkdir(exist_ok=True)
        _write_json(kept, floor.to_json())
    except OSError:
        pass
    print(f"map's own error from {floor.num_pnp} references with known poses: camera-centre std "
          f"floor {np.sqrt(3 * floor.pnp[0]) * 1e3:.2f} mm (PnP), "
          f"{np.sqrt(3 * floor.refined[0]) * 1e3:.2f} mm (refined, {floor.num_refined} kept)")
    return floor


def _read_records(qdir: Path, queries, indices) -> dict[int, dict]:
    """The finished per-query records among ``indices`` (a half-written one is recomputed)."""
    records = {}
    for i in indices:
        p = qdir / f"{i:05d}.json"
        if p.is_file():
            try:
                rec = json.loads(p.read_text())
                if rec.get("name") == queries[i].name:
                    records[i] = rec
            except json.JSONDecodeError:
                pass  # a half-written record: recompute it
    return records


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m jaxloc.eval",
        description="Localise every query of a scene: features -> score-filtered matching -> "
                    "PnP-RANSAC -> rendering-based LM refinement; writes results.json, poses.txt, "
                    "summary.md, plots and an HTML 3D view to --out.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    add_scene_args(p)
    p.add_argument("--map", default=None, help="trained map folder (from python -m jaxloc.train); "
                   "without it a map is trained (or a cached one reused)")
    p.add_argument("--out", required=True, help="output folder (resumable)")
    p.add_argument("--features", default="sift", help="feature extractor (sift, r2d2)")
    p.add_argument("--weights", default=None, help="R2D2 checkpoint (.pt or .npz) for --features r2d2")
    p.add_argument("--preset", default="cpu", help="training preset when a map must be trained")
    p.add_argument("--score-threshold", type=unit_float, default=EvalConfig.score_threshold,
                   help="S_t")
    p.add_argument("--max-keypoints", type=positive_int, default=EvalConfig.max_keypoints)
    p.add_argument("--retrieval-k", type=nonneg_int, default=EvalConfig.retrieval_k,
                   help="match only the keypoint points of the k references most similar to "
                        "the query (bag of words, the map's retrieval.npz); 0 = the whole map "
                        "[default: 3/10 of the map's references, at least 10 and at most 60: "
                        "jaxloc.retrieval.default_k]")
    p.add_argument("--ransac-iterations", type=positive_int, default=EvalConfig.ransac_iterations)
    p.add_argument("--ransac-threshold", type=positive_float,
                   default=EvalConfig.ransac_threshold_px)
    p.add_argument("--ransac-tight-threshold", type=nonneg_float,
                   default=EvalConfig.ransac_tight_threshold_px,
                   help="second RANSAC at this threshold (px), keep the pose with more "
                        "exact (2 px) matches; 0 = off (one RANSAC, as the paper)")
    p.add_argument("--no-refine", action="store_true", help="stop after PnP (ablation)")
    from jaxloc.refine import PRESETS, ROBUST_LOSSES, SOLVERS

    p.add_argument("--refine-preset", choices=tuple(PRESETS), default="default",
                   help="refinement configuration (jaxloc.refine.PRESETS); the flags below "
                        "override its fields")
    p.add_argument("--solver", choices=SOLVERS, default=None,
                   help="refinement solver: lm / gauss_newton (optimistix), jaxopt_lm, or the "
                        "ablations adam (warping + Adam) and photometric (iNeRF-style) "
                        "[default: the preset's]")
    p.add_argument("--num-pixels", type=positive_int, default=None,
                   help="pixels rendered once [default: the preset's]")
    p.add_argument("--rerenders", type=positive_int, default=None,
                   help="render + solve rounds [default: the preset's]")
    p.add_argument("--robust-loss", choices=ROBUST_LOSSES, default=None,
                   help="robust loss on each pixel's colour residual, against occluders and "
                        "badly rendered pixels (none = plain least squares) [default: the "
                        "preset's]")
    p.add_argument("--no-depth-mask", action="store_true", help="ablation: keep blank pixels")
    p.add_argument("--no-consistency-check", action="store_true",
                   help="keep every refined pose, even one the PnP inliers reject")
    p.add_argument("--max-queries", type=positive_int, default=None,
                   help="only the first N queries")
    p.add_argument("--batch-size", type=positive_int, default=None,
                   help="queries localised at once, split over --devices (rounded up to a "
                        "multiple of them) [default: one per device]; one device and one query "
                        "at a time is the unbatched path")
    from jaxloc import distributed

    distributed.add_args(p, "queries")
    return p


def refine_config_from_args(args):
    """The ``--refine-preset`` configuration with the per-field flags that were given."""
    from jaxloc.refine import get_preset

    given = {k: getattr(args, k) for k in ("solver", "num_pixels", "rerenders", "robust_loss")
             if getattr(args, k) is not None}
    if args.no_depth_mask:
        given["depth_mask"] = False
    return dataclasses.replace(get_preset(args.refine_preset), **given)


def process_out_dir(out: Path) -> Path:
    """Where this process writes: ``out`` for process 0, ``out/processes/P`` for process P of
    a run of several (its own records and lock; process 0 writes the merged outputs)."""
    import jax

    return out if jax.process_index() == 0 else out / "processes" / str(jax.process_index())


def _main(argv: Sequence[str] | None) -> int:
    args = build_parser().parse_args(argv)
    from jaxloc import distributed
    from jaxloc.io import out_dir_lock, prepare_out_dir

    distributed.initialize_from_args(args)
    with out_dir_lock(prepare_out_dir(process_out_dir(Path(args.out))), "python -m jaxloc.eval"):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    import jax

    from jaxloc import distributed
    from jaxloc.features import get_extractor

    scene = scene_from_args(args)
    extractor = get_extractor(args.features, args.weights)
    nmap = obtain_map(args, scene, extractor)
    cfg = EvalConfig(score_threshold=args.score_threshold, max_keypoints=args.max_keypoints,
                     check_consistency=not args.no_consistency_check,
                     ransac_iterations=args.ransac_iterations,
                     ransac_threshold_px=args.ransac_threshold,
                     ransac_tight_threshold_px=args.ransac_tight_threshold or None,
                     refine=not args.no_refine, retrieval_k=args.retrieval_k)
    rcfg = refine_config_from_args(args)
    map_dir = Path(args.map) if args.map else map_cache_dir(
        args.dataset, scene.name, args.seed, args.features, args.preset)
    index = None
    if args.retrieval_k != 0:
        from jaxloc.retrieval import load_or_build_index

        index = load_or_build_index(map_dir, nmap)
    mesh = distributed.local_mesh(args.devices)
    batch = args.batch_size or mesh.devices.size
    results = evaluate(scene, nmap, extractor, process_out_dir(Path(args.out)), cfg,
                       refine_config=rcfg, max_queries=args.max_queries,
                       mesh=None if mesh.devices.size == 1 and batch == 1 else mesh,
                       batch_size=batch, retrieval_index=index, map_dir=map_dir)
    if jax.process_index() != 0:
        print(f"process {jax.process_index()}: records in {process_out_dir(Path(args.out))}; "
              "process 0 writes the outputs")
        return 0
    print((Path(args.out) / "summary.md").read_text())
    print(f"wrote {args.out}/results.json, poses.txt, error_cdf.png, strips.png, viewer.html")
    return 0 if results["num_failed"] < results["num_queries"] else 1


main = main_guard(_main)

if __name__ == "__main__":
    raise SystemExit(main())
