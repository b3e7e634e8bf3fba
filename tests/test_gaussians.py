"""Property tests of the Gaussian model: rotations, covariances, quaternion round trips, validation."""

import math

import pytest
import torch

from gsff_plugin.errors import InvalidGaussiansError
from gsff_plugin.gaussians import SH_C0, Gaussians, matrix_to_quaternion, quaternion_to_matrix


def random_gaussians(n: int, sh_size: int = 4, seed: int = 0, dtype=torch.float32) -> Gaussians:
    g = torch.Generator().manual_seed(seed)
    return Gaussians(
        means=torch.randn(n, 3, generator=g, dtype=dtype),
        quats=torch.randn(n, 4, generator=g, dtype=dtype) * 3,
        log_scales=torch.randn(n, 3, generator=g, dtype=dtype) - 2,
        opacity_logits=torch.randn(n, generator=g, dtype=dtype),
        sh=torch.randn(n, sh_size, 3, generator=g, dtype=dtype),
    )


def axis_angle_matrix(axes: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, an oracle independent of the quaternion code (float64)."""
    axes = axes / axes.norm(dim=1, keepdim=True)
    zero = torch.zeros_like(angles)
    x, y, z = axes.unbind(1)
    k = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], 1).reshape(-1, 3, 3)
    s, c = torch.sin(angles)[:, None, None], torch.cos(angles)[:, None, None]
    return torch.eye(3, dtype=axes.dtype) + s * k + (1 - c) * k @ k


def test_rotations_are_orthonormal_with_det_one():
    quats = torch.randn(2000, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1)) * 5
    rotations = quaternion_to_matrix(quats)
    eye = torch.eye(3, dtype=torch.float64).expand(2000, 3, 3)
    assert torch.allclose(rotations @ rotations.transpose(1, 2), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(rotations), torch.ones(2000, dtype=torch.float64), atol=1e-12)


def test_quaternion_to_matrix_matches_rodrigues():
    gen = torch.Generator().manual_seed(2)
    axes = torch.randn(500, 3, dtype=torch.float64, generator=gen)
    angles = torch.rand(500, dtype=torch.float64, generator=gen) * 2 * math.pi
    unit = axes / axes.norm(dim=1, keepdim=True)
    quats = torch.cat([torch.cos(angles / 2)[:, None], torch.sin(angles / 2)[:, None] * unit], 1)
    assert torch.allclose(quaternion_to_matrix(quats * 7.5), axis_angle_matrix(axes, angles), atol=1e-12)


ANGLE_RANGES = [(0.0, math.pi), (math.pi - 1e-3, math.pi), (math.pi - 1e-7, math.pi)]


@pytest.mark.parametrize("angle_range", ANGLE_RANGES, ids=["any", "near-180", "180"])
def test_matrix_to_quaternion_inverts_quaternion_to_matrix(angle_range):
    gen = torch.Generator().manual_seed(3)
    axes = torch.randn(1000, 3, dtype=torch.float64, generator=gen)
    lo, hi = angle_range
    angles = lo + (hi - lo) * torch.rand(1000, dtype=torch.float64, generator=gen)
    rotations = axis_angle_matrix(axes, angles)
    quats = matrix_to_quaternion(rotations)
    assert torch.allclose(quats.norm(dim=1), torch.ones(1000, dtype=torch.float64), atol=1e-12)
    assert bool((quats[:, 0] >= 0).all())
    assert torch.allclose(quaternion_to_matrix(quats), rotations, atol=1e-10)
    # the quaternion of Rodrigues' (axis, angle) is +-(cos(a/2), sin(a/2) axis)
    unit = axes / axes.norm(dim=1, keepdim=True)
    expected = torch.cat([torch.cos(angles / 2)[:, None], torch.sin(angles / 2)[:, None] * unit], 1)
    sign = torch.where((quats * expected).sum(1, keepdim=True) < 0, -1.0, 1.0)
    assert torch.allclose(quats, sign * expected, atol=1e-7)


def test_exact_half_turns():
    rotations = torch.diag_embed(torch.tensor([[1.0, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=torch.float64))
    expected = torch.tensor([[0.0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=torch.float64)
    quats = matrix_to_quaternion(rotations)
    sign = torch.where((quats * expected).sum(1, keepdim=True) < 0, -1.0, 1.0)
    assert torch.allclose(sign * quats, expected, atol=1e-15)


def test_covariances_symmetric_positive_definite_with_the_right_eigenvalues():
    gaussians = random_gaussians(1000, dtype=torch.float64)
    cov = gaussians.covariances
    assert torch.allclose(cov, cov.transpose(1, 2), atol=1e-15)
    eigenvalues = torch.linalg.eigvalsh(cov)
    assert bool((eigenvalues > 0).all())
    expected = torch.sort(gaussians.scales**2, dim=1).values
    assert torch.allclose(eigenvalues, expected, rtol=1e-9, atol=1e-14)
    # the rotation's columns are the eigenvectors: cov @ r_i = s_i^2 r_i
    r = gaussians.rotations
    assert torch.allclose(cov @ r, r * gaussians.scales[:, None, :] ** 2, rtol=1e-9, atol=1e-14)
    # float32 (as loaded from files) is symmetric and positive definite too
    cov32 = random_gaussians(1000).covariances
    assert torch.allclose(cov32, cov32.transpose(1, 2), atol=1e-7)
    assert bool((torch.linalg.eigvalsh(cov32.double()) > 0).all())


def test_scales_opacities_rgb():
    gaussians = random_gaussians(10, sh_size=1)
    assert torch.allclose(gaussians.scales, torch.exp(gaussians.log_scales))
    assert torch.allclose(gaussians.opacities, 1 / (1 + torch.exp(-gaussians.opacity_logits)))
    gaussians.sh[0, 0] = torch.tensor([0.0, 10.0, -10.0])
    assert torch.allclose(gaussians.rgb[0], torch.tensor([0.5, 1.0, 0.0]))
    assert gaussians.sh_degree == 0
    assert random_gaussians(3, sh_size=16).sh_degree == 3
    assert math.isclose(SH_C0, 1 / (2 * math.sqrt(math.pi)))


def test_indexing_and_cat():
    gaussians = random_gaussians(20)
    mask = torch.arange(20) % 3 == 0
    picked = gaussians[mask]
    assert len(picked) == 7 and torch.equal(picked.means, gaussians.means[mask])
    assert torch.equal(gaussians[torch.tensor([4, 2])].sh, gaussians.sh[[4, 2]])
    assert torch.equal(gaussians[5:8].opacity_logits, gaussians.opacity_logits[5:8])
    joined = Gaussians.cat([gaussians[:5], gaussians[5:]])
    for name in ("means", "quats", "log_scales", "opacity_logits", "sh"):
        assert torch.equal(getattr(joined, name), getattr(gaussians, name))
    with pytest.raises(InvalidGaussiansError, match="SH sizes differ"):
        Gaussians.cat([gaussians, random_gaussians(2, sh_size=1)])
    with pytest.raises(InvalidGaussiansError, match="at least one"):
        Gaussians.cat([])


def test_validate_accepts_valid_and_names_nan_field_and_count():
    gaussians = random_gaussians(50)
    assert gaussians.validate() is gaussians
    gaussians.log_scales[[3, 7, 9], 1] = float("nan")
    gaussians.log_scales[7, 2] = float("inf")
    with pytest.raises(InvalidGaussiansError, match=r"model.ply: field 'log_scales' .*in 3 of 50 rows"):
        gaussians.validate(source="model.ply")


def test_validate_zero_quaternion():
    gaussians = random_gaussians(10)
    gaussians.quats[[2, 5]] = 0.0
    with pytest.raises(InvalidGaussiansError, match=r"'quats' has 2 zero quaternions of 10 rows"):
        gaussians.validate()


def test_validate_inconsistent_lengths_and_sh_shape():
    gaussians = random_gaussians(10)
    gaussians.opacity_logits = gaussians.opacity_logits[:9]
    with pytest.raises(InvalidGaussiansError, match=r"'opacity_logits' has shape \(9,\), expected \(10,\)"):
        gaussians.validate()
    gaussians = random_gaussians(10, sh_size=5)
    with pytest.raises(InvalidGaussiansError, match=r"field 'sh' has shape \(10, 5, 3\)"):
        gaussians.validate()
