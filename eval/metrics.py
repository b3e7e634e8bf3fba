"""Pose errors and recall against ground truth, the way hloc's Cambridge/7Scenes evaluation scores them.

Per ground-truth query: translation error = distance between the camera centres (metres), rotation error =
angle of ``R_gt^T R_est`` (degrees). A query without an estimate counts as (inf, 180 deg). Medians are over
all ground-truth queries; recall at (t, r) is the fraction with ``t_err < t and r_err < r`` (strict), over
all of them. Estimated names that match no ground-truth query are kept in ``PoseErrors.unmatched``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from gsff_plugin import logger
from gsff_plugin.errors import NameMismatchError

MISSING_ROTATION_DEG = 180.0


@dataclass(frozen=True)
class Threshold:
    """A recall threshold: translation in metres and rotation in degrees (both strict upper bounds)."""

    t_m: float
    r_deg: float

    @property
    def key(self) -> str:
        """Report key in centimetres and degrees, e.g. ``"25cm2deg"``, ``"500cm10deg"``."""
        return f"{round(self.t_m * 100, 6):g}cm{round(self.r_deg, 6):g}deg"


HLOC_THRESHOLDS = tuple(
    Threshold(t, r) for t, r in ((0.01, 1), (0.02, 2), (0.03, 3), (0.05, 5), (0.25, 2), (0.5, 5), (5.0, 10))
)
"""hloc's recall thresholds: 1cm/1deg, 2cm/2deg, 3cm/3deg, 5cm/5deg, 25cm/2deg, 50cm/5deg, 5m/10deg."""

_UNITS_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
_THRESHOLD_PATTERN = re.compile(
    r"^\s*([0-9]*\.?[0-9]+)\s*(mm|cm|m)\s*[,/]?\s*([0-9]*\.?[0-9]+)\s*(deg|°)\s*$"
)


def parse_threshold(text: str) -> Threshold:
    """``"10cm,1deg"``, ``"0.5m,5deg"``, ``"25cm2deg"`` or ``"5mm/0.5deg"`` to a :class:`Threshold`."""
    match = _THRESHOLD_PATTERN.match(text)
    if match is None:
        raise ValueError(
            f"threshold {text!r}: write a distance with mm/cm/m and an angle in deg, e.g. 10cm,1deg"
        )
    distance, unit, angle, _ = match.groups()
    return Threshold(float(distance) * _UNITS_M[unit], float(angle))


@dataclass(frozen=True)
class PoseErrors:
    """Errors of every ground-truth query, in ground-truth order.

    ``t_err (N,)`` metres (inf where not localized), ``r_err (N,)`` degrees (180 where not localized),
    ``localized (N,)`` bool; ``unmatched``: estimated names with no ground truth (not in the statistics above,
    reported beside them).
    """

    names: list[str]
    t_err: np.ndarray
    r_err: np.ndarray
    localized: np.ndarray
    unmatched: list[str]


def camera_centers(cam_from_world: np.ndarray) -> np.ndarray:
    """(N,4,4) world-to-camera poses to (N,3) camera centres ``-R^T t`` in world coordinates."""
    rotations, translations = cam_from_world[:, :3, :3], cam_from_world[:, :3, 3]
    return -np.einsum("nji,nj->ni", rotations, translations)


def nearest_rotations(matrices: np.ndarray) -> np.ndarray:
    """(N,3,3) nearest rotation matrices (Frobenius norm, via SVD) of almost-orthonormal (N,3,3) matrices.

    Poses read from files (e.g. 7Scenes ``pose.txt``) are orthonormal to a few 1e-4 only; without this, the
    trace of ``R_gt^T R_est`` can exceed 3 and clip a real error of tenths of a degree to 0.
    """
    u, _, vt = np.linalg.svd(matrices)
    fix = np.ones(matrices.shape[:-1])
    fix[..., -1] = np.sign(np.linalg.det(u @ vt))
    return (u * fix[..., None, :]) @ vt


def rotation_errors_deg(r_gt: np.ndarray, r_est: np.ndarray) -> np.ndarray:
    """(N,) angles in degrees of ``R_gt^T R_est`` for (N,3,3) rotations, each first made exactly orthonormal
    (``nearest_rotations``); the cosine is clipped to [-1, 1]."""
    trace = np.einsum("nij,nij->n", nearest_rotations(r_gt), nearest_rotations(r_est))  # trace(R_gt^T R_est)
    return np.degrees(np.arccos(np.clip((trace - 1) / 2, -1.0, 1.0)))


def compute_errors(
    gt: Mapping[str, np.ndarray], estimates: Mapping[str, np.ndarray], label: str = ""
) -> PoseErrors:
    """Errors of ``estimates`` against ``gt`` (both ``{name: (4,4) cam_from_world}``).

    Warns with the list of estimated names that match no ground truth; raises :class:`NameMismatchError` when
    none of them does (a different naming scheme, not a bad localizer).
    """
    names = list(gt)
    prefix = f"{label}: " if label else ""
    unmatched = [name for name in estimates if name not in gt]
    if unmatched and len(unmatched) == len(estimates):
        raise NameMismatchError(
            f"{prefix}none of the {len(estimates)} estimated names matches a ground-truth name "
            f"(e.g. estimate {unmatched[0]!r}, ground truth {names[0]!r}); name them as the ground truth"
        )
    if unmatched:
        shown = ", ".join(unmatched[:10]) + (
            f", ... ({len(unmatched) - 10} more)" if len(unmatched) > 10 else ""
        )
        logger.warning(
            "%s%d estimated name(s) match no ground-truth query (counted in num_unmatched, not scored): %s",
            prefix,
            len(unmatched),
            shown,
        )
    localized = np.array([name in estimates for name in names], dtype=bool)
    t_err = np.full(len(names), np.inf)
    r_err = np.full(len(names), MISSING_ROTATION_DEG)
    found = [name for name in names if name in estimates]
    if found:
        gt_poses = np.stack([gt[name] for name in found])
        est_poses = np.stack([estimates[name] for name in found])
        t_err[localized] = np.linalg.norm(camera_centers(gt_poses) - camera_centers(est_poses), axis=1)
        r_err[localized] = rotation_errors_deg(gt_poses[:, :3, :3], est_poses[:, :3, :3])
    return PoseErrors(names, t_err, r_err, localized, unmatched)


def all_thresholds(extra: Iterable[Threshold] = ()) -> list[Threshold]:
    """hloc's thresholds followed by ``extra`` ones not already among them (by key)."""
    thresholds = list(HLOC_THRESHOLDS)
    keys = {threshold.key for threshold in thresholds}
    for threshold in extra:
        if threshold.key not in keys:
            thresholds.append(threshold)
            keys.add(threshold.key)
    return thresholds


def recall(errors: PoseErrors, thresholds: Iterable[Threshold]) -> dict[str, float]:
    """``{key: fraction of all ground-truth queries with t_err < t and r_err < r}``."""
    return {
        threshold.key: float(np.mean((errors.t_err < threshold.t_m) & (errors.r_err < threshold.r_deg)))
        for threshold in thresholds
    }


def recall_by_group(errors: PoseErrors, groups: dict[str, str], threshold: Threshold) -> dict[str, float]:
    """``{group: recall at threshold over the queries of that group}``; ``groups``: query name -> group (queries
    not in it belong to none)."""
    by_group = {}
    for group in sorted(set(groups.values())):
        mask = np.array([groups.get(name) == group for name in errors.names], dtype=bool)
        hit = (errors.t_err[mask] < threshold.t_m) & (errors.r_err[mask] < threshold.r_deg)
        by_group[group] = float(np.mean(hit))
    return by_group


def summarize(errors: PoseErrors, extra_thresholds: Iterable[Threshold] = ()) -> dict:
    """The JSON report of one scene: counts, medians (cm, deg) and recall at hloc's and ``extra`` thresholds.

    ``median_t_cm`` is ``inf`` when more than half the queries are not localized (``report.write_json`` stores
    it as null).
    """
    return {
        "num_queries": len(errors.names),
        "num_localized": int(errors.localized.sum()),
        "num_unmatched": len(errors.unmatched),
        "median_t_cm": float(np.median(errors.t_err) * 100),
        "median_r_deg": float(np.median(errors.r_err)),
        "recall": recall(errors, all_thresholds(extra_thresholds)),
        "unmatched": list(errors.unmatched),
    }


def average(summaries: Mapping[str, dict]) -> dict:
    """The paper's average row over scenes: plain means of the per-scene medians and recalls."""
    scenes = list(summaries.values())
    keys = [key for key in scenes[0]["recall"] if all(key in scene["recall"] for scene in scenes)]
    return {
        "num_scenes": len(scenes),
        "median_t_cm": float(np.mean([scene["median_t_cm"] for scene in scenes])),
        "median_r_deg": float(np.mean([scene["median_r_deg"] for scene in scenes])),
        "recall": {key: float(np.mean([scene["recall"][key] for scene in scenes])) for key in keys},
    }
