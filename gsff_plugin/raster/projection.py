"""EWA projection of 3D Gaussians into a pinhole view, with the semantics of the Inria 3DGS rasterizer.

Conventions: ``cam_from_world`` is world-to-camera (``p_cam = R p_world + t``), ``K`` maps camera coordinates
to COLMAP pixel coordinates (image corner at (0, 0), centre of pixel (x, y) at (x + 0.5, y + 0.5)).

Per Gaussian (Inria's ``preprocessCUDA``): culled when its camera depth is <= 0.2 (the near plane); the
Jacobian of the perspective map is taken at the centre with x/z and y/z clamped to 1.3 times the half field of
view on each side of the principal point (``1.3 cx / fx`` to the left, ``1.3 (width - cx) / fx`` to the
right; Inria's symmetric ``1.3 tan(fov_x / 2)`` when ``cx = width / 2``); 0.3 px^2 is added to the diagonal of
the 2D covariance (low-pass); the conic is its inverse, invalid when the determinant is 0; the radius is
``ceil(3 sqrt(lambda_max))`` px; the Gaussian is invalid when its radius box touches no 16x16 tile.
The projection runs in float64 (a float32 centre 300 px from the corner is off by 1e-5 px, enough to move
a weight by more than 1e-6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..errors import InvalidViewError
from ..gaussians import Gaussians, quaternion_to_matrix

TILE = 16
"""Tile edge in pixels (Inria's BLOCK_X = BLOCK_Y)."""
NEAR_PLANE = 0.2
FOV_CLAMP = 1.3
LOW_PASS = 0.3
MAX_RADIUS = 2**31 - 1
"""Radii are clamped here (int32); a box that wide covers every tile of any image anyway."""
PROJECTION_CHUNK = 1 << 19
"""Gaussians projected per step (bounds the float64 temporaries to about 150 MB)."""


@dataclass
class Projected:
    """N projected Gaussians (rows match the input; use ``valid``).

    ``means2d (N,2)`` float64 COLMAP pixel coordinates; ``depths (N,)`` float64 camera z; ``conics (N,3)``
    float32 ``[a, b, c]`` of the inverse 2D covariance (``d^T conic d = a dx^2 + 2 b dx dy + c dy^2``);
    ``radii (N,)`` int32 pixels (0 where invalid); ``valid (N,)`` bool: in front of the near plane, finite,
    invertible covariance, radius box on at least one tile.
    """

    means2d: torch.Tensor
    depths: torch.Tensor
    conics: torch.Tensor
    radii: torch.Tensor
    valid: torch.Tensor

    def tile_rects(self, width: int, height: int) -> torch.Tensor:
        """(N,4) int64 tile boxes ``[x0, y0, x1, y1)`` of the radius squares (Inria's ``getRect``).

        Inria works in pixel coordinates with centres at integers (COLMAP's minus 0.5); empty where invalid.
        """
        grid = torch.tensor([tiles_x(width), tiles_y(height)], device=self.means2d.device)
        centre = self.means2d - 0.5
        radius = self.radii.to(torch.float64)[:, None]
        low = torch.floor((centre - radius) / TILE).clamp(min=0).to(torch.int64)
        high = torch.floor((centre + radius + TILE - 1) / TILE).clamp(min=0).to(torch.int64)
        low = torch.minimum(low, grid)
        high = torch.minimum(high, grid)
        high = torch.where(self.valid[:, None], high, low)
        return torch.cat([low, high], dim=1)


def tiles_x(width: int) -> int:
    return (width + TILE - 1) // TILE


def tiles_y(height: int) -> int:
    return (height + TILE - 1) // TILE


def camera_tensors(K, cam_from_world, width: int, height: int, device: torch.device) -> tuple:
    """Check a view; return ``fx, fy, cx, cy`` (floats) and float64 ``R (3,3)``, ``t (3,)`` on ``device``.

    Raises InvalidViewError on non-finite values, skew, non-positive focal lengths or sizes, or an R that is
    not a rotation.
    """
    if int(width) != width or int(height) != height or width <= 0 or height <= 0:
        raise InvalidViewError(f"image size {width}x{height}: width and height must be positive integers")
    K = _as_float64(K, "K", ((3, 3),))
    pose = _as_float64(cam_from_world, "cam_from_world", ((4, 4), (3, 4)))
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    if not (fx > 0 and fy > 0) or K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise InvalidViewError(
            f"K = {K.tolist()}: expected a pinhole matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with "
            "fx, fy > 0 (undistort the camera first)"
        )
    rotation = pose[:3, :3]
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-5) or np.linalg.det(rotation) <= 0:
        raise InvalidViewError(
            "cam_from_world: the 3x3 block is not a rotation (R R^T != I or det <= 0); pass the "
            "world-to-camera rigid transform [R | t]"
        )
    R = torch.as_tensor(rotation, dtype=torch.float64, device=device)
    t = torch.as_tensor(pose[:3, 3], dtype=torch.float64, device=device)
    return fx, fy, cx, cy, R, t


def _as_float64(value, name: str, shapes: tuple[tuple[int, int], ...]) -> np.ndarray:
    array = value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else np.asarray(value)
    array = array.astype(np.float64)
    if array.shape not in shapes:
        raise InvalidViewError(f"{name} has shape {array.shape}, expected one of {list(shapes)}")
    if not np.isfinite(array).all():
        raise InvalidViewError(f"{name} has non-finite values (NaN or inf): {array.tolist()}")
    return array


def project(gaussians: Gaussians, K, cam_from_world, width: int, height: int) -> Projected:
    """Project every Gaussian into the view (module docstring); ``K``, ``cam_from_world``: numpy or torch."""
    device = gaussians.device
    fx, fy, cx, cy, R, t = camera_tensors(K, cam_from_world, width, height, device)
    n = len(gaussians)
    means2d = torch.zeros(n, 2, dtype=torch.float64, device=device)
    depths = torch.zeros(n, dtype=torch.float64, device=device)
    conics = torch.zeros(n, 3, dtype=torch.float32, device=device)
    radii = torch.zeros(n, dtype=torch.int32, device=device)
    valid = torch.zeros(n, dtype=torch.bool, device=device)
    limits = (FOV_CLAMP * cx / fx, FOV_CLAMP * (width - cx) / fx,
              FOV_CLAMP * cy / fy, FOV_CLAMP * (height - cy) / fy)
    for start in range(0, n, PROJECTION_CHUNK):
        rows = slice(start, min(n, start + PROJECTION_CHUNK))
        part = _project_chunk(gaussians[rows], fx, fy, cx, cy, R, t, limits)
        means2d[rows], depths[rows], conics[rows], radii[rows], valid[rows] = part
    projected = Projected(means2d, depths, conics, radii, valid)
    rects = projected.tile_rects(width, height)
    on_tiles = (rects[:, 2] > rects[:, 0]) & (rects[:, 3] > rects[:, 1])
    projected.valid &= on_tiles
    projected.radii[~projected.valid] = 0
    return projected


def _project_chunk(gaussians: Gaussians, fx, fy, cx, cy, R, t, limits):
    p = gaussians.means.to(torch.float64) @ R.T + t
    x, y, z = p.unbind(1)
    in_front = z > NEAR_PLANE
    z_safe = torch.where(in_front, z, torch.ones_like(z))
    means2d = torch.stack([fx * x / z_safe + cx, fy * y / z_safe + cy], dim=1)
    # Jacobian at the centre, its direction clamped to 1.3x the field of view (as Inria).
    tx = (x / z_safe).clamp(-limits[0], limits[1]) * z_safe
    ty = (y / z_safe).clamp(-limits[2], limits[3]) * z_safe
    row0 = (fx / z_safe)[:, None] * R[0] - (fx * tx / z_safe**2)[:, None] * R[2]
    row1 = (fy / z_safe)[:, None] * R[1] - (fy * ty / z_safe**2)[:, None] * R[2]
    jacobian_world = torch.stack([row0, row1], dim=1)  # (n, 2, 3): J R, world -> pixel
    scaled_axes = quaternion_to_matrix(gaussians.quats.to(torch.float64)) * torch.exp(
        gaussians.log_scales.to(torch.float64)
    )[:, None, :]
    A = jacobian_world @ scaled_axes  # cov2d = A A^T
    a = (A[:, 0] * A[:, 0]).sum(1) + LOW_PASS
    b = (A[:, 0] * A[:, 1]).sum(1)
    c = (A[:, 1] * A[:, 1]).sum(1) + LOW_PASS
    det = a * c - b * b
    ok = in_front & (det != 0) & torch.isfinite(det) & torch.isfinite(means2d).all(1)
    det_safe = torch.where(ok, det, torch.ones_like(det))
    conics = torch.stack([c / det_safe, -b / det_safe, a / det_safe], dim=1)
    mid = 0.5 * (a + c)
    lambda_max = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
    radius = torch.ceil(3.0 * torch.sqrt(torch.where(ok, lambda_max, torch.zeros_like(lambda_max))))
    ok &= torch.isfinite(conics).all(1) & torch.isfinite(radius)
    radius = torch.where(ok, radius, torch.zeros_like(radius)).clamp(max=MAX_RADIUS)
    return means2d, torch.where(ok, z, 0.0), conics.to(torch.float32), radius.to(torch.int32), ok
