"""Shared CLI plumbing: one-line errors unless ``--debug``, and scene selection flags."""

from __future__ import annotations

import argparse
import math
import os
import sys
import traceback
from pathlib import Path
from typing import Callable, Sequence

from jaxloc.errors import JaxlocError


def _number(kind: type, lo: float | None, lo_open: bool, what: str,
            hi: float | None = None) -> Callable[[str], float]:
    """An argparse ``type`` that parses ``kind`` and rejects values below ``lo`` (or at it, when
    ``lo_open``) and above ``hi``."""

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}") from None
        if kind is float and not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"{text!r} is not {what}")
        if ((lo is not None and (value < lo or (lo_open and value == lo)))
                or (hi is not None and value > hi)):
            raise argparse.ArgumentTypeError(f"{text!r}: expected {what}")
        return value

    parse.__name__ = what  # argparse names the type in its messages
    return parse


positive_int = _number(int, 0, True, "a positive integer")
nonneg_int = _number(int, 0, False, "a non-negative integer")
positive_float = _number(float, 0.0, True, "a positive number")
nonneg_float = _number(float, 0.0, False, "a non-negative number")
finite_float = _number(float, None, False, "a finite number")
unit_float = _number(float, 0.0, False, "a number in [0, 1]", hi=1.0)
above_one_float = _number(float, 1.0, True, "a number > 1")


def add_scene_args(parser: argparse.ArgumentParser, default_dataset: str = "synthetic") -> None:
    """``--dataset``, ``--data-dir D``, ``--scene S``, frame selection and ``--debug``, the same
    in every CLI."""
    from jaxloc.data import DATASETS

    parser.add_argument("--dataset", choices=sorted(DATASETS), default=default_dataset,
                        help="dataset layout of --data-dir (default: %(default)s)")
    parser.add_argument("--data-dir", default=None,
                        help="dataset root, or a scene folder itself (then --scene may be omitted)")
    parser.add_argument("--scene", default=None, help="scene folder inside --data-dir")
    parser.add_argument("--depth-dir", default=None,
                        help="Cambridge only: folder of per-image depth maps (see README)")
    parser.add_argument("--ref-step", type=positive_int, default=None,
                        help="use every n-th reference frame (dataset default if omitted)")
    parser.add_argument("--query-step", type=positive_int, default=None,
                        help="use every n-th query frame (dataset default if omitted)")
    parser.add_argument("--split", default=None,
                        help="tum only: which frames map and which are queries: 'alternate' "
                             "(default: even frames map, odd ones are queries), 'half' (first "
                             "half maps), or a file naming the query frames")
    parser.add_argument("--seed", type=nonneg_int, default=0, help="synthetic only: scene seed")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")


def scene_from_args(args: argparse.Namespace):
    """Load the :class:`~jaxloc.data.types.Scene` selected by :func:`add_scene_args` flags."""
    from jaxloc.data import load_scene, selection_summary

    scene = load_scene(args.dataset, data_dir=args.data_dir, scene=args.scene,
                       ref_step=args.ref_step, query_step=args.query_step,
                       depth_dir=args.depth_dir, seed=args.seed, split=args.split)
    print(selection_summary(scene))
    return scene


def enable_compile_cache() -> Path | None:
    """Keep the programs XLA compiles for more than a second in ``<cache root>/xla``
    (:func:`jaxloc.data.cache_root`), so that a later run of a CLI on the same sizes reads
    them instead of compiling them again (the refinement's program alone takes seconds on a
    CPU). ``JAX_COMPILATION_CACHE_DIR`` chooses another folder and an empty value turns the
    cache off; either way JAX's own setting is left as it is. Nothing is evicted (a bound
    needs the ``filelock`` package): deleting the folder is safe. Returns the folder, or
    None."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return None
    import jax

    from jaxloc.data import cache_root

    folder = cache_root() / "xla"
    jax.config.update("jax_compilation_cache_dir", str(folder))
    return folder


def main_guard(main: Callable[[Sequence[str] | None], int]) -> Callable[[Sequence[str] | None], int]:
    """Wrap a CLI ``main(argv)`` so a :class:`JaxlocError` prints one line and exits 2; the
    compiled-program cache is on for the run (:func:`enable_compile_cache`)."""

    def wrapped(argv: Sequence[str] | None = None) -> int:
        args = list(sys.argv[1:] if argv is None else argv)
        enable_compile_cache()
        try:
            return main(args)
        except JaxlocError as e:
            if "--debug" in args:
                traceback.print_exc()
            print(f"error: {e}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("interrupted: partial results are kept; rerun the same command to resume",
                  file=sys.stderr)
            return 130

    return wrapped
