"""jaxloc: PNeRFLoc-style visual localisation in JAX (re-exports only)."""

from jaxloc.errors import JaxlocError
from jaxloc.geometry import Camera, pose_error, se3_exp, se3_log

__all__ = ["JaxlocError", "Camera", "pose_error", "se3_exp", "se3_log"]
