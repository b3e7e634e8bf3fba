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
from ..gaussians import Gaussians

TILE = 16
"""Tile edge in pixels (Inria's BLOCK_X = BLOCK_Y)."""
NEAR_PLANE = 0.2
FOV_CLAMP = 1.3
LOW_PASS = 0.3
MAX_RADIUS = 2**31 - 1
"""Radii are clamped here (int32); a box that wide covers every tile of any image anyway."""
PROJECTION_CHUNK = 1 << 16
"""Gaussians projected per step: float64 temporaries of 0.5 MB; 2 to 8 % faster a 1M-Gaussian view than 1 << 15
(whose vectors stay under torch's 32768-element grain for two threads), the same numbers."""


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
        """(N,4) int64 tile boxes ``[x0, y0, x1, y1)`` of the radius squares (Inria's ``getRect``); empty
        where invalid."""
        rects = radius_tile_rects(self.means2d, self.radii.to(torch.float64), width, height)
        return torch.where(self.valid[:, None], rects, rects[:, :2].repeat(1, 2))


@dataclass
class Shapes:
    """The view-independent part of ``project`` for N Gaussians (``gaussian_shapes``), kept across the views of
    a pass: ``rotations (9, N)`` float64 row-major entries of each unit quaternion's rotation matrix, ``scales
    (3, N)`` float64 standard deviations (``exp(log_scales)``); 96 bytes a Gaussian."""

    rotations: torch.Tensor
    scales: torch.Tensor


def gaussian_shapes(gaussians: Gaussians) -> Shapes:
    """Every Gaussian's ``Shapes`` (the numbers ``project`` computes for it in any view)."""
    n = len(gaussians)
    shapes = Shapes(torch.empty(9, n, dtype=torch.float64, device=gaussians.device),
                    torch.empty(3, n, dtype=torch.float64, device=gaussians.device))
    for start in range(0, n, PROJECTION_CHUNK):
        rows = slice(start, min(n, start + PROJECTION_CHUNK))
        shapes.rotations[:, rows], shapes.scales[:, rows] = _rotations_and_scales(gaussians.quats[rows],
                                                                                  gaussians.log_scales[rows])
    return shapes


def radius_tile_rects(means2d: torch.Tensor, radii: torch.Tensor, width: int, height: int) -> torch.Tensor:
    """(N,4) int64 ``[x0, y0, x1, y1)`` tiles touched by the squares of half-width ``radii`` (float64) around
    ``means2d``, as Inria's ``getRect`` (which works with pixel centres at integers: COLMAP's minus 0.5)."""
    grid = torch.tensor([tiles_x(width), tiles_y(height)], dtype=torch.float64, device=means2d.device)
    centre = means2d - 0.5
    radius = radii[:, None]
    low = torch.minimum(torch.floor((centre - radius) / TILE).clamp(min=0), grid)
    high = torch.minimum(torch.floor((centre + radius + TILE - 1) / TILE).clamp(min=0), grid)
    return torch.cat([low, high], dim=1).nan_to_num(0.0).to(torch.int64)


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


def project(gaussians: Gaussians, K, cam_from_world, width: int, height: int,
            shapes: Shapes | None = None) -> Projected:
    """Project every Gaussian into the view (module docstring); ``K``, ``cam_from_world``: numpy or torch;
    ``shapes``: ``gaussian_shapes(gaussians)`` when projecting them into many views (the same numbers, without
    computing the rotations and scales again each view)."""
    device = gaussians.device
    fx, fy, cx, cy, R, t = camera_tensors(K, cam_from_world, width, height, device)
    n = len(gaussians)
    projected = Projected(
        means2d=torch.zeros(n, 2, dtype=torch.float64, device=device),
        depths=torch.zeros(n, dtype=torch.float64, device=device),
        conics=torch.zeros(n, 3, dtype=torch.float32, device=device),
        radii=torch.zeros(n, dtype=torch.int32, device=device),
        valid=torch.zeros(n, dtype=torch.bool, device=device),
    )
    view = _View(
        R=R, t=t, width=width, height=height,
        focal=torch.tensor([fx, fy], dtype=torch.float64, device=device),
        principal=torch.tensor([cx, cy], dtype=torch.float64, device=device),
        # Jacobian clamp of x/z and y/z: 1.3x the field of view on each side of the principal point.
        low=torch.tensor([-FOV_CLAMP * cx / fx, -FOV_CLAMP * cy / fy], dtype=torch.float64, device=device),
        high=torch.tensor([FOV_CLAMP * (width - cx) / fx, FOV_CLAMP * (height - cy) / fy], dtype=torch.float64,
                          device=device),
    )
    for start in range(0, n, PROJECTION_CHUNK):
        rows = slice(start, min(n, start + PROJECTION_CHUNK))
        _project_chunk(gaussians.means[rows], gaussians.quats[rows], gaussians.log_scales[rows], view,
                       projected, start, shapes)
    return projected


@dataclass
class _View:
    R: torch.Tensor
    t: torch.Tensor
    width: int
    height: int
    focal: torch.Tensor
    principal: torch.Tensor
    low: torch.Tensor
    high: torch.Tensor


def _quaternion_map() -> tuple[torch.Tensor, torch.Tensor]:
    """(16, 9) map and (9,) offset with ``R.flatten() = offset + (q q^T / |q|^2).flatten() @ map`` for
    quaternions q = (w, x, y, z): the rotation matrix as one matrix product."""
    w, x, y, z = range(4)
    entries = [  # (row-major entry of R, constant, [(coefficient, i, j) of q_i q_j])
        (1, [(-2, y, y), (-2, z, z)]), (0, [(2, x, y), (-2, w, z)]), (0, [(2, x, z), (2, w, y)]),
        (0, [(2, x, y), (2, w, z)]), (1, [(-2, x, x), (-2, z, z)]), (0, [(2, y, z), (-2, w, x)]),
        (0, [(2, x, z), (-2, w, y)]), (0, [(2, y, z), (2, w, x)]), (1, [(-2, x, x), (-2, y, y)]),
    ]
    mapping = torch.zeros(16, 9, dtype=torch.float64)
    offset = torch.zeros(9, dtype=torch.float64)
    for k, (constant, terms) in enumerate(entries):
        offset[k] = constant
        for coefficient, i, j in terms:
            mapping[4 * i + j, k] += coefficient
    return mapping, offset


_QUAT_MAP, _QUAT_OFFSET = _quaternion_map()


def _rotations_and_scales(quats: torch.Tensor, log_scales: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(9, m)`` float64 rotation matrix entries (row-major) of the normalised ``quats (m, 4)`` and ``(3, m)``
    float64 ``exp(log_scales (m, 3))``, one contiguous vector per entry."""
    q = quats.to(torch.float64)
    q = q / q.norm(dim=1, keepdim=True)
    qq = (q[:, :, None] * q[:, None, :]).reshape(-1, 16)
    rotation = torch.addmm(_QUAT_OFFSET.to(q.device), qq, _QUAT_MAP.to(q.device)).T.contiguous()
    return rotation, torch.exp(log_scales.to(torch.float64)).T.contiguous()


def _project_chunk(means, quats, log_scales, view: _View, out: Projected, start: int,
                   shapes: Shapes | None) -> None:
    """Project rows ``start ..`` into ``out``; the covariance only for Gaussians whose radius bound reaches a
    tile (``lambda_max <= a + c + 0.32 <= ||J||_F^2 max_scale^2 + 0.92``); rotations and scales from ``shapes``
    where given."""
    p = torch.addmm(view.t, means.to(torch.float64), view.R.T)
    z = p[:, 2]
    in_front = z > NEAR_PLANE
    inv_z = torch.where(in_front, z, 1.0).reciprocal()
    xy = p[:, :2] * inv_z[:, None]
    means2d = torch.addcmul(view.principal, xy, view.focal)
    clamped = torch.clamp(xy, min=view.low, max=view.high)
    scale = view.focal * inv_z[:, None]  # f / z
    jacobian_norm2 = (scale * scale * (1.0 + clamped * clamped)).sum(1)
    max_scale = torch.exp(2.0 * log_scales.max(1).values.to(torch.float64))
    bound = 3.0 * torch.sqrt(jacobian_norm2 * max_scale + 0.92) + 1.0
    rects = radius_tile_rects(means2d, bound, view.width, view.height)
    maybe = in_front & (rects[:, 2] > rects[:, 0]) & (rects[:, 3] > rects[:, 1])
    rows = torch.nonzero(maybe).squeeze(1)
    end = start + means.shape[0]
    out.means2d[start:end] = means2d
    if rows.numel() == 0:
        return
    means2d = means2d[rows]
    # Structure of arrays from here: one contiguous (m,) vector per matrix entry (fast small-vector ops).
    # J R: row i = (f_i / z) (R_i - clamp(xy_i / z) R_2), the Jacobian at the clamped direction.
    R = view.R.tolist()
    scale, clamped = scale[rows].T.contiguous(), clamped[rows].T.contiguous()
    jacobian = [[torch.add(scale[i] * R[i][k], scale[i] * clamped[i], alpha=-R[2][k]) for k in range(3)]
                for i in range(2)]
    if shapes is None:
        rotation, scales = _rotations_and_scales(quats[rows], log_scales[rows])
    else:
        rotation, scales = shapes.rotations[:, rows + start], shapes.scales[:, rows + start]
    # A = J R Rg S (2 x 3), cov2d = A A^T.
    A = []
    for i in range(2):
        row = []
        for k in range(3):
            entry = jacobian[i][0] * rotation[k]
            entry.addcmul_(jacobian[i][1], rotation[3 + k]).addcmul_(jacobian[i][2], rotation[6 + k])
            row.append(entry.mul_(scales[k]))
        A.append(row)
    a = (A[0][0] * A[0][0]).addcmul_(A[0][1], A[0][1]).addcmul_(A[0][2], A[0][2]).add_(LOW_PASS)
    b = (A[0][0] * A[1][0]).addcmul_(A[0][1], A[1][1]).addcmul_(A[0][2], A[1][2])
    c = (A[1][0] * A[1][0]).addcmul_(A[1][1], A[1][1]).addcmul_(A[1][2], A[1][2]).add_(LOW_PASS)
    det = a * c - b * b
    mid = 0.5 * (a + c)
    lambda_max = mid + torch.sqrt(torch.clamp(mid * mid - det, min=0.1))
    radius = torch.ceil(3.0 * torch.sqrt(lambda_max))
    ok = (det != 0) & torch.isfinite(det + radius + means2d.sum(1))
    inv_det = torch.where(ok, det, 1.0).reciprocal()
    radius = torch.where(ok, radius, 0.0).clamp(max=MAX_RADIUS)
    rects = radius_tile_rects(means2d, radius, view.width, view.height)
    ok &= (rects[:, 2] > rects[:, 0]) & (rects[:, 3] > rects[:, 1])
    index = rows + start
    out.depths[index] = torch.where(ok, z[rows], 0.0)
    out.conics[index] = torch.stack([c * inv_det, -b * inv_det, a * inv_det], dim=1).to(torch.float32)
    out.radii[index] = torch.where(ok, radius, 0.0).to(torch.int32)
    out.valid[index] = ok
