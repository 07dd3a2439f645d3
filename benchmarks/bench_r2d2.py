"""R2D2's network on one 640x480 image, single scale (PNeRFLoc's query setting), on the CPU.

Two paths on the same image, calls alternating so that a load that comes and goes on a shared
machine falls on both alike:

* ``new``: the default, :func:`jaxloc.features.r2d2._forward` (each BatchNorm folded into its
  conv, NHWC, plus the keypoint NMS mask);
* ``old``: :func:`jaxloc.features.r2d2.unfolded_forward`, conv then BN as separate ops, the
  previous implementation's op order.

Keys (model ``r2d2_WASF_N8_big``, the one PNeRFLoc uses): ``r2d2_s_per_image`` (new, median
wall seconds after compilation), ``r2d2_cpu_s_per_image`` (its process CPU seconds, less
inflated by other users of a shared machine), ``r2d2_compile_s`` (apart),
``r2d2_old_s_per_image`` and ``r2d2_old_cpu_s_per_image``, ``r2d2_old_vs_new`` (old / new wall),
``r2d2_gflop_per_image`` (2 x the multiply-adds of the convs) and ``r2d2_gflop_per_s`` (what the
new path sustains). Full mode adds the same for
``r2d2_WASF_N16`` (``r2d2_n16_*``). Without ``../shared/r2d2`` (the weights are not part of
jaxloc) the benchmark reports ``r2d2_skipped`` with the reason and times nothing.

Usage: ``python -m benchmarks.bench_r2d2 [--quick]`` prints the JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxloc.features import r2d2

WEIGHTS_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "r2d2" / "weights"
HEIGHT, WIDTH = 480, 640


def conv_gflop(mchan: int, height: int = HEIGHT, width: int = WIDTH) -> float:
    """2 x sum over conv layers of k^2 c_in c_out, per pixel, times the pixels (heads excluded)."""
    macs, cin = 0, 3
    for _, mult, k, _, _, _ in r2d2._LAYERS:
        cout = 128 if mult is None else mult * mchan
        macs += k * k * cin * cout
        cin = cout
    return 2.0 * macs * height * width / 1e9


def _image(seed: int = 0) -> np.ndarray:
    """A smooth random 640x480 RGB image (the network's cost does not depend on the content)."""
    import cv2

    rng = np.random.default_rng(seed)
    small = rng.uniform(0, 1, size=(HEIGHT // 8, WIDTH // 8, 3)).astype(np.float32)
    return cv2.resize(small, (WIDTH, HEIGHT), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _time_alternating(fns: dict, repeats: int) -> dict[str, tuple[float, float]]:
    """{name: (median wall s, median process CPU s)}, the calls alternating between fns."""
    wall: dict[str, list[float]] = {k: [] for k in fns}
    cpu: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn())
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    return {k: (statistics.median(wall[k]), statistics.median(cpu[k])) for k in fns}


def bench_model(model: str, repeats: int, with_old: bool = True) -> dict:
    sd, _ = r2d2.load_state_dict(WEIGHTS_DIR / f"r2d2_WASF_{model}.npz")
    variables, mchan = r2d2.variables_from_state_dict(sd, model)
    x = jnp.asarray(r2d2.normalise_rgb(_image()))
    new = jax.jit(lambda v, x: r2d2._forward(v, x, mchan, 0.7, 0.7))
    t0 = time.perf_counter()
    new_c = new.lower(variables, x).compile()
    compile_s = time.perf_counter() - t0
    fns = {"new": lambda: new_c(variables, x)}
    if with_old:
        old = jax.jit(r2d2.unfolded_forward)
        old_c = old.lower(sd, x).compile()
        fns["old"] = lambda: old_c(sd, x)
    for fn in fns.values():  # warm-up
        jax.block_until_ready(fn())
    t = _time_alternating(fns, repeats)
    gflop = conv_gflop(mchan)
    out = {"s_per_image": t["new"][0], "cpu_s_per_image": t["new"][1], "compile_s": compile_s,
           "gflop_per_image": gflop, "gflop_per_s": gflop / t["new"][0]}
    if with_old:
        out.update(old_s_per_image=t["old"][0], old_cpu_s_per_image=t["old"][1],
                   old_vs_new=t["old"][0] / t["new"][0])
    return out


def run(quick: bool = False) -> dict:
    if not (WEIGHTS_DIR / "r2d2_WASF_N8_big.npz").is_file():
        return {"r2d2_skipped": f"R2D2 weights not found in {WEIGHTS_DIR} (research licence: "
                                "not shipped with jaxloc); put them there to run this benchmark"}
    res = {f"r2d2_{k}": v for k, v in bench_model("N8_big", 1 if quick else 3).items()}
    if not quick:
        res.update({f"r2d2_n16_{k}": v for k, v in bench_model("N16", 3, with_old=False).items()})
    res["r2d2_image"] = f"{WIDTH}x{HEIGHT}"
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bench_r2d2", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="one timed call per path, N8_big only")
    args = p.parse_args(argv)
    print(json.dumps(run(quick=args.quick), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
