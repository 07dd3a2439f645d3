"""Rendering-based pose refinement (paper Sec. 3.3), solved as nonlinear least squares.

The map is rendered **once** at the initial (PnP) pose, at ``N`` sampled pixels; the pose
update minimises the warping residual of :mod:`jaxloc.warp` (Eq. 10-11). Where the paper runs
Adam on Eq. 10, we solve the squared form with Levenberg-Marquardt (optimistix), under a
robust loss, coarse to fine over a blurred query pyramid, and keep the refined pose only if it
lowered the cost. The modules, one concept each:

* :mod:`~jaxloc.refine.config`: :class:`RefineConfig` and the named :data:`PRESETS`;
* :mod:`~jaxloc.refine.image`: pixel sampling, Gaussian blur, the query pyramid;
* :mod:`~jaxloc.refine.robust`: the robust losses, their weights and adaptive scale;
* :mod:`~jaxloc.refine.lm`: the reduced Gauss-Newton problem given to optimistix;
* :mod:`~jaxloc.refine.ablations`: jaxopt LM, the paper's Adam, the photometric loss;
* :mod:`~jaxloc.refine.covariance`: the 6x6 covariance of the returned pose;
* :mod:`~jaxloc.refine.solve`: the driver (acceptance, coarse-level check, jit, inputs).

Statuses: :class:`jaxloc.status.Status`; ``RefineResult.status`` holds the integer codes
``STATUS_*``, indices into :data:`jaxloc.status.REFINE_CODES`.
"""

from jaxloc.refine.config import (ADAPTIVE_FACTORS, PRESETS, ROBUST_LOSSES, SAMPLINGS, SOLVERS,
                                  RefineConfig, get_preset)
from jaxloc.refine.image import sample_pixels
from jaxloc.refine.solve import (STATUS_COST_INCREASED, STATUS_NAMES, STATUS_REFINED,
                                 STATUS_SOLVER_FAILED, STATUS_TOO_FEW_VALID, RefineResult,
                                 RenderFn, refine_batch, refine_pose, render_in_parts,
                                 render_reference)

__all__ = ["RenderFn", "RefineConfig", "RefineResult", "refine_pose", "refine_batch",
           "render_reference", "render_in_parts", "sample_pixels", "PRESETS", "get_preset",
           "SOLVERS", "ROBUST_LOSSES", "ADAPTIVE_FACTORS", "SAMPLINGS", "STATUS_NAMES",
           "STATUS_REFINED", "STATUS_TOO_FEW_VALID", "STATUS_COST_INCREASED",
           "STATUS_SOLVER_FAILED"]
