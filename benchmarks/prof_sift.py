"""Where SIFT's time goes: each piece of ``SiftExtractor.detect`` next to OpenCV's own
``detectAndCompute``, on TUM frames, calls interleaved so a changing load falls on all alike.

Prints wall and process-CPU medians (ms) per piece; CPU time is the steadier figure on a shared
machine, but with cv2 threads > 1 it counts OpenCV's idle workers spinning too
(``cv2.setNumThreads(1)`` first for a clean per-piece CPU split). ``python benchmarks/prof_sift.py [REPEATS] [OLD_SIFT_PY]``: with a path to an older
``sift.py`` (e.g. ``git show HEAD~1:jaxloc/features/sift.py > /tmp/sift_old.py``) its ``detect``
is timed beside the current one.
"""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from jaxloc.features.sift import SiftExtractor, dominant_orientations, root_sift, to_gray_uint8

TUM_RGB = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tum-fr1-rpy" / "rgb"


def _timed(out: dict, name: str, fn):
    t, c = time.perf_counter(), time.process_time()
    r = fn()
    out[name] = (time.perf_counter() - t, time.process_time() - c)
    return r


def pieces(ex: SiftExtractor, opencv, old, rgb: np.ndarray) -> dict:
    old_orient = sys.modules["sift_old"].dominant_orientations if old is not None else None
    T: dict = {}
    s = ex._sift
    gray = _timed(T, "gray", lambda: to_gray_uint8(rgb))
    kps = _timed(T, "detect (cv2)", lambda: s.detect(gray, None))
    uv = ex.detect(rgb, 1024).uv
    small = _timed(T, "pyrDown", lambda: cv2.pyrDown(gray))
    ang = _timed(T, "orientation", lambda: dominant_orientations(small, uv / 2, 3.0))
    if old is not None:
        _timed(T, "orientation (old)", lambda: old_orient(small, uv / 2, 3.0))
    kl = _timed(T, "cv2.KeyPoint list", lambda: [
        cv2.KeyPoint(float(u), float(v), 12.0, float(a), 0.0, ex.descriptor_octave)
        for (u, v), a in zip(uv.tolist(), ang.tolist())])
    _timed(T, "compute: pyramid only (1 kp)", lambda: s.compute(gray, kl[:1]))
    d = _timed(T, "compute", lambda: s.compute(gray, kl)[1])
    _timed(T, "root_sift", lambda: root_sift(d))
    _timed(T, "OPENCV detectAndCompute", lambda: opencv.detectAndCompute(gray, None))
    _timed(T, "OURS detect", lambda: ex.detect(rgb, 1024))
    if old is not None:
        _timed(T, "OURS_OLD detect", lambda: old.detect(rgb, 1024))
    T["(kps cv2 / kept)"] = (len(kps), len(uv))
    return T


def main(repeats: int, old_path: str | None) -> None:
    old = None
    if old_path:
        spec = importlib.util.spec_from_file_location("sift_old", old_path)
        mod = importlib.util.module_from_spec(spec)
        sys.modules["sift_old"] = mod
        spec.loader.exec_module(mod)
        old = mod.SiftExtractor()
    files = sorted(TUM_RGB.glob("*.png"))[::20][:5]
    rgbs = [cv2.cvtColor(cv2.imread(str(f)), cv2.COLOR_BGR2RGB).astype(np.float32) / 255
            for f in files]
    ex, opencv = SiftExtractor(), cv2.SIFT_create()
    acc: dict = {}
    for r in range(repeats + 1):
        for rgb in rgbs:
            T = pieces(ex, opencv, old, rgb)
            for k, v in T.items():
                if r:
                    acc.setdefault(k, []).append(v)
    for k, v in acc.items():
        v = np.array(v, float)
        print(f"{k:32s} wall {1e3 * np.median(v[:, 0]):8.2f}  cpu {1e3 * np.median(v[:, 1]):8.2f}"
              if not k.startswith("(") else f"{k:32s} {np.median(v, 0)}")
    ocv = np.array(acc["OPENCV detectAndCompute"])
    for name in ("OURS detect", "OURS_OLD detect"):
        if name in acc:
            o = np.array(acc[name])
            print(f"{name} / OpenCV: wall {np.median(o[:, 0] / ocv[:, 0]):.3f}  "
                  f"cpu {np.median(o[:, 1] / ocv[:, 1]):.3f}")
    print("cv2 threads", cv2.getNumThreads())


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 4, sys.argv[2] if len(sys.argv) > 2 else None)
