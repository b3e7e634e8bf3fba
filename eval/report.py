"""Reports of pose errors: JSON summary, per-query CSV and markdown tables in the paper's format.

Files are written atomically (``gsff_plugin.adapters.atomic``).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping
from pathlib import Path

from gsff_plugin.adapters.atomic import atomic_path, atomic_write_text

from .metrics import PoseErrors

CSV_COLUMNS = ("scene", "name", "status", "t_err_m", "r_err_deg")
"""Per-query CSV: status is ``localized``, ``missing`` (no estimate: inf m, 180 deg) or ``unmatched``
(an estimated name without ground truth: no errors)."""


def _finite_or_none(value):
    """JSON has no inf/NaN: such floats become null, recursively through dicts and lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {key: _finite_or_none(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [_finite_or_none(item) for item in value]
    return value


def write_json(report: Mapping, path: str | Path) -> None:
    """``report`` (from ``metrics.summarize`` or a dict of them) as indented JSON; inf becomes null."""
    atomic_write_text(path, json.dumps(_finite_or_none(dict(report)), indent=2, allow_nan=False) + "\n")


def write_csv(errors_by_scene: Mapping[str, PoseErrors], path: str | Path) -> None:
    """One row per ground-truth query and per unmatched estimate of every scene (``CSV_COLUMNS``)."""
    with atomic_path(path) as temporary, open(temporary, "w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(CSV_COLUMNS)
        for scene, errors in errors_by_scene.items():
            for name, localized, t_err, r_err in zip(
                errors.names, errors.localized, errors.t_err, errors.r_err, strict=True
            ):
                writer.writerow(
                    [
                        scene,
                        name,
                        "localized" if localized else "missing",
                        repr(float(t_err)),
                        repr(float(r_err)),
                    ]
                )
            writer.writerows([scene, name, "unmatched", "", ""] for name in errors.unmatched)


def format_median(summary: Mapping) -> str:
    """``"11.7/0.08"``: median translation error in cm (1 decimal) / rotation error in deg (2 decimals)."""
    return f"{summary['median_t_cm']:.1f}/{summary['median_r_deg']:.2f}"


def paper_row(summaries: Mapping[str, Mapping], average: Mapping, label: str = "method") -> str:
    """Markdown table with one row as in the paper's tables: median cm/deg per scene, then their average."""
    header = ["", *summaries, "Average (cm/°)"]
    row = [label, *(format_median(summary) for summary in summaries.values()), format_median(average)]
    return "\n".join(
        ["| " + " | ".join(header) + " |", "|" + "---|" * len(header), "| " + " | ".join(row) + " |"]
    )


def scenes_table(summaries: Mapping[str, Mapping], average: Mapping | None = None) -> str:
    """Markdown table, a row per scene (and the ``average`` row if given): counts, median cm/deg, recall %."""
    keys = list((average or next(iter(summaries.values())))["recall"])
    header = ["scene", "queries", "localized", "unmatched", "median (cm/°)", *keys]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for scene, summary in summaries.items():
        cells = [
            scene,
            str(summary["num_queries"]),
            str(summary["num_localized"]),
            str(summary["num_unmatched"]),
            format_median(summary),
            *(f"{100 * summary['recall'][key]:.1f}" for key in keys),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if average is not None:
        cells = [
            "**Average**",
            "",
            "",
            "",
            format_median(average),
            *(f"{100 * average['recall'][key]:.1f}" for key in keys),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
