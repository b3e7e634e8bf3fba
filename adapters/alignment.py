"""Frame check: do the Gaussians and the COLMAP model live in the same world frame?

Two shares, each near 1 for aligned inputs and near 0 when the Gaussians sit in another frame (the common
case: a nerfstudio export read without its dataparser_transforms.json):
- ``point_share``: of (a seeded sample of) the points3D, those with a Gaussian centre within
  ``radius_factor`` times the points' median nearest-neighbour distance;
- ``visible_share``: of (a seeded sample of) the Gaussians, those in front of (camera z > ``min_depth``, world
  units) and projecting inside at least one camera.

Thresholds: ``MIN_POINT_SHARE`` and ``MIN_VISIBLE_SHARE``, chosen from the shares measured on correct and on moved
inputs (docs/METHOD.md, "The frame check").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pycolmap
import torch

from gsff_plugin import logger
from gsff_plugin.build.select import knn_distances
from gsff_plugin.gaussians import Gaussians
from gsff_plugin.views import View

from .colmap import pose_matrix

MIN_POINT_SHARE = 0.75
"""Below it the Gaussians are likely in another frame (docs/METHOD.md, "The frame check")."""
MIN_VISIBLE_SHARE = 0.4
"""Below it the Gaussians are likely in another frame (docs/METHOD.md, "The frame check")."""
MAX_SCENE_SCALE = 100.0
"""A Gaussian whose largest standard deviation is over this many times the scene's extent is far beyond it."""
MAX_OVERSIZED_SHARE = 0.01
"""Over this share of such Gaussians stops a build (``oversized_share``; ``--allow-large-gaussians`` goes on)."""
MIN_GAUSSIANS = 100
"""Fewer Gaussians than this are named as too few when the frame check fails (a trained 3DGS has thousands)."""
MAX_FOCAL_EDGES = 100.0
"""A focal length over this many times the image's longest edge (a field of view under about 0.6 deg) is named
as wrong intrinsics when the frame check fails."""


@dataclass(frozen=True)
class AlignmentReport:
    """Result of ``check_alignment``; ``point_share``/``radius`` are None without points3D."""

    num_gaussians: int
    num_points: int
    num_cameras: int
    point_share: float | None
    radius: float | None
    visible_share: float
    likely_misaligned: bool

    def summary(self) -> str:
        points = (
            f"{self.point_share:.1%} of {self.num_points} points3D have a Gaussian within {self.radius:.4g}"
            if self.point_share is not None
            else "no points3D checked"
        )
        return (
            f"{points}; {self.visible_share:.1%} of {self.num_gaussians} Gaussians are in front of and "
            f"inside at least one of {self.num_cameras} cameras"
        )


def _cameras(source: pycolmap.Reconstruction | list[View]) -> list[tuple[np.ndarray, np.ndarray, int, int]]:
    """(K, cam_from_world 4x4, width, height) per registered image / view."""
    if isinstance(source, pycolmap.Reconstruction):
        cameras = []
        for image in source.images.values():
            if image.has_pose:
                camera = source.cameras[image.camera_id]
                cameras.append((np.asarray(camera.calibration_matrix()), pose_matrix(image.cam_from_world()),
                                camera.width, camera.height))
        return cameras
    return [(np.asarray(v.K), np.asarray(v.cam_from_world), v.width, v.height) for v in source]


def _sample(rows: torch.Tensor, max_rows: int, rng: np.random.Generator) -> torch.Tensor:
    """At most ``max_rows`` rows, drawn without replacement, in their original order."""
    if len(rows) <= max_rows:
        return rows
    return rows[torch.from_numpy(np.sort(rng.choice(len(rows), max_rows, replace=False)))]


def visible_mask(
    means: torch.Tensor, cameras: list[tuple[np.ndarray, np.ndarray, int, int]], min_depth: float
) -> torch.Tensor:
    """(N,) bool: in front (z > min_depth > 0) and inside the image of at least one camera (float64).

    Batched over blocks of cameras: with ``K [R | t] p = (z u, z v, z)`` and z > 0 the image test needs no
    division (``0 <= z u < z width``).
    """
    visible = torch.zeros(len(means), dtype=torch.bool)
    block = max(1, (1 << 20) // max(1, len(means)))
    for start in range(0, len(cameras), block):
        chunk = cameras[start : start + block]
        K = torch.from_numpy(np.stack([np.asarray(c[0], dtype=np.float64) for c in chunk]))
        pose = torch.from_numpy(np.stack([np.asarray(c[1], dtype=np.float64)[:3] for c in chunk]))
        size = torch.tensor([[c[2], c[3]] for c in chunk], dtype=torch.float64)
        projection = K @ pose  # (C,3,4)
        homogeneous = means @ projection[:, :, :3].transpose(1, 2) + projection[:, None, :, 3]  # (C,N,3)
        z = homogeneous[..., 2]
        inside = (homogeneous[..., :2] >= 0) & (homogeneous[..., :2] < z[..., None] * size[:, None, :])
        visible |= ((z > min_depth) & inside.all(dim=-1)).any(dim=0)
    return visible


def check_alignment(
    gaussians: Gaussians,
    reconstruction_or_views: pycolmap.Reconstruction | list[View],
    points_xyz: np.ndarray | None = None,
    radius_factor: float = 3.0,
    min_point_share: float = MIN_POINT_SHARE,
    min_visible_share: float = MIN_VISIBLE_SHARE,
    min_depth: float = 0.2,
    max_points: int = 500,
    max_gaussians: int = 100_000,
    seed: int = 0,
    warn: bool = True,
) -> AlignmentReport:
    """Compare Gaussian centres with the points3D and cameras (see the module docstring).

    Points come from ``points_xyz (P,3)`` if given, else from the reconstruction. ``likely_misaligned`` is set
    (and, with ``warn``, a warning logged) when ``point_share < min_point_share`` or ``visible_share <
    min_visible_share``.
    """
    rng = np.random.default_rng(seed)
    means = gaussians.means.detach().cpu().double()
    if points_xyz is None and isinstance(reconstruction_or_views, pycolmap.Reconstruction):
        points_xyz = np.array([p.xyz for p in reconstruction_or_views.points3D.values()]).reshape(-1, 3)
    cameras = _cameras(reconstruction_or_views)
    subset = _sample(means, max_gaussians, rng)
    visible_share = float(visible_mask(subset, cameras, min_depth).double().mean()) if len(subset) else 0.0
    point_share = radius = None
    num_points = 0
    if points_xyz is not None and len(points_xyz) >= 2 and len(means):
        points = torch.as_tensor(np.asarray(points_xyz, dtype=np.float64))
        sample = _sample(points, max_points, rng)
        num_points = len(sample)
        radius = radius_factor * float(knn_distances(sample, points, 2)[:, 1].median())
        point_share = float((knn_distances(sample, means, 1)[:, 0] <= radius).double().mean())
    report = AlignmentReport(
        num_gaussians=len(means),
        num_points=num_points,
        num_cameras=len(cameras),
        point_share=point_share,
        radius=radius,
        visible_share=visible_share,
        likely_misaligned=visible_share < min_visible_share
        or (point_share is not None and point_share < min_point_share),
    )
    if report.likely_misaligned and warn:
        logger.warning(
            "The Gaussians and the COLMAP model look like different frames: %s. Train the 3DGS on this "
            "COLMAP model, or, for a nerfstudio export, load it with its dataparser_transforms.json.",
            report.summary(),
        )
    return report


def misalignment_cause(num_gaussians: int, views: list[View]) -> str | None:
    """What makes a failed frame check likelier than another frame, in words, or None: fewer than
    ``MIN_GAUSSIANS`` Gaussians, or a view whose focal length is over ``MAX_FOCAL_EDGES`` image edges."""
    if num_gaussians < MIN_GAUSSIANS:
        return (f"the 3DGS holds only {num_gaussians} Gaussians (a trained one has thousands or more): is it the "
                "model trained on these images?")
    for view in views:
        focal = float(max(view.K[0][0], view.K[1][1]))
        edge = max(view.width, view.height)
        if focal > MAX_FOCAL_EDGES * edge:
            degrees = np.degrees(2 * np.arctan(edge / (2 * focal)))
            return (f"the camera of {view.name} has a focal length of {focal:.4g} px for a {view.width}x"
                    f"{view.height} image (a {degrees:.2g} deg field of view): check the COLMAP cameras' intrinsics")
    return None


def oversized_share(gaussians: Gaussians, points_xyz: np.ndarray | None, views: list[View]) -> tuple[float, float]:
    """``(share, extent)``: the share of the Gaussians whose largest standard deviation is over
    ``MAX_SCENE_SCALE`` times the scene's extent, and that extent (world units): the diagonal of the box of the
    middle 98 % of the points3D ``(P, 3)``, or of the views' camera centres where there are fewer than 10 points."""
    if points_xyz is not None and len(points_xyz) >= 10:
        corners = np.percentile(np.asarray(points_xyz, dtype=np.float64), [1, 99], axis=0)
    else:
        centres = np.array([-np.asarray(v.cam_from_world)[:3, :3].T @ np.asarray(v.cam_from_world)[:3, 3]
                            for v in views]).reshape(-1, 3)
        corners = np.stack([centres.min(0), centres.max(0)]) if len(centres) else np.zeros((2, 3))
    extent = float(np.linalg.norm(corners[1] - corners[0]))
    if not len(gaussians) or extent <= 0:
        return 0.0, extent
    largest = gaussians.log_scales.detach().double().max(dim=1).values.cpu()
    return float((largest > np.log(MAX_SCENE_SCALE * extent)).double().mean()), extent
