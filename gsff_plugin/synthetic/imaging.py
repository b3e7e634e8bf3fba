"""Images of synthetic views: rendered with the project's rasterizer, then (for queries) degraded like a
real photo: exposure gain, a slight blur and sensor noise. Images are float32 (3, H, W) in [0, 1], RGB."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ..gaussians import Gaussians
from ..progress import progress
from ..raster import render
from ..views import View


def render_views(
    gaussians: Gaussians, views: list[View], background: tuple[float, float, float], desc: str = "rendering"
) -> list[torch.Tensor]:
    """One rendered (3, H, W) image per view (the rasterizer's ``render``, on the Gaussians' device, returned
    on the CPU)."""
    return [
        render(gaussians, v.K, v.cam_from_world, v.width, v.height, background)[0].cpu()
        for v in progress(views, desc=desc, unit="view")
    ]


def gaussian_blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of a (3, H, W) image, std ``sigma`` pixels, edges replicated."""
    if sigma <= 0.05:
        return image
    radius = max(1, math.ceil(4 * sigma))
    x = torch.arange(-radius, radius + 1, dtype=torch.float32)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()
    out = F.pad(image[:, None], (radius, radius, 0, 0), mode="replicate")
    out = F.conv2d(out, kernel.reshape(1, 1, 1, -1))
    out = F.pad(out, (0, 0, radius, radius), mode="replicate")
    return F.conv2d(out, kernel.reshape(1, 1, -1, 1))[:, 0]


def degrade(
    image: torch.Tensor, generator: torch.Generator, noise: float, max_blur: float, exposure: tuple[float, float]
) -> torch.Tensor:
    """``image`` times an exposure gain uniform in ``exposure``, blurred with a std uniform in [0, max_blur]
    pixels, plus Gaussian noise of std ``noise``, clamped to [0, 1]."""
    gain = exposure[0] + (exposure[1] - exposure[0]) * float(torch.rand(1, generator=generator))
    sigma = max_blur * float(torch.rand(1, generator=generator))
    out = gaussian_blur(image * gain, sigma)
    out = out + noise * torch.randn(out.shape, generator=generator)
    return out.clamp(0.0, 1.0)
