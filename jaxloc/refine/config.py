"""Options of the rendering-based refinement, and its named presets.

The measured figures behind each default are in the README and the benchmark output
(``benchmarks/bench_refine.py``); the reasoning is here.
"""

from __future__ import annotations

import dataclasses

from jaxloc.errors import JaxlocError

SOLVERS = ("lm", "gauss_newton", "jaxopt_lm", "adam", "photometric")
ROBUST_LOSSES = ("none", "huber", "cauchy", "geman_mcclure")
ADAPTIVE_FACTORS = {"none": 0.0, "huber": 1.5, "cauchy": 1.5, "geman_mcclure": 3.0}
"""Each robust loss's default ``robust_adaptive``: Geman-McClure saturates, so it needs a wider
scale far from the optimum than the losses that keep growing."""
SAMPLINGS = ("uniform", "gradient")


@dataclasses.dataclass(frozen=True)
class RefineConfig:
    """Options of the refinement (hashable: it is a static jit argument)."""

    num_pixels: int = 4096
    """N, pixels rendered once at the initial pose."""
    margin_px: int = 16
    """Pixels are sampled at least this far from the image border."""
    sampling: str = "uniform"
    """"uniform" inside the margin, or "gradient" (a pixel drawn with probability ~ the
    query's gradient magnitude plus a floor); both sub-pixel and deterministic given the key.
    Gradient sampling is more accurate on clean texture but piles pixels onto an occluder's
    edges, so uniform is the default."""
    min_depth: float = 0.01
    """Blank-depth mask threshold (metres, camera z): N_v = {p_i | D(p_i) >= min_depth}."""
    depth_mask: bool = True
    """False = ablation without the blank-depth mask (blank pixels are kept)."""
    solver: str = "lm"
    """"lm" (optimistix LevenbergMarquardt), "gauss_newton" (optimistix), "jaxopt_lm",
    "adam" (the paper's optimiser on the warping loss), "photometric" (iNeRF-style, Adam)."""
    max_steps: int = 12
    """Iteration cap of one least-squares solve on the sharp image (per robust round).
    Reaching it is not a failure: the acceptance test judges the pose. Under a robust loss a
    solve often runs to the cap, so it trades time for the last fraction of a millimetre."""
    coarse_max_steps: int = 10
    """Iteration cap of one solve on each blurred pyramid level."""
    coarse_tol_factor: float = 10.0
    """Blurred levels stop at ``rtol`` and ``atol`` times this: they only need to bring the
    pose into the sharp level's basin, not to their own (blur-biased) optimum; too loose and
    the coarse level stops before it has done that."""
    coarse_pixel_fraction: float = 0.25
    """Blurred levels use this fraction of the N pixels (the first ones of the random draw)."""
    rtol: float = 1e-2
    atol: float = 2e-4
    """Convergence tolerances, in colour units: a solve stops once its last step changed the
    valid residuals by less than ``atol + rtol |y|`` RMS to first order (``|y|``: the RMS
    change from where the solve started, see :func:`jaxloc.refine.lm.metric`) and the cost
    by less than ``rtol``. A robust loss makes the convergence linear (Gauss-Newton overrates
    the curvature of pixels beyond the robust scale), so the last step still says how far the
    pose is from the optimum: a looser ``atol`` stops early and off. jaxopt's LM reads
    ``rtol`` as its step tolerance and ``atol * 1e-3`` as its gradient tolerance."""
    robust_loss: str = "geman_mcclure"
    """"none", "huber", "cauchy" or "geman_mcclure" on each pixel's colour residual norm
    (against occluders and badly rendered pixels). With x = e^2 / k^2: Huber is linear beyond
    k, Cauchy k^2 log(1 + x) grows logarithmically, Geman-McClure k^2 x / (1 + x) saturates
    (an outlier's pull falls as 1 / e^3). Plain L2 is no better than PnP on a rendered map:
    rendering outliers dominate it."""
    robust_scale: float = 0.02
    """Robust loss scale k, in colour units (images in [0, 1])."""
    robust_iterations: int = 5
    """Most robust solves on the sharp image, each with the scale taken afresh where it starts
    (they stop early once a solve no longer moves the pose, or once the scale has settled);
    each blurred level gets one. The robust cost is minimised directly (the residual scaled by
    sqrt(rho(e^2) / e^2), re-weighted at every iterate), which converges in fewer steps and
    closer than classic IRLS with weights fixed per solve."""
    robust_adaptive: float | None = None
    """Scale k_t = max(robust_scale, robust_adaptive * median_i |r_i|) from the residuals where a
    solve starts: mild far from the optimum (wide basin), robust_scale once aligned. 0 = fixed
    k; None = the loss's own default (:data:`ADAPTIVE_FACTORS`)."""
    rerenders: int = 1
    """R: render at the current pose and solve again, R times in all (paper: 1)."""
    pyramid_sigmas: tuple[float, ...] = (4.0,)
    """Gaussian blur sigmas (pixels) of the query pyramid levels solved coarse to fine before
    the sharp image, e.g. (8.0, 4.0); () = sharp image only. The rendered colours stay sharp."""
    photometric: bool = True
    """Estimate the query's affine colour (gain and bias per channel: exposure and white
    balance, :mod:`jaxloc.appearance`) with the pose, a 6 + 6 parameter least-squares problem
    (as direct-alignment odometry does), started from the gain and bias that match the means
    and standard deviations of the rendered and the observed colours. Without it a brighter
    or warmer query pulls the pose toward wherever its colours look most like the map's. The
    "photometric" solver (re-rendering Adam) ignores it."""
    photometric_prior: float = 1e-4
    """Weight per pixel of the prior ``|theta - theta_start|^2`` on the photometric
    parameters (log gain and bias, both in colour units): far below one pixel's data term, it
    only steadies parameters that a textureless view barely constrains."""
    min_valid_pixels: int = 32
    """Fall back to the PnP pose with fewer valid pixels than this (initial or final)."""
    min_valid_fraction: float = 0.3
    """... or when fewer than this fraction of the initially valid pixels stay in the image."""
    adam_lr: float = 1e-3
    adam_steps: int = 250
    """Adam settings of the "adam" and "photometric" ablations (the paper's)."""

    def adaptive_factor(self) -> float:
        """``robust_adaptive``, or the robust loss's default when it is None."""
        if self.robust_adaptive is None:
            return ADAPTIVE_FACTORS[self.robust_loss]
        return self.robust_adaptive

    def __post_init__(self):
        def bad(what):
            raise JaxlocError(f"RefineConfig: {what}")
        if self.solver not in SOLVERS:
            bad(f"solver {self.solver!r} is unknown; use one of {', '.join(SOLVERS)}")
        if self.robust_loss not in ROBUST_LOSSES:
            bad(f"robust_loss {self.robust_loss!r} is unknown; use one of {', '.join(ROBUST_LOSSES)}")
        if self.sampling not in SAMPLINGS:
            bad(f"sampling {self.sampling!r} is unknown; use one of {', '.join(SAMPLINGS)}")
        if self.num_pixels < 7:
            bad(f"num_pixels={self.num_pixels} is too small; use at least 7 (a few thousand is typical)")
        counts = (self.rerenders, self.max_steps, self.coarse_max_steps, self.robust_iterations,
                  self.adam_steps)
        if min(counts) < 1:
            bad("rerenders, max_steps, coarse_max_steps, robust_iterations and adam_steps "
                "must be >= 1")
        if self.photometric_prior < 0:
            bad(f"photometric_prior={self.photometric_prior} must be >= 0")
        if self.robust_scale <= 0:
            bad(f"robust_scale={self.robust_scale} must be > 0")
        if not isinstance(self.pyramid_sigmas, tuple):
            bad("pyramid_sigmas must be a tuple of floats, e.g. (4.0, 2.0)")


PRESETS: dict[str, RefineConfig] = {
    "default": RefineConfig(),
    # half the pixels, fewer robust rounds and steps: for sweeps where time matters more
    "fast": RefineConfig(num_pixels=2048, max_steps=8, robust_iterations=2),
    # twice the pixels and a second rendering at the refined pose: for the final figures
    "accurate": RefineConfig(num_pixels=8192, max_steps=15, rerenders=2),
    # the pose alone (6 parameters): the query's colours taken as the map's
    "pose-only": RefineConfig(photometric=False),
    # the paper's optimiser: Adam on the warping loss (one level, its L2-norm loss)
    "paper": RefineConfig(solver="adam"),
}
"""Named configurations (``python -m jaxloc.eval --refine-preset NAME``); ``default`` is
``RefineConfig()``."""


def get_preset(name: str) -> RefineConfig:
    """The named :data:`PRESETS` entry (one-line error naming the choices)."""
    if name not in PRESETS:
        raise JaxlocError(f"refine preset {name!r} is unknown; use one of {', '.join(PRESETS)}")
    return PRESETS[name]


__all__ = ["RefineConfig", "PRESETS", "get_preset", "SOLVERS", "ROBUST_LOSSES",
           "ADAPTIVE_FACTORS", "SAMPLINGS"]
