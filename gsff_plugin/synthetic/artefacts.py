"""What photometric 3DGS training leaves besides clean surface splats.

- large, flattened blobs just behind the surfaces (they fill low-texture areas and show through gaps),
- needles: Gaussians elongated along a surface,
- duplicates: jittered, overlapping copies of surface Gaussians (clone densification),
- floaters: small semi-transparent Gaussians in free space,
- haze: large, nearly transparent Gaussians in free space.
"""

from __future__ import annotations

import math

import torch

from ..gaussians import Gaussians
from .presets import ArtefactConfig
from .splats import make_gaussians, tangent_frames
from .surfaces import Surface, sample_points


def _uniform(generator: torch.Generator, n: int, bounds: tuple[float, float]) -> torch.Tensor:
    low, high = bounds
    return low + (high - low) * torch.rand(n, generator=generator, dtype=torch.float64)


def _log_uniform(generator: torch.Generator, n: int, bounds: tuple[float, float]) -> torch.Tensor:
    return torch.exp(_uniform(generator, n, (math.log(bounds[0]), math.log(bounds[1]))))


def _random_rotations(generator: torch.Generator, n: int) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=1, dim2=2))[:, None, :]
    return q * torch.sign(torch.linalg.det(q))[:, None, None]


def large_blobs(
    surfaces: list[Surface], count: int, spacing: float, sizes: tuple[float, float], generator: torch.Generator
) -> Gaussians:
    """Blobs of tangent std ``sizes`` x ``spacing``, flattened 10:1, up to one normal std behind the surface,
    with the colour at their centre (darkened up to 15 %) and opacity 0.2-0.6."""
    samples = sample_points(surfaces, count, generator)
    sigma = spacing * _log_uniform(generator, count, sizes)
    rotations = tangent_frames(samples.normals, samples.tangents, _uniform(generator, count, (0, math.pi)))
    scales = torch.stack([sigma, sigma * _uniform(generator, count, (0.4, 1.0)), 0.1 * sigma], 1)
    means = samples.points - samples.normals * (0.1 * sigma * _uniform(generator, count, (0.5, 1.0)))[:, None]
    colours = samples.colours * (0.85 + 0.15 * torch.rand(count, 1, generator=generator))
    return make_gaussians(means, rotations, scales, _uniform(generator, count, (0.2, 0.6)), colours)


def needles(
    surfaces: list[Surface], count: int, spacing: float, lengths: tuple[float, float], generator: torch.Generator
) -> Gaussians:
    """Gaussians along the surface: std ``lengths`` x ``spacing`` along a random tangent, 0.3 ``spacing``
    across, thin along the normal, 0.3 ``spacing`` behind it, opacity 0.1-0.6."""
    samples = sample_points(surfaces, count, generator)
    rotations = tangent_frames(samples.normals, samples.tangents, _uniform(generator, count, (0, math.pi)))
    length = spacing * _log_uniform(generator, count, lengths)
    scales = torch.stack([length, torch.full_like(length, 0.3 * spacing), torch.full_like(length, 0.05 * spacing)], 1)
    means = samples.points - samples.normals * (0.3 * spacing)
    return make_gaussians(means, rotations, scales, _uniform(generator, count, (0.1, 0.6)), samples.colours)


def duplicates(surface_gaussians: Gaussians, count: int, spacing: float, generator: torch.Generator) -> Gaussians:
    """Copies of ``count`` random surface Gaussians moved by up to 0.3 ``spacing`` in their plane, with
    opacity scaled by 0.5-1 and 5 % colour noise."""
    ids = torch.randperm(len(surface_gaussians), generator=generator)[:count]
    copy = surface_gaussians[ids]
    rotations = copy.rotations.double()
    shift = (torch.rand(len(ids), 2, generator=generator, dtype=torch.float64) * 2 - 1) * 0.3 * spacing
    means = copy.means.double() + (rotations[:, :, :2] @ shift[:, :, None])[:, :, 0]
    opacities = copy.opacities.double() * _uniform(generator, len(ids), (0.5, 1.0))
    colours = copy.rgb * (1 + 0.05 * torch.randn(len(ids), 1, generator=generator))
    return make_gaussians(means, rotations, copy.scales.double(), opacities, colours)


def volume_gaussians(
    low: torch.Tensor,
    high: torch.Tensor,
    count: int,
    sizes: tuple[float, float],
    opacities: tuple[float, float],
    colours: torch.Tensor,
    generator: torch.Generator,
) -> Gaussians:
    """Gaussians uniform in the box [low, high] (float64 (3,)), random orientation, stds log-uniform in
    ``sizes`` (anisotropic up to 3:1), opacities uniform in ``opacities``, colours drawn from ``colours (C,3)``."""
    means = low + (high - low) * torch.rand(count, 3, generator=generator, dtype=torch.float64)
    sigma = _log_uniform(generator, count, sizes)
    scales = sigma[:, None] * (1 / 3 + 2 / 3 * torch.rand(count, 3, generator=generator, dtype=torch.float64))
    pick = torch.randint(len(colours), (count,), generator=generator)
    return make_gaussians(
        means, _random_rotations(generator, count), scales, _uniform(generator, count, opacities), colours[pick]
    )


KINDS = ("surface", "large", "needle", "duplicate", "floater", "haze")
"""Labels of the Gaussians ``add_artefacts`` returns (index = label)."""


def add_artefacts(
    surface_gaussians: Gaussians,
    surfaces: list[Surface],
    spacing: float,
    free_low: torch.Tensor,
    free_high: torch.Tensor,
    config: ArtefactConfig,
    generator: torch.Generator,
) -> tuple[Gaussians, torch.Tensor]:
    """``surface_gaussians`` followed by every kind of artefact, counts as ``config``'s fractions of them,
    and a label per Gaussian (int8, an index into ``KINDS``).

    Floaters and haze go in the free-space box [free_low, free_high] (layout frame), coloured like the scene.
    """
    n = len(surface_gaussians)
    palette = surface_gaussians.rgb[torch.randint(n, (256,), generator=generator)]
    grey = palette.mean(1, keepdim=True).expand(-1, 3) * 0.5 + 0.25
    makers = {
        "large": (config.large, lambda k: large_blobs(surfaces, k, spacing, config.large_size, generator)),
        "needle": (config.needles, lambda k: needles(surfaces, k, spacing, config.needle_length, generator)),
        "duplicate": (config.duplicates, lambda k: duplicates(surface_gaussians, k, spacing, generator)),
        "floater": (
            config.floaters,
            lambda k: volume_gaussians(free_low, free_high, k, config.floater_size, (0.1, 0.7), palette, generator),
        ),
        "haze": (
            config.haze,
            lambda k: volume_gaussians(free_low, free_high, k, config.haze_size, (0.01, 0.04), grey, generator),
        ),
    }
    parts, labels = [surface_gaussians], [torch.zeros(n, dtype=torch.int8)]
    for kind, (fraction, make) in makers.items():
        if (k := round(fraction * n)) > 0:
            parts.append(make(k))
            labels.append(torch.full((k,), KINDS.index(kind), dtype=torch.int8))
    return Gaussians.cat(parts), torch.cat(labels)
