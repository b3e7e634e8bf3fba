"""Absolute pose from 2D-3D correspondences: pycolmap's LO-RANSAC P3P and non-linear refinement.

Points handed in are in COLMAP's pixel convention (the centre of pixel (x, y) at (x + 0.5, y + 0.5)) for the
image the ``camera`` describes; the pose is world-to-camera (``p_cam = R p_world + t``), a 4x4 float64 array.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap

from gsff_plugin import logger

from .colmap import pose_matrix

MIN_POINTS = 4
"""Fewest correspondences worth a RANSAC (P3P takes 3, plus one to check)."""


@dataclass(frozen=True)
class PoseEstimate:
    """``cam_from_world (4, 4)`` float64, ``num_inliers``, ``inlier_mask (m,)`` bool over the input points."""

    cam_from_world: np.ndarray
    num_inliers: int
    inlier_mask: np.ndarray


def _as_points(array, columns: int, name: str) -> np.ndarray:
    points = np.ascontiguousarray(np.asarray(array, dtype=np.float64))
    if points.ndim != 2 or points.shape[1] != columns:
        raise ValueError(f"{name} must be an (m, {columns}) array, got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"{name} holds non-finite values; drop those correspondences first")
    return points


def estimate_pose(
    points2d,
    points3d,
    camera: pycolmap.Camera,
    max_error: float = 12.0,
    min_trials: int = 1000,
    max_trials: int = 100000,
    confidence: float = 0.99999,
    seed: int | None = 0,
    refine: bool = True,
) -> PoseEstimate | None:
    """Pose of ``camera`` from ``points2d (m, 2)`` COLMAP pixels and ``points3d (m, 3)`` world points.

    RANSAC with ``max_error`` pixels, ``min_trials``..``max_trials`` iterations and ``confidence``, seeded by
    ``seed`` (the same inputs and seed give the same pose; ``None`` draws a fresh seed), then (``refine``) a
    robust non-linear refinement of the pose on the inliers (intrinsics fixed). Returns None when there are
    fewer than ``MIN_POINTS`` correspondences or pycolmap finds no pose; the reason goes to the debug log.
    """
    points2d = _as_points(points2d, 2, "points2d")
    points3d = _as_points(points3d, 3, "points3d")
    if len(points2d) != len(points3d):
        raise ValueError(f"{len(points2d)} 2D points but {len(points3d)} 3D points: they must pair up")
    if len(points2d) < MIN_POINTS:
        logger.debug("absolute pose: %d correspondences, fewer than %d", len(points2d), MIN_POINTS)
        return None
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = float(max_error)
    options.ransac.min_num_trials = int(min_trials)
    options.ransac.max_num_trials = int(max_trials)
    options.ransac.confidence = float(confidence)
    options.ransac.random_seed = -1 if seed is None else int(seed)
    if refine:
        refinement = pycolmap.AbsolutePoseRefinementOptions()
        refinement.refine_focal_length = False
        refinement.refine_extra_params = False
        result = pycolmap.estimate_and_refine_absolute_pose(points2d, points3d, camera, options, refinement)
    else:
        result = pycolmap.estimate_absolute_pose(points2d, points3d, camera, options)
    if result is None:
        logger.debug("absolute pose: pycolmap found no pose from %d correspondences", len(points2d))
        return None
    cam_from_world = pose_matrix(result["cam_from_world"])
    inlier_mask = np.asarray(result["inlier_mask"], dtype=bool).reshape(-1)
    return PoseEstimate(
        cam_from_world=cam_from_world, num_inliers=int(result["num_inliers"]), inlier_mask=inlier_mask
    )
