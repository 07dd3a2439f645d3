"""Per-image appearance on a real recording (issue 17): held-out PSNR of maps trained on the
TUM fr1/rpy references with and without the per-reference-image affine colour
(``TrainConfig.appearance``), a short run of the cpu preset each.

Two PSNRs per map on the held-out references: as rendered (the held-out frame's own exposure is
unknown to the map), and after fitting that frame's affine colour (gain and bias per channel,
least squares) to the rendering, which measures the map's colour up to exposure.

    python experiments/tum_appearance.py [--data-dir ../shared/data/tum-fr1-rpy] [--steps 300]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import add_out_argument, out_root, write_result  # noqa: E402


def affine_fit_psnr(nmap, frames, n_pixels: int, seed: int = 0) -> float:
    """PSNR (dB) over ``n_pixels`` random pixels of each frame after the per-frame,
    per-channel least-squares affine fit of the rendering to the frame."""
    import numpy as np

    from jaxloc.render import render_pixels_chunked

    rng = np.random.default_rng(seed + 1)
    se, n = 0.0, 0
    for f in frames:
        rgb = f.rgb()
        H, W = rgb.shape[:2]
        flat = rng.choice(H * W, min(n_pixels, H * W), replace=False)
        uv = np.stack([flat % W, flat // W], -1).astype(np.float32)
        pred, _ = render_pixels_chunked(nmap, f.camera, np.asarray(f.T_world_cam, np.float32), uv)
        gt = rgb.reshape(-1, 3)[flat]
        for c in range(3):
            A = np.stack([pred[:, c], np.ones(len(pred))], -1)
            coef, *_ = np.linalg.lstsq(A, gt[:, c], rcond=None)
            se += float(np.sum((A @ coef - gt[:, c]) ** 2))
        n += gt.size
    return -10 * math.log10(max(se / max(n, 1), 1e-12))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", type=Path,
                   default=Path(__file__).resolve().parents[2] / "shared/data/tum-fr1-rpy")
    p.add_argument("--steps", type=int, default=300)
    add_out_argument(p, "runs/experiments/tum_appearance")
    args = p.parse_args(argv)
    out = out_root(args, "runs/experiments/tum_appearance")

    from jaxloc.configs import get_preset
    from jaxloc.data import load_scene
    from jaxloc.features import get_extractor
    from jaxloc.train import TRAIN_JSON, load_references, train_map

    import json

    scene = load_scene("tum", data_dir=args.data_dir)
    ex = get_extractor("sift")
    rows = ["| per-image appearance | held-out PSNR (dB) | held-out PSNR, frame affine fitted (dB) "
            "| depth error (cm) | training s |", "|---|---|---|---|---|"]
    for on in (False, True):
        cfg = dataclasses.replace(get_preset("cpu"), steps=args.steps, appearance=on)
        run = out / ("appearance" if on else "plain")
        nmap = train_map(scene, cfg, run, ex, progress=False)
        facts = json.loads((run / TRAIN_JSON).read_text())
        fitted = affine_fit_psnr(nmap, load_references(scene, cfg).holdout, cfg.holdout_pixels)
        rows.append(f"| {'on' if on else 'off'} | {facts['psnr_holdout']:.2f} | {fitted:.2f} | "
                    f"{facts['depth_abs_err_holdout_median'] * 100:.2f} | "
                    f"{facts['seconds_steps']:.0f} |")
        print(rows[-1], flush=True)
    write_result("tum_appearance", f"TUM fr1/rpy: per-image appearance ({args.steps} steps)",
                 "\n".join(rows))


if __name__ == "__main__":
    main()
