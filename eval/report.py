"""Reports of pose errors: JSON summary, per-query CSV and markdown tables in the paper's format.

Files are written atomically (``gsff_plugin.adapters.atomic``).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterable, Mapping
from pathlib import Path

from gsff_plugin.adapters.atomic import atomic_path, atomic_write_text

from gsff_plugin.config import BuildConfig
from gsff_plugin.features import DEFAULT_EXTRACTOR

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


METHOD_LABELS = {"split": "SplitGS-Loc", "plug": "PlugGS-Loc"}


def method_label(config: BuildConfig) -> str:
    """The paper's name of a build's method, with its extractor when that is not the default one:
    ``split`` -> SplitGS-Loc, ``plug`` with aliked-t16 -> PlugGS-Loc (aliked-t16)."""
    label = METHOD_LABELS[config.method]
    extractor = config.register.extractor
    return label if extractor == DEFAULT_EXTRACTOR else f"{label} ({extractor})"


def format_duration(seconds: float) -> str:
    """``"42 s"`` below two minutes, ``"6.5 min"`` below two hours, else ``"15.0 h"``."""
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _row(cells: Iterable[str]) -> str:
    """One markdown table row of ``cells``."""
    return "| " + " | ".join(cells) + " |"


def benchmark_tables(title: str, label: str, scenes: Mapping[str, Mapping], average: Mapping) -> str:
    """Markdown: the paper's table row (mapping time and size as means per scene, median cm/deg per scene, average),
    ``scenes_table`` (counts, medians, recall), then per scene the map and what its inputs came from."""
    header = ["", "Mapping time", "Size (MB)", *scenes, "Average (cm/°)"]
    paper = [
        _row(header),
        "|" + "---|" * len(header),
        _row([label, format_duration(average["mapping_seconds"]), f"{average['map_mb']:.1f}",
              *(format_median(record) for record in scenes.values()), format_median(average)]),
    ]
    details = [
        _row(["scene", "training views", "map points", "size (MB)", "mapping (s)", "training poses",
              "query intrinsics", "ground truth"]),
        "|" + "---|" * 8,
        *(
            _row([scene, str(record["num_train"]), str(record["num_points"]), f"{record['map_mb']:.2f}",
                  f"{record['mapping_seconds']:.1f}", record["sources"].get("training_poses", ""),
                  record["sources"].get("query_intrinsics", ""), record["sources"].get("ground_truth", "")])
            for scene, record in scenes.items()
        ),
    ]
    note = (
        "Mapping time: the map build alone, mean per scene (the paper adds the RGB 3DGS training, about 6 min). "
        "Size: what localization loads (xyz float64 + float16 descriptors), mean per scene. Medians in cm/°; a query "
        "not localized counts as infinitely wrong."
    )
    return "\n".join([f"## {title}: {label}", "", *paper, "", note, "", scenes_table(scenes, average), "",
                      *details]) + "\n"
