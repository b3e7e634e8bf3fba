"""Gaussians from points on surfaces: the flat, opaque splats a trained 3DGS puts on textured surfaces."""

from __future__ import annotations

import math

import torch

from ..gaussians import SH_C0, Gaussians, matrix_to_quaternion
from .surfaces import SurfaceSamples


def logit(p: torch.Tensor) -> torch.Tensor:
    """Inverse sigmoid of opacities in (0, 1)."""
    return torch.log(p) - torch.log1p(-p)


def make_gaussians(
    means: torch.Tensor, rotations: torch.Tensor, scales: torch.Tensor, opacities: torch.Tensor, colours: torch.Tensor
) -> Gaussians:
    """float32 Gaussians (SH degree 0) from means (N,3), rotations (N,3,3) (columns = axes), standard
    deviations (N,3), opacities (N,) in (0, 1) and RGB colours (N,3) in [0, 1]."""
    sh = ((colours.float().clamp(0, 1) - 0.5) / SH_C0)[:, None, :]
    return Gaussians(
        means=means.float().contiguous(),
        quats=matrix_to_quaternion(rotations.double()).float().contiguous(),
        log_scales=torch.log(scales.double()).float().contiguous(),
        opacity_logits=logit(opacities.double().clamp(1e-4, 1 - 1e-4)).float().contiguous(),
        sh=sh,
    )


def tangent_frames(normals: torch.Tensor, tangents: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """(N,3,3) rotations with columns (t1, t2, n): t1 is ``tangents`` turned by ``angles`` about ``normals``."""
    bitangents = torch.linalg.cross(normals, tangents)
    c, s = torch.cos(angles)[:, None], torch.sin(angles)[:, None]
    t1 = c * tangents + s * bitangents
    t2 = torch.linalg.cross(normals, t1)
    return torch.stack([t1, t2, normals], dim=2)


def flat_gaussians(samples: SurfaceSamples, spacing: float, generator: torch.Generator) -> Gaussians:
    """One flat Gaussian per sample: random in-plane orientation, tangent standard deviations around
    0.75 ``spacing`` (log-normal, anisotropic up to 10:7), 0.02 ``spacing`` along the normal, opacity in
    [0.9, 0.99] (opaque surfaces), colour = the sample's colour with 3 % noise. Near a surface's boundary
    the tangent stds shrink to half the distance to it (at least 0.3 ``spacing``), so edges stay sharp."""
    n = len(samples)
    options = {"generator": generator, "dtype": torch.float64}
    angles = torch.rand(n, **options) * math.pi
    rotations = tangent_frames(samples.normals, samples.tangents, angles)
    major = 0.75 * spacing * torch.exp(0.2 * torch.randn(n, **options))
    minor = major * (0.7 + 0.3 * torch.rand(n, **options))
    limit = (0.5 * samples.edge_distance).clamp_min(0.3 * spacing)
    major, minor = torch.minimum(major, limit), torch.minimum(minor, limit)
    scales = torch.stack([major, minor, torch.full_like(major, 0.02 * spacing)], 1)
    opacities = 0.9 + 0.09 * torch.rand(n, **options)
    colours = samples.colours * (1 + 0.03 * torch.randn(n, 1, generator=generator))
    return make_gaussians(samples.points, rotations, scales, opacities, colours)


def transform_gaussians(gaussians: Gaussians, rotation: torch.Tensor, translation: torch.Tensor) -> Gaussians:
    """The Gaussians moved by the rigid map ``x -> rotation x + translation`` (float64 (3,3), (3,))."""
    means = gaussians.means.double() @ rotation.T + translation
    rotations = rotation @ gaussians.rotations.double()
    return Gaussians(
        means=means.float(),
        quats=matrix_to_quaternion(rotations).float(),
        log_scales=gaussians.log_scales,
        opacity_logits=gaussians.opacity_logits,
        sh=gaussians.sh,
    )


def with_sh_degree(gaussians: Gaussians, degree: int) -> Gaussians:
    """The Gaussians with ``(degree + 1)^2`` SH coefficients: the DC term kept, higher bands zero (view-
    independent colour, as the rasterizer renders it)."""
    sh = torch.zeros(len(gaussians), (degree + 1) ** 2, 3)
    sh[:, 0] = gaussians.sh[:, 0]
    return Gaussians(gaussians.means, gaussians.quats, gaussians.log_scales, gaussians.opacity_logits, sh)
