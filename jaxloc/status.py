"""Every status a query can end in: one vocabulary for PnP, the refinement and the evaluation.

The values are the strings that ``results.json`` and ``queries/NNNNN.json`` carry under
``status`` (a record's ``status_detail``, where present, adds the specifics, e.g. the inlier
count of a PnP without consensus or an exception's message). :class:`Status` is a ``str``
enum, so a member compares equal to its string.

A query ends in exactly one of:

* ``REFINED``: the refined pose was kept.
* ``PNP_ONLY``: refinement was off; the PnP pose is returned.
* ``FALLBACK_*``: the refinement ran and its pose was rejected; the PnP pose is returned.
  ``TOO_FEW_VALID``: too few rendered pixels, before or after; ``COST_INCREASED``: the
  warping cost did not go down; ``SOLVER_FAILED``: the solver reported an error or a
  non-finite pose; ``INCONSISTENT``: the PnP inliers reject the refined pose.
  A fallback also ends a refined pose that is not a finite rigid transform or whose
  covariance is not finite (``SOLVER_FAILED``, the detail says which).
* ``PNP_*`` failures: no pose at all. ``BAD_CAMERA``: intrinsics not finite and positive;
  ``TOO_FEW_MATCHES``: fewer than 4 finite correspondences, including a query with fewer
  than 4 keypoints (a textureless view; the detail gives the keypoint count);
  ``NO_CONSENSUS``: RANSAC found no model or too few inliers (e.g. a query outside the mapped
  region: its matches are random); ``DEGENERATE``: the pose is not finite, not rigid, or its
  inliers are collinear; ``SOLVER_ERROR``: the PnP library raised.
* ``ERROR``: the query raised (e.g. an unreadable image); the message is the detail.

A status says which pose a query returns, not whether to trust it: a record's ``warnings``
(a list, empty when there is none) says why a returned pose may still be wrong, from the PnP
stage (:class:`jaxloc.pnp.PnPResult` ``warnings``): an inlier count close to what a chance
consensus reaches, or a predicted pose standard deviation (the inliers' Gauss-Newton
covariance) above the warning bounds, e.g. all matches on a small patch of one plane.

``OK`` is the PnP stage's success (:class:`jaxloc.pnp.PnPResult`), never a query's final
status: after it the query goes on to ``REFINED``, ``PNP_ONLY`` or a ``FALLBACK_*``.
"""

from __future__ import annotations

import enum


class Status(str, enum.Enum):
    """One status string per outcome (see the module docstring)."""

    OK = "ok"
    REFINED = "refined"
    PNP_ONLY = "pnp only"
    FALLBACK_TOO_FEW_VALID = "fallback: too few valid pixels"
    FALLBACK_COST_INCREASED = "fallback: cost increased"
    FALLBACK_SOLVER_FAILED = "fallback: solver failed"
    FALLBACK_INCONSISTENT = "fallback: inconsistent with PnP inliers"
    PNP_BAD_CAMERA = "pnp failed: bad camera"
    PNP_TOO_FEW_MATCHES = "pnp failed: too few matches"
    PNP_NO_CONSENSUS = "pnp failed: no consensus"
    PNP_DEGENERATE = "pnp failed: degenerate"
    PNP_SOLVER_ERROR = "pnp failed: solver error"
    ERROR = "error"

    def __str__(self) -> str:
        return self.value

    @property
    def failed(self) -> bool:
        """True for the statuses that leave a query without any pose."""
        return self in _FAILED


_FAILED = frozenset({Status.PNP_BAD_CAMERA, Status.PNP_TOO_FEW_MATCHES, Status.PNP_NO_CONSENSUS,
                     Status.PNP_DEGENERATE, Status.PNP_SOLVER_ERROR, Status.ERROR})

REFINE_CODES: tuple[Status, ...] = (Status.REFINED, Status.FALLBACK_TOO_FEW_VALID,
                                    Status.FALLBACK_COST_INCREASED, Status.FALLBACK_SOLVER_FAILED)
"""The refinement's outcomes by the integer code that its jit-compiled code returns
(:data:`jaxloc.refine.STATUS_REFINED` ... are the indices into this table)."""


def from_refine_code(code: int) -> Status:
    """The :class:`Status` of a refinement's integer status code."""
    return REFINE_CODES[int(code)]


__all__ = ["Status", "REFINE_CODES", "from_refine_code"]
