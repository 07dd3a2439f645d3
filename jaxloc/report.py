"""Localisation metrics and human-readable outputs: results.json fields, poses.txt, markdown, plots.

Errors follow the paper: translation = distance between camera centres (m); rotation =
``arccos((trace(R_gt^T R) - 1) / 2)`` in degrees (:func:`jaxloc.geometry.rotation_error_deg`).
A query without a pose (failed) counts as an infinite error: it lowers recalls and is
included in medians, as hloc and the paper's tables do.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from jaxloc.geometry import rotation_to_quaternion

RECALL_THRESHOLDS = ((0.02, 2.0), (0.05, 5.0), (0.10, 10.0))  # (metres, degrees)
MAX_LISTED_WARNINGS = 10  # summary.md lists the warnings of this many queries, results.json all


def _finite_or_inf(values: Iterable[float | None]) -> np.ndarray:
    return np.array([np.inf if v is None or not math.isfinite(v) else float(v) for v in values],
                    dtype=np.float64)


def recall(t_err_m: Sequence[float | None], r_err_deg: Sequence[float | None], t_m: float, r_deg: float) -> float:
    """Fraction of queries with both errors within (t_m, r_deg); failures count as misses."""
    t, r = _finite_or_inf(t_err_m), _finite_or_inf(r_err_deg)
    if t.size == 0:
        return 0.0
    return float(np.mean((t <= t_m) & (r <= r_deg)))


def median(values: Sequence[float | None]) -> float | None:
    """Median with failures as +inf; ``None`` (JSON null) when it is infinite or empty."""
    v = _finite_or_inf(values)
    if v.size == 0:
        return None
    m = float(np.median(v))
    return m if math.isfinite(m) else None


def _warned(query: dict) -> bool:
    """A query that has a pose and a warning about it."""
    return query.get("t_err_m") is not None and bool(query.get("warnings"))


def summarise(queries: list[dict]) -> dict:
    """The aggregate keys of ``results.json`` from the per-query records.

    Each record has ``t_err_m``, ``r_err_deg``, ``pnp_t_err_m``, ``pnp_r_err_deg`` (``None``
    when that stage gave no pose), ``status`` and optionally ``warnings`` (why its pose may
    be wrong); ``num_warned`` counts the queries with a pose and a warning.
    """
    t = [q["t_err_m"] for q in queries]
    r = [q["r_err_deg"] for q in queries]
    pt = [q["pnp_t_err_m"] for q in queries]
    pr = [q["pnp_r_err_deg"] for q in queries]
    out = {
        "median_t_m": median(t),
        "median_r_deg": median(r),
    }
    for tm, rd in RECALL_THRESHOLDS:
        out[f"recall_{round(tm * 100)}cm_{round(rd)}deg"] = recall(t, r, tm, rd)
    out.update({
        "pnp_median_t_m": median(pt),
        "pnp_median_r_deg": median(pr),
        "pnp_recall_5cm_5deg": recall(pt, pr, 0.05, 5.0),
        "num_queries": len(queries),
        "num_failed": sum(1 for q in queries if q["t_err_m"] is None),
        "num_warned": sum(1 for q in queries if _warned(q)),
    })
    return out


def write_poses(path: Path, records: list[tuple[str, np.ndarray]]) -> None:
    """hloc/ACE ``poses.txt``: ``name qw qx qy qz tx ty tz`` of T_cam_world (world-to-camera)."""
    lines = []
    for name, T_world_cam in records:
        T = np.asarray(T_world_cam, dtype=np.float64)
        R_cw = T[:3, :3].T
        t_cw = -R_cw @ T[:3, 3]
        q = np.asarray(rotation_to_quaternion(R_cw))
        lines.append(f"{name} " + " ".join(f"{x:.9g}" for x in (*q, *t_cw)))
    path.write_text("\n".join(lines) + ("\n" if lines else ""))


def _fmt(v, scale=1.0, unit="", digits=2):
    return "fail" if v is None else f"{v * scale:.{digits}f}{unit}"


def markdown_table(results: dict, title: str) -> str:
    """A short markdown summary of ``results.json`` (printed by the CLI and written to disk)."""
    st = results.get("s_per_query_stages", {})
    rows = [
        f"### {title}",
        "",
        "| stage | median t | median R | recall 2cm/2° | recall 5cm/5° | recall 10cm/10° |",
        "|---|---|---|---|---|---|",
        f"| PnP only | {_fmt(results['pnp_median_t_m'], 100, ' cm')} | {_fmt(results['pnp_median_r_deg'], 1, '°', 3)} "
        f"| - | {results['pnp_recall_5cm_5deg'] * 100:.1f} % | - |",
        f"| refined | {_fmt(results['median_t_m'], 100, ' cm')} | {_fmt(results['median_r_deg'], 1, '°', 3)} "
        f"| {results['recall_2cm_2deg'] * 100:.1f} % | {results['recall_5cm_5deg'] * 100:.1f} % "
        f"| {results['recall_10cm_10deg'] * 100:.1f} % |",
        "",
        f"{results['num_queries']} queries, {results['num_failed']} failed, "
        f"{results.get('num_warned', 0)} with warnings; "
        f"{results.get('s_per_query', float('nan')):.3f} s per query after compilation"
        + (" (" + ", ".join(f"{k} {v:.3f}" for k, v in st.items()) + ")" if st else ""),
    ]
    warned = [q for q in results.get("queries", ()) if _warned(q)]
    if warned:
        rows += ["", "Warnings:"]
        rows += [f"- {q['name']}: " + "; ".join(q["warnings"])
                 for q in warned[:MAX_LISTED_WARNINGS]]
        if len(warned) > MAX_LISTED_WARNINGS:
            rows.append(f"- ... and {len(warned) - MAX_LISTED_WARNINGS} more (results.json)")
    return "\n".join(rows) + "\n"


def plot_error_cdf(queries: list[dict], path: Path) -> None:
    """Cumulative distribution of translation and rotation errors, PnP-only vs refined."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, keys, scale, label, xmax in (
        (axes[0], ("pnp_t_err_m", "t_err_m"), 100.0, "translation error (cm)", 10.0),
        (axes[1], ("pnp_r_err_deg", "r_err_deg"), 1.0, "rotation error (deg)", 5.0),
    ):
        for key, name, style in ((keys[0], "PnP only", "--"), (keys[1], "refined", "-")):
            v = np.sort(_finite_or_inf(q[key] for q in queries) * scale)
            y = np.arange(1, v.size + 1) / max(v.size, 1)
            ax.step(np.minimum(v, xmax * 10), y, style, where="post", label=name)
        ax.set_xlim(0, xmax)
        ax.set_ylim(0, 1)
        ax.set_xlabel(label)
        ax.set_ylabel("fraction of queries")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_strips(strips: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], path: Path) -> None:
    """Rows of query | rendering at the PnP pose | rendering at the refined pose."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not strips:
        return
    fig, axes = plt.subplots(len(strips), 3, figsize=(10, 2.1 * len(strips) + 0.4), squeeze=False)
    for row, (name, query, at_pnp, at_refined) in zip(axes, strips):
        for ax, img, title in zip(row, (query, at_pnp, at_refined),
                                  (f"query {name}", "rendered at PnP pose", "rendered at refined pose")):
            ax.imshow(np.clip(img, 0, 1))
            ax.set_title(title, fontsize=8)
            ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
