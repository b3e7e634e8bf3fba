"""Dense refinement of 2D-3D correspondences around a coarse pose, from the query's dense descriptor map.

Under a pose, every map point that projects into the query image is looked for in a window of
``(2 radius + 1)^2`` pixel centres around its projection: the pixel whose dense query descriptor has the
largest cosine with the point's map descriptor. A point is kept when that cosine is > ``min_score`` and the
best pixel is not on the window's border (a maximum the window cuts off is no local maximum); its 2D location
is then that pixel centre moved by a parabola fit through the scores of its neighbours, along x and along y
(at most half a pixel each way). The kept pairs go to PnP again (``localize.localize_image``).

Pixel convention: COLMAP's (the centre of pixel (x, y) at (x + 0.5, y + 0.5)); the dense map is ``(H, W, D)``
(channels last) at the query image's resolution, ``dense[y, x]`` being the descriptor at that pixel centre.
Poses are world-to-camera 4x4 arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

NEAR_PLANE = 1e-6
"""Points with a camera-frame depth at or below this (in map units) are behind the camera and skipped."""
CHUNK_POINTS = 4096
"""Map points scored at once: ``CHUNK_POINTS * (2 radius + 1)^2 * D`` floats (53 MB for radius 2, D 128)."""


class QueryCamera(Protocol):
    """What refinement needs of a query camera; a ``pycolmap.Camera`` is one (the method never imports pycolmap).

    ``width`` x ``height`` px; ``img_from_cam(points (N, 3), check_cheirality)`` -> ``(N, 2)`` COLMAP pixels of
    camera-frame points, its distortion included.
    """

    width: int
    height: int

    def img_from_cam(self, points: np.ndarray, check_cheirality: bool = ...) -> np.ndarray: ...


@dataclass(frozen=True)
class RefinedMatches:
    """``points2d (P, 2)`` float64 COLMAP pixels in the query, ``map_idx (P,)`` int64, ``scores (P,)`` float32."""

    points2d: np.ndarray
    map_idx: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return int(self.map_idx.shape[0])


def project_points(xyz: np.ndarray, camera: QueryCamera, cam_from_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP pixels ``(N, 2)`` of world points ``xyz (N, 3)`` through the pycolmap ``camera`` (its distortion
    included) and the indices ``(N,)`` of the points in front of the camera they belong to."""
    in_camera = np.asarray(xyz, dtype=np.float64) @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    in_front = np.nonzero(in_camera[:, 2] > NEAR_PLANE)[0]
    pixels = camera.img_from_cam(np.ascontiguousarray(in_camera[in_front]), check_cheirality=False)
    return np.asarray(pixels, dtype=np.float64).reshape(-1, 2), in_front


def _parabola_offset(left: torch.Tensor, centre: torch.Tensor, right: torch.Tensor) -> torch.Tensor:
    """Sub-pixel offset in [-0.5, 0.5] of the maximum of the parabola through (-1, left), (0, centre), (1, right)."""
    curvature = (left - 2 * centre + right).clamp(max=-1e-6)
    return (0.5 * (left - right) / curvature).clamp(-0.5, 0.5)


def refine_correspondences(
    dense: torch.Tensor,
    xyz: np.ndarray,
    map_descriptors: torch.Tensor,
    camera: QueryCamera,
    cam_from_world: np.ndarray,
    radius: int = 2,
    min_score: float = 0.75,
) -> RefinedMatches:
    """Correspondences of the map points ``xyz (M, 3)`` with descriptors ``map_descriptors (M, D)`` (L2-normalised,
    on the dense map's device) found in ``dense (H, W, D)`` (L2-normalised) around their projections under
    ``cam_from_world`` by ``camera`` (a pycolmap.Camera of the query image, H x W). See the module docstring."""
    if radius < 1:
        raise ValueError(f"refinement radius must be >= 1 pixel, got {radius}")
    height, width, dim = dense.shape
    if (camera.width, camera.height) != (width, height):
        raise ValueError(f"the dense map is {width}x{height} but the camera is {camera.width}x{camera.height}")
    if map_descriptors.shape != (len(xyz), dim):
        raise ValueError(f"map descriptors of shape {tuple(map_descriptors.shape)} for {len(xyz)} points of {dim}-D")
    pixels, in_front = project_points(xyz, camera, cam_from_world)
    # The pixel whose area holds the projection; far-off or non-finite projections (points near the camera
    # plane) are clipped outside the image first, so that no cast overflows.
    finite = np.isfinite(pixels).all(axis=1)[:, None]
    corner = np.floor(np.where(finite, np.clip(pixels, -1, max(width, height) + 1), -1)).astype(np.int64)
    inside = np.nonzero(
        (corner[:, 0] >= radius) & (corner[:, 0] < width - radius)
        & (corner[:, 1] >= radius) & (corner[:, 1] < height - radius)
    )[0]
    point_ids, corner = in_front[inside], corner[inside]
    side = 2 * radius + 1
    offsets = torch.arange(-radius, radius + 1, device=dense.device)
    window = (offsets[:, None] * width + offsets[None, :]).reshape(-1)  # row-major (dy, dx)
    flat_dense = dense.reshape(height * width, dim)
    corner_t = torch.from_numpy(corner).to(dense.device)
    ids_t = torch.from_numpy(point_ids).to(dense.device)
    kept_points, kept_ids, kept_scores = [], [], []
    for start in range(0, len(point_ids), CHUNK_POINTS):
        stop = start + CHUNK_POINTS
        centre_index = corner_t[start:stop, 1] * width + corner_t[start:stop, 0]
        gathered = flat_dense.index_select(0, (centre_index[:, None] + window).reshape(-1)).view(-1, side * side, dim)
        descriptors = map_descriptors[ids_t[start:stop]].to(dense.dtype)
        scores = torch.bmm(gathered, descriptors[:, :, None])[:, :, 0]
        best_score, best = scores.max(dim=1)
        best_y, best_x = best // side, best % side
        keep = (best_score > min_score) & (best_y > 0) & (best_y < side - 1) & (best_x > 0) & (best_x < side - 1)
        if not bool(keep.any()):
            continue
        grid = scores[keep].view(-1, side, side)
        rows = torch.arange(len(grid), device=dense.device)
        by, bx = best_y[keep], best_x[keep]
        centre = grid[rows, by, bx]
        dx = _parabola_offset(grid[rows, by, bx - 1], centre, grid[rows, by, bx + 1])
        dy = _parabola_offset(grid[rows, by - 1, bx], centre, grid[rows, by + 1, bx])
        base = corner_t[start:stop][keep] - radius + 0.5
        kept_points.append(torch.stack([base[:, 0] + bx + dx, base[:, 1] + by + dy], dim=1).double().cpu())
        kept_ids.append(ids_t[start:stop][keep].cpu())
        kept_scores.append(best_score[keep].float().cpu())
    if not kept_ids:
        return RefinedMatches(np.zeros((0, 2)), np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.float32))
    return RefinedMatches(
        points2d=torch.cat(kept_points).numpy(),
        map_idx=torch.cat(kept_ids).numpy().astype(np.int64),
        scores=torch.cat(kept_scores).numpy(),
    )
