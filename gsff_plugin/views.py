"""Camera views at the working resolution, shared by map building and localization.

Pixel convention (COLMAP's, used everywhere in this package unless a name says otherwise): the top-left
corner of the image is (0, 0) and the centre of pixel (x, y) is (x + 0.5, y + 0.5). ``K`` maps camera
coordinates to those continuous pixel coordinates. hloc keypoint files use centres at integers; adapters
convert at that boundary (hloc = colmap - 0.5).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch


@dataclass(frozen=True)
class View:
    """One undistorted pinhole view at the working resolution.

    ``K (3,3)`` float64 intrinsics in COLMAP's pixel convention; ``cam_from_world (4,4)`` float64
    world-to-camera (``p_cam = R p_world + t``); ``width``/``height`` in pixels of the working resolution.
    ``image_path`` is the original file; ``source_size`` is its (width, height) before resizing.
    ``distortion`` holds the source camera's OpenCV distortion coefficients ``(k1, k2, p1, p2)`` (dimensionless,
    in normalised camera coordinates, so valid at any resolution); empty for a pinhole camera. ``K`` is then the
    pinhole camera the image is undistorted to (the camera's own focal length and principal point).
    """

    name: str
    image_path: Path
    K: np.ndarray
    cam_from_world: np.ndarray
    width: int
    height: int
    source_size: tuple[int, int] | None = None
    distortion: tuple[float, ...] = ()

    @property
    def camera_center(self) -> np.ndarray:
        """(3,) camera centre in world coordinates."""
        rotation, translation = self.cam_from_world[:3, :3], self.cam_from_world[:3, 3]
        return -rotation.T @ translation


def project_to_view(points: torch.Tensor, view: View) -> tuple[torch.Tensor, torch.Tensor]:
    """World points ``points (N, 3)`` through ``view``'s pose and pinhole K: COLMAP pixel coordinates ``(N, 2)``
    and camera-frame depths ``(N,)``, float64 on the points' device. Points at depth <= 0 are divided by 1
    instead (their pixels mean nothing: filter them by depth)."""
    K = torch.as_tensor(np.asarray(view.K), dtype=torch.float64, device=points.device)
    pose = torch.as_tensor(np.asarray(view.cam_from_world), dtype=torch.float64, device=points.device)
    in_camera = points.double() @ pose[:3, :3].T + pose[:3, 3]
    depth = in_camera[:, 2]
    pixels = (in_camera @ K.T)[:, :2] / torch.where(depth > 0, depth, 1.0)[:, None]
    return pixels, depth


def working_size(width: int, height: int, max_size: int) -> tuple[int, int]:
    """(width, height) resized so the longest edge is ``max_size`` (never upscaled), rounded to pixels."""
    scale = min(1.0, max_size / max(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


def scale_intrinsics(K: np.ndarray, source_size: tuple[int, int], target_size: tuple[int, int]) -> np.ndarray:
    """K for an image resized from ``source_size`` to ``target_size`` ((w, h) each), COLMAP pixel convention.

    With the corner at (0, 0) a resize is an exact per-axis scale of fx, cx (by w'/w) and fy, cy (by h'/h).
    """
    sx = target_size[0] / source_size[0]
    sy = target_size[1] / source_size[1]
    return np.diag([sx, sy, 1.0]) @ np.asarray(K, dtype=np.float64)
