"""Initial Gaussians from a point cloud (COLMAP points3D), as 3DGS training starts."""

from __future__ import annotations

import math

import numpy as np
import torch

from gsff_plugin.build.select import knn_distances
from gsff_plugin.errors import InputFileError
from gsff_plugin.gaussians import SH_C0, Gaussians


def gaussians_from_points3d(
    xyz: np.ndarray | torch.Tensor, rgb: np.ndarray | torch.Tensor, k: int = 3, opacity: float = 0.5
) -> Gaussians:
    """Isotropic Gaussians at points ``xyz (N,3)`` coloured ``rgb (N,3) uint8``.

    Standard deviation: the mean distance to the ``k`` nearest other points (at least 1e-7 of the
    bounding-box diagonal, so duplicates stay finite); identity rotations; opacity ``opacity``; SH degree 0
    with DC ``(rgb / 255 - 0.5) / SH_C0``. float32 on the CPU.
    """
    xyz = torch.as_tensor(np.asarray(xyz), dtype=torch.float64).reshape(-1, 3)
    rgb = torch.as_tensor(np.asarray(rgb)).reshape(-1, 3)
    if len(xyz) < 2 or len(rgb) != len(xyz):
        raise InputFileError(
            f"gaussians_from_points3d: needs at least 2 points with one colour each, got {len(xyz)} points "
            f"and {len(rgb)} colours"
        )
    if not 0.0 < opacity < 1.0:
        raise ValueError(f"opacity must be in (0, 1), got {opacity}")
    distances = knn_distances(xyz, xyz, min(k, len(xyz) - 1) + 1)[:, 1:].mean(dim=1)  # the point itself dropped
    floor = max(1e-7 * float((xyz.amax(0) - xyz.amin(0)).norm()), 1e-30)
    n = len(xyz)
    return Gaussians(
        means=xyz.float(),
        quats=torch.tensor([1.0, 0.0, 0.0, 0.0]).repeat(n, 1),
        log_scales=distances.clamp_min(floor).log().float()[:, None].repeat(1, 3),
        opacity_logits=torch.full((n,), math.log(opacity / (1.0 - opacity))),
        sh=((rgb.double() / 255.0 - 0.5) / SH_C0).float()[:, None, :],
    )
