"""The map's own error as a floor under a pose's covariance, measured on its held-out references.

A pose's covariance (PnP's from the keypoint noise, :func:`jaxloc.pnp.pose_covariance`; the
refinement's from the warping residuals, :mod:`jaxloc.refine.covariance`) is the noise of one
query's measurements against the map, with the map taken as exact. It is not: its points and
colours carry the errors of the references' depth, poses, exposure and depth-to-colour
registration, and such an error moves every query localised against that part of the map
alike. A query's own residuals cannot show it (the pose absorbs a shared error); the map's
held-out references can: their poses are known and they fed neither the field nor the points
(:func:`jaxloc.train.split_references`), so localised like queries, their errors exceed what
their covariances predict by the map's share. The training references add many more frames
for PnP poses, each localised against the map without its own keypoint points (leave one out:
its neighbours' points, with their own depth errors, are what a query matches).

Model, per held-out frame j with tangent error ``eps_j`` (left perturbation of
``T_cam_world``, translation first: ``T_cam_world_gt = exp(eps) T_cam_world_est``) and
predicted covariance ``Sigma_j``: ``eps_j = e_j + m_j`` with ``e_j ~ N(0, Sigma_j)`` and the
map's error ``m_j ~ N(0, diag(s_t^2 I_3, s_r^2 I_3))`` independent of it (isotropic: nothing
in a map singles out a direction). Then ``E |eps_t|^2 = tr Sigma_t + 3 s_t^2``, and the
method-of-moments estimate over the k frames is

    s_t^2 = max(0, sum_j (|eps_t,j|^2 - tr Sigma_t,j) / (3 k)),

the same for the rotation block. A query's reported covariance is ``Sigma + diag(s_t^2 I_3,
s_r^2 I_3)``: the two errors add in quadrature. Adding the same isotropic floor to every query
keeps the order of their predicted camera-centre stds.

PnP poses and refined poses get floors of their own (a refined pose inherits the map's
colour errors, a PnP pose its point positions): the refined floor from the held-out frames
whose refinement was kept, the PnP floor from all of them; with none kept, refined poses get
the PnP floor.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Sequence

import numpy as np
from jaxtyping import Float

FLOOR_JSON = "pose_floor.json"
"""File (in an eval's ``--out``) holding the floor calibrated for that run's map."""
MAX_LEAVE_ONE_OUT = 48
"""Training references localised leave-one-out per calibration: bounds its time on a large
map; the method-of-moments estimate's relative error shrinks as 1 / sqrt(3 k)."""


@dataclasses.dataclass(frozen=True)
class PoseFloor:
    """Per-axis variances ``(s_t^2 in m^2, s_r^2 in rad^2)`` added to the covariance of a PnP
    pose and of a refined one, and how many held-out frames measured each."""

    pnp: tuple[float, float]
    refined: tuple[float, float]
    num_pnp: int
    num_refined: int

    def add_to(self, covariance: Float[np.ndarray, "6 6"], refined: bool) -> np.ndarray:
        """``covariance`` (6, 6, translation first) plus this floor, in quadrature."""
        var_t, var_r = self.refined if refined else self.pnp
        return np.asarray(covariance, np.float64) + np.diag([var_t] * 3 + [var_r] * 3)

    def to_json(self) -> dict:
        """Plain JSON types (lists, not tuples), so that a floor read back from its file gives
        the same dict: eval compares it with the run identity it resumes."""
        return {"pnp": [float(v) for v in self.pnp], "refined": [float(v) for v in self.refined],
                "num_pnp": int(self.num_pnp), "num_refined": int(self.num_refined)}

    @classmethod
    def from_json(cls, d: dict) -> "PoseFloor":
        return cls(pnp=tuple(d["pnp"]), refined=tuple(d["refined"]),
                   num_pnp=int(d["num_pnp"]), num_refined=int(d["num_refined"]))


def read_floor(path: Path) -> PoseFloor:
    """The floor written to ``path`` (:meth:`PoseFloor.to_json`). A file that does not read
    as one (cut off, edited, not JSON) is a one-line :class:`jaxloc.errors.JaxlocError`
    naming it, as a corrupt cache in ``--out`` is elsewhere: the floor is part of a run's
    identity, so it is never replaced silently under records made with it."""
    from jaxloc.errors import JaxlocError

    try:
        floor = PoseFloor.from_json(json.loads(Path(path).read_text()))
        if not all(len(v) == 2 and all(np.isfinite(x) and x >= 0 for x in v)
                   for v in (floor.pnp, floor.refined)):
            raise ValueError("variances")
    except (OSError, UnicodeDecodeError, ValueError, KeyError, TypeError) as e:
        raise JaxlocError(f"{path}: cannot read the pose floor ({type(e).__name__}); delete "
                          "it to recalibrate") from None
    return floor


def tangent_error(T_world_cam_gt: Float[np.ndarray, "4 4"],
                  T_world_cam_est: Float[np.ndarray, "4 4"]) -> np.ndarray:
    """(6,) ``eps`` with ``T_cam_world_gt = exp(eps) T_cam_world_est`` (translation first)."""
    from jaxloc.geometry import se3_log

    return np.asarray(se3_log(np.linalg.inv(np.asarray(T_world_cam_gt, np.float64))
                              @ np.asarray(T_world_cam_est, np.float64)), np.float64)


def excess_variance(eps: Float[np.ndarray, "k 6"],
                    covariances: Float[np.ndarray, "k 6 6"]) -> tuple[float, float]:
    """``(s_t^2, s_r^2)``: the per-axis variance of the errors ``eps`` beyond what their
    ``covariances`` predict (method of moments, module docstring); (0, 0) for no frames."""
    eps, cov = np.asarray(eps, np.float64), np.asarray(covariances, np.float64)
    if len(eps) == 0:
        return 0.0, 0.0
    out = []
    for block in (slice(0, 3), slice(3, 6)):
        seen = np.sum(eps[:, block] ** 2)
        predicted = np.sum(np.trace(cov[:, block, block], axis1=1, axis2=2))
        out.append(max(0.0, float(seen - predicted) / (3 * len(eps))))
    return out[0], out[1]


def floor_from_records(records: Sequence[dict], frames) -> PoseFloor:
    """The floor from the held-out ``frames`` (ground-truth poses) and their localisation
    records (:meth:`jaxloc.eval.Localiser.localise` made without a floor: ``T_world_cam_pnp``
    / ``covariance_pnp`` and, where the refinement was kept, ``T_world_cam`` /
    ``covariance``)."""
    from jaxloc.status import Status

    pnp, refined = ([], []), ([], [])
    for rec, frame in zip(records, frames):
        if rec.get("T_world_cam_pnp") is not None and rec.get("covariance_pnp") is not None:
            pnp[0].append(tangent_error(frame.T_world_cam, rec["T_world_cam_pnp"]))
            pnp[1].append(rec["covariance_pnp"])
        if rec.get("status") == Status.REFINED.value and rec.get("covariance") is not None:
            refined[0].append(tangent_error(frame.T_world_cam, rec["T_world_cam"]))
            refined[1].append(rec["covariance"])

    def floor(eps, cov):
        return excess_variance(np.reshape(eps, (-1, 6)), np.reshape(cov, (-1, 6, 6)))

    floor_pnp = floor(*pnp)
    return PoseFloor(pnp=floor_pnp, refined=floor(*refined) if refined[0] else floor_pnp,
                     num_pnp=len(pnp[0]), num_refined=len(refined[0]))


def split_frames(run_dir: Path, scene) -> tuple[list, list]:
    """(training references, held-out references) of the map in ``run_dir``, by
    ``train.json``'s ``holdout_frames``; both empty for a map that records none."""
    path = Path(run_dir) / "train.json"
    if not path.is_file():
        return [], []
    names = set(json.loads(path.read_text()).get("holdout_frames") or ())
    if not names:
        return [], []
    return ([f for f in scene.references if f.name not in names],
            [f for f in scene.references if f.name in names])


def calibrate(localiser, run_dir: Path, scene,
              max_leave_one_out: int = MAX_LEAVE_ONE_OUT) -> PoseFloor | None:
    """The floor of the map in ``run_dir`` (module docstring), None when it records no
    held-out references. The held-out references are localised by ``localiser``'s whole
    pipeline (a floor for PnP and refined poses); up to ``max_leave_one_out`` training
    references, evenly spaced, by PnP against the map without their own keypoint points
    (``RUN/retrieval.npz`` names each point's source reference): they are in the field, so
    they calibrate the PnP floor only, with many more frames than are held out."""
    from jaxloc.distributed import chunks
    from jaxloc.retrieval import INDEX_FILE, load_index, reference_rows

    train, held = split_frames(run_dir, scene)
    if not held:
        return None
    records, frames = [], []
    for batch in chunks(held, localiser.batch_size):
        for rec, T_pnp, T_ref, _ in localiser.localise_batch(batch):
            rec["T_world_cam_pnp"], rec["T_world_cam"] = T_pnp, T_ref
            records.append(rec)
    frames += held
    index = load_index(run_dir) if (Path(run_dir) / INDEX_FILE).is_file() else None
    if index is not None and index.num_refs == len(train):
        ref_rows = reference_rows(index, localiser.keep)  # each one's matchable rows
        picks = np.unique(np.linspace(0, len(train) - 1, min(max_leave_one_out, len(train)))
                          .round().astype(int))
        for j in picks:
            rec, T_pnp, _, _ = localiser.localise_without(train[j], ref_rows[j])
            rec["T_world_cam_pnp"] = T_pnp
            records.append(rec)
            frames.append(train[j])
    return floor_from_records(records, frames)


__all__ = ["PoseFloor", "FLOOR_JSON", "MAX_LEAVE_ONE_OUT", "read_floor", "tangent_error",
           "excess_variance", "floor_from_records", "split_frames", "calibrate"]
