"""Colour rendering with the same compositing (Inria 3DGS semantics; see ``torch_backend``).

``rgb = sum_n w_n c_n + T background`` and ``alpha = 1 - T`` per pixel, compositing every Gaussian of a
tile until all its pixels stop (T < 1e-4) or its list ends. Colours are per Gaussian: the DC term
(``Gaussians.rgb``) or spherical harmonics up to ``sh_degree`` evaluated along the ray from the camera
centre to the Gaussian's centre (Inria), then ``+ 0.5`` and clamped to [0, 1] like ``Gaussians.rgb``.
"""

from __future__ import annotations

import torch

from ..errors import InvalidConfigError
from ..gaussians import SH_C0, Gaussians
from .projection import camera_tensors, project
from .tiles import build_tile_lists, tile_pixels
from .torch_backend import T_MIN, composite
from .weights import DEFAULT_BUDGET, TORCH_BLOCK

SH_C1 = 0.4886025119029199
SH_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792,
         0.5462742152960396)
SH_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
         1.445305721320277, -0.5900435899266435)


def render(gaussians: Gaussians, K, cam_from_world, width: int, height: int, background=(0.0, 0.0, 0.0),
           sh_degree: int = 0, budget: int = DEFAULT_BUDGET) -> tuple[torch.Tensor, torch.Tensor]:
    """``(rgb (3,H,W) float32, alpha (H,W) float32)`` of the view, on the Gaussians' device.

    ``K``/``cam_from_world`` as for ``project``; ``background``: 3 floats; ``sh_degree`` <= the Gaussians'.
    """
    if not 0 <= sh_degree <= gaussians.sh_degree:
        raise InvalidConfigError(
            f"sh_degree = {sh_degree}: must be between 0 and the Gaussians' SH degree {gaussians.sh_degree}"
        )
    device = gaussians.device
    background = torch.as_tensor(background, dtype=torch.float32, device=device).reshape(3)
    projected = project(gaussians, K, cam_from_world, width, height)
    opacities = gaussians.opacities.to(torch.float32)
    lists = build_tile_lists(projected, opacities, width, height, budget, TORCH_BLOCK)
    if sh_degree == 0:
        colors = gaussians.rgb.to(torch.float32)
    else:
        *_, R, t = camera_tensors(K, cam_from_world, width, height, device)
        directions = gaussians.means.to(torch.float64) + (R.T @ t)  # mean - camera centre
        colors = sh_colors(gaussians.sh, directions, sh_degree)
    pixels = tile_pixels(width, height, TORCH_BLOCK, device)
    result = composite(lists, projected.means2d, projected.conics, opacities, pixels, stop=T_MIN,
                       budget=budget, colors=colors)
    inside = pixels >= 0
    transmittance = torch.empty(height * width, dtype=torch.float32, device=device)
    transmittance[pixels[inside]] = result.transmittance[inside]
    rgb = torch.empty(height * width, 3, dtype=torch.float32, device=device)
    rgb[pixels[inside]] = result.color[inside]
    rgb += transmittance[:, None] * background
    return rgb.T.reshape(3, height, width).contiguous(), (1.0 - transmittance).reshape(height, width)


def sh_colors(sh: torch.Tensor, directions: torch.Tensor, degree: int) -> torch.Tensor:
    """(N,3) float32 colours from SH coefficients ``sh (N,K,3)`` up to ``degree`` along ``directions (N,3)``
    (any length; normalised here), ``+ 0.5`` and clamped to [0, 1]."""
    x, y, z = (directions / directions.norm(dim=1, keepdim=True)).to(sh.dtype).unbind(1)
    basis = [torch.full_like(x, SH_C0)]
    if degree >= 1:
        basis += [-SH_C1 * y, SH_C1 * z, -SH_C1 * x]
    if degree >= 2:
        xx, yy, zz, xy, yz, xz = x * x, y * y, z * z, x * y, y * z, x * z
        basis += [SH_C2[0] * xy, SH_C2[1] * yz, SH_C2[2] * (2 * zz - xx - yy), SH_C2[3] * xz,
                  SH_C2[4] * (xx - yy)]
    if degree >= 3:
        basis += [SH_C3[0] * y * (3 * xx - yy), SH_C3[1] * xy * z, SH_C3[2] * y * (4 * zz - xx - yy),
                  SH_C3[3] * z * (2 * zz - 3 * xx - 3 * yy), SH_C3[4] * x * (4 * zz - xx - yy),
                  SH_C3[5] * z * (xx - yy), SH_C3[6] * x * (xx - 3 * yy)]
    basis = torch.stack(basis, dim=1)  # (N, (degree + 1)^2)
    color = torch.einsum("nk,nkc->nc", basis, sh[:, : basis.shape[1]])
    return (color + 0.5).clamp(0.0, 1.0).to(torch.float32)
