"""What every experiment script needs: a trained map per scene (cached), and a results file
that records the command and the machine that produced it."""

from __future__ import annotations

import platform
import shlex
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
_LOAD_AT_START = None
_OUT = None
_REV_AT_START = None


def code_revision() -> str:
    """``git describe`` of the checkout, with "+ uncommitted changes" when jaxloc/ differs from it."""
    import subprocess

    root = Path(__file__).resolve().parent.parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "jaxloc"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + (" + uncommitted changes in jaxloc/" if dirty else "")


# Modules whose code cannot change a table's figures (presentation, CLI plumbing, file helpers).
_DIGEST_EXCLUDE = ("cli.py", "config_cli.py", "io.py", "errors.py", "report.py", "viewer.py",
                   "__main__.py")
DIGEST_MARK = "code digest:"


def _strip_docstrings(tree):
    """``tree`` without docstrings (module, class, function and attribute docstrings: every
    statement that is a bare string) and type annotations: neither computes a figure."""
    import ast

    for node in ast.walk(tree):
        if isinstance(node, ast.arg):
            node.annotation = None
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            node.returns = None
        elif isinstance(node, ast.AnnAssign):
            node.annotation = ast.Constant(None)
        for field in ("body", "orelse", "finalbody"):
            body = getattr(node, field, None)
            if isinstance(body, list) and body:
                kept = [st for st in body if not (isinstance(st, ast.Expr)
                                                  and isinstance(st.value, ast.Constant)
                                                  and isinstance(st.value.value, str))]
                setattr(node, field, kept or [ast.Pass()])
    return tree


def code_digest() -> str:
    """sha256 (first 16 hex digits) of the code that computes the tables: every module of
    ``jaxloc/`` (except presentation and CLI plumbing) as its syntax tree without docstrings
    and type annotations, so comments, docstrings, annotations and formatting do not change
    it, any other change to the code does.

    Each results file records it; ``tests/test_experiments.py`` fails when a table was made
    by other code than the checkout's, i.e. when it must be rerun.
    """
    import ast
    import hashlib

    root = Path(__file__).resolve().parent.parent / "jaxloc"
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        if path.name in _DIGEST_EXCLUDE:
            continue
        tree = _strip_docstrings(ast.parse(path.read_text(), filename=str(path)))
        h.update(path.relative_to(root).as_posix().encode())
        h.update(ast.dump(tree, annotate_fields=False).encode())
    return h.hexdigest()[:16]


def add_out_argument(parser, base: str) -> None:
    """``--out``: where the per-query records go. Left out, every run gets a fresh folder under
    ``base``: ``evaluate`` resumes a folder's records when scene, map and configs match, but
    it cannot tell which code version made them, so a fixed default folder would republish
    results of older code."""
    global _LOAD_AT_START, _REV_AT_START
    _LOAD_AT_START = load_average()
    _REV_AT_START = code_revision()
    parser.add_argument("--out", default=None,
                        help=f"output folder; an existing one is resumed (default: a fresh {base}/<UTC time>)")


def out_root(args, base: str) -> Path:
    global _OUT
    if args.out is None:
        args.out = f"{base}/{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"
    _OUT = args.out
    return Path(args.out)


def load_average() -> str:
    import os

    try:
        return ", ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def machine() -> str:
    import os

    import jax

    cpu = platform.processor()
    try:
        cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return f"{cpu}, {os.cpu_count()} cores, jax {jax.__version__} ({jax.default_backend()})"


def scene_and_map(dataset: str = "synthetic", seed: int = 0, data_dir=None, scene=None,
                  preset: str = "cpu", features: str = "sift", weights=None, **scene_options):
    """(scene, extractor, map, run folder): the map is trained once into the cache and reused."""
    from jaxloc.data import load_scene
    from jaxloc.eval import cached_map
    from jaxloc.features import get_extractor

    sc = load_scene(dataset, data_dir=data_dir, scene=scene, seed=seed, **scene_options)
    ex = get_extractor(features, weights)
    nmap, run = cached_map(dataset, sc, ex, seed, features, preset)
    return sc, ex, nmap, run


def write_result(name: str, title: str, table: str, notes: str = "") -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.md"
    cmd = "python " + " ".join(shlex.quote(a) for a in sys.argv)
    load = f"load average (1, 5, 15 min) {_LOAD_AT_START} at the start, {load_average()} at the end"
    path.write_text(f"# {title}\n\n{table}\n{notes}\n\nProduced by `{cmd}` on {machine()}, "
                    f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, code at {_REV_AT_START} "
                    f"(start of the run; {code_revision()} at the end).\n\n"
                    f"The machine was shared with other jobs while this ran ({load}); "
                    f"the s / query columns are wall-clock under that load.\n"
                    + (f"Per-query records: `{_OUT}`.\n" if _OUT else "")
                    + f"\n{DIGEST_MARK} `{code_digest()}` (checked by tests/test_experiments.py: "
                    f"rerun the command above when it fails)\n")
    print(path.read_text())
    return path


def fmt_cm(v) -> str:
    return "fail" if v is None else f"{v * 100:.2f}"


def fmt_deg(v) -> str:
    return "fail" if v is None else f"{v:.3f}"
