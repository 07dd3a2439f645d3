"""Scene-agnostic local features: the :class:`Extractor` interface and its registry.

``EXTRACTORS`` maps a name to a factory ``(weights: str | None) -> Extractor``:

* ``"sift"``: OpenCV SIFT + RootSIFT (:mod:`jaxloc.features.sift`), the default; no weights.
* ``"r2d2"``: a flax port of R2D2 (:mod:`jaxloc.features.r2d2`); needs ``weights=`` a user-supplied
  original ``.pt`` checkpoint or an ``.npz`` of its state dict.
"""

from __future__ import annotations

from typing import Callable

from jaxloc.errors import JaxlocError
from jaxloc.features.base import Extractor, Keypoints


def _sift(weights: str | None = None) -> Extractor:
    from jaxloc.features.sift import SiftExtractor

    return SiftExtractor()


def _r2d2(weights: str | None = None) -> Extractor:
    if weights is None:
        raise JaxlocError("r2d2: no weights given; pass --weights PATH to an original R2D2 "
                          "checkpoint (e.g. r2d2_WASF_N8_big.pt) or an .npz of its state dict "
                          "(jaxloc ships no weights)")
    from jaxloc.features.r2d2 import R2D2Extractor

    return R2D2Extractor.from_checkpoint(weights)


EXTRACTORS: dict[str, Callable[..., Extractor]] = {"sift": _sift, "r2d2": _r2d2}


def get_extractor(name: str, weights: str | None = None) -> Extractor:
    """The extractor ``name`` (a key of :data:`EXTRACTORS`), loading ``weights`` if it needs any."""
    if name not in EXTRACTORS:
        raise JaxlocError(f"unknown feature extractor {name!r}; choose one of {sorted(EXTRACTORS)}")
    return EXTRACTORS[name](weights)


__all__ = ["EXTRACTORS", "Extractor", "Keypoints", "get_extractor"]
