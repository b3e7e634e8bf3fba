"""Triangulation and reprojection on tensors, for the point refinement (``refine_points``).

Batched over points: ``N`` points, each seen in up to ``V`` views (``mask (N, V)`` says which observations
count), every view with intrinsics ``K (3, 3)`` and a world-to-camera pose ``(4, 4)``. COLMAP pixels (centre of
pixel (x, y) at (x + 0.5, y + 0.5)); float64 throughout; distances in the units of the map.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from ..views import View

GAUSS_NEWTON_STEPS = 5
"""Gauss-Newton iterations of each triangulation solve ."""


def window_bilinear(windows: torch.Tensor, rows: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
    """Descriptors ``(P, D)`` float32, L2-normalised: the windows ``windows[rows]`` (``windows (W, S*S, D)``,
    ``rows (P,)``) sampled bilinearly at ``position (P, 2)`` (x, y) in window pixels from the top-left entry,
    clamped to [0, S - 1]; only the four pixels around each position are read."""
    side = int(round(windows.shape[1] ** 0.5))
    position = position.float().clamp(0, side - 1)
    low = position.floor().clamp(max=side - 2).long()
    frac = position - low

    def at(dx: int, dy: int) -> torch.Tensor:
        return windows[rows, (low[:, 1] + dy) * side + low[:, 0] + dx].float()

    fx, fy = frac[:, :1], frac[:, 1:]
    value = (1 - fy) * ((1 - fx) * at(0, 0) + fx * at(1, 0)) + fy * ((1 - fx) * at(0, 1) + fx * at(1, 1))
    return F.normalize(value, dim=1)


def triangulate(
    observations: torch.Tensor, mask: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor,
    start: torch.Tensor | None = None,
) -> torch.Tensor:
    """World points ``(N, 3)`` float64 minimising the squared reprojection error of ``observations (N, V, 2)``
    (COLMAP pixels) where ``mask (N, V)``, in views with intrinsics ``K (N, V, 3, 3)`` and world-to-camera
    poses ``cam_from_world (N, V, 4, 4)``. Starts from the least-squares meeting point of the viewing rays (or
    ``start (N, 3)``), then ``GAUSS_NEWTON_STEPS`` Gauss-Newton steps. Points need >= 2 observations."""
    w = mask.double()[..., None, None]
    rotation, translation = cam_from_world[..., :3, :3], cam_from_world[..., :3, 3]
    if start is None:
        homogeneous = torch.cat([observations, torch.ones_like(observations[..., :1])], dim=-1)
        rays = torch.linalg.solve(K, homogeneous[..., None])
        directions = F.normalize((rotation.transpose(-1, -2) @ rays)[..., 0], dim=-1)
        centres = -(rotation.transpose(-1, -2) @ translation[..., None])[..., 0]
        eye = torch.eye(3, dtype=torch.float64, device=K.device)
        projector = w * (eye - directions[..., :, None] * directions[..., None, :])
        start = torch.linalg.solve(projector.sum(1) + 1e-9 * eye, (projector @ centres[..., None]).sum(1))[..., 0]
    point = start.double()
    for _ in range(GAUSS_NEWTON_STEPS):
        residual, jacobian = _reprojection(point, observations, K, rotation, translation)
        hessian = (w * jacobian.transpose(-1, -2) @ jacobian).sum(1)
        gradient = (w * jacobian.transpose(-1, -2) @ residual[..., None]).sum(1)
        damping = 1e-9 * hessian.diagonal(dim1=-2, dim2=-1).sum(-1)[:, None, None] * torch.eye(3, device=K.device)
        point = point + torch.linalg.solve(hessian + damping, gradient)[..., 0]
    return point


def _reprojection(point, observations, K, rotation, translation):
    """Residuals ``observation - projection (N, V, 2)`` and their Jacobians d projection / d point ``(N, V, 2, 3)``."""
    in_camera = (rotation @ point[:, None, :, None])[..., 0] + translation
    image = (K @ in_camera[..., None])[..., 0]
    depth = image[..., 2:].clamp(min=1e-12)
    projected = image[..., :2] / depth
    zero = torch.zeros_like(depth)
    one = torch.ones_like(depth)
    d_projection = torch.stack([torch.cat([one, zero, -projected[..., :1]], -1),
                                torch.cat([zero, one, -projected[..., 1:]], -1)], dim=-2) / depth[..., None]
    return observations - projected, d_projection @ K @ rotation


def residuals(point: torch.Tensor, observations: torch.Tensor, K: torch.Tensor, cam_from_world: torch.Tensor):
    """Reprojection errors ``(N, V)`` in px of ``point (N, 3)`` against ``observations (N, V, 2)``."""
    residual, _ = _reprojection(point.double(), observations, K, cam_from_world[..., :3, :3],
                                cam_from_world[..., :3, 3])
    return residual.norm(dim=-1)


def project(points: torch.Tensor, K: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """COLMAP pixels ``(P, 2)`` and camera-frame depths ``(P,)`` of ``points (P, 3)`` in views ``K (P, 3, 3)``,
    ``pose (P, 4, 4)``."""
    in_camera = (pose[:, :3, :3] @ points[..., None])[..., 0] + pose[:, :3, 3]
    image = (K @ in_camera[..., None])[..., 0]
    return image[:, :2] / image[:, 2:].clamp(min=1e-12), in_camera[:, 2]


def view_tensors(views: Sequence[View], device) -> tuple[torch.Tensor, torch.Tensor]:
    """Every view's intrinsics ``(V, 3, 3)`` and world-to-camera pose ``(V, 4, 4)``, float64 on ``device``."""
    K = torch.as_tensor(np.stack([v.K for v in views]), dtype=torch.float64, device=device)
    pose = torch.as_tensor(np.stack([v.cam_from_world for v in views]), dtype=torch.float64, device=device)
    return K, pose

