"""The confidence gate: whether a pose PnP found is trusted, from its numbers alone (``LocalizationResult``'s
counts and how far the refinement moved it), against ``LocalizerConfig``'s thresholds. How the thresholds were
chosen: ``benchmarks/confidence_gate.py``, docs/RESULTS.md."""

from __future__ import annotations

import math

import numpy as np

from ..config import LocalizerConfig
from .result import LocalizationResult

LOW_CONFIDENCE = "low_confidence"
"""The failure reason of a pose the confidence gate does not pass (its failed tests are in ``doubts``)."""


def doubts(result: LocalizationResult, config: LocalizerConfig, refined: bool) -> list[str]:
    """The gate's tests that ``result`` fails, one line each (empty: confident). ``refined``: refinement ran, so
    its tests (``min_refined_inliers``, ``max_refine_rotation_deg``, ``max_refine_shift``) apply too."""
    tests = [
        (result.num_inliers >= config.min_inliers, f"inliers {result.num_inliers} < {config.min_inliers}"),
        (result.inlier_ratio >= config.min_inlier_ratio,
         f"inlier ratio {result.inlier_ratio:.3f} < {config.min_inlier_ratio}"),
    ]
    if refined:
        tests += [
            (result.num_refined_inliers >= config.min_refined_inliers,
             f"refined inliers {result.num_refined_inliers} < {config.min_refined_inliers}"),
            (result.refine_rotation_deg <= config.max_refine_rotation_deg,
             f"refinement turned the pose by {result.refine_rotation_deg:.2f} > {config.max_refine_rotation_deg} deg"),
            (result.refine_shift <= config.max_refine_shift,
             f"refinement moved the camera by {result.refine_shift:.3f} > {config.max_refine_shift} of the depth"),
        ]
    return [message for passed, message in tests if not passed]


def pose_change(first: np.ndarray, second: np.ndarray, points3d: np.ndarray) -> tuple[float, float]:
    """``(degrees, shift)`` from 4x4 world-to-camera pose ``first`` to ``second``: the angle of the relative
    rotation, and the distance between the camera centres per median depth of ``points3d`` (n, 3) under ``first``
    (inf when that depth is not positive or there are no points)."""
    relative = second[:3, :3] @ first[:3, :3].T
    degrees = math.degrees(math.acos(float(np.clip((np.trace(relative) - 1) / 2, -1.0, 1.0))))
    centres = [-pose[:3, :3].T @ pose[:3, 3] for pose in (first, second)]
    depth = float(np.median(points3d @ first[2, :3] + first[2, 3])) if len(points3d) else 0.0
    shift = float(np.linalg.norm(centres[1] - centres[0])) / depth if depth > 0 else math.inf
    return degrees, shift
