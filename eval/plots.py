"""PNG plots of localization results (matplotlib, Agg backend): trajectory from above, cumulative errors.

The trajectory view projects camera centres onto the two principal axes of the ground-truth centres (the
ground plane of a walked or driven trajectory) and colours each query as the paper's GreatCourt figure does:
green within (25 cm, 2 deg), yellow within (50 cm, 5 deg), red otherwise (strict bounds, as recall).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from gsff_plugin.adapters.atomic import atomic_path  # noqa: E402

from .metrics import PoseErrors, camera_centers  # noqa: E402

ERROR_BANDS = (("green", 0.25, 2.0), ("yellow", 0.5, 5.0))
"""(colour, translation bound in metres, rotation bound in degrees), tested in order; red beyond the last."""


def error_colors(t_err_m: np.ndarray, r_err_deg: np.ndarray) -> np.ndarray:
    """(N,) colour names ``"green"``/``"yellow"``/``"red"`` for errors in metres and degrees."""
    t_err_m, r_err_deg = np.asarray(t_err_m, dtype=np.float64), np.asarray(r_err_deg, dtype=np.float64)
    colors = np.full(t_err_m.shape, "red", dtype=object)
    for color, t_bound, r_bound in reversed(ERROR_BANDS):
        colors[(t_err_m < t_bound) & (r_err_deg < r_bound)] = color
    return colors


def principal_axes(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean (3,) and the two principal directions (2,3) of (N,3) points (largest spread first)."""
    mean = points.mean(axis=0)
    _, _, directions = np.linalg.svd(points - mean)  # full (3,3): two axes even for one or two points
    return mean, directions[:2]


def plot_trajectory(
    gt: Mapping[str, np.ndarray],
    estimates: Mapping[str, np.ndarray],
    errors: PoseErrors,
    path: str | Path,
    title: str = "",
) -> None:
    """Camera centres seen from above: ground truth in grey, estimates coloured by ``error_colors``.

    Queries without an estimate are drawn as red crosses at their ground-truth position. The view spans the
    ground-truth centres (with a margin); estimates farther away lie outside it but are counted in the legend.
    """
    gt_centers = camera_centers(np.stack([gt[name] for name in errors.names]))
    mean, axes = principal_axes(gt_centers)
    gt_2d = (gt_centers - mean) @ axes.T
    colors = error_colors(errors.t_err, errors.r_err)
    found = [name for name in errors.names if name in estimates]
    est_2d = np.zeros((0, 2))
    if found:
        est_2d = (camera_centers(np.stack([estimates[name] for name in found])) - mean) @ axes.T

    figure, ax = plt.subplots(figsize=(7, 6))
    ax.scatter(gt_2d[:, 0], gt_2d[:, 1], s=4, c="0.75", label=f"ground truth ({len(gt_2d)})", zorder=1)
    found_colors = colors[errors.localized]
    labels = {"green": "< 25 cm, 2°", "yellow": "< 50 cm, 5°", "red": "worse"}
    for color, label in labels.items():
        selected = found_colors == color
        ax.scatter(
            est_2d[selected, 0],
            est_2d[selected, 1],
            s=10,
            c=color,
            edgecolors="none",
            zorder=2,
            label=f"{label} ({int(selected.sum())})",
        )
    missing = ~errors.localized
    if missing.any():
        ax.scatter(
            gt_2d[missing, 0],
            gt_2d[missing, 1],
            s=18,
            c="red",
            marker="x",
            zorder=3,
            label=f"not localized ({int(missing.sum())})",
        )
    low, high = gt_2d.min(axis=0), gt_2d.max(axis=0)
    margin = 0.1 * max(float((high - low).max()), 1e-6)
    ax.set_xlim(low[0] - margin, high[0] + margin)
    ax.set_ylim(low[1] - margin, high[1] + margin)
    ax.set_aspect("equal")
    ax.set_xlabel("first principal axis of GT centres (m)")
    ax.set_ylabel("second principal axis (m)")
    ax.set_title(title or "localized query poses")
    ax.legend(loc="best", fontsize=8)
    _save(figure, path)


def plot_cumulative(errors_by_scene: Mapping[str, PoseErrors], path: str | Path) -> None:
    """Cumulative error curves: fraction of ground-truth queries below an error (translation cm, rotation °).

    Log-scaled error axes; queries not localized never count, so a curve tops out at the localized fraction.
    """
    figure, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(11, 4.5))
    for scene, errors in errors_by_scene.items():
        for ax, values in ((ax_t, errors.t_err * 100), (ax_r, errors.r_err)):
            finite = np.sort(values[errors.localized])
            fractions = np.arange(1, len(finite) + 1) / len(values)
            ax.step(np.maximum(finite, 1e-3), fractions, where="post", label=scene)
    for ax, unit in ((ax_t, "translation error (cm)"), (ax_r, "rotation error (°)")):
        ax.set_xscale("log")
        ax.set_xlabel(unit)
        ax.set_ylabel("fraction of queries")
        ax.set_ylim(0, 1)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    _save(figure, path)


def plot_error_against_size(series: Mapping[str, list[tuple[float, float, float]]], path: str | Path) -> None:
    """Median translation (cm) and rotation (deg) error against map size (MB), one line per series: ``series``
    maps a label to its ``(map MB, median cm, median deg)`` points (drawn in order of size)."""
    figure, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for label, points in series.items():
        sizes, t_cm, r_deg = zip(*sorted(points), strict=True) if points else ((), (), ())
        axes[0].plot(sizes, t_cm, "o-", label=label)
        axes[1].plot(sizes, r_deg, "o-", label=label)
    for axis, unit in zip(axes, ("median translation error (cm)", "median rotation error (deg)"), strict=True):
        axis.set_xlabel("map size (MB)")
        axis.set_ylabel(unit)
        axis.grid(alpha=0.3)
    axes[0].legend()
    figure.tight_layout()
    _save(figure, path)


def _save(figure, path: str | Path) -> None:
    try:
        with atomic_path(path) as temporary:
            figure.savefig(temporary, format="png", dpi=120, bbox_inches="tight")
    finally:
        plt.close(figure)
